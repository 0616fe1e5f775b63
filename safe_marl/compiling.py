"""``torch.compile`` as the library uses it for its pure tensor functions (the QP's passes,
``PatrolEnv``'s step): one cached compiled version of each function."""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterable

import torch
from torch import Tensor

#: inductor splits kernels past 64 nodes (its default): the QP's unrolled search (~1,000
#: elementwise nodes) would pass its intermediates through memory instead of registers
FUSION_OPTIONS = {"max_fusion_size": 512}


@functools.cache
def compiled(fn: Callable[..., object]) -> Callable[..., object]:
    """``fn`` through ``torch.compile``, created once per function."""
    # one graph per shape family, dimension and dtype (the batch dynamic from the start where
    # the caller marks it, :func:`dynamic_batch`; elsewhere on its first change): more than
    # dynamo's default of 8, past which it would silently run eagerly
    torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, 64)
    return torch.compile(fn, options=FUSION_OPTIONS)


def dynamic_batch(tensors: Iterable[Tensor | None], dim: int = 0) -> None:
    """Mark ``dim`` of each tensor as the batch of a :func:`compiled` call: its first compile
    then serves every batch size, instead of a static graph that the second size replaces."""
    if not torch.compiler.is_compiling():  # inside an outer compiled graph the mark is moot
        for t in tensors:
            if t is not None:
                torch._dynamo.maybe_mark_dynamic(t, dim)
