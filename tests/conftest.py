"""One torch thread: these tensors are small, and two threads on a shared 2-core machine are
far slower than one."""

import torch

torch.set_num_threads(1)
