"""Component-first vector helpers shared by the barrier rows and the QP.

Vectors are ``[d, ...]`` (the component dimension first, batch dimensions last): every operation
is then elementwise on large contiguous blocks, which is several times faster on CPU than tiny
trailing dimensions, eager or compiled (``torch.compile`` fuses such code into vectorised loops
over the batch; with ``[..., d]`` its innermost loops run over 2 or 3 elements: scalar code).
"""

from __future__ import annotations

import torch
from torch import Tensor


def dot(x: Tensor, y: Tensor) -> Tensor:
    """Inner product over the leading (component) dimension, unrolled: a reduction over a
    dimension of size 2 or 3 runs several times slower than the two or three products."""
    out = x[0] * y[0]
    for i in range(1, len(x)):
        out = out + x[i] * y[i]
    return out


def norm(x: Tensor) -> Tensor:
    """Euclidean norm over the leading dimension."""
    return dot(x, x).sqrt()


def any_along_first(x: Tensor) -> Tensor:
    """``x.any(0)`` of bool ``x`` ``[k, ...]``, as a float maximum: inductor compiles a bool
    reduction into per-element mask conversions (measured ~10x slower at 8 rows)."""
    if len(x) == 0:
        return x.new_zeros(x.shape[1:])
    return torch.where(x, 1.0, 0.0).amax(0) > 0


def to_components(x: Tensor, trailing: int) -> Tensor:
    """``x`` ``[*B, *T]`` with ``trailing`` dimensions ``T`` as ``[*reversed(T), *B]`` (a view):
    agents ``[*B, n, d]`` become ``[d, n, *B]``, radii ``[*B, m]`` become ``[m, *B]``."""
    batch = x.dim() - trailing
    return x.permute(*reversed(range(batch, x.dim())), *range(batch))


def from_components(x: Tensor, leading: int) -> Tensor:
    """Inverse of :func:`to_components`: ``[*L, *B]`` with ``leading`` dimensions ``L`` as
    ``[*B, *reversed(L)]`` (a view)."""
    return x.permute(*range(leading, x.dim()), *reversed(range(leading)))
