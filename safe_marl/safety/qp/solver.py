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

import math
from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import Tensor

from safe_marl.compiling import compiled
from safe_marl.components import dot
from safe_marl.safety.qp.closed_form import _closed_form
from safe_marl.safety.qp.least_violation import _REPAIR_BUCKET, _bisected_into, _gathered, _repaired
from safe_marl.safety.qp.search import _search
from safe_marl.safety.qp.tolerances import (
    _PRIMAL_TOL_F32,
    _TOL,
    _chunk_instances,
    _is_feasible,
    _tolerance,
)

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
    N, k_lin = batch.numel(), A.shape[-2]
    u_c, A_c, b_c = _component_first(u_hat, A, b)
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


def _component_first(u_hat: Tensor, A: Tensor, b: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Instances ``[*B, d]``, ``[*B, k, d]``, ``[*B, k]`` as the component-first views
    ``[d, N]``, ``[d, k, N]``, ``[k, N]`` that :func:`prepare_instances` copies into contiguous
    blocks."""
    N, k, d = u_hat.shape[:-1].numel(), A.shape[-2], u_hat.shape[-1]
    # explicit shapes: reshape(-1, 0, d) is ambiguous
    return u_hat.reshape(N, d).T, A.reshape(N, k, d).permute(2, 1, 0), b.reshape(N, k).T


def unrepaired_solution(u_hat: Tensor, A: Tensor, b: Tensor, a_max: float) -> tuple[Tensor, Tensor]:
    """:func:`solve_safety_qp`'s action for the norm bound ``a_max`` (``[*B, d]``, rows ``A``
    ``[*B, k, d]``, ``b`` ``[*B, k]``), without the repair of the instances :func:`to_repair`
    flags, and whether there are any (a 0-d bool tensor): when there are none, the action is
    :func:`solve_safety_qp`'s. Unchecked, with no host sync, so that a caller's compiled graph
    can hold it (the projection loss's, :func:`~safe_marl.algorithms.maddpg.make_update`);
    the search is unrolled as ``solve_safety_qp(compile=True)`` unrolls it."""
    k_lin = A.shape[-2]
    u_c, A_c, b_c = _component_first(u_hat, A, b)
    radius = u_c.new_full(u_c.shape[1:], a_max)
    *prepared, degenerate = screened_instances(u_c, A_c, b_c, None, radius, "norm")
    *solution, repair = batch_pass(*prepared, unroll=unrolls(k_lin, len(u_c), "norm"))
    fix = to_repair(solution[0], repair, prepared, k_lin, degenerate)
    action, _ = bounded(solution[0], prepared, k_lin, degenerate)
    return action.view(u_hat.shape), fix.any()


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
    *prepared, degenerate = (compiled(screened_instances) if compile else screened_instances)(
        u_hat, A, b, row_mask, radius, bound
    )
    return solve_prepared(prepared, A.shape[1], relax_weight, degenerate, compile, chunk_size)


def screened_instances(
    u_hat: Tensor, A: Tensor, b: Tensor, row_mask: Tensor | None, radius: Tensor, bound: str
) -> tuple[Tensor, ...]:
    """:func:`prepare_instances` and then :func:`degenerate_instances` of the same instances,
    as one tuple: one graph under ``compile=True`` (eager, the screen is ~20 operations)."""
    prepared = prepare_instances(u_hat, A, b, row_mask, radius, bound)
    return (*prepared, degenerate_instances(u_hat, A, b, radius, row_mask))


def solve_prepared(
    prepared: Sequence[Tensor],
    k_lin: int,
    relax_weight: Tensor | None = None,
    degenerate: Tensor | None = None,
    compile: bool = False,
    chunk_size: int = 1 << 20,
) -> QPSolution:
    """Solve :func:`prepare_instances`' output of ``k_lin`` linear rows: the pass over the whole
    batch (:func:`batch_pass`, compiled with ``compile``), then :func:`finish`. (The shield
    runs the same steps with its rows built in the pass's graph and the bounding in that of
    its outputs.)"""
    d = len(prepared[0])
    bound = "box" if prepared[1].shape[1] > k_lin else "norm"
    solve = compiled(batch_pass) if compile else batch_pass
    fields = solve(*prepared, unroll=compile and unrolls(k_lin, d, bound))
    return finish(fields, prepared, k_lin, relax_weight, chunk_size, compile, degenerate)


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
    instances (:func:`prepare_instances`) of ``k_lin`` linear rows (the box's follow): the
    instances :func:`to_repair` flags solved again (:func:`repaired`), then every action
    brought within the bound (:func:`bounded`)."""
    *solution, repair = fields
    flags = compiled(to_repair) if compile else to_repair
    fix = flags(solution[0], repair, prepared, k_lin, degenerate)
    solution = repaired(solution, prepared, fix, k_lin, relax_weight, chunk_size, compile)
    action, infeasible, active_rows, norm_active, relaxation = solution
    action, flagged = (compiled(bounded) if compile else bounded)(
        action, prepared, k_lin, degenerate
    )
    return QPSolution(
        action, infeasible.bool() | flagged, active_rows, norm_active.bool(), relaxation
    )


def repaired(
    solution: Sequence[Tensor],
    prepared: Sequence[Tensor],
    fix: Tensor,
    k_lin: int,
    relax_weight: Tensor | None = None,
    chunk_size: int = 1 << 20,
    compile: bool = False,
) -> list[Tensor]:
    """``solution`` (:class:`QPSolution`'s fields of a pass) with the instances flagged in
    ``fix`` ``[N]`` solved again (``relax_weight`` as in :func:`solve_components`,
    :func:`_repaired`): a few, a count new at every call, so eager, or ``compile``d for buckets
    of :data:`_REPAIR_BUCKET` (padded; eager, these are ~300 small operations)."""
    solution = list(solution)
    fix = fix.nonzero().squeeze(-1)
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
    return solution


def to_repair(
    action: Tensor,
    repair: Tensor,
    prepared: Sequence[Tensor],
    k_lin: int,
    degenerate: Tensor | None,
) -> Tensor:
    """The instances to solve again: those the pass flagged and those whose answer is outside
    the bound (rows tangent to the ball), but not the degenerate ones (their NaNs have no
    least violation)."""
    repair = repair.bool() | _outside_bound(action, prepared, k_lin)
    return repair if degenerate is None else repair & ~degenerate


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


def bounded(
    action: Tensor, prepared: Sequence[Tensor], k_lin: int, degenerate: Tensor | None
) -> tuple[Tensor, Tensor]:
    """``action`` ``[N, d]`` brought within the bound (the ball radially, a box's rows by
    clamping) and made finite, and which instances that changed beyond the tolerance.

    Every returned action is finite and within the bound (``||u|| <= a_max``, or the box): an
    answer the search put outside it is scaled back (radially) and flagged infeasible if that
    breaks a row; ``degenerate`` instances (:func:`degenerate_instances`) are flagged with
    action 0."""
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
