"""One torch thread: these tensors are small, and two threads on a shared 2-core machine are
far slower than one. Property tests draw the same examples on every run (``derandomize``), so
that a run is reproducible; ``HYPOTHESIS_PROFILE=explore`` draws new ones."""

import os

import torch
from hypothesis import settings

torch.set_num_threads(1)
settings.register_profile("reproducible", derandomize=True, database=None)
settings.register_profile("explore")
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "reproducible"))
