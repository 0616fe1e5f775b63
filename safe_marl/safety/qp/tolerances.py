"""Feasibility tolerances of the batched QP (eq. 9) and the checks that use them."""

from __future__ import annotations

import functools
import math

import torch
from torch import Tensor

from safe_marl.components import dot

#: feasibility tolerance on normalised rows, relative to ``1 + ||u_hat|| + a_max``
_TOL = {torch.float64: 1e-9, torch.float32: 2e-5}
#: the float32 certificate's primal tolerance (relative like ``_TOL``), checked in float32 on
#: the action as returned: float32 residuals of rows that can bind are exact to ~2e-7 (1 +
#: ||u||), so a float32 instance's action is feasible to float32 precision, not float64's
_PRIMAL_TOL_F32 = 1e-6
#: Gram determinant below which a row subset counts as linearly dependent
_MIN_DET = {torch.float64: 1e-12, torch.float32: 1e-7}


def _tolerance(u_hat: Tensor, radius: Tensor, unit: float) -> Tensor:
    """Feasibility tolerance ``[N]`` of instances ``u_hat`` ``[d, N]``, scaled like them."""
    # a comparison, not isinf: inductor compiles isinf to a scalar loop (radius >= 0)
    finite_r = torch.where(radius < math.inf, radius, 0)
    return unit * (1 + dot(u_hat, u_hat).sqrt() + finite_r)


def _is_feasible(
    u: Tensor, A: Tensor, b: Tensor, radius: Tensor, tol: Tensor, unroll: bool = False
) -> Tensor:
    """``u`` ``[d, N]`` satisfies every row of ``A`` ``[d, k, N]``, ``b`` ``[k, N]`` and the
    norm bound, within ``tol``. ``unroll``: the rows' maximum as ``k`` elementwise maxima, which
    ``torch.compile`` fuses into the loop around it (a reduction is a loop of its own, which
    reads the rows from memory again)."""
    # reductions over rows in float (max violation): inductor compiles a bool ``all`` over the
    # rows into per-element mask conversions
    if not A.shape[1]:
        rows_ok = torch.ones_like(tol, dtype=torch.bool)
    elif unroll:
        rows_ok = (
            functools.reduce(torch.maximum, (dot(A[:, i], u) - b[i] for i in range(A.shape[1])))
            <= tol
        )
    else:
        rows_ok = (dot(A, u.unsqueeze(1)) - b).amax(0) <= tol
    return rows_ok & (dot(u, u).sqrt() <= radius + tol)


def _chunk_instances(chunk_size: int, k: int, d: int) -> int:
    """Instances per chunk: chunks bound the eager search's memory (instances times
    ``k^(d-1)`` sub-rows) to ``chunk_size``."""
    return max(1, chunk_size // max(1, k) ** (d - 1))
