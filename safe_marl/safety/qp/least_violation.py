"""The fallback of infeasible instances: the least maximal (weighted) row violation, read off
candidate points and certified, bisected where the certificate fails; the repair of flagged
instances."""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import torch
from torch import Tensor

from safe_marl.components import dot
from safe_marl.safety.qp.closed_form import _closed_form, _gram_adjugate
from safe_marl.safety.qp.search import _project
from safe_marl.safety.qp.tolerances import _MIN_DET, _TOL, _chunk_instances, _tolerance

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
    delta = torch.maximum(4 * fine / _least_weight(lin), tol / lin.amax(0).clamp_min(1))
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


def _least_weight(lin: Tensor) -> Tensor:
    """The least weight ``[M]`` of the relaxed rows (``lin`` ``[k, M]``, > 0), at most 1: a
    tolerance on the rows is one of ``tolerance / weight`` on ``t``."""
    return torch.where(lin > 0, lin, math.inf).amin(0).clamp_max(1)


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
    bisection on ``[0, hi]``, and their relaxed projections' active sets and sphere flags.

    The bisection's end passes a feasibility test that accepts sets empty by up to ``fine`` on
    the rows, so it may undercut the least violation by ``fine`` over the least weight: two such
    margins more make the relaxed set non-empty (with two ``fine`` in ``t`` alone, a row of
    weight 0.1 tangent to the ball is left just past it and the closed form leaves the ball)."""
    t, sphere = torch.empty_like(hi), torch.empty_like(hi, dtype=torch.bool)
    sets = hi.new_empty(len(A), len(hi), dtype=torch.long)
    per_part = max(1, _chunk_instances(chunk_size, A.shape[1], len(A)) // _SECTIONS)  # sections
    for part in torch.arange(len(hi)).split(per_part):  # multiply the memory
        margin = 2 * fine[part] / _least_weight(lin[:, part])
        t[part] = (
            _bisect_violation(
                A[..., part], b[:, part], radius[part], lin[:, part], fine[part], hi[part]
            )
            + margin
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


def _renormalised(A: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """Rows ``A`` ``[d, k, M]``, ``b`` ``[k, M]`` divided by their norms (zero rows, the ignored
    ``0 u <= 1``, as they are): the same half-planes, unit to float64 precision. A float32
    instance's prepared rows are unit only to float32's, ~6e-8, and the repair's float64
    geometry takes them as unit: a row ``a u <= beta`` then meets the ball, for
    :func:`_project`, from ``beta = -radius`` on, not ``-radius ||a||``. For a row that is
    tangent at the least violation (a relaxed row just past the ball) that misjudges
    feasibility by ~6e-8 / weight in ``t``, far past the float64 tolerances: the certificate
    rejects the exact ``t``, the bisection then settles below the least violation, and the
    relaxed set's closed form leaves the ball."""
    square = dot(A, A)
    scale = torch.where(square > 0, square, 1).rsqrt()  # zero rows: no NaN gradient
    return A * scale, b * scale


def _gathered(
    prepared: Sequence[Tensor], relax_weight: Tensor | None, ids: Tensor, k_lin: int
) -> tuple[list[Tensor], Tensor]:
    """The prepared instances ``ids`` ``[M]`` in float64, the repair's dtype, their rows unit
    again in it (:func:`_renormalised`), and each of their rows' relaxation weight ``[k, M]``:
    ``relax_weight``'s ``[k_lin, N]`` (default 1) on the linear rows, 0 on the box's."""
    x = [p[..., ids].double() for p in prepared]
    x[1], x[2] = _renormalised(x[1], x[2])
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
