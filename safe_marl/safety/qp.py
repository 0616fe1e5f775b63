"""Exact batched safety QP (eq. 9): ``min 1/2 ||u - u_hat||^2  s.t.  A u <= b,  ||u|| <= a_max``.

The feasible set is convex, so the solution is the Euclidean projection of ``u_hat`` onto it,
found in two exact steps, neither iterative:

1. **Search** (:func:`_project`, no autograd): the incremental algorithm of Seidel's LP method,
   applied to the projection. Rows are added one at a time; when the current point violates the
   new row, the new optimum lies on that row's hyperplane (strict convexity) and solves the same
   problem one dimension lower, down to an interval in 1-D. Those lower problems do not depend on
   the current point, so they are solved for all rows at once, as elementwise tensor operations
   on the whole batch, and only the cheap choice runs row by row. It yields the active set: at
   most ``d`` rows, with or without the norm bound.
2. **Closed form** of that active set (:func:`_candidates`, float64, with autograd):

   - rows only: the projection of ``u_hat`` onto the affine set ``{A_S u = b_S}``,
     ``q = u_hat - A_S^T (A_S A_S^T)^{-1} (A_S u_hat - b_S)``;
   - rows and the norm bound: the point of that affine set on the sphere ``||u|| = a_max``
     nearest ``u_hat``, ``c + rho (q - c) / ||q - c||`` with ``c`` the set's minimal-norm point
     and ``rho = sqrt(a_max^2 - ||c||^2)``.

   Gradients w.r.t. ``u_hat``, ``A``, ``b`` and ``a_max`` are those of the active set's closed
   form (the standard QP-layer derivative, cf. OptNet).

float32 instances are searched in float32; near-parallel rows can then pick a wrong active set,
so every float32 result is certified in float64 (primal feasibility and non-negative KKT
multipliers) and the few that fail are searched again in float64.

Infeasible instances (the rows and the bound have no common point) fall back to the *least
maximal violation*: every normalised row (not the bound, norm or box: it stays hard) is relaxed
by the smallest ``t >= 0`` that makes the problem feasible (found by bisection on the exact
feasibility test), and the relaxed QP is solved. Such instances are flagged; the result is
always finite.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import torch
from torch import Tensor

#: feasibility tolerance on normalised rows, relative to ``1 + ||u_hat|| + a_max``
_TOL = {torch.float64: 1e-9, torch.float32: 2e-5}
#: Gram determinant below which a row subset counts as linearly dependent
_MIN_DET = {torch.float64: 1e-12, torch.float32: 1e-7}


class QPSolution(NamedTuple):
    """Result of :func:`solve_safety_qp`, every field with the batch shape ``[*B]`` (+ ``[d]``)."""

    action: Tensor  #: ``[*B, d]`` the safe action
    infeasible: Tensor  #: ``[*B]`` bool, the fallback relaxation was used
    active_rows: Tensor  #: ``[*B]`` long, linear rows active at the solution
    norm_active: Tensor  #: ``[*B]`` bool, the bound ``||u|| <= a_max`` is active
    relaxation: Tensor  #: ``[*B]`` the slack ``t`` added to every normalised row (0 if feasible)


# Internally vectors are *component-first*, ``[d, ...]``, and row sets ``[slot, d, ...]``: every
# operation is then elementwise on large contiguous blocks, which is several times faster on CPU
# than tiny trailing dimensions (batched matmul of 2 x 2 matrices is dominated by overhead).


def _dot(x: Tensor, y: Tensor) -> Tensor:
    """Inner product over the leading (component) dimension, unrolled: a reduction over a
    dimension of size 2 or 3 runs several times slower than the two or three products."""
    out = x[0] * y[0]
    for i in range(1, max(len(x), len(y))):
        out = out + x[i if len(x) > 1 else 0] * y[i if len(y) > 1 else 0]
    return out


def _gram(A_S: Tensor) -> Tensor:
    """Gram matrix ``[slot, slot, ...]`` of the rows ``A_S`` ``[slot, d, ...]``."""
    A_c = A_S.transpose(0, 1)
    return _dot(A_c.unsqueeze(2), A_c.unsqueeze(1))


def _gram_adjugate(g: Tensor) -> tuple[Tensor, Tensor]:
    """Adjugate ``[d, d, ...]`` and determinant of symmetric ``g`` ``[d, d, ...]``, d = 2, 3."""
    d = g.shape[0]
    if d == 2:
        adj = torch.stack([torch.stack([g[1, 1], -g[0, 1]]), torch.stack([-g[1, 0], g[0, 0]])])
        return adj, g[0, 0] * g[1, 1] - g[0, 1] * g[1, 0]
    if d == 3:
        c00 = g[1, 1] * g[2, 2] - g[1, 2] * g[2, 1]
        c01 = g[1, 2] * g[2, 0] - g[1, 0] * g[2, 2]
        c02 = g[1, 0] * g[2, 1] - g[1, 1] * g[2, 0]
        c11 = g[0, 0] * g[2, 2] - g[0, 2] * g[2, 0]
        c12 = g[0, 2] * g[1, 0] - g[0, 0] * g[1, 2]
        c22 = g[0, 0] * g[1, 1] - g[0, 1] * g[1, 0]
        adj = torch.stack([torch.stack([c00, c01, c02]), torch.stack([c01, c11, c12]),
                           torch.stack([c02, c12, c22])])
        return adj, g[0, 0] * c00 + g[0, 1] * c01 + g[0, 2] * c02
    raise ValueError(f"the exact safety QP supports action dimension 2 or 3, got {d}")


def _candidates(
    u_hat: Tensor, A_S: Tensor, b_S: Tensor, pad: Tensor, on_sphere: Tensor, radius: Tensor
) -> tuple[Tensor, Tensor]:
    """Closed-form candidate of each active set (module docstring) and whether it exists.

    ``u_hat`` ``[d, ...]``; ``A_S`` ``[d_slots, d, ...]`` with padded slots zero and flagged by
    ``pad`` ``[d_slots, ...]``; ``b_S`` ``[d_slots, ...]``; ``on_sphere``, ``radius`` ``[...]``
    (broadcastable). Returns ``u`` ``[d, ...]`` and ``exists`` ``[...]``.
    """
    eps = _MIN_DET[u_hat.dtype]
    d = A_S.shape[0]
    eye = torch.eye(d, dtype=A_S.dtype, device=A_S.device).view(d, d, *[1] * (A_S.dim() - 2))
    gram = _gram(A_S) + eye * pad.unsqueeze(0)
    adj, det = _gram_adjugate(gram)
    safe_det = torch.where(det.abs() > 0, det, torch.ones_like(det))
    residual = _dot(A_S.transpose(0, 1), u_hat.unsqueeze(1)) - b_S
    lam = _dot(adj, residual.unsqueeze(1)) / safe_det  # adj is symmetric
    nu = _dot(adj, b_S.unsqueeze(1)) / safe_det
    q = u_hat - _dot(A_S, lam.unsqueeze(1))
    c = _dot(A_S, nu.unsqueeze(1))
    rho2 = radius**2 - _dot(c, c)
    w = q - c
    w2 = _dot(w, w)
    # double-where: square roots only see safe inputs, so no NaN/inf leaks into gradients
    use = on_sphere & (rho2 > 0) & (w2 > eps**2)
    rho = torch.where(use, rho2, torch.ones_like(rho2)).sqrt()
    w_norm = torch.where(use, w2, torch.ones_like(w2)).sqrt()
    u = torch.where(use, c + (rho / w_norm) * w, q)
    exists = (det > eps) & (~on_sphere | (rho2 >= 0))
    return u, exists


def _tolerance(u_hat: Tensor, radius: Tensor, unit: float) -> Tensor:
    finite_r = torch.where(torch.isinf(radius), 0, radius)
    return unit * (1 + _dot(u_hat.T, u_hat.T).sqrt() + finite_r)


def _is_feasible(u: Tensor, A: Tensor, b: Tensor, radius: Tensor, tol: Tensor) -> Tensor:
    """``u`` ``[N, d]`` satisfies every row of ``A`` ``[N, k, d]`` and the norm bound."""
    rows_ok = (_dot(A.movedim(-1, 0), u.T.unsqueeze(-1)) <= b + tol.unsqueeze(-1)).all(-1)
    return rows_ok & (_dot(u.T, u.T).sqrt() <= radius + tol)


def _hyperplane_basis(a: Tensor) -> Tensor:
    """Orthonormal basis ``[d - 1, d, ...]`` of the hyperplane orthogonal to unit ``a``
    ``[d, ...]`` (``d`` = 2, 3; a zero ``a`` gets a zero basis)."""
    if a.shape[0] == 2:
        return torch.stack([-a[1], a[0]]).unsqueeze(0)
    # d = 3: cross ``a`` with the axis it is least aligned with, then complete the frame
    axis = torch.nn.functional.one_hot(a.abs().argmin(0), 3).movedim(-1, 0).to(a.dtype)
    t1 = torch.linalg.cross(a, axis, dim=0)
    t1 = t1 / _dot(t1, t1).sqrt().clamp_min(_MIN_DET[a.dtype])
    return torch.stack([t1, torch.linalg.cross(a, t1, dim=0)])


def _project(u_hat: Tensor, A: Tensor, b: Tensor, radius: Tensor, tol: Tensor,
             rows_in: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Project ``u_hat`` onto ``{A u <= b, ||u|| <= radius}`` exactly (call without autograd).

    Component-first: ``u_hat`` ``[d, *B]`` (any ``d >= 1``), ``A`` ``[d, k, *B]``, ``b``
    ``[k, *B]``, ``radius`` and ``tol`` ``[*B]``; ``rows_in`` (bool, broadcastable to
    ``[k, *B]``) selects the rows that count. A row with a zero normal is the constant
    ``0 <= b``. Incremental, as in Seidel's LP algorithm: with ``u_j`` the projection onto the
    ball and rows ``0..j``, ``u_j = u_{j-1}`` if that satisfies row ``j``; otherwise row ``j`` is
    active at ``u_j`` (strict convexity), so ``u_j`` solves the same problem one dimension lower,
    on row ``j``'s hyperplane with rows ``0..j-1`` and the ball's cut; if that is empty, so is the
    whole set. The lower problems do not depend on ``u_{j-1}``, so all ``k`` are solved at once
    (recursively, down to intervals in 1-D) and only the choice runs row by row: ``O(k^d)``
    elementwise work per instance in ``O(k d)`` batched operations. ``tol`` only judges
    emptiness; a row counts as violated when it is, exactly.

    Returns the projection ``[d, *B]``, its active rows ``[d, *B]`` (``k`` = none), whether the
    ball is active ``[*B]`` and whether the set is non-empty ``[*B]``.
    """
    d, k = A.shape[:2]
    eps, inf = _MIN_DET[A.dtype] ** 0.5, float("inf")
    if k and d == 1:  # an interval: clip to the tightest row bounds and the ball
        slope = A[0]
        up, down = slope > eps, slope < -eps
        flat_miss = ~(up | down) & (b < -tol)
        if rows_in is not None:
            up, down, flat_miss = up & rows_in, down & rows_in, flat_miss & rows_in
        ratio = b / slope
        hi_row, hi_arg = torch.where(up, ratio, inf).min(0)
        lo_row, lo_arg = torch.where(down, ratio, -inf).max(0)
        hi, lo = torch.minimum(hi_row, radius), torch.maximum(lo_row, -radius)
        s = u_hat[0]
        below, above = s < lo, ~(s < lo) & (s > hi)
        rows = torch.where(below & (lo_row >= -radius), lo_arg,
                           torch.where(above & (hi_row <= radius), hi_arg, k))
        on_sphere = (below & (lo_row < -radius)) | (above & (hi_row > radius))
        feasible = (lo <= hi + tol) & ~flat_miss.any(0)
        return s.clamp(lo, hi).unsqueeze(0), rows.unsqueeze(0), on_sphere, feasible

    n = _dot(u_hat, u_hat).sqrt()
    on_sphere = n > radius
    u = torch.where(on_sphere, u_hat * (radius / n), u_hat)
    rows = torch.full_like(u_hat, k, dtype=torch.long)
    if k == 0:
        return u, rows, on_sphere, torch.ones_like(on_sphere)
    norm = _dot(A, A).sqrt()  # unit rows: the hyperplane frames below assume them
    live = norm > eps
    flat_miss = ~live & (b < -tol)
    if rows_in is not None:
        live, flat_miss = live & rows_in, flat_miss & rows_in
    A, b = A / norm.clamp_min(eps), b / norm.clamp_min(eps)
    feasible = ~flat_miss.any(0)

    # row j's hyperplane {b_j a_j + T_j^T y}: row i < j reads (T_j a_i) y <= b_i - b_j a_i.a_j;
    # the lower problems have rows i and batch (j, *B)
    T = _hyperplane_basis(A)  # [d - 1, d, j, *B]
    batch_ones = [1] * (b.dim() - 1)
    earlier = torch.ones(k, k, dtype=torch.bool, device=A.device).triu(1).view(k, k, *batch_ones)
    sub_u, sub_rows, sub_sphere, sub_ok = _project(
        _dot(T.transpose(0, 1), u_hat.unsqueeze(1).unsqueeze(1)),  # [d - 1, j, *B]
        _dot(T.transpose(0, 1).unsqueeze(2), A.unsqueeze(2).unsqueeze(1)),  # [d - 1, i, j, *B]
        b.unsqueeze(1) - b.unsqueeze(0) * _dot(A.unsqueeze(2), A.unsqueeze(1)),  # [i, j, *B]
        (radius**2 - b**2).clamp_min(0).sqrt(),  # the ball's cut by the plane, [j, *B]
        tol.expand(b.shape),
        earlier & live.unsqueeze(1),
    )
    lifted = b * A + _dot(sub_u.unsqueeze(1), T)  # [d, j, *B]
    sub_ok = sub_ok & (b.abs() <= radius + tol)  # the plane meets the ball
    for j in range(k):
        violated = live[j] & (_dot(A[:, j], u) > b[j])
        u = torch.where(violated, lifted[:, j], u)
        row_j = torch.cat([torch.full_like(rows[:1], j), sub_rows[:, j]])
        rows = torch.where(violated, row_j, rows)
        on_sphere = torch.where(violated, sub_sphere[j], on_sphere)
        feasible = feasible & (~violated | sub_ok[j])
    return u, rows, on_sphere, feasible


def _search(u_hat: Tensor, A: Tensor, b: Tensor, radius: Tensor, tol: Tensor
            ) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`_project` of instance-first ``u_hat`` ``[N, d]``, ``A`` ``[N, k, d]``, ``b``
    ``[N, k]``: the active rows ``[N, d]``, ball flags and feasibility ``[N]``."""
    _, rows, on_sphere, feasible = _project(
        u_hat.T.contiguous(), A.permute(2, 1, 0).contiguous(), b.T.contiguous(), radius, tol)
    return rows.T, on_sphere, feasible


def _slot_rows(A: Tensor, b: Tensor, sets: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The active rows ``[d_slots, d, N]``, right sides ``[d_slots, N]`` and padding flags of
    ``sets`` ``[N, d_slots]`` (``k`` = padding) from ``A`` ``[N, k, d]``, ``b`` ``[N, k]``."""
    N, k, d = A.shape
    A_ext = torch.cat([A, A.new_zeros(N, 1, d)], 1)
    b_ext = torch.cat([b, b.new_zeros(N, 1)], 1)
    rows = torch.arange(N, device=A.device).unsqueeze(-1)
    return A_ext[rows, sets].permute(1, 2, 0), b_ext[rows, sets].T, (sets == k).T


def _closed_form(u_hat: Tensor, A: Tensor, b: Tensor, radius: Tensor, sets: Tensor,
                 on_sphere: Tensor) -> Tensor:
    """The solution ``[N, d]`` of each instance's active set (differentiable)."""
    A_S, b_S, pad = _slot_rows(A, b, sets)
    return _candidates(u_hat.T, A_S, b_S, pad, on_sphere, radius)[0].T


def _kkt_holds(u_hat: Tensor, u: Tensor, A: Tensor, b: Tensor, radius: Tensor, sets: Tensor,
               on_sphere: Tensor, unit: float) -> Tensor:
    """``u`` ``[N, d]`` is the projection: feasible, and ``u_hat - u`` is a non-negative
    combination of the active rows and (if active) the sphere's normal ``u / ||u||``."""
    A_S, _, pad = _slot_rows(A, b, sets)
    normal_slot = on_sphere & pad & (pad.cumsum(0) == 1)  # the first free slot takes the normal
    u_T = u.T
    A_S = torch.where(normal_slot.unsqueeze(1), u_T / _dot(u_T, u_T).sqrt().clamp_min(1e-300), A_S)
    pad = pad & ~normal_slot
    d = A_S.shape[0]
    eye = torch.eye(d, dtype=A.dtype, device=A.device).unsqueeze(-1)
    adj, det = _gram_adjugate(_gram(A_S) + eye * pad)
    lam = _dot(adj, _dot(A_S.transpose(0, 1), (u_hat - u).T.unsqueeze(1)).unsqueeze(1)) / det
    tol = _tolerance(u_hat, radius, unit)
    return (_is_feasible(u, A, b, radius, tol) & (det > _MIN_DET[A.dtype])
            & ((lam >= -tol) | pad).all(0))


@functools.cache
def _compiled_search() -> Callable[..., tuple[Tensor, Tensor, Tensor]]:
    return torch.compile(_search, dynamic=True)


def _least_violation(A: Tensor, b: Tensor, radius: Tensor, lin: Tensor, unit: float) -> Tensor:
    """Smallest ``t >= 0`` such that ``A u <= b + t lin, ||u|| <= radius`` is feasible (bisection).

    ``lin`` ``[k]`` is 1 on the linear rows, 0 on the box rows: the bound itself is never relaxed.
    """
    hi = (-b).amax(-1).clamp_min(0) * (1 + 1e-6) + 1e-12  # u = 0 is feasible at t = hi
    lo = torch.zeros_like(hi)
    zero = torch.zeros(A.shape[0], A.shape[-1], dtype=A.dtype, device=A.device)
    tol = _tolerance(zero, radius, unit)
    for _ in range(40 if A.dtype == torch.float64 else 24):
        mid = (lo + hi) / 2
        ok = _search(zero, A, b + mid.unsqueeze(-1) * lin, radius, tol)[2]
        hi, lo = torch.where(ok, mid, hi), torch.where(ok, lo, mid)
    # the test above accepts points violating by up to its tolerance, so ``hi`` may undercut the
    # exact minimum by that much; the relaxed set can then be empty for the exact candidates of
    # another ``u_hat`` (e.g. a tangent point of the sphere with rho^2 < 0). Two tolerances more
    # make it non-empty with interior, so the final search always finds its projection.
    return hi + 2 * tol


def solve_safety_qp(
    u_hat: Tensor,
    A: Tensor,
    b: Tensor,
    row_mask: Tensor | None = None,
    a_max: float | Tensor = 1.0,
    bound: str = "norm",
    chunk_size: int = 1 << 20,
    compile: bool = False,
) -> QPSolution:
    """Solve eq. 9 exactly for every instance of a batch.

    Args:
        u_hat: ``[*B, d]`` nominal actions, ``d`` = 2 or 3, float32 or float64 (searched in
            that dtype, closed form in float64; the result has the input's dtype).
        A: ``[*B, k, d]`` constraint rows (``k`` may be 0).
        b: ``[*B, k]`` right-hand sides.
        row_mask: ``[*B, k]`` bool, ``False`` rows are ignored (padding). Rows with a zero normal
            are ignored too.
        a_max: bound on the action, float or tensor broadcastable to ``[*B]``.
        bound: ``"norm"`` for ``||u||_2 <= a_max`` (the paper) or ``"box"`` for
            ``|u_i| <= a_max``.
        chunk_size: bounds the search's memory (instances times ``k^(d-1)``), not results.
        compile: run the search through ``torch.compile`` (inductor fuses its elementwise
            operations into a few loops: several times faster on large batches, one compile of
            ~10-30 s per row count and dimension; needs a C++ compiler on CPU).

    Returns:
        :class:`QPSolution`; ``action`` is differentiable w.r.t. ``u_hat``, ``A``, ``b``, ``a_max``.
    """
    if u_hat.dim() < 1 or u_hat.shape[-1] not in (2, 3):
        raise ValueError(f"u_hat must be [*B, d] with d = 2 or 3, got shape {tuple(u_hat.shape)}")
    if u_hat.dtype not in _TOL:
        raise ValueError(f"u_hat must be float32 or float64, got {u_hat.dtype}")
    batch, d = u_hat.shape[:-1], u_hat.shape[-1]
    if A.shape[:-2] != batch or A.shape[-1] != d or b.shape != A.shape[:-1]:
        raise ValueError(f"A must be [*B, k, {d}] and b [*B, k] for u_hat {tuple(u_hat.shape)}, "
                         f"got A {tuple(A.shape)}, b {tuple(b.shape)}")
    if row_mask is not None and (row_mask.shape != b.shape or row_mask.dtype != torch.bool):
        raise ValueError(f"row_mask must be a bool tensor shaped like b {tuple(b.shape)}, got "
                         f"{row_mask.dtype} {tuple(row_mask.shape)}")
    if bound not in ("norm", "box"):
        raise ValueError(f"bound must be 'norm' or 'box', got {bound!r}")
    radius = torch.as_tensor(a_max, dtype=u_hat.dtype, device=u_hat.device).expand(batch)
    if (radius <= 0).any():
        raise ValueError("a_max must be > 0")
    # the closed forms are evaluated in float64: two near-parallel rows divide by det ~ angle^2
    # and cancel catastrophically in float32 (1e-2 errors at angle 1e-2)
    out_dtype, nominal_tol, unit = u_hat.dtype, _TOL[u_hat.dtype], _TOL[torch.float64]
    u_hat, A, b, radius = (x.to(torch.float64) for x in (u_hat, A, b, radius))

    # unit rows: scale-free tolerances; ignored rows become the always-true 0 u <= 1
    norm = A.norm(dim=-1)  # zero rows: a zero (sub)gradient, where a bare sqrt gives NaN
    keep = norm > 0 if row_mask is None else row_mask & (norm > 0)
    A = torch.where(keep.unsqueeze(-1), A / torch.where(keep, norm, 1).unsqueeze(-1), 0)
    b = torch.where(keep, b / torch.where(keep, norm, 1), 1)
    with_norm = bound == "norm"
    k_lin = A.shape[-2]  # the relaxation of infeasible instances is on these rows only
    if not with_norm:  # the box is 2 d more rows, the sphere is off
        eye = torch.eye(d, dtype=A.dtype, device=A.device).expand(*batch, d, d)
        A = torch.cat([A, eye, -eye], -2)
        b = torch.cat([b, radius.unsqueeze(-1).expand(*batch, 2 * d)], -1)
        radius = torch.full_like(radius, float("inf"))

    u_flat = u_hat.reshape(-1, d)  # explicit N below: reshape(-1, 0, d) is ambiguous for k = 0
    A_flat = A.reshape(len(u_flat), A.shape[-2], d)
    b_flat, r_flat = b.reshape(len(u_flat), A.shape[-2]), radius.reshape(-1)
    N, k = A_flat.shape[:2]
    sets = torch.full((N, d), k, dtype=torch.long, device=A.device)  # default: no active row
    on_sphere = torch.zeros(N, dtype=torch.bool, device=A.device)
    found = torch.ones(N, dtype=torch.bool, device=A.device)
    relax = torch.zeros_like(r_flat)
    lin = (torch.arange(k, device=A.device) < k_lin).to(A.dtype)  # [k], 0 on the box rows
    search = _compiled_search() if compile else _search
    with torch.no_grad():
        u0, A0, b0, r0 = (x.detach() for x in (u_flat, A_flat, b_flat, r_flat))
        # minimal interference: a nominal action that satisfies everything is returned as is
        # (a float32 nominal is judged at float32 precision)
        todo = ~_is_feasible(u0, A0, b0, r0, _tolerance(u0, r0, nominal_tol))
        # the search runs in the input's dtype, in chunks that bound its k^(d-1) sub-rows
        step = max(1, chunk_size // max(1, k) ** (d - 1))
        for chunk in todo.nonzero().squeeze(-1).split(step):
            x = [t[chunk].to(out_dtype) for t in (u0, A0, b0, r0)]
            sets[chunk], on_sphere[chunk], found[chunk] = search(
                *x, _tolerance(x[0], x[-1], nominal_tol))
        if out_dtype != torch.float64:
            # a float32 search can pick a wrong active set among near-parallel rows; its float64
            # closed form is certified (KKT) and the rest searched again in float64
            u = _closed_form(u0, A0, b0, r0, sets, on_sphere)
            redo = (todo & ~(found & _kkt_holds(u0, u, A0, b0, r0, sets, on_sphere, unit)))
            redo = redo.nonzero().squeeze(-1)
            if len(redo):
                sets[redo], on_sphere[redo], found[redo] = _search(
                    u0[redo], A0[redo], b0[redo], r0[redo], _tolerance(u0[redo], r0[redo], unit))
        bad = (~found).nonzero().squeeze(-1)
        if len(bad):
            # finer tolerance: the relaxed set is a sliver, its projection ill-conditioned
            fine = unit * 1e-3
            relax[bad] = _least_violation(A0[bad], b0[bad], r0[bad], lin, fine)
            sets[bad], on_sphere[bad], _ = _search(
                u0[bad], A0[bad], b0[bad] + relax[bad].unsqueeze(-1) * lin, r0[bad],
                _tolerance(u0[bad], r0[bad], fine))

    u = _closed_form(u_flat, A_flat, b_flat + relax.unsqueeze(-1) * lin, r_flat, sets, on_sphere)
    return QPSolution(
        action=u.reshape(*batch, d).to(out_dtype),
        infeasible=(~found).reshape(batch),
        active_rows=(sets < k).sum(-1).reshape(batch),
        norm_active=on_sphere.reshape(batch),
        relaxation=relax.reshape(batch).to(out_dtype),
    )
