"""Exact batched safety QP (eq. 9): ``min 1/2 ||u - u_hat||^2  s.t.  A u <= b,  ||u|| <= a_max``.

The feasible set is convex, so the solution is the Euclidean projection of ``u_hat`` onto it.
For ``d = 2, 3`` the projection is found exactly by *active-set enumeration*: every subset ``S``
of at most ``d`` rows, with or without the norm bound, gives a closed-form candidate

- rows only: the projection of ``u_hat`` onto the affine set ``{A_S u = b_S}``,
  ``q = u_hat - A_S^T (A_S A_S^T)^{-1} (A_S u_hat - b_S)``;
- rows and the norm bound: the point of that affine set on the sphere ``||u|| = a_max``
  nearest ``u_hat``, ``c + rho (q - c) / ||q - c||`` with ``c`` the set's minimal-norm point and
  ``rho = sqrt(a_max^2 - ||c||^2)``.

The optimum is one of the candidates (KKT) and every feasible candidate is at least as far from
``u_hat`` as the optimum, so the nearest feasible candidate *is* the optimum: no iteration, no
step size. The search runs without autograd; the winner's closed form is then evaluated once
more with autograd, so gradients w.r.t. ``u_hat``, ``A``, ``b`` and ``a_max`` are those of the
active set's closed form (the standard QP-layer derivative, cf. OptNet).

Infeasible instances (the rows and the bound have no common point) fall back to the *least
maximal violation*: every normalised row (not the bound, norm or box: it stays hard) is relaxed
by the smallest ``t >= 0`` that makes the problem feasible (found by bisection on the exact
feasibility test), and the relaxed QP is solved. Such instances are flagged; the result is
always finite.
"""

from __future__ import annotations

import functools
import itertools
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


@functools.lru_cache(maxsize=64)
def _active_sets(k: int, d: int, with_norm: bool) -> tuple[Tensor, Tensor]:
    """Every candidate active set: rows ``[C, d]`` (padded with ``k``), norm-bound flag ``[C]``."""
    rows, norm = [], []
    for size in range(d + 1):
        for subset in itertools.combinations(range(k), size):
            padded = list(subset) + [k] * (d - size)
            rows.append(padded)
            norm.append(False)
            if with_norm and size < d:  # d rows fix a point: the sphere generically misses it
                rows.append(padded)
                norm.append(True)
    return torch.tensor(rows, dtype=torch.long), torch.tensor(norm)


# Internally vectors are *component-first*, ``[d, ...]``, and row sets ``[slot, d, ...]``: every
# operation is then elementwise on large contiguous blocks, which is several times faster on CPU
# than tiny trailing dimensions (batched matmul of 2 x 2 matrices is dominated by overhead).


def _dot(x: Tensor, y: Tensor) -> Tensor:
    """Inner product over the leading (component) dimension."""
    return (x * y).sum(0)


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
    gram = (A_S.unsqueeze(1) * A_S.unsqueeze(0)).sum(2) + eye * pad.unsqueeze(0)
    adj, det = _gram_adjugate(gram)
    safe_det = torch.where(det.abs() > 0, det, torch.ones_like(det))
    residual = (A_S * u_hat.unsqueeze(0)).sum(1) - b_S
    lam = (adj * residual.unsqueeze(0)).sum(1) / safe_det
    nu = (adj * b_S.unsqueeze(0)).sum(1) / safe_det
    q = u_hat - (A_S * lam.unsqueeze(1)).sum(0)
    c = (A_S * nu.unsqueeze(1)).sum(0)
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
    return unit * (1 + u_hat.norm(dim=-1) + finite_r)


def _is_feasible(u: Tensor, A: Tensor, b: Tensor, radius: Tensor, tol: Tensor) -> Tensor:
    """``u`` ``[N, d]`` satisfies every row of ``A`` ``[N, k, d]`` and the norm bound."""
    rows_ok = ((A * u.unsqueeze(-2)).sum(-1) <= b + tol.unsqueeze(-1)).all(-1)
    return rows_ok & (u.norm(dim=-1) <= radius + tol)


def _search(u_hat: Tensor, A: Tensor, b: Tensor, radius: Tensor, with_norm: bool, unit: float
            ) -> tuple[Tensor, Tensor, Tensor]:
    """Nearest feasible candidate's active set per instance (call without autograd).

    ``u_hat`` ``[N, d]``, ``A`` ``[N, k, d]`` unit rows (ignored rows are ``0 u <= 1``),
    ``b`` ``[N, k]``, ``radius`` ``[N]``. Returns row indices ``[N, d]`` (``k`` = padding), the
    norm-bound flag ``[N]`` and whether a feasible candidate exists ``[N]``.
    """
    N, k, d = A.shape
    sets, norm_flag = (x.to(A.device) for x in _active_sets(k, d, with_norm))
    A_ext = torch.cat([A, A.new_zeros(N, 1, d)], 1).permute(2, 0, 1)  # [d, N, k + 1]
    b_ext = torch.cat([b, b.new_zeros(N, 1)], 1)
    u, exists = _candidates(
        u_hat.T.unsqueeze(-1),
        A_ext[:, :, sets].permute(3, 0, 1, 2).contiguous(),  # [slot, d, N, C]
        b_ext[:, sets].permute(2, 0, 1),  # [slot, N, C]
        (sets == k).T.unsqueeze(1),  # [slot, 1, C]
        norm_flag,
        radius.unsqueeze(-1),
    )
    tol = _tolerance(u_hat, radius, unit).unsqueeze(-1)
    rows_ok = torch.ones_like(exists)
    for j in range(k):  # one row at a time keeps every tensor [N, C]
        value = sum(u[i] * A[:, j, i].unsqueeze(-1) for i in range(d))
        rows_ok &= value <= b[:, j].unsqueeze(-1) + tol
    norm_ok = _dot(u, u) <= (radius.unsqueeze(-1) + tol) ** 2
    dist = _dot(u - u_hat.T.unsqueeze(-1), u - u_hat.T.unsqueeze(-1))
    dist = torch.where(exists & rows_ok & norm_ok, dist, torch.full_like(dist, float("inf")))
    best = dist.argmin(-1)
    return sets[best], norm_flag[best], torch.isfinite(dist.gather(1, best[:, None])).squeeze(1)


def _least_violation(
    A: Tensor, b: Tensor, radius: Tensor, with_norm: bool, lin: Tensor, unit: float
) -> Tensor:
    """Smallest ``t >= 0`` such that ``A u <= b + t lin, ||u|| <= radius`` is feasible (bisection).

    ``lin`` ``[k]`` is 1 on the linear rows, 0 on the box rows: the bound itself is never relaxed.
    """
    hi = (-b).amax(-1).clamp_min(0) * (1 + 1e-6) + 1e-12  # u = 0 is feasible at t = hi
    lo = torch.zeros_like(hi)
    zero = torch.zeros(A.shape[0], A.shape[-1], dtype=A.dtype, device=A.device)
    for _ in range(40 if A.dtype == torch.float64 else 24):
        mid = (lo + hi) / 2
        ok = _search(zero, A, b + mid.unsqueeze(-1) * lin, radius, with_norm, unit)[2]
        hi, lo = torch.where(ok, mid, hi), torch.where(ok, lo, mid)
    # the test above accepts points violating by up to its tolerance, so ``hi`` may undercut the
    # exact minimum by that much; the relaxed set can then be empty for the exact candidates of
    # another ``u_hat`` (e.g. a tangent point of the sphere with rho^2 < 0). Two tolerances more
    # make it non-empty with interior, so the final search always finds its projection.
    return hi + 2 * _tolerance(zero, radius, unit)


def solve_safety_qp(
    u_hat: Tensor,
    A: Tensor,
    b: Tensor,
    row_mask: Tensor | None = None,
    a_max: float | Tensor = 1.0,
    bound: str = "norm",
    chunk_size: int = 1 << 20,
) -> QPSolution:
    """Solve eq. 9 exactly for every instance of a batch.

    Args:
        u_hat: ``[*B, d]`` nominal actions, ``d`` = 2 or 3, float32 or float64 (both solved in
            float64; the result has the input's dtype).
        A: ``[*B, k, d]`` constraint rows (``k`` may be 0).
        b: ``[*B, k]`` right-hand sides.
        row_mask: ``[*B, k]`` bool, ``False`` rows are ignored (padding). Rows with a zero normal
            are ignored too.
        a_max: bound on the action, float or tensor broadcastable to ``[*B]``.
        bound: ``"norm"`` for ``||u||_2 <= a_max`` (the paper) or ``"box"`` for
            ``|u_i| <= a_max``.
        chunk_size: instances per internal chunk (bounds memory, not results).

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
    # float32 instances are solved in float64: the closed form of two near-parallel rows divides
    # by det ~ angle^2 and cancels catastrophically in float32 (1e-2 errors at angle 1e-2)
    out_dtype, nominal_tol, unit = u_hat.dtype, _TOL[u_hat.dtype], _TOL[torch.float64]
    u_hat, A, b, radius = (x.to(torch.float64) for x in (u_hat, A, b, radius))

    # unit rows: scale-free tolerances; ignored rows become the always-true 0 u <= 1
    norm = A.norm(dim=-1)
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
    with torch.no_grad():
        u0, A0, b0, r0 = (x.detach() for x in (u_flat, A_flat, b_flat, r_flat))
        # minimal interference: a nominal action that satisfies everything is returned as is
        # (a float32 nominal is judged at float32 precision, the search then at float64's)
        tol = _tolerance(u0, r0, nominal_tol)
        todo = (~_is_feasible(u0, A0, b0, r0, tol)).nonzero().squeeze(-1)
        step = max(1, chunk_size // len(_active_sets(k, d, with_norm)[0]))
        for chunk in todo.split(step):
            sets[chunk], on_sphere[chunk], found[chunk] = _search(
                u0[chunk], A0[chunk], b0[chunk], r0[chunk], with_norm, unit)
        bad = (~found).nonzero().squeeze(-1)
        if len(bad):
            relax[bad] = _least_violation(A0[bad], b0[bad], r0[bad], with_norm, lin, unit)
            sets[bad], on_sphere[bad], _ = _search(
                u0[bad], A0[bad], b0[bad] + relax[bad].unsqueeze(-1) * lin, r0[bad], with_norm,
                unit)

    # differentiable closed form of the winning active set, component-first
    A_ext = torch.cat([A_flat, A_flat.new_zeros(N, 1, d)], 1)
    b_ext = torch.cat([b_flat + relax.unsqueeze(-1) * lin, b_flat.new_zeros(N, 1)], 1)
    rows = torch.arange(N, device=A.device).unsqueeze(-1)
    u, _ = _candidates(u_flat.T, A_ext[rows, sets].permute(1, 2, 0), b_ext[rows, sets].T,
                       (sets == k).T, on_sphere, r_flat)
    return QPSolution(
        action=u.T.reshape(*batch, d).to(out_dtype),
        infeasible=(~found).reshape(batch),
        active_rows=(sets < k).sum(-1).reshape(batch),
        norm_active=on_sphere.reshape(batch),
        relaxation=relax.reshape(batch).to(out_dtype),
    )
