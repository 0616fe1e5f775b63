"""``torch.compile`` as the library uses it for its pure tensor functions (the QP's passes,
``PatrolEnv``'s step): one cached compiled version of each function."""

from __future__ import annotations

import functools
from collections.abc import Callable

import torch


@functools.cache
def compiled(fn: Callable[..., object]) -> Callable[..., object]:
    """``fn`` through ``torch.compile``, created once per function."""
    # one graph per shape family, dimension and dtype (the batch size becomes dynamic on its
    # first change): more than dynamo's default of 8, past which it would silently run eagerly
    torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, 64)
    # inductor splits kernels past 64 nodes (its default): the QP's unrolled search (~1,000
    # elementwise nodes) would pass its intermediates through memory instead of registers
    return torch.compile(fn, options={"max_fusion_size": 512})
