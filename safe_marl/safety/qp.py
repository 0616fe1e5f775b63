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
2. **Closed form** of that active set (:func:`_closed_form`, float64, with autograd):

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

import math
from typing import NamedTuple

import torch
from torch import Tensor

from safe_marl.compiling import compiled

#: feasibility tolerance on normalised rows, relative to ``1 + ||u_hat|| + a_max``
_TOL = {torch.float64: 1e-9, torch.float32: 2e-5}
#: Gram determinant below which a row subset counts as linearly dependent
_MIN_DET = {torch.float64: 1e-12, torch.float32: 1e-7}
#: most rows (with the box's) whose plane search ``compile=True`` unrolls. Measured at 65,536
#: instances, float32 (compile, call): 8 rows ~45 s, ~27 ms; 12 rows (8 and the box) ~110 s,
#: ~126 ms against ~390 ms batched; 16 rows ~155 s, ~320 ms: past 12 the kernel no longer fuses
#: into one loop and gcc's time grows with its size
_UNROLL_ROWS = 12


class QPSolution(NamedTuple):
    """Result of :func:`solve_safety_qp`, every field with the batch shape ``[*B]`` (+ ``[d]``)."""

    action: Tensor  #: ``[*B, d]`` the safe action
    infeasible: Tensor  #: ``[*B]`` bool, the fallback relaxation was used
    active_rows: Tensor  #: ``[*B]`` long, linear rows active at the solution
    norm_active: Tensor  #: ``[*B]`` bool, the bound ``||u|| <= a_max`` is active
    #: ``[*B]`` the slack ``t``: normalised row ``i`` was relaxed by ``t w_i`` (0 if feasible)
    relaxation: Tensor


# Internally vectors are *component-first*, ``[d, ...]``, and row sets ``[slot, d, ...]``: every
# operation is then elementwise on large contiguous blocks, which is several times faster on CPU
# than tiny trailing dimensions (batched matmul of 2 x 2 matrices is dominated by overhead).


def _dot(x: Tensor, y: Tensor) -> Tensor:
    """Inner product over the leading (component) dimension, unrolled: a reduction over a
    dimension of size 2 or 3 runs several times slower than the two or three products."""
    out = x[0] * y[0]
    for i in range(1, len(x)):
        out = out + x[i] * y[i]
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


def _active_set_solution(
    u_hat: Tensor, A_S: Tensor, b_S: Tensor, pad: Tensor, on_sphere: Tensor, radius: Tensor
) -> Tensor:
    """Closed-form solution of each active set (module docstring).

    ``u_hat`` ``[d, ...]``; ``A_S`` ``[d_slots, d, ...]`` with padded slots zero and flagged by
    ``pad`` ``[d_slots, ...]``; ``b_S`` ``[d_slots, ...]``; ``on_sphere``, ``radius`` ``[...]``
    (broadcastable). Returns ``u`` ``[d, ...]``.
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
    return u


def _tolerance(u_hat: Tensor, radius: Tensor, unit: float) -> Tensor:
    """Feasibility tolerance ``[N]`` of instances ``u_hat`` ``[d, N]``, scaled like them."""
    finite_r = torch.where(torch.isinf(radius), 0, radius)
    return unit * (1 + _dot(u_hat, u_hat).sqrt() + finite_r)


def _is_feasible(u: Tensor, A: Tensor, b: Tensor, radius: Tensor, tol: Tensor) -> Tensor:
    """``u`` ``[d, N]`` satisfies every row of ``A`` ``[d, k, N]``, ``b`` ``[k, N]`` and the
    norm bound, within ``tol``."""
    rows_ok = (_dot(A, u.unsqueeze(1)) <= b + tol).all(0)
    return rows_ok & (_dot(u, u).sqrt() <= radius + tol)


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


def _unit_rows(A: Tensor, b: Tensor, tol: Tensor, rows_in: Tensor | None
               ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Normalised rows ``A`` ``[d, k, *B]``, ``b`` ``[k, *B]`` (the hyperplane frames assume unit
    normals), which rows count (``rows_in`` and a non-zero normal) and whether the rows with a
    zero normal, the constants ``0 <= b``, all hold."""
    eps = _MIN_DET[A.dtype] ** 0.5
    norm = _dot(A, A).sqrt()
    live = norm > eps
    flat_miss = ~live & (b < -tol)
    if rows_in is not None:
        live, flat_miss = live & rows_in, flat_miss & rows_in
    return A / norm.clamp_min(eps), b / norm.clamp_min(eps), live, ~flat_miss.any(0)


def _restrict(u_hat: Tensor, A: Tensor, b: Tensor, radius: Tensor, a: Tensor, beta: Tensor
              ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """The problem restricted to the hyperplane ``{a.u = beta}`` (``a`` ``[d, *P]`` unit), in
    the plane's frame ``u = beta a + T^T y``: row ``i`` reads ``(T a_i) y <= b_i - beta a.a_i``
    and the ball becomes ``||y||^2 <= radius^2 - beta^2``. ``u_hat`` ``[d, *P]``, ``A``
    ``[d, k, *P]``, ``b`` ``[k, *P]``, ``radius`` ``[*P]`` broadcast against ``a``.

    Returns the frame ``T`` ``[d - 1, d, *P]``, ``y_hat`` ``[d - 1, *P]``, the rows
    ``[d - 1, k, *P]`` and ``[k, *P]`` and the radius ``[*P]``.
    """
    T = _hyperplane_basis(a)
    T_c = T.transpose(0, 1)  # [d, d - 1, *P]
    return (T, _dot(T_c, u_hat.unsqueeze(1)), _dot(T_c.unsqueeze(2), A.unsqueeze(1)),
            b - beta.unsqueeze(0) * _dot(A, a.unsqueeze(1)),
            (radius**2 - beta**2).clamp_min(0).sqrt())


def _interval(y_hat: Tensor, slope: Tensor, b: Tensor, radius: Tensor, tol: Tensor,
              rows_in: Tensor, no_row: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Project ``y_hat`` ``[*B]`` onto the 1-D set ``{s: slope_i s <= b_i (rows_in), |s| <=
    radius}`` (``slope``, ``b`` ``[k, *B]``). The rows are visited one by one, keeping the tightest
    bounds so far and the rows that set them: a reduction would materialise every row's bound,
    this loop fuses into one pass under ``torch.compile``.

    Returns ``s`` ``[*B]``, its active row ``[1, *B]`` (``no_row`` = none), whether the sphere
    ``|s| = radius`` is active and whether the set is non-empty ``[*B]``.
    """
    eps = _MIN_DET[y_hat.dtype] ** 0.5
    lo, hi = torch.full_like(y_hat, -math.inf), torch.full_like(y_hat, math.inf)
    lo_row = hi_row = torch.full_like(y_hat, no_row, dtype=torch.int32)
    feasible = torch.ones_like(y_hat, dtype=torch.bool)
    for i in range(len(slope)):
        ratio = b[i] / slope[i]
        up, down = rows_in[i] & (slope[i] > eps), rows_in[i] & (slope[i] < -eps)
        tighter_hi, tighter_lo = up & (ratio < hi), down & (ratio > lo)
        hi, hi_row = torch.where(tighter_hi, ratio, hi), torch.where(tighter_hi, i, hi_row)
        lo, lo_row = torch.where(tighter_lo, ratio, lo), torch.where(tighter_lo, i, lo_row)
        feasible = feasible & ~(rows_in[i] & ~(up | down) & (b[i] < -tol))
    lo_sphere, hi_sphere = lo < -radius, hi > radius  # a row at the sphere's end counts as the row
    lo, hi = torch.maximum(lo, -radius), torch.minimum(hi, radius)
    below, above = y_hat < lo, (y_hat >= lo) & (y_hat > hi)
    row = torch.where(below & ~lo_sphere, lo_row,
                      torch.where(above & ~hi_sphere, hi_row, no_row))
    sphere = (below & lo_sphere) | (above & hi_sphere)
    return y_hat.clamp(lo, hi), row.unsqueeze(0), sphere, feasible & (lo <= hi + tol)


def _project(u_hat: Tensor, A: Tensor, b: Tensor, radius: Tensor, tol: Tensor,
             rows_in: Tensor | None = None, unroll: bool = False
             ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Project ``u_hat`` onto ``{A u <= b, ||u|| <= radius}`` exactly (call without autograd).

    Component-first: ``u_hat`` ``[d, *B]`` (``d >= 2``), ``A`` ``[d, k, *B]``, ``b``
    ``[k, *B]``, ``radius`` and ``tol`` ``[*B]``; ``rows_in`` (bool, broadcastable to
    ``[k, *B]``) selects the rows that count. With ``u_j`` the projection onto the ball and rows
    ``0..j``, ``u_j = u_{j-1}`` if that satisfies row ``j``; otherwise row ``j`` is active at
    ``u_j``, which then solves the problem restricted to row ``j``'s hyperplane with rows
    ``0..j-1``; if that is empty, so is the whole set. The restricted problems do not depend on
    ``u_j`` (recursively, down to intervals); only the choice runs row by row: ``O(k^d)``
    elementwise work per instance, no index bookkeeping (it would not fuse under
    ``torch.compile``). ``tol`` only judges emptiness; a row counts as violated when it is,
    exactly.

    ``unroll`` (``d = 2``): solve the ``k`` restricted problems one by one on their ``j`` rows,
    ``k^2 / 2`` operations on ``[*B]`` that ``torch.compile`` fuses into one pass over the batch;
    otherwise all at once as ``[k, *B]`` problems with the later rows masked (``O(k)`` operations:
    fewer dispatches when eager, twice the arithmetic).

    Returns the projection ``[d, *B]``, its active set: rows ``[d, *B]`` (``k`` = empty slot) and
    whether the sphere is active ``[*B]``, and whether the set is non-empty ``[*B]``.
    """
    d, k = A.shape[:2]
    n = _dot(u_hat, u_hat).sqrt()
    sphere = n > radius
    u = torch.where(sphere, u_hat * (radius / n), u_hat)
    # int32, not int64: a 16-lane vector of int64 row indices costs four registers when compiled
    first = torch.full_like(n, k, dtype=torch.int32)  # the row that moved u last
    rest = torch.full_like(u_hat[1:], k, dtype=torch.int32)  # its restricted problem's rows
    if k == 0:
        return u, torch.cat([first.unsqueeze(0), rest]), sphere, torch.ones_like(sphere)
    A, b, live, feasible = _unit_rows(A, b, tol, rows_in)
    if unroll and d == 2:
        restricted = [_restricted_line(u_hat, A, b, radius, tol, live, j) for j in range(k)]
    else:  # row j's restricted problem has the rows i < j and batch (j, *B)
        i_before_j = _row_index(k, b.dim(), A.device) < _row_index(k, b.dim() - 1, A.device)
        lifted, sub_rows, sub_sphere, sub_ok = _restricted(
            u_hat.unsqueeze(1), A.unsqueeze(2), b.unsqueeze(1), radius.unsqueeze(0), tol,
            i_before_j & live.unsqueeze(1), A, b)
        restricted = [(lifted[:, j], sub_rows[:, j], sub_sphere[j], sub_ok[j]) for j in range(k)]
    # vectors as lists of components: every operation of the loop then has the shape [*B]
    u, rest = list(u), list(rest)
    for j, (lifted, sub_rows, sub_sphere, sub_ok) in enumerate(restricted):
        violated = live[j] & (_dot(A[:, j], u) > b[j])
        u = [torch.where(violated, new, old) for new, old in zip(lifted, u, strict=True)]
        rest = [torch.where(violated, new, old) for new, old in zip(sub_rows, rest, strict=True)]
        first = torch.where(violated, j, first)
        sphere = torch.where(violated, sub_sphere, sphere)
        feasible = feasible & (~violated | sub_ok)
    return torch.stack(u), torch.stack([first, *rest]), sphere, feasible


def _restricted_line(u_hat: Tensor, A: Tensor, b: Tensor, radius: Tensor, tol: Tensor,
                     live: Tensor, j: int) -> tuple[list[Tensor], Tensor, Tensor, Tensor]:
    """:func:`_restricted` for row ``j`` of a plane problem (``d = 2``, unit rows) written on
    ``[*B]`` components, so that it fuses with the rest of the search: the line is
    ``u = b_j a_j + s t_j`` with ``t_j = (-a_j1, a_j0)`` (:func:`_hyperplane_basis`), row
    ``i < j`` reads ``(t_j . a_i) s <= b_i - b_j a_j . a_i``."""
    (ax, ay), beta = A, b[j]
    tx, ty = -ay[j], ax[j]
    slope = [tx * ax[i] + ty * ay[i] for i in range(j)]
    rhs = [b[i] - beta * (ax[i] * ax[j] + ay[i] * ay[j]) for i in range(j)]
    sub_r = (radius**2 - beta**2).clamp_min(0).sqrt()
    s, rows, sphere, ok = _interval(tx * u_hat[0] + ty * u_hat[1], slope, rhs, sub_r, tol, live,
                                    len(b))
    return [beta * ax[j] + s * tx, beta * ay[j] + s * ty], rows, sphere, ok & (
        beta.abs() <= radius + tol)


def _restricted(u_hat: Tensor, A: Tensor, b: Tensor, radius: Tensor, tol: Tensor,
                rows_in: Tensor, a: Tensor, beta: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """:func:`_project` restricted to the hyperplane(s) ``{a.u = beta}`` (unit ``a``
    ``[d, *P]``, broadcast against the problem): the solution lifted back ``[d, *P]``, its active
    rows ``[d - 1, *P]`` and sphere flag, and whether the restricted set is non-empty."""
    T, y_hat, sub_A, sub_b, sub_r = _restrict(u_hat, A, b, radius, a, beta)
    if len(a) == 2:
        y, rows, sphere, ok = _interval(y_hat[0], sub_A[0], sub_b, sub_r, tol, rows_in,
                                        len(sub_b))
        y = y.unsqueeze(0)
    else:
        y, rows, sphere, ok = _project(y_hat, sub_A, sub_b, sub_r, tol, rows_in)
    lifted = beta * a + _dot(y.unsqueeze(1), T)
    return lifted, rows, sphere, ok & (beta.abs() <= radius + tol)  # the plane meets the ball


def _row_index(k: int, trailing: int, device: torch.device) -> Tensor:
    """``0..k-1`` as ``[k, 1, ..., 1]`` with ``trailing`` ones, to broadcast against rows."""
    return torch.arange(k, device=device).view(k, *[1] * trailing)


def _search(u_hat: Tensor, A: Tensor, b: Tensor, radius: Tensor, tol_unit: float,
            unroll: bool = False) -> tuple[Tensor, Tensor, Tensor]:
    """Active rows ``[d, N]`` (long), ball flags and feasibility ``[N]`` (:func:`_project`
    arguments, the tolerance from its unit)."""
    _, rows, sphere, feasible = _project(u_hat, A, b, radius, _tolerance(u_hat, radius, tol_unit),
                                         unroll=unroll)
    return rows.long(), sphere, feasible


def _slot_rows(A: Tensor, b: Tensor, sets: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The active rows ``[slot, d, N]`` (zero on padding), right sides ``[slot, N]`` and padding
    flags of ``sets`` ``[slot, N]`` (``k`` = padding) from ``A`` ``[d, k, N]``, ``b`` ``[k, N]``."""
    d, k, N = A.shape
    pad = sets == k
    idx = sets.clamp_max(max(k - 1, 0))
    slots = len(sets)
    if k == 0:
        return A.new_zeros(slots, d, N), b.new_zeros(slots, N), pad
    A_S = A.unsqueeze(0).expand(slots, d, k, N).gather(
        2, idx.view(slots, 1, 1, N).expand(slots, d, 1, N)).squeeze(2)
    return (torch.where(pad.unsqueeze(1), 0, A_S), torch.where(pad, 0, b.gather(0, idx)), pad)


def _closed_form(u_hat: Tensor, A: Tensor, b: Tensor, radius: Tensor, sets: Tensor,
                 on_sphere: Tensor) -> Tensor:
    """The solution ``[d, N]`` of each instance's active set (differentiable)."""
    A_S, b_S, pad = _slot_rows(A, b, sets)
    return _active_set_solution(u_hat, A_S, b_S, pad, on_sphere, radius)


def _kkt_holds(u_hat: Tensor, u: Tensor, A: Tensor, b: Tensor, radius: Tensor, sets: Tensor,
               on_sphere: Tensor, unit: float) -> Tensor:
    """``u`` ``[d, N]`` is the projection: feasible, and ``u_hat - u`` is a non-negative
    combination of the active rows and (if active) the sphere's normal ``u / ||u||``."""
    A_S, _, pad = _slot_rows(A, b, sets)
    normal_slot = on_sphere & pad & (pad.cumsum(0) == 1)  # the first free slot takes the normal
    A_S = torch.where(normal_slot.unsqueeze(1), u / _dot(u, u).sqrt().clamp_min(1e-300), A_S)
    pad = pad & ~normal_slot
    d = len(A_S)
    eye = torch.eye(d, dtype=A.dtype, device=A.device).unsqueeze(-1)
    adj, det = _gram_adjugate(_gram(A_S) + eye * pad)
    lam = _dot(adj, _dot(A_S.transpose(0, 1), (u_hat - u).unsqueeze(1)).unsqueeze(1)) / det
    tol = _tolerance(u_hat, radius, unit)
    return (_is_feasible(u, A, b, radius, tol) & (det > _MIN_DET[A.dtype])
            & ((lam >= -tol) | pad).all(0))


#: sections per round of the least-violation search (:func:`_least_violation`)
_SECTIONS = 64


def _least_violation(A: Tensor, b: Tensor, radius: Tensor, lin: Tensor, unit: float,
                     sections: int = _SECTIONS) -> Tensor:
    """Smallest ``t >= 0`` such that ``A u <= b + t lin, ||u|| <= radius`` is feasible.

    ``lin`` ``[k, n]`` holds each row's relaxation weight (> 0 on the linear rows, 0 on the box
    rows: the bound is never relaxed).
    Feasibility is monotone in ``t``, so the bracket is cut into ``sections`` per round, all
    tested in one batched :func:`_project` call: ``log2(sections)`` bits a round, 42 in all.
    """
    # u = 0 is feasible at t = hi (box rows have b = a_max > 0)
    hi = ((-b).clamp_min(0) / torch.where(lin > 0, lin, 1)).amax(0) * (1 + 1e-6) + 1e-12
    lo = torch.zeros_like(hi)
    n = hi.shape[-1]
    zero = A.new_zeros(A.shape[0], sections - 1, n)
    tol = _tolerance(zero, radius, unit)
    frac = torch.arange(1, sections, dtype=A.dtype, device=A.device).unsqueeze(-1) / sections
    for _ in range(math.ceil(42 / math.log2(sections))):
        t = lo + (hi - lo) * frac  # [sections - 1, n]
        ok = _project(zero, A.unsqueeze(2), (b.unsqueeze(1) + lin.unsqueeze(1) * t),
                      radius, tol)[3]
        below = (~ok).sum(0)  # sections known infeasible
        lo, hi = lo + (hi - lo) * below / sections, lo + (hi - lo) * (below + 1) / sections
    # the test above accepts points violating by up to its tolerance, so ``hi`` may undercut the
    # exact minimum by that much; the relaxed set can then be empty for the exact candidates of
    # another ``u_hat`` (e.g. a tangent point of the sphere with rho^2 < 0). Two tolerances more
    # make it non-empty with interior, so the final search always finds its projection.
    return hi + 2 * tol[0]


def _prepare(u_hat: Tensor, A: Tensor, b: Tensor, row_mask: Tensor | None, radius: Tensor,
             bound: str) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Instances ``[N, d]``, ``[N, k, d]``, ``[N, k]``, ``[N]`` as float64 unit rows, the box
    bound as ``2 d`` more rows (and no sphere), component-first: ``[d, N]``, ``[d, k', N]``,
    ``[k', N]``, ``[N]``, contiguous (differentiable). Its own graph under ``compile=True``: fused
    into the search, every read of a row would be a strided gather from the ``[N, k, d]`` input."""
    # the closed forms are evaluated in float64: two near-parallel rows divide by det ~ angle^2
    # and cancel catastrophically in float32 (1e-2 errors at angle 1e-2)
    # component-first before any arithmetic, so that it runs on contiguous [k, N] blocks
    u_c, A_c, b_c, r_c = (x.to(torch.float64) for x in (u_hat.T, A.permute(2, 1, 0), b.T, radius))
    # unit rows: scale-free tolerances; ignored rows become the always-true 0 u <= 1
    square = _dot(A_c, A_c)
    keep = square > 0 if row_mask is None else row_mask.T & (square > 0)
    norm = torch.where(keep, square, 1).sqrt()  # zero rows: a zero gradient, not NaN
    A_c, b_c = torch.where(keep, A_c / norm, 0), torch.where(keep, b_c / norm, 1)
    if bound == "box":  # the box is 2 d more rows, the sphere is off
        d, N = u_c.shape
        eye = torch.eye(d, dtype=A_c.dtype, device=A_c.device).unsqueeze(-1).expand(d, d, N)
        A_c = torch.cat([A_c, eye, -eye], 1)
        b_c = torch.cat([b_c, r_c.expand(2 * d, N)])
        r_c = torch.full_like(r_c, math.inf)
    return u_c.contiguous(), A_c.contiguous(), b_c.contiguous(), r_c.contiguous()


def _solve(u_c: Tensor, A_c: Tensor, b_c: Tensor, r_c: Tensor, dtype: torch.dtype,
           unroll: bool = False) -> tuple[Tensor, ...]:
    """The pass over the whole prepared batch (:func:`_prepare`), searched in ``dtype``, one
    graph under ``solve_safety_qp(compile=True)``: :class:`QPSolution`'s fields flattened to
    ``[N, d]`` and ``[N]`` (the action differentiable, in ``dtype``; relaxation 0) and which
    instances need the eager repair (an empty set, or a float32 active set that fails the
    float64 certificate)."""
    with torch.no_grad():
        x = [t.detach() for t in (u_c, A_c, b_c, r_c)]
        # minimal interference: a nominal action that satisfies everything is returned as is
        # (a float32 nominal is judged at float32 precision)
        todo = ~_is_feasible(*x, _tolerance(x[0], x[3], _TOL[dtype]))
        sets, on_sphere, found = _search(*(t.to(dtype) for t in x), _TOL[dtype], unroll)
        sets, on_sphere = torch.where(todo, sets, A_c.shape[1]), on_sphere & todo
        found = found | ~todo
    u = _closed_form(u_c, A_c, b_c, r_c, sets, on_sphere)
    with torch.no_grad():
        if dtype == torch.float64:
            repair = ~found
        else:  # a float32 search can pick a wrong set among near-parallel rows
            repair = todo & ~(found & _kkt_holds(x[0], u.detach(), *x[1:], sets, on_sphere,
                                                 _TOL[torch.float64]))
    return (u.T.to(dtype), ~found, (sets < A_c.shape[1]).sum(0), on_sphere,
            torch.zeros_like(u_c[0], dtype=dtype), repair)


def solve_safety_qp(
    u_hat: Tensor,
    A: Tensor,
    b: Tensor,
    row_mask: Tensor | None = None,
    a_max: float | Tensor = 1.0,
    bound: str = "norm",
    chunk_size: int = 1 << 20,
    compile: bool = False,
    relax_weight: Tensor | None = None,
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
        compile: run the pass over the batch as two ``torch.compile`` graphs, the preparation
            and then the screening, search, closed form and float32 certificate (inductor fuses
            their elementwise operations into a few loops, which also removes most
            per-operation dispatch: faster at every batch size; one compile of ~20-60 s per row
            count, dimension, dtype and bound; needs a C++ compiler on CPU). The rare repaired
            instances stay eager.
        relax_weight: ``[*B, k]`` positive weights of the least-violation fallback (default 1):
            an infeasible instance relaxes normalised row ``i`` by ``t w_i`` with the smallest
            feasible ``t``, so rows with small weights give way last.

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
    if relax_weight is not None and (relax_weight.shape != b.shape or not bool(
            (relax_weight > 0).all())):
        raise ValueError(f"relax_weight must be positive and shaped like b {tuple(b.shape)}, got "
                         f"{tuple(relax_weight.shape)}")
    if isinstance(a_max, Tensor):
        if (a_max <= 0).any():
            raise ValueError("a_max must be > 0")
        radius = a_max.to(u_hat).expand(batch).reshape(-1)
    elif not a_max > 0:
        raise ValueError(f"a_max must be > 0, got {a_max}")
    else:
        radius = u_hat.new_full((batch.numel(),), a_max)
    N, k_lin = batch.numel(), A.shape[-2]  # explicit shapes: reshape(-1, 0, d) is ambiguous
    k = k_lin + (2 * d if bound == "box" else 0)  # the box bound becomes rows
    flat = [u_hat.reshape(N, d), A.reshape(N, k_lin, d), b.reshape(N, k_lin),
            None if row_mask is None else row_mask.reshape(N, k_lin), radius]
    # chunks bound the eager search's memory (instances times k^(d-1) sub-rows)
    step = max(1, chunk_size // max(1, k) ** (d - 1))
    prepare, solve = (compiled(_prepare), compiled(_solve)) if compile else (_prepare, _solve)
    chunks = [flat] if N <= step else [[None if x is None else x[i:i + step] for x in flat]
                                       for i in range(0, N, step)]
    unroll = compile and k <= _UNROLL_ROWS
    parts = [solve(*prepare(*chunk, bound), u_hat.dtype, unroll=unroll) for chunk in chunks]
    action, infeasible, active_rows, norm_active, relaxation, repair = (
        p[0] if len(p) == 1 else torch.cat(p) for p in zip(*parts, strict=True))
    fix = repair.nonzero().squeeze(-1)
    if len(fix):  # few instances, a count new at every call: eager, not one more compile
        # searched again in float64, and the empty ones relaxed first (least violation)
        u_f, A_f, b_f, r_f = _prepare(*(None if x is None else x[fix] for x in flat), bound)
        with torch.no_grad():
            x = [t.detach() for t in (u_f, A_f, b_f, r_f)]
            sets, on_sphere, found = _search(*x, _TOL[torch.float64])
            weight = (b_f.new_ones(len(fix), k_lin) if relax_weight is None
                      else relax_weight.detach().to(b_f.dtype).reshape(N, k_lin)[fix])
            lin = torch.cat([weight, weight.new_zeros(len(fix), k - k_lin)], -1).T  # 0 on box
            bad = (~found).nonzero().squeeze(-1)
            # finer tolerance: the relaxed set is a sliver, its projection ill-conditioned
            fine = _TOL[torch.float64] * 1e-3
            relax = torch.zeros_like(r_f)
            for chunk in bad.split(max(1, step // _SECTIONS)):  # sections multiply the memory
                relax[chunk] = _least_violation(A_f[..., chunk], b_f[..., chunk], r_f[chunk],
                                                lin[:, chunk], fine)
            if len(bad):
                sets[:, bad], on_sphere[bad], _ = _search(
                    x[0][:, bad], x[1][..., bad], (x[2] + relax * lin)[:, bad], x[3][bad], fine)
        u_f = _closed_form(u_f, A_f, b_f + relax * lin, r_f, sets, on_sphere)
        action = action.index_copy(0, fix, u_f.T.to(u_hat.dtype))
        infeasible = infeasible.index_copy(0, fix, ~found)
        active_rows = active_rows.index_copy(0, fix, (sets < k).sum(0))
        norm_active = norm_active.index_copy(0, fix, on_sphere)
        relaxation = relaxation.index_copy(0, fix, relax.to(u_hat.dtype))
    return QPSolution(action.reshape(*batch, d), infeasible.reshape(batch),
                      active_rows.reshape(batch), norm_active.reshape(batch),
                      relaxation.reshape(batch))
