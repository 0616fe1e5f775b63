"""The closed form of an active set: the solution, its multipliers and the float32
certificate (eq. 9's KKT conditions)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from safe_marl.components import dot
from safe_marl.safety.qp.tolerances import _MIN_DET, _TOL, _tolerance

# Internally vectors are component-first (:mod:`safe_marl.components`): ``[d, ...]``,
# row sets ``[slot, d, ...]``.


# The closed form and its certificate index rows as ``A_S[slot][component]``, each ``[N]``: under
# ``torch.compile`` every operation then has the batch's shape and the whole pass is one loop
# over the batch (``[slot, d, N]`` tensors would be a dozen loops through memory); eager, the
# ``[slot, d, N]`` tensor of a gather is indexed the same way.


def _gram(A_S: Sequence[Sequence[Tensor]], pad: Sequence[Tensor]) -> list[list[Tensor]]:
    """Gram matrix ``G[s][t] = A_S[s] . A_S[t]`` of the active rows, with 1 on the diagonal of
    the padded slots (which are zero rows) so that it stays invertible."""
    slots = range(len(A_S))
    return [[dot(A_S[s], A_S[t]) + (pad[s] if s == t else 0) for t in slots] for s in slots]


def _gram_adjugate(g: Sequence[Sequence[Tensor]]) -> tuple[list[list[Tensor]], Tensor]:
    """Adjugate and determinant of a symmetric ``d x d`` matrix of ``[N]`` entries, d = 1-3."""
    d = len(g)
    if d == 1:
        return [[torch.ones_like(g[0][0])]], g[0][0]
    if d == 2:
        return [[g[1][1], -g[0][1]], [-g[1][0], g[0][0]]], g[0][0] * g[1][1] - g[0][1] * g[1][0]
    if d == 3:
        c00 = g[1][1] * g[2][2] - g[1][2] * g[2][1]
        c01 = g[1][2] * g[2][0] - g[1][0] * g[2][2]
        c02 = g[1][0] * g[2][1] - g[1][1] * g[2][0]
        c11 = g[0][0] * g[2][2] - g[0][2] * g[2][0]
        c12 = g[0][2] * g[1][0] - g[0][0] * g[1][2]
        c22 = g[0][0] * g[1][1] - g[0][1] * g[1][0]
        adj = [[c00, c01, c02], [c01, c11, c12], [c02, c12, c22]]
        return adj, g[0][0] * c00 + g[0][1] * c01 + g[0][2] * c02
    raise ValueError(f"the exact safety QP supports action dimension 2 or 3, got {d}")


def _combine(A_S: Sequence[Sequence[Tensor]], weights: Sequence[Tensor]) -> list[Tensor]:
    """``sum_s weights[s] A_S[s]``, per component."""
    return [dot([row[c] for row in A_S], weights) for c in range(len(A_S[0]))]


def _active_set_solution(
    u_hat: Tensor,
    A_S: Sequence[Sequence[Tensor]],
    b_S: Sequence[Tensor],
    pad: Sequence[Tensor],
    on_sphere: Tensor,
    radius: Tensor,
    certify: bool = False,
) -> Tensor | tuple[Tensor, Tensor]:
    """Closed-form solution of each active set (module docstring).

    ``u_hat`` ``[d, N]``; ``A_S[s][c]``, ``b_S[s]``, ``pad[s]`` ``[N]`` for ``d`` slots, padded
    slots zero and flagged by ``pad``; ``on_sphere``, ``radius`` ``[N]``. Returns ``u`` ``[d, N]``
    and, with ``certify``, whether its KKT multipliers are non-negative ``[N]``: ``u_hat - u``
    is a non-negative combination of the active rows and (if active) the sphere's normal, with
    the rows independent of each other and of the normal. Off the sphere ``u_hat - u = A_S^T
    lam``; on it ``u = c + s w`` (``c = A_S^T nu``) gives ``u_hat - u = A_S^T (lam - m nu) + m
    u`` with ``m = (1 - s) / s``: the multipliers fall out of the closed form (no second Gram
    system).
    """
    eps = _MIN_DET[u_hat.dtype]
    adj, det = _gram_adjugate(_gram(A_S, pad))
    safe_det = torch.where(det.abs() > 0, det, torch.ones_like(det))
    residual = [dot(row, u_hat) - b for row, b in zip(A_S, b_S, strict=True)]
    lam = [dot(adj_s, residual) / safe_det for adj_s in adj]  # adj is symmetric
    nu = [dot(adj_s, b_S) / safe_det for adj_s in adj]
    q = [x - y for x, y in zip(u_hat, _combine(A_S, lam), strict=True)]
    c = _combine(A_S, nu)
    rho2 = radius**2 - dot(c, c)
    w = [x - y for x, y in zip(q, c, strict=True)]
    w2 = dot(w, w)
    # double-where: square roots only see safe inputs, so no NaN/inf leaks into gradients
    use = on_sphere & (rho2 > 0) & (w2 > eps**2)
    scale = (
        torch.where(use, rho2, torch.ones_like(rho2)).sqrt()
        / torch.where(use, w2, torch.ones_like(w2)).sqrt()
    )
    u = torch.stack(
        [torch.where(use, c_i + scale * w_i, q_i) for c_i, w_i, q_i in zip(c, w, q, strict=True)]
    )
    if not certify:
        return u
    tol = _tolerance(u_hat, radius, _TOL[u_hat.dtype])
    m = torch.where(use, (1 - scale) / scale, 0)
    # the normal u / radius is independent of the rows: Gram determinant rho2 / radius^2
    ok = (det > eps) & (~on_sphere | (use & (rho2 > eps * radius**2) & (m * radius >= -tol)))
    for lam_s, nu_s, pad_s in zip(lam, nu, pad, strict=True):
        ok = ok & ((lam_s - m * nu_s >= -tol) | pad_s)
    return u, ok


def _slot_rows(
    A: Tensor, b: Tensor, sets: Tensor, unroll: bool = False
) -> tuple[Sequence[Sequence[Tensor]], Sequence[Tensor], Tensor]:
    """The active rows ``A_S[slot][component]`` (zero on padding), right sides ``b_S[slot]``,
    each ``[N]`` in float64 (the closed forms' dtype: two near-parallel rows divide by det ~
    angle^2 and cancel catastrophically in float32, 1e-2 errors at angle 1e-2), and padding
    flags ``[slot, N]`` of ``sets`` ``[slot, N]`` (``k`` = padding) from ``A`` ``[d, k, N]``,
    ``b`` ``[k, N]``. Converted once picked: torch 2.13's vector library has no float32 <->
    float64 conversion for AVX-512 or AVX2, so inductor's code converts through a scalar loop
    (docs/performance.md). ``unroll``: pick
    them by ``k`` selects, which ``torch.compile`` fuses and vectorises (a gather compiles to
    scalar indirect loads); eager, one gather (a ``[slot, d, N]`` tensor, indexed the same way)
    is fewer dispatches."""
    d, k, N = A.shape
    pad = sets == k
    slots = len(sets)
    if unroll or k == 0:
        A_S = [[A.new_zeros(N) for _ in range(d)] for _ in range(slots)]
        b_S = [b.new_zeros(N) for _ in range(slots)]
        for s in range(slots):
            for j in range(k):
                hit = sets[s] == j
                A_S[s] = [torch.where(hit, A[c, j], x) for c, x in enumerate(A_S[s])]
                b_S[s] = torch.where(hit, b[j], b_S[s])
        return [[a.double() for a in row] for row in A_S], [x.double() for x in b_S], pad
    idx = sets.clamp_max(k - 1)
    A_S = (
        A.unsqueeze(0)
        .expand(slots, d, k, N)
        .gather(2, idx.view(slots, 1, 1, N).expand(slots, d, 1, N))
        .squeeze(2)
    )
    return (
        torch.where(pad.unsqueeze(1), 0, A_S).double(),
        torch.where(pad, 0, b.gather(0, idx)).double(),
        pad,
    )


def _closed_form(
    u_hat: Tensor,
    A: Tensor,
    b: Tensor,
    radius: Tensor,
    sets: Tensor,
    on_sphere: Tensor,
    unroll: bool = False,
    certify: bool = False,
) -> Tensor | tuple[Tensor, Tensor]:
    """The solution ``[d, N]`` of each instance's active set (differentiable), in float64, and
    with ``certify`` its multipliers' sign test (:func:`_active_set_solution`)."""
    A_S, b_S, pad = _slot_rows(A, b, sets, unroll)
    return _active_set_solution(u_hat.double(), A_S, b_S, pad, on_sphere, radius.double(), certify)
