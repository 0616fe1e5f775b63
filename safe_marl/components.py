"""Tensor helpers shared by the env, the barrier rows and the QP (the safety package depends on
nothing else of this project).

Vectors are ``[d, ...]`` (the component dimension first, batch dimensions last): every operation
is then elementwise on large contiguous blocks, which is several times faster on CPU than tiny
trailing dimensions, eager or compiled (``torch.compile`` fuses such code into vectorised loops
over the batch; with ``[..., d]`` its innermost loops run over 2 or 3 elements: scalar code).

Compiled code built on these keeps bool tensors out of memory: inductor (torch 2.13, CPU) stores
and loads them element by element (docs/performance.md), so masks are folded into values and
flags are kept as integers.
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


def to_components(x: Tensor, trailing: int) -> Tensor:
    """``x`` ``[*B, *T]`` with ``trailing`` dimensions ``T`` as ``[*reversed(T), *B]`` (a view):
    agents ``[*B, n, d]`` become ``[d, n, *B]``, radii ``[*B, m]`` become ``[m, *B]``."""
    batch = x.dim() - trailing
    return x.permute(*reversed(range(batch, x.dim())), *range(batch))


def from_components(x: Tensor, leading: int) -> Tensor:
    """Inverse of :func:`to_components`: ``[*L, *B]`` with ``leading`` dimensions ``L`` as
    ``[*B, *reversed(L)]`` (a view)."""
    return x.permute(*range(leading, x.dim()), *reversed(range(leading)))


def component_first(x: Tensor, trailing: int) -> Tensor:
    """``x`` ``[*B, *T]`` with its shape and values, laid out batch-innermost in memory: a view
    of a contiguous :func:`to_components` copy. The env keeps its state this way, so that
    compiled code reading it through :func:`to_components` loads contiguous blocks."""
    return from_components(to_components(x, trailing).contiguous(), trailing)


def pairs_first(x: Tensor) -> Tensor:
    """Pairwise ``x`` ``[*B, n, k]`` (agent ``i``, entity ``j``) as ``[n, k, *B]`` (a view)."""
    return x.movedim((-2, -1), (0, 1))


def clip_to_norm(action: Tensor, a_max: float) -> Tensor:
    """Scale every action radially onto the ball ``||a||_2 <= a_max`` (the paper's bound).

    Actions inside the ball are returned unchanged; longer ones keep their direction.
    """
    # the norm of the action divided by its largest entry: no overflow for huge actions
    big = action.abs().amax(-1, keepdim=True).clamp_min(torch.finfo(action.dtype).tiny)
    norm = (action / big).norm(dim=-1, keepdim=True) * big
    scaled = (action / big) * (a_max / (action / big).norm(dim=-1, keepdim=True))
    return torch.where(norm > a_max, scaled, action)  # exactly ``action`` inside the ball


def off_diagonal(x: Tensor, features: int = 0) -> Tensor:
    """Entries ``[..., i, j, *F]`` with ``j != i`` of ``x`` ``[..., n, n, *F]`` (``features``
    trailing dimensions ``F``) as ``[..., n, n - 1, *F]``: slot ``s`` of row ``i`` holds ``j = s``
    if ``s < i`` else ``s + 1`` (the other agents in index order). Views
    and one copy, no index tensor: it fuses into elementwise code under ``torch.compile``."""
    dim = x.dim() - features - 2
    n = x.shape[dim]
    # row-major, the diagonal sits at every (n + 1)-th entry: drop the first, cut rows of n + 1
    flat = x.flatten(dim, dim + 1).narrow(dim, 1, n * n - 1)
    rows = flat.unflatten(dim, (n - 1, n + 1)).narrow(dim + 1, 0, n)
    return rows.flatten(dim, dim + 1).unflatten(dim, (n, n - 1))
