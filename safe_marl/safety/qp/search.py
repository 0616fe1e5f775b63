"""The exact active-set search: Seidel's incremental projection, every hyperplane problem at
once as elementwise tensor operations."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from safe_marl.components import dot
from safe_marl.safety.qp.tolerances import _MIN_DET, _tolerance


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
