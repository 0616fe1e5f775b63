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
maximal violation*: every normalised row is relaxed by the smallest ``t >= 0`` that makes the
problem feasible (found by bisection on the exact feasibility test), and the relaxed QP is
solved. Such instances are flagged; the result is always finite.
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


def _solve_gram(gram: Tensor, rhs: Tensor) -> tuple[Tensor, Tensor]:
    """``gram^{-1} rhs`` for symmetric ``gram`` ``[..., d, d]``, ``rhs`` ``[..., r, d]``; d = 2, 3.

    Closed-form adjugate in elementwise arithmetic: ``torch.linalg`` and batched matmul loop over
    tiny matrices far slower than this. Returns the solutions ``[..., r, d]`` and ``det(gram)``.
    """
    d = gram.shape[-1]
    if d == 2:
        g00, g01, g11 = gram[..., 0, 0], gram[..., 0, 1], gram[..., 1, 1]
        det = g00 * g11 - g01 * g01
        adj = torch.stack([torch.stack([g11, -g01], -1), torch.stack([-g01, g00], -1)], -2)
    elif d == 3:
        r0, r1, r2 = gram[..., 0, :], gram[..., 1, :], gram[..., 2, :]
        adj = torch.stack([torch.linalg.cross(r1, r2), torch.linalg.cross(r2, r0),
                           torch.linalg.cross(r0, r1)], -2)  # symmetric: rows = cofactors
        det = (r0 * adj[..., 0, :]).sum(-1)
    else:
        raise ValueError(f"the exact safety QP supports action dimension 2 or 3, got {d}")
    safe_det = torch.where(det.abs() > 0, det, torch.ones_like(det))
    solution = (adj.unsqueeze(-3) * rhs.unsqueeze(-2)).sum(-1) / safe_det[..., None, None]
    return solution, det


def _candidates(
    u_hat: Tensor, A_S: Tensor, b_S: Tensor, pad: Tensor, on_sphere: Tensor, radius: Tensor
) -> tuple[Tensor, Tensor]:
    """Closed-form candidate of each active set (module docstring) and whether it exists.

    ``A_S`` ``[..., d, d]`` (padded slots are zero rows, flagged by ``pad`` ``[..., d]``),
    ``b_S`` ``[..., d]``, ``on_sphere`` ``[...]``, ``radius`` broadcastable to ``[...]``.
    """
    eps = _MIN_DET[u_hat.dtype]
    gram = (A_S.unsqueeze(-2) * A_S.unsqueeze(-3)).sum(-1) + torch.diag_embed(pad.to(A_S.dtype))
    residual = (A_S * u_hat.unsqueeze(-2)).sum(-1) - b_S
    both, det = _solve_gram(gram, torch.stack([residual, b_S], -2))
    lam, nu = both[..., 0, :], both[..., 1, :]
    q = u_hat - (A_S * lam.unsqueeze(-1)).sum(-2)
    c = (A_S * nu.unsqueeze(-1)).sum(-2)
    rho2 = radius**2 - (c * c).sum(-1)
    w = q - c
    w_norm = w.norm(dim=-1)
    # double-where: the sphere formula only sees safe inputs, so no NaN/inf leaks into gradients
    use = on_sphere & (rho2 > 0) & (w_norm > eps)
    rho_safe = torch.where(use, rho2, torch.ones_like(rho2)).sqrt()
    w_norm_safe = torch.where(use, w_norm, torch.ones_like(w_norm))
    sphere_point = c + (rho_safe / w_norm_safe).unsqueeze(-1) * w
    u = torch.where(use.unsqueeze(-1), sphere_point, q)
    exists = (det > eps) & (~on_sphere | (rho2 >= 0))
    return u, exists


def _search(u_hat: Tensor, A: Tensor, b: Tensor, radius: Tensor, with_norm: bool):
    """Index of the nearest feasible candidate per instance (no autograd) and whether one exists.

    ``u_hat`` ``[N, d]``, ``A`` ``[N, k, d]`` unit rows (ignored rows are ``0 u <= 1``),
    ``b`` ``[N, k]``, ``radius`` ``[N]``.
    """
    N, k, d = A.shape
    sets, norm_flag = _active_sets(k, d, with_norm)
    sets, norm_flag = sets.to(A.device), norm_flag.to(A.device)
    A_ext = torch.cat([A, A.new_zeros(N, 1, d)], 1)
    b_ext = torch.cat([b, b.new_zeros(N, 1)], 1)
    u, exists = _candidates(
        u_hat.unsqueeze(1).expand(N, len(sets), d),
        A_ext[:, sets], b_ext[:, sets], sets == k, norm_flag.expand(N, -1),
        radius.unsqueeze(-1),
    )
    finite_r = torch.where(torch.isinf(radius), 0, radius).unsqueeze(-1)
    tol = _TOL[u_hat.dtype] * (1 + u_hat.norm(dim=-1, keepdim=True) + finite_r)
    row_ok = ((u @ A.transpose(-1, -2)) - b.unsqueeze(1) <= tol.unsqueeze(-1)).all(-1)
    norm_ok = u.norm(dim=-1) <= radius.unsqueeze(-1) + tol
    dist = (u - u_hat.unsqueeze(1)).square().sum(-1)
    dist = torch.where(exists & row_ok & norm_ok, dist, torch.full_like(dist, float("inf")))
    best = dist.argmin(-1)
    return sets[best], norm_flag[best], torch.isfinite(dist.gather(1, best[:, None])).squeeze(1)


def _least_violation(A: Tensor, b: Tensor, radius: Tensor, with_norm: bool) -> Tensor:
    """Smallest ``t >= 0`` such that ``A u <= b + t, ||u|| <= radius`` is feasible (bisection)."""
    hi = (-b).amax(-1).clamp_min(0) * (1 + 1e-6) + 1e-12  # u = 0 is feasible at t = hi
    lo = torch.zeros_like(hi)
    zero = torch.zeros(A.shape[0], A.shape[-1], dtype=A.dtype, device=A.device)
    for _ in range(60 if A.dtype == torch.float64 else 30):
        mid = (lo + hi) / 2
        ok = _search(zero, A, b + mid.unsqueeze(-1), radius, with_norm)[2]
        hi, lo = torch.where(ok, mid, hi), torch.where(ok, lo, mid)
    return hi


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
        u_hat: ``[*B, d]`` nominal actions, ``d`` = 2 or 3, float32 or float64.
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
    if bound not in ("norm", "box"):
        raise ValueError(f"bound must be 'norm' or 'box', got {bound!r}")
    radius = torch.as_tensor(a_max, dtype=u_hat.dtype, device=u_hat.device).expand(batch)
    if (radius <= 0).any():
        raise ValueError("a_max must be > 0")

    # unit rows: scale-free tolerances; ignored rows become the always-true 0 u <= 1
    norm = A.norm(dim=-1)
    keep = norm > 0 if row_mask is None else row_mask & (norm > 0)
    A = torch.where(keep.unsqueeze(-1), A / torch.where(keep, norm, 1).unsqueeze(-1), 0)
    b = torch.where(keep, b / torch.where(keep, norm, 1), 1)
    with_norm = bound == "norm"
    if not with_norm:  # the box is 2 d more rows, the sphere is off
        eye = torch.eye(d, dtype=A.dtype, device=A.device).expand(*batch, d, d)
        A = torch.cat([A, eye, -eye], -2)
        b = torch.cat([b, radius.unsqueeze(-1).expand(*batch, 2 * d)], -1)
        radius = torch.full_like(radius, float("inf"))

    flat = u_hat.reshape(-1, d), A.reshape(-1, A.shape[-2], d), b.reshape(-1, A.shape[-2])
    flat_r = radius.reshape(-1)
    step = max(1, chunk_size // len(_active_sets(A.shape[-2], d, with_norm)[0]))
    with torch.no_grad():
        parts = [_search(*(x[i:i + step].detach() for x in (*flat, flat_r)), with_norm)
                 for i in range(0, flat_r.shape[0], step)] or [_search(*flat, flat_r, with_norm)]
    sets, on_sphere, found = (torch.cat(p) for p in zip(*parts, strict=True))

    relax = torch.zeros_like(flat_r)
    if not found.all():
        bad = (~found).nonzero().squeeze(-1)
        with torch.no_grad():
            t = _least_violation(flat[1][bad].detach(), flat[2][bad].detach(),
                                 flat_r[bad].detach(), with_norm)
            relax[bad] = t
            relaxed = flat[2][bad].detach() + t.unsqueeze(-1)
            s, o, _ = _search(flat[0][bad].detach(), flat[1][bad].detach(), relaxed,
                              flat_r[bad].detach(), with_norm)
        sets, on_sphere = sets.clone(), on_sphere.clone()
        sets[bad], on_sphere[bad] = s, o

    # differentiable closed form of the winning active set
    k = flat[1].shape[1]
    A_ext = torch.cat([flat[1], flat[1].new_zeros(flat[1].shape[0], 1, d)], 1)
    b_ext = torch.cat([flat[2] + relax.unsqueeze(-1), flat[2].new_zeros(flat[2].shape[0], 1)], 1)
    rows = torch.arange(A_ext.shape[0], device=A.device).unsqueeze(-1)
    u, _ = _candidates(flat[0], A_ext[rows, sets], b_ext[rows, sets], sets == k, on_sphere,
                       flat_r)
    active = (sets < k).sum(-1)
    return QPSolution(
        action=u.reshape(*batch, d),
        infeasible=(~found).reshape(batch),
        active_rows=active.reshape(batch),
        norm_active=on_sphere.reshape(batch),
        relaxation=relax.reshape(batch),
    )
