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
so every float32 result is certified (non-negative KKT multipliers in float64, the returned
float32 action feasible to float32 precision) and the few that fail are searched again in
float64.

Infeasible instances (the rows and the bound have no common point) fall back to the *least
maximal violation*: every normalised row (not the bound, norm or box: it stays hard) is relaxed
by the smallest ``t >= 0`` that makes the problem feasible, and the relaxed QP is solved. That
``t`` is read off a finite set of candidate points (the extreme points an optimum can sit at) and
certified, to within the feasibility tolerance, by one feasibility test; the rare degenerate
instance the test rejects is bisected.
Such instances are flagged; the result is always finite.
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import Tensor

from safe_marl.compiling import compiled
from safe_marl.components import dot

#: feasibility tolerance on normalised rows, relative to ``1 + ||u_hat|| + a_max``
_TOL = {torch.float64: 1e-9, torch.float32: 2e-5}
#: the float32 certificate's primal tolerance (relative like ``_TOL``), checked in float32 on
#: the action as returned: float32 residuals of rows that can bind are exact to ~2e-7 (1 +
#: ||u||), so a float32 instance's action is feasible to float32 precision, not float64's
_PRIMAL_TOL_F32 = 1e-6
#: Gram determinant below which a row subset counts as linearly dependent
_MIN_DET = {torch.float64: 1e-12, torch.float32: 1e-7}
#: most rows (with the box's) whose plane search ``compile=True`` unrolls: past 12 the kernel
#: no longer fuses into one loop and its compile time grows with its size (docs/performance.md)
_UNROLL_ROWS = 12


class QPSolution(NamedTuple):
    """Result of :func:`solve_safety_qp`, every field with the batch shape ``[*B]`` (+ ``[d]``)."""

    action: Tensor  #: ``[*B, d]`` the safe action
    infeasible: Tensor  #: ``[*B]`` bool, the fallback relaxation was used
    active_rows: Tensor  #: ``[*B]`` long, linear rows active at the solution
    norm_active: Tensor  #: ``[*B]`` bool, the bound ``||u|| <= a_max`` is active
    #: ``[*B]`` the slack ``t``: normalised row ``i`` was relaxed by ``t w_i`` (0 if feasible)
    relaxation: Tensor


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


def _hyperplane_basis(a: Tensor) -> Tensor:
    """Orthonormal basis ``[d - 1, d, ...]`` of the hyperplane orthogonal to unit ``a``
    ``[d, ...]`` (``d`` = 2, 3; a zero ``a`` gets a zero basis)."""
    if a.shape[0] == 2:
        return torch.stack([-a[1], a[0]]).unsqueeze(0)
    # d = 3: cross ``a`` with the axis it is least aligned with, then complete the frame
    axis = torch.nn.functional.one_hot(a.abs().argmin(0), 3).movedim(-1, 0).to(a.dtype)
    t1 = torch.linalg.cross(a, axis, dim=0)
    t1 = t1 / dot(t1, t1).sqrt().clamp_min(_MIN_DET[a.dtype])
    return torch.stack([t1, torch.linalg.cross(a, t1, dim=0)])


def _unit_rows(A: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """Rows ``A`` ``[d, k, *B]``, ``b`` ``[k, *B]`` scaled to unit normals, as :func:`_project`
    takes them; a row whose normal is below ``eps`` becomes the constant ``0 <= b`` (its right
    side unscaled)."""
    eps = _MIN_DET[A.dtype] ** 0.5
    norm = dot(A, A).sqrt()
    live, norm = norm > eps, norm.clamp_min(eps)
    return torch.where(live, A / norm, 0), torch.where(live, b / norm, b)


def _live_rows(A: Tensor, b: Tensor, tol: Tensor, rows_in: Tensor | None) -> tuple[Tensor, Tensor]:
    """Which of the unit or zero rows ``A`` ``[d, k, *B]`` count (``rows_in`` and a non-zero
    normal) and whether the zero rows, the constants ``0 <= b`` ``[k, *B]``, all hold."""
    nonzero = dot(A, A) > 0  # compiled, ``== 0`` compiles to a slower pass
    live = nonzero if rows_in is None else nonzero & rows_in
    flat = ~nonzero if rows_in is None else ~nonzero & rows_in
    return live, torch.where(flat, -b, -math.inf).amax(0) <= tol  # float: see _is_feasible


def _restrict(
    u_hat: Tensor, A: Tensor, b: Tensor, radius: Tensor, a: Tensor, beta: Tensor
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
    return (
        T,
        dot(T_c, u_hat.unsqueeze(1)),
        dot(T_c.unsqueeze(2), A.unsqueeze(1)),
        b - beta.unsqueeze(0) * dot(A, a.unsqueeze(1)),
        (radius**2 - beta**2).clamp_min(0).sqrt(),
    )


def _interval(
    y_hat: Tensor,
    slope: Tensor,
    b: Tensor,
    radius: Tensor,
    tol: Tensor,
    rows_in: Tensor,
    no_row: int,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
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
    row = torch.where(below & ~lo_sphere, lo_row, torch.where(above & ~hi_sphere, hi_row, no_row))
    sphere = (below & lo_sphere) | (above & hi_sphere)
    return y_hat.clamp(lo, hi), row.unsqueeze(0), sphere, feasible & (lo <= hi + tol)


def _project(
    u_hat: Tensor,
    A: Tensor,
    b: Tensor,
    radius: Tensor,
    tol: Tensor,
    rows_in: Tensor | None = None,
    unroll: bool = False,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Project ``u_hat`` onto ``{A u <= b, ||u|| <= radius}`` exactly (call without autograd).

    Component-first: ``u_hat`` ``[d, *B]`` (``d >= 2``), ``A`` ``[d, k, *B]`` with unit or zero
    rows (:func:`prepare_instances`, :func:`_unit_rows`: the hyperplane frames assume unit
    normals), ``b`` ``[k, *B]``, ``radius`` and ``tol`` ``[*B]``; ``rows_in`` (bool,
    broadcastable to ``[k, *B]``) selects the rows that count. With ``u_j`` the projection onto
    the ball and rows ``0..j``, ``u_j = u_{j-1}`` if that satisfies row ``j``; otherwise row
    ``j`` is active at ``u_j``, which then solves the problem restricted to row ``j``'s
    hyperplane with rows ``0..j-1``; if that is empty, so is the whole set. The restricted
    problems do not depend on ``u_j`` (recursively, down to intervals); only the choice runs row
    by row: ``O(k^d)`` elementwise work per instance, no index bookkeeping (it would not fuse
    under ``torch.compile``). ``tol`` only judges emptiness; a row counts as violated when it is,
    exactly.

    ``unroll`` (``d = 2``): solve the ``k`` restricted problems one by one on their ``j`` rows,
    ``k^2 / 2`` operations on ``[*B]`` that ``torch.compile`` fuses into one pass over the batch;
    otherwise all at once as ``[k, *B]`` problems with the later rows masked (``O(k)`` operations:
    fewer dispatches when eager, twice the arithmetic).

    Returns the projection ``[d, *B]``, its active set: rows ``[d, *B]`` (``k`` = empty slot) and
    whether the sphere is active ``[*B]``, and whether the set is non-empty ``[*B]``.
    """
    d, k = A.shape[:2]
    n = dot(u_hat, u_hat).sqrt()
    sphere = n > radius
    u = torch.where(sphere, u_hat * (radius / n), u_hat)
    # int32, not int64: a 16-lane vector of int64 row indices costs four registers when compiled
    first = torch.full_like(n, k, dtype=torch.int32)  # the row that moved u last
    rest = torch.full_like(u_hat[1:], k, dtype=torch.int32)  # its restricted problem's rows
    if k == 0:
        return u, torch.cat([first.unsqueeze(0), rest]), sphere, torch.ones_like(sphere)
    live, feasible = _live_rows(A, b, tol, rows_in)
    if unroll and d == 2:
        restricted = [_restricted_line(u_hat, A, b, radius, tol, live, j) for j in range(k)]
    else:  # row j's restricted problem has the rows i < j and batch (j, *B)
        i_before_j = _row_index(k, b.dim(), A.device) < _row_index(k, b.dim() - 1, A.device)
        lifted, sub_rows, sub_sphere, sub_ok = _restricted(
            u_hat.unsqueeze(1),
            A.unsqueeze(2),
            b.unsqueeze(1),
            radius.unsqueeze(0),
            tol,
            i_before_j & live.unsqueeze(1),
            A,
            b,
        )
        restricted = [(lifted[:, j], sub_rows[:, j], sub_sphere[j], sub_ok[j]) for j in range(k)]
    # vectors as lists of components: every operation of the loop then has the shape [*B]
    u, rest = list(u), list(rest)
    for j, (lifted, sub_rows, sub_sphere, sub_ok) in enumerate(restricted):
        violated = live[j] & (dot(A[:, j], u) > b[j])
        u = [torch.where(violated, new, old) for new, old in zip(lifted, u, strict=True)]
        rest = [torch.where(violated, new, old) for new, old in zip(sub_rows, rest, strict=True)]
        first = torch.where(violated, j, first)
        sphere = torch.where(violated, sub_sphere, sphere)
        feasible = feasible & (~violated | sub_ok)
    return torch.stack(u), torch.stack([first, *rest]), sphere, feasible


def _restricted_line(
    u_hat: Tensor, A: Tensor, b: Tensor, radius: Tensor, tol: Tensor, live: Tensor, j: int
) -> tuple[list[Tensor], Tensor, Tensor, Tensor]:
    """:func:`_restricted` for row ``j`` of a plane problem (``d = 2``, unit rows) written on
    ``[*B]`` components, so that it fuses with the rest of the search: the line is
    ``u = b_j a_j + s t_j`` with ``t_j = (-a_j1, a_j0)`` (:func:`_hyperplane_basis`), row
    ``i < j`` reads ``(t_j . a_i) s <= b_i - b_j a_j . a_i``."""
    (ax, ay), beta = A, b[j]
    tx, ty = -ay[j], ax[j]
    slope = [tx * ax[i] + ty * ay[i] for i in range(j)]
    rhs = [b[i] - beta * (ax[i] * ax[j] + ay[i] * ay[j]) for i in range(j)]
    sub_r = (radius**2 - beta**2).clamp_min(0).sqrt()
    s, rows, sphere, ok = _interval(
        tx * u_hat[0] + ty * u_hat[1], slope, rhs, sub_r, tol, live, len(b)
    )
    return (
        [beta * ax[j] + s * tx, beta * ay[j] + s * ty],
        rows,
        sphere,
        ok & (beta.abs() <= radius + tol),
    )


def _restricted(
    u_hat: Tensor,
    A: Tensor,
    b: Tensor,
    radius: Tensor,
    tol: Tensor,
    rows_in: Tensor,
    a: Tensor,
    beta: Tensor,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """:func:`_project` restricted to the hyperplane(s) ``{a.u = beta}`` (unit ``a``
    ``[d, *P]``, broadcast against the problem): the solution lifted back ``[d, *P]``, its active
    rows ``[d - 1, *P]`` and sphere flag, and whether the restricted set is non-empty."""
    T, y_hat, sub_A, sub_b, sub_r = _restrict(u_hat, A, b, radius, a, beta)
    if len(a) == 2:
        y, rows, sphere, ok = _interval(y_hat[0], sub_A[0], sub_b, sub_r, tol, rows_in, len(sub_b))
        y = y.unsqueeze(0)
    else:
        y, rows, sphere, ok = _project(y_hat, *_unit_rows(sub_A, sub_b), sub_r, tol, rows_in)
    lifted = beta * a + dot(y.unsqueeze(1), T)
    return lifted, rows, sphere, ok & (beta.abs() <= radius + tol)  # the plane meets the ball


def _row_index(k: int, trailing: int, device: torch.device) -> Tensor:
    """``0..k-1`` as ``[k, 1, ..., 1]`` with ``trailing`` ones, to broadcast against rows."""
    return torch.arange(k, device=device).view(k, *[1] * trailing)


def _search(
    u_hat: Tensor, A: Tensor, b: Tensor, radius: Tensor, tol_unit: float, unroll: bool = False
) -> tuple[Tensor, Tensor, Tensor]:
    """Active rows ``[d, N]`` (long), ball flags and feasibility ``[N]`` (:func:`_project`
    arguments, the tolerance from its unit)."""
    _, rows, sphere, feasible = _project(
        u_hat, A, b, radius, _tolerance(u_hat, radius, tol_unit), unroll=unroll
    )
    return rows.long(), sphere, feasible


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


# The least-violation candidates are component-first like the rest (``[d, C, M]``, instances
# innermost, so that compiled loops vectorise over the instances) and their tiny linear systems,
# ``d`` = 2, 3 unknowns, are spelled out elementwise: batched LAPACK calls looped over the
# matrices one by one.


def _solve_square(E: Tensor, e: Tensor) -> Tensor:
    """``u`` ``[d, ...]`` with ``E u = e`` for rows ``E`` ``[d, ..., d (row), ...]`` (the row
    index at dimension 2), ``e`` ``[..., d (row), ...]``, ``d`` = 2, 3, by Cramer's rule: column
    ``i`` of the adjugate is the cross product of the other rows (in 2-D, the perpendicular of
    the other row). Non-finite where ``E`` is singular."""
    rows = E.unbind(2)
    if len(rows) == 2:
        cols = [torch.stack([rows[1][1], -rows[1][0]]), torch.stack([-rows[0][1], rows[0][0]])]
    else:
        cols = [torch.linalg.cross(rows[(i + 1) % 3], rows[(i + 2) % 3], dim=0) for i in range(3)]
    return sum(e[:, i] * col for i, col in enumerate(cols)) / dot(rows[0], cols[0])


def _row_space_solve(E: Tensor, r: Tensor) -> Tensor:
    """``E^T (E E^T)^{-1} r`` ``[d, ...]`` for ``m`` = 1, 2 rows ``E`` ``[d, ..., m, ...]`` (the
    row index at dimension 2), ``r`` ``[..., m, ...]``: the minimal-norm ``u`` with ``E u = r``.
    Non-finite where the rows are dependent."""
    rows = E.unbind(2)
    adj, det = _gram_adjugate([[dot(x, y) for y in rows] for x in rows])
    weights = [sum(a * r[:, t] for t, a in enumerate(adj_s)) / det for adj_s in adj]
    return sum(w * row for w, row in zip(weights, rows, strict=True))


def _violation_points(A: Tensor, b: Tensor, lin: Tensor, radius: Tensor, ball: bool) -> Tensor:
    """Candidate points ``[d, C, M]`` for the least-violation problem ``min t`` s.t.
    ``A u <= b + t lin, ||u|| <= radius`` (:func:`_least_violation`: ``A`` ``[d, k, M]`` unit
    rows, ``b``, ``lin`` ``[k, M]``, the unrelaxed rows, ``lin = 0``, last; ``ball``: the bound
    is the norm's, not the box's rows).

    It is a linear program in ``(u, t)`` with the ball, so some optimum is an extreme point of
    the optimal set: either a vertex where ``d + 1`` rows are active, the relaxed ones at the
    common value ``t`` (off the sphere, fewer active rows would leave a direction along which
    ``t`` decreases), or a point of the sphere where ``m <= d`` rows are active, the one of
    their tie set (an affine set in ``u``) where the common value is least (a line meets the
    sphere in two points: both). The rows of a subset ``S`` tie where
    ``(lin_0 a_j - lin_j a_0) u = lin_0 b_j - lin_j b_0`` for ``j`` in ``S`` (``S``'s first row
    ``0`` is relaxed unless all are; those subsets are skipped). Degenerate subsets give
    ``u = 0``, which is always a candidate (the unrelaxed box rows have ``b > 0``); the caller
    certifies the result.
    """
    d, k, M = A.shape
    points = [A.new_zeros(d, 1, M)]
    for m in range(1, min(k, d + 1) + 1):
        if m <= d and not ball:
            continue
        # [C, m], a constant under torch.compile
        S = torch.tensor(list(itertools.combinations(range(k), m)), device=A.device)
        a0, b0, w0 = A[:, S[:, 0]], b[S[:, 0]], lin[S[:, 0]]  # [d, C, M], [C, M]
        a_j, b_j, w_j = A[:, S[:, 1:]], b[S[:, 1:]], lin[S[:, 1:]]  # [d, C, m-1, M], [C, m-1, M]
        E = w0.unsqueeze(1) * a_j - w_j * a0.unsqueeze(2)  # [d, C, m-1, M]
        e = w0.unsqueeze(1) * b_j - w_j * b0.unsqueeze(1)  # [C, m-1, M]
        ok = w0 > 0
        if m == d + 1:  # a vertex
            u = _solve_square(E, e)
            points.append(torch.where(ok & torch.isfinite(u).all(0), u, 0))
            continue
        # on the sphere: c the tie set's minimal-norm point, rho the radius of its slice
        if m > 1:
            c = _row_space_solve(E, e)
            ok = ok & torch.isfinite(c).all(0)
        else:
            c = torch.zeros_like(a0)
        rho = (radius**2 - dot(c, c)).clamp_min(0).sqrt()
        if m == d:  # the tie set is a line: its direction spans E's null space
            v = (
                torch.stack([-E[1, :, 0], E[0, :, 0]])
                if d == 2
                else torch.linalg.cross(E[:, :, 0], E[:, :, 1], dim=0)
            )
            steps = [v, -v]
        else:  # least common value: along minus the first row's normal, within the tie set
            steps = [-(a0 - _row_space_solve(E, dot(E, a0.unsqueeze(2)))) if m > 1 else -a0]
        for step in steps:
            length = dot(step, step).sqrt()
            use = ok & (length > _MIN_DET[A.dtype])
            points.append(torch.where(use, c + rho * step / length.clamp_min(1e-300), 0))
    return torch.cat(points, 1)


def _violation_bound(
    A: Tensor, b: Tensor, radius: Tensor, lin: Tensor, tol: Tensor, chunk_size: int, ball: bool
) -> Tensor:
    """``t`` ``[M]`` at the best of :func:`_violation_points` (``A`` ``[d, k, M]``, ``b``,
    ``lin`` ``[k, M]``): an upper bound on the least violation, equal to it unless the optimum
    is degenerate. A point is first brought into the ball; it counts if it satisfies the
    unrelaxed rows within ``tol`` ``[M]``."""
    d, k, M = A.shape
    if k == 0:  # the ball alone is never empty
        return b.new_zeros(M)
    points = 1 + 2 * sum(math.comb(k, m) for m in range(1, d + 1)) + math.comb(k, d + 1)
    relaxed = lin > 0
    scale = torch.where(relaxed, lin, 1)
    bounds = []
    step = max(1, chunk_size // (points * k))  # the [points, k, M] row values bound the memory
    for i in range(0, M, step):
        part = slice(i, i + step)
        u = _violation_points(A[..., part], b[:, part], lin[:, part], radius[part], ball)
        u = u * (radius[part] / dot(u, u).sqrt()).clamp(max=1)
        excess = dot(u.unsqueeze(2), A[:, None, :, part]) - b[:, part]  # [C, k, M]
        t = torch.where(relaxed[:, part], excess / scale[:, part], -math.inf).amax(1)
        hard = torch.where(relaxed[:, part], -math.inf, excess).amax(1)
        bounds.append(torch.where(hard <= tol[part], t, math.inf).amin(0))
    return torch.cat(bounds).clamp_min(0)


#: sections per round of the least-violation bisection (:func:`_bisect_violation`)
_SECTIONS = 64


def _bisect_violation(
    A: Tensor,
    b: Tensor,
    radius: Tensor,
    lin: Tensor,
    tol: Tensor,
    hi: Tensor,
    sections: int = _SECTIONS,
) -> Tensor:
    """The least violation by bisection on ``[0, hi]`` (``hi`` feasible), for the instances
    whose optimum :func:`_violation_bound` missed. Feasibility is monotone in ``t``, so the
    bracket is cut into ``sections`` per round, all tested in one batched :func:`_project`
    call: ``log2(sections)`` bits a round, 42 in all. Returns the bracket's feasible end."""
    lo = torch.zeros_like(hi)
    zero = A.new_zeros(A.shape[0], sections - 1, hi.shape[-1])
    frac = torch.arange(1, sections, dtype=A.dtype, device=A.device).unsqueeze(-1) / sections
    for _ in range(math.ceil(42 / math.log2(sections))):
        t = lo + (hi - lo) * frac  # [sections - 1, n]
        ok = _project(zero, A.unsqueeze(2), (b.unsqueeze(1) + lin.unsqueeze(1) * t), radius, tol)[3]
        below = (~ok).sum(0)  # sections known infeasible
        lo, hi = lo + (hi - lo) * below / sections, lo + (hi - lo) * (below + 1) / sections
    return hi


def _relaxed_search(
    u_hat: Tensor, A: Tensor, b: Tensor, radius: Tensor, lin: Tensor, t: Tensor, tol: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`_project` of every instance with its rows relaxed by each ``t[c]`` (``t``, ``tol``
    ``[copies, M]``), as one batched call: active sets ``[d, copies, M]``, sphere flags and
    non-emptiness ``[copies, M]``."""
    copies, M = t.shape
    _, sets, sphere, found = _project(
        u_hat.repeat(1, copies),
        A.repeat(1, 1, copies),
        (b.unsqueeze(1) + lin.unsqueeze(1) * t).flatten(1),
        radius.repeat(copies),
        tol.flatten(),
    )
    return sets.long().view(len(sets), copies, M), sphere.view(copies, M), found.view(copies, M)


def _least_violation(
    u_hat: Tensor, A: Tensor, b: Tensor, radius: Tensor, lin: Tensor, chunk_size: int, ball: bool
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Search prepared float64 instances (no autograd) and relax the empty ones by the least
    violation: the smallest ``t >= 0`` such that ``A u <= b + t lin, ||u|| <= radius`` is
    feasible (``lin`` ``[k, M]``: each row's relaxation weight, > 0 on the linear rows, 0 on the
    box rows: the bound is never relaxed).

    ``t`` comes from :func:`_violation_bound`, certified by one more feasibility test: the set
    must be empty at ``t - delta``, so ``t`` exceeds the least violation by less than ``delta``
    (and the two fine tolerances it adds): the larger of the fine tolerance's margin and the
    feasibility tolerance over the largest weight (or 1). The search at ``t = 0``, the relaxed
    search and that test run as one batched :func:`_project` call. No data-dependent step, so
    that it compiles: instances the test rejects (degenerate optima) are flagged for
    :func:`_bisected`.

    Returns the active sets ``[d, M]`` and sphere flags of the (relaxed) projection, whether the
    unrelaxed set was empty, ``t`` (0 for the others), the flags and the fine tolerance, ``[M]``.
    """
    tol = _tolerance(u_hat, radius, _TOL[torch.float64])
    # finer tolerance for the relaxed set: a sliver, its projection ill-conditioned
    fine = _tolerance(u_hat, radius, _TOL[torch.float64] * 1e-3)
    hi = _violation_bound(A, b, radius, lin, tol, chunk_size, ball)
    # the feasibility test accepts sets empty by up to its tolerance, so a t that undercuts the
    # least violation by that much may pass: two tolerances more make the relaxed set non-empty
    # with interior (the final search always finds its projection); delta is well past it.
    # And a t within the feasibility tolerance of the least counts as the least: exact optima
    # the candidates miss by rounding (6e-12 to 2e-9 in 2-D rollouts) then pass instead of going
    # to the much slower bisection
    relaxed = torch.where(lin > 0, lin, math.inf).amin(0)
    delta = torch.maximum(4 * fine / relaxed.clamp_max(1), tol / lin.amax(0).clamp_min(1))
    sets, sphere, found = _relaxed_search(
        u_hat,
        A,
        b,
        radius,
        lin,
        torch.stack([torch.zeros_like(hi), hi + 2 * fine, hi - delta]),
        torch.stack([tol, fine, fine]),
    )
    empty = ~found[0]
    t = torch.where(empty, hi + 2 * fine, 0)
    sets, sphere = (
        torch.where(empty, sets[:, 1], sets[:, 0]),
        torch.where(empty, sphere[1], sphere[0]),
    )
    return sets, sphere, empty, t, empty & found[2], fine


def _bisected(
    u_hat: Tensor,
    A: Tensor,
    b: Tensor,
    radius: Tensor,
    lin: Tensor,
    hi: Tensor,
    fine: Tensor,
    chunk_size: int,
) -> tuple[Tensor, Tensor, Tensor]:
    """The relaxation ``t`` ``[M]`` of the instances :func:`_least_violation` flagged, by
    bisection on ``[0, hi]``, and their relaxed projections' active sets and sphere flags."""
    t, sphere = torch.empty_like(hi), torch.empty_like(hi, dtype=torch.bool)
    sets = hi.new_empty(len(A), len(hi), dtype=torch.long)
    per_part = max(1, _chunk_instances(chunk_size, A.shape[1], len(A)) // _SECTIONS)  # sections
    for part in torch.arange(len(hi)).split(per_part):  # multiply the memory
        t[part] = (
            _bisect_violation(
                A[..., part], b[:, part], radius[part], lin[:, part], fine[part], hi[part]
            )
            + 2 * fine[part]
        )
        part_sets, part_sphere, _ = _relaxed_search(
            u_hat[:, part],
            A[..., part],
            b[:, part],
            radius[part],
            lin[:, part],
            t[part].unsqueeze(0),
            fine[part].unsqueeze(0),
        )
        sets[:, part], sphere[part] = part_sets[:, 0], part_sphere[0]
    return t, sets, sphere


#: instances per compiled repair call (:func:`finish`), padded: one graph for any count. 8, one
#: float64 vector: shielded rollouts at 4,096 envs repair 1-6 agents a step
_REPAIR_BUCKET = 8


def _repair(
    u_hat: Tensor, A: Tensor, b: Tensor, radius: Tensor, lin: Tensor, chunk_size: int, ball: bool
) -> tuple[Tensor, ...]:
    """Prepared float64 instances solved again: :func:`_least_violation`, then the closed form
    of the (relaxed) projection (differentiable). Returns the solution ``[d, M]``, whether the
    set was empty, the active rows, the sphere flags, ``t``, and (for :func:`_bisected`) which
    ``t`` the certificate rejected and the fine tolerance."""
    with torch.no_grad():
        sets, sphere, empty, t, missed, fine = _least_violation(
            *(x.detach() for x in (u_hat, A, b, radius)), lin, chunk_size, ball
        )
    u = _closed_form(u_hat, A, b + t * lin, radius, sets, sphere)
    return u, empty, sets, sphere, t, missed, fine


def _gathered(
    prepared: Sequence[Tensor], relax_weight: Tensor | None, ids: Tensor, k_lin: int
) -> tuple[list[Tensor], Tensor]:
    """The prepared instances ``ids`` ``[M]`` in float64, the repair's dtype, and each of their
    rows' relaxation weight ``[k, M]``: ``relax_weight``'s ``[k_lin, N]`` (default 1) on the
    linear rows, 0 on the box's."""
    x = [p[..., ids].double() for p in prepared]
    weight = (
        x[2].new_ones(k_lin, len(ids))
        if relax_weight is None
        else relax_weight.detach()[:, ids].double()
    )
    return x, torch.cat([weight, weight.new_zeros(x[1].shape[1] - k_lin, len(ids))])


def _written(
    solution: Sequence[Tensor],
    ids: Tensor,
    u: Tensor,
    empty: Tensor,
    sets: Tensor,
    sphere: Tensor,
    relax: Tensor,
    k: int,
) -> list[Tensor]:
    """A pass's ``solution`` fields (:class:`QPSolution`'s, flags as int32) with the instances
    ``ids`` ``[M]`` replaced: solution ``u`` ``[d, M]``, ``empty``, active ``sets`` ``[d, M]``
    (``k`` = empty slot), sphere flags and relaxation ``[M]``."""
    action, infeasible, active_rows, norm_active, relaxation = solution
    # written along the pass's layout ([N, d] viewing [d, N]): the outputs then keep one set of
    # strides whether or not a repair ran, so the graphs that read them compile once
    return [
        action.T.index_copy(1, ids, u.to(action.dtype)).T,
        infeasible.index_copy(0, ids, empty.to(infeasible.dtype)),
        active_rows.index_copy(0, ids, (sets < k).sum(0)),
        norm_active.index_copy(0, ids, sphere.to(norm_active.dtype)),
        relaxation.index_copy(0, ids, relax.to(relaxation.dtype)),
    ]


def _repaired(
    solution: Sequence[Tensor],
    x: Sequence[Tensor],
    lin: Tensor,
    ids: Tensor,
    real: Tensor,
    chunk_size: int,
    ball: bool,
) -> tuple[list[Tensor], Tensor, Tensor, Tensor]:
    """:func:`_repair` of the gathered instances ``x`` (:func:`_gathered`, ``ids`` ``[M]``),
    written into a pass's ``solution`` (:func:`_written`): one graph under ``compile`` (with the
    gathers in it too, every loop read them indirectly: ~20% slower). ``real`` ``[M]`` marks the
    ids that are not padding: a padded duplicate passes no gradient on. Also returns, per id,
    which ``t`` the certificate rejected, ``t`` and the fine tolerance (for :func:`_bisected`)."""
    u, empty, sets, sphere, t, missed, fine = _repair(*x, lin, chunk_size, ball)
    u = torch.where(real, u, u.detach())
    return _written(solution, ids, u, empty, sets, sphere, t, x[1].shape[1]), missed, t, fine


def _bisected_into(
    solution: Sequence[Tensor],
    prepared: Sequence[Tensor],
    relax_weight: Tensor | None,
    ids: Tensor,
    hi: Tensor,
    fine: Tensor,
    k_lin: int,
    chunk_size: int,
) -> list[Tensor]:
    """The instances ``ids`` whose least violation :func:`_repaired` missed (degenerate optima,
    rare), by :func:`_bisected` from its bound ``hi``, written into ``solution``."""
    x, lin = _gathered(prepared, relax_weight, ids, k_lin)
    with torch.no_grad():
        t, sets, sphere = _bisected(*(p.detach() for p in x), lin, hi, fine, chunk_size)
    u = _closed_form(x[0], x[1], x[2] + t * lin, x[3], sets, sphere)
    return _written(solution, ids, u, torch.ones_like(sphere), sets, sphere, t, x[1].shape[1])


def prepare_instances(
    u_hat: Tensor, A: Tensor, b: Tensor, row_mask: Tensor | None, radius: Tensor, bound: str
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Instances ``[d, N]``, ``[d, k, N]``, ``[k, N]`` (and the mask), ``[N]`` (any strides) as
    contiguous unit rows in their own dtype, the box bound as ``2 d`` more rows (and no sphere):
    ``[d, N]``, ``[d, k', N]``, ``[k', N]``, ``[N]`` (differentiable). Its own graph under
    ``compile=True``: fused into the search, every read of a row from a transposed input would
    be a strided gather. A float32 instance is searched as it comes out (its unit rows rounded
    to float32, ~6e-8 of each row) and its active rows solved in float64 (:func:`_slot_rows`).
    """
    # unit rows: scale-free tolerances; ignored rows become the always-true 0 u <= 1. Huge and
    # tiny rows are first divided by their largest entry, so that they neither overflow nor vanish
    big = torch.stack([a.abs() for a in A]).amax(0).detach()
    big = torch.where((big > 0) & (big < math.inf) & ((big > 2.0**30) | (big < 2.0**-30)), big, 1)
    A, b = A / big, b / big
    square = dot(A, A)
    keep = square > 0 if row_mask is None else row_mask & (square > 0)
    scale = torch.where(keep, square, 1).rsqrt()  # zero rows: no NaN gradient
    # per component, so that every use of ``keep`` has its [k, N] shape: compiled, one loop, and
    # the flag never goes through memory as a bool (see batch_pass)
    A_c = torch.stack([torch.where(keep, a * scale, 0) for a in A])
    b_c, r_c = torch.where(keep, b * scale, 1), radius
    if bound == "box":  # the box is 2 d more rows, the sphere is off
        d, N = u_hat.shape
        eye = torch.eye(d, dtype=A_c.dtype, device=A_c.device).unsqueeze(-1).expand(d, d, N)
        A_c = torch.cat([A_c, eye, -eye], 1)
        b_c = torch.cat([b_c, r_c.expand(2 * d, N)])
        r_c = torch.full_like(r_c, math.inf)
    return u_hat.contiguous(), A_c.contiguous(), b_c.contiguous(), r_c.contiguous()


def degenerate_instances(
    u_hat: Tensor, A: Tensor, b: Tensor, radius: Tensor, row_mask: Tensor | None = None
) -> Tensor:
    """Instances ``[N]`` (component-first inputs as :func:`prepare_instances`) that have no
    meaningful answer: a non-finite nominal action or bound, a row with a NaN or infinite
    entry, a NaN or ``-inf`` right side, or a zero row with a negative right side (``0 u <= b <
    0``: never satisfiable). :func:`finish` returns them flagged infeasible, with action 0."""
    live = torch.ones_like(b, dtype=torch.bool) if row_mask is None else row_mask
    bad_row = (~torch.isfinite(A)).any(0) | torch.isnan(b) | (b == -math.inf)
    zero_row = (A == 0).all(0) & (b < 0)
    return (
        (~torch.isfinite(u_hat)).any(0)
        | ~torch.isfinite(radius)
        | (radius <= 0)
        | ((bad_row | zero_row) & live).any(0)
    )


def batch_pass(
    u_c: Tensor, A_c: Tensor, b_c: Tensor, r_c: Tensor, unroll: bool = False
) -> tuple[Tensor, ...]:
    """The pass over the whole prepared batch (:func:`prepare_instances`), screened and searched
    in its dtype, one graph under ``solve_safety_qp(compile=True)``: :class:`QPSolution`'s fields
    flattened to ``[N, d]`` and ``[N]`` (the action differentiable, in the batch's dtype;
    relaxation 0) and which instances need the repair (an empty set, or a float32 active set
    that fails the certificate, :func:`finish`). Flags are int32 (bool tensors compile badly,
    :mod:`safe_marl.components`)."""
    dtype = u_c.dtype
    with torch.no_grad():
        x = [t.detach() for t in (u_c, A_c, b_c, r_c)]
        # minimal interference: a nominal action that satisfies everything is returned as is
        # (judged at the search's precision)
        todo = ~_is_feasible(*x, _tolerance(x[0], x[3], _TOL[dtype]), unroll)
        sets, on_sphere, found = _search(*x, _TOL[dtype], unroll)
        sets, on_sphere = torch.where(todo, sets, A_c.shape[1]), on_sphere & todo
        found = found | ~todo
    if dtype == torch.float64:
        u = _closed_form(u_c, A_c, b_c, r_c, sets, on_sphere, unroll)
        repair = ~found
    else:  # a float32 search can pick a wrong set among near-parallel rows: certified
        u, optimal = _closed_form(u_c, A_c, b_c, r_c, sets, on_sphere, unroll, certify=True)
        with torch.no_grad():
            # the action as returned, feasible to float32 precision (_PRIMAL_TOL_F32)
            feasible = _is_feasible(
                u.detach().to(dtype), *x[1:], _tolerance(x[0], x[3], _PRIMAL_TOL_F32), unroll
            )
            repair = todo & ~(found & optimal & feasible)
    return (
        u.T.to(dtype),
        (~found).int(),
        (sets < A_c.shape[1]).sum(0),
        on_sphere.int(),
        torch.zeros_like(u_c[0]),
        repair.int(),
    )


def _chunk_instances(chunk_size: int, k: int, d: int) -> int:
    """Instances per chunk: chunks bound the eager search's memory (instances times
    ``k^(d-1)`` sub-rows) to ``chunk_size``."""
    return max(1, chunk_size // max(1, k) ** (d - 1))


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
            count, dimension, dtype and bound; needs a C++ compiler on CPU). The repaired
            instances run as a third graph, in padded buckets (:func:`finish`).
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
        raise ValueError(
            f"A must be [*B, k, {d}] and b [*B, k] for u_hat {tuple(u_hat.shape)}, "
            f"got A {tuple(A.shape)}, b {tuple(b.shape)}"
        )
    if row_mask is not None and (row_mask.shape != b.shape or row_mask.dtype != torch.bool):
        raise ValueError(
            f"row_mask must be a bool tensor shaped like b {tuple(b.shape)}, got "
            f"{row_mask.dtype} {tuple(row_mask.shape)}"
        )
    if bound not in ("norm", "box"):
        raise ValueError(f"bound must be 'norm' or 'box', got {bound!r}")
    if relax_weight is not None and (
        relax_weight.shape != b.shape or not bool((relax_weight > 0).all())
    ):
        raise ValueError(
            f"relax_weight must be positive and shaped like b {tuple(b.shape)}, got "
            f"{tuple(relax_weight.shape)}"
        )
    if isinstance(a_max, Tensor):
        if (a_max <= 0).any():
            raise ValueError("a_max must be > 0")
        radius = a_max.to(u_hat).expand(batch).reshape(-1)
    elif not a_max > 0:
        raise ValueError(f"a_max must be > 0, got {a_max}")
    else:
        radius = u_hat.new_full((batch.numel(),), a_max)
    N, k_lin = batch.numel(), A.shape[-2]  # explicit shapes: reshape(-1, 0, d) is ambiguous
    # component-first views; prepare_instances copies them into contiguous blocks
    u_c, A_c, b_c = (
        u_hat.reshape(N, d).T,
        A.reshape(N, k_lin, d).permute(2, 1, 0),
        b.reshape(N, k_lin).T,
    )
    mask_c, weight_c = (
        None if x is None else x.reshape(N, k_lin).T for x in (row_mask, relax_weight)
    )
    k = k_lin + (2 * d if bound == "box" else 0)
    step = _chunk_instances(chunk_size, k, d)
    parts = [
        solve_components(
            u_c[:, i : i + step],
            A_c[..., i : i + step],
            b_c[:, i : i + step],
            radius[i : i + step],
            bound,
            None if mask_c is None else mask_c[:, i : i + step],
            compile,
            None if weight_c is None else weight_c[:, i : i + step],
            chunk_size,
        )
        for i in range(0, N, step)
    ]
    fields = (p[0] if len(p) == 1 else torch.cat(p) for p in zip(*parts, strict=True))
    return QPSolution(*(x.reshape(batch + x.shape[1:]) for x in fields))


def solve_components(
    u_hat: Tensor,
    A: Tensor,
    b: Tensor,
    radius: Tensor,
    bound: str = "norm",
    row_mask: Tensor | None = None,
    compile: bool = False,
    relax_weight: Tensor | None = None,
    chunk_size: int = 1 << 20,
) -> QPSolution:
    """:func:`solve_safety_qp` on component-first instances, unchecked: ``u_hat`` ``[d, N]``,
    ``A`` ``[d, k, N]``, ``b``, ``row_mask``, ``relax_weight`` ``[k, N]``, ``radius`` ``[N]``
    (the bound ``a_max``). Returns the solution's fields per instance: ``[N, d]`` and ``[N]``."""
    prepare, solve = (
        (compiled(prepare_instances), compiled(batch_pass))
        if compile
        else (prepare_instances, batch_pass)
    )
    prepared = prepare(u_hat, A, b, row_mask, radius, bound)
    fields = solve(*prepared, unroll=compile and unrolls(A.shape[1], len(A), bound))
    return finish(
        fields,
        prepared,
        A.shape[1],
        relax_weight,
        chunk_size,
        compile,
        degenerate_instances(u_hat, A, b, radius, row_mask),
    )


def unrolls(rows: int, d: int, bound: str) -> bool:
    """Whether a compiled pass unrolls the plane search of ``rows`` linear rows."""
    return rows + (2 * d if bound == "box" else 0) <= _UNROLL_ROWS


def finish(
    fields: Sequence[Tensor],
    prepared: Sequence[Tensor],
    k_lin: int,
    relax_weight: Tensor | None = None,
    chunk_size: int = 1 << 20,
    compile: bool = False,
    degenerate: Tensor | None = None,
) -> QPSolution:
    """The :class:`QPSolution` of a pass (:func:`batch_pass`'s ``fields``) over ``prepared``
    instances (:func:`prepare_instances`) of ``k_lin`` linear rows (the box's follow), with the
    instances it flagged solved again (``relax_weight`` as in :func:`solve_components`,
    :func:`_repaired`): a few, a count new at every call, so eager, or ``compile``d for buckets
    of :data:`_REPAIR_BUCKET` (padded; eager, these are ~300 small operations).

    Every returned action is finite and within the bound (``||u|| <= a_max``, or the box): an
    answer the search put outside it is scaled back (radially) and flagged infeasible if that
    breaks a row; ``degenerate`` instances (:func:`degenerate_instances`) are flagged with
    action 0."""
    *solution, repair = fields
    # an answer outside the bound (rows tangent to the ball) goes to the repair too
    repair = repair | _outside_bound(solution[0], prepared, k_lin).int()
    if degenerate is not None:  # never repaired: their NaNs have no least violation
        repair = torch.where(degenerate, 0, repair)
    fix = repair.nonzero().squeeze(-1)
    if len(fix):
        bucket = _REPAIR_BUCKET if compile else len(fix)
        pad = -len(fix) % bucket
        ids = torch.cat([fix, fix[-1:].expand(pad)])  # whole buckets
        real = torch.arange(len(ids), device=ids.device) < len(fix)
        run = compiled(_repaired) if compile else _repaired
        ball = prepared[1].shape[1] == k_lin
        for part, part_real in zip(ids.split(bucket), real.split(bucket), strict=True):
            x, lin = _gathered(prepared, relax_weight, part, k_lin)
            solution, missed, t, fine = run(solution, x, lin, part, part_real, chunk_size, ball)
            redo = missed & part_real  # a padded duplicate's gradient would count twice
            if redo.any():
                solution = _bisected_into(
                    solution,
                    prepared,
                    relax_weight,
                    part[redo],
                    t[redo],
                    fine[redo],
                    k_lin,
                    chunk_size,
                )
    action, infeasible, active_rows, norm_active, relaxation = solution
    action, flagged = _bounded(action, prepared, k_lin, degenerate)
    return QPSolution(
        action, infeasible.bool() | flagged, active_rows, norm_active.bool(), relaxation
    )


def _outside_bound(action: Tensor, prepared: Sequence[Tensor], k_lin: int) -> Tensor:
    """Instances ``[N]`` whose ``action`` ``[N, d]`` lies outside the ball (or box) beyond the
    tolerance, or is not finite."""
    u_c, A_c, b_c, r_c = prepared
    tol = _tolerance(u_c.detach(), r_c, _PRIMAL_TOL_F32)
    x = action.detach()
    if A_c.shape[1] > k_lin:
        out = (x.abs() - b_c[k_lin : k_lin + len(A_c)].T).amax(-1) > tol
    else:
        out = x.norm(dim=-1) > r_c + tol
    return out | ~torch.isfinite(x).all(-1)


def _bounded(
    action: Tensor, prepared: Sequence[Tensor], k_lin: int, degenerate: Tensor | None
) -> tuple[Tensor, Tensor]:
    """``action`` ``[N, d]`` brought within the bound (the ball radially, a box's rows by
    clamping) and made finite, and which instances that changed beyond the tolerance."""
    u_c, A_c, b_c, r_c = prepared
    radius = r_c.unsqueeze(-1)
    finite = torch.isfinite(action).all(-1, keepdim=True)
    if degenerate is not None:
        finite = finite & ~degenerate.unsqueeze(-1)
    action = torch.where(finite, action, 0)
    outside = _outside_bound(action, prepared, k_lin).unsqueeze(-1)  # else left untouched
    if A_c.shape[1] > k_lin:  # box: the bound is the last 2 d rows, u_i <= b_i, -u_i <= b_i
        box = b_c[k_lin : k_lin + len(A_c)].T
        scaled = torch.maximum(torch.minimum(action, box), -box)
    else:
        scaled = action * radius / action.detach().norm(dim=-1, keepdim=True).clamp_min(1e-30)
    scaled = torch.where(outside, scaled, action)
    tol = _tolerance(u_c.detach(), r_c, _PRIMAL_TOL_F32)
    A_lin, b_lin = A_c[:, :k_lin], b_c[:k_lin]

    def rows_hold(u: Tensor) -> Tensor:
        return (dot(A_lin, u.detach().T.to(A_c.dtype).unsqueeze(1)) <= b_lin + tol).all(0)

    moved = ((scaled - action).detach().norm(dim=-1) > tol) & ~rows_hold(scaled)
    if k_lin and A_c.shape[1] == k_lin:
        # a row that touches (or just misses) the ball admits only -a_max times its normal:
        # the answer there, and the least violation of a row just past the ball
        first = b_lin.argmin(0, keepdim=True)
        normal = A_lin.gather(1, first.unsqueeze(0).expand(len(A_lin), 1, -1)).squeeze(1)
        touching = -normal.T.to(action.dtype) * radius
        scaled = torch.where(moved.unsqueeze(-1), touching, scaled)
        moved = moved & ~rows_hold(scaled)
    return scaled, ~finite.squeeze(-1) | moved
