"""Collision-avoidance control barrier functions as linear constraints ``A a <= b`` (Section IV).

For agent ``a`` and entity ``b`` with ``dp = p_a - p_b``, ``dv = v_a - v_b``, ``n = ||dp||``,
required centre distance ``D`` and braking capacity ``A_br``:

    h = dp.dv / n + sqrt(2 A_br (n - D))                         (eqs. 15 / 18)
    B = 1 / h,   dB/dt <= Gamma / B   <=>   dh/dt >= -Gamma h^3  (eqs. 7, 16, 17)

which is linear in the relative acceleration ``a_a - a_b`` (eqs. 16, 21):

    -dp.(a_a - a_b) <= alpha(h) n + ||dv||^2 - (dp.dv)^2 / n^2 + A_br dp.dv / sqrt(2 A_br (n - D))

with ``alpha(h) = Gamma h^3`` (the paper's inverse barrier) or ``gamma h`` (linear class-K).
These are continuous-time conditions. :func:`braking_bound` is the exact discrete-time condition
for the zero-order-hold double integrator (``docs/safety.md``); :func:`discrete_pair_barrier`
and :func:`discrete_wall_barrier` build its rows. Pure tensor functions on component-first
vectors ``[d, ...]`` (:mod:`safe_marl.components`), batched over any trailing shape.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from safe_marl.components import dot, norm

#: minimal ``n - D`` (and wall ``g - d_s``) treated as inside the barrier's domain
DOMAIN_EPS = 1e-6


def _step(dt: float | None) -> float:
    if dt is None or not 0 < dt < float("inf"):
        raise ValueError(f"barrier='discrete' needs the env's step dt > 0, got {dt}")
    return dt


def class_k(h: Tensor, gamma: float, barrier: str) -> Tensor:
    """``alpha(h)``: ``gamma h^3`` for the inverse barrier ``B = 1/h`` (eq. 7), else ``gamma h``."""
    if barrier == "inverse":
        return gamma * h**3
    if barrier == "linear":
        return gamma * h
    raise ValueError(f"barrier must be 'inverse' or 'linear', got {barrier!r}")


def braking_bound(
    gap: Tensor,
    rate: Tensor,
    braking: Tensor | float,
    dt: float,
    decay: float = 1.0,
    decay_distance: float = math.inf,
) -> Tensor:
    """Least acceleration ``alpha*`` away from a plane that keeps the braking invariant (exact).

    A point at distance ``gap`` from a plane, moving away at ``rate``, holds an acceleration
    ``alpha`` (away from the plane) for ``dt``: ``gap+ = gap + rate dt + alpha dt^2 / 2``,
    ``rate+ = rate + alpha dt`` (the zero-order hold, eqs. 12-13). The invariant is

        phi(gap, rate) = gap - c - max(0, -rate)^2 / (2 beta) >= 0,   c = beta dt^2 / 2

    (braking at ``beta`` from there stops before the plane; ``c`` covers the lowest point within
    a step). ``phi(gap+, rate+)`` is strictly increasing in ``alpha``, so the discrete-time CBF
    condition ``phi+ >= (1 - decay) clamp(phi, 0, decay_distance)`` holds exactly on
    ``alpha >= alpha*``, with ``alpha*`` in closed form: with ``R = gap + rate dt / 2 - c'``
    (``phi+`` when the step ends at rest, ``c' = c + (1 - decay) clamp(phi, 0, decay_distance)``)
    the step ends approaching at
    ``y = sqrt(beta^2 dt^2 / 4 + 2 beta R) - beta dt / 2`` if ``R >= 0``, so
    ``alpha* = -(y + rate) / dt``; else it must end moving away, ``alpha* = 2 (c' - gap -
    rate dt) / dt^2``. From ``phi >= 0``, ``alpha = beta`` satisfies it (it keeps ``phi``):
    ``alpha* <= beta``. ``decay < 1`` makes the approach to the last ``decay_distance`` of
    ``phi`` geometric, so that an agent reaches a barrier's edge slowly instead of braking at
    ``beta`` there, which keeps authority for the other rows.
    """
    c = braking * dt**2 / 2
    if decay < 1:
        phi = gap - c - rate.clamp(max=0) ** 2 / (2 * braking)
        c = c + (1 - decay) * phi.clamp(0, decay_distance)
    rest = gap + rate * dt / 2 - c
    y = ((braking * dt / 2) ** 2 + 2 * braking * rest.clamp_min(0)).sqrt() - braking * dt / 2
    return torch.where(rest >= 0, -(y + rate) / dt, 2 * (c - gap - rate * dt) / dt**2)


def _perpendicular(unit: Tensor) -> Tensor:
    """A unit vector perpendicular to ``unit`` ``[d, ...]`` (d = 2 or 3), odd in ``unit`` (the
    two agents of a pair, seeing ``-unit``, get opposite ones: the same plane)."""
    if len(unit) == 2:
        return torch.stack([-unit[1], unit[0]])
    axis = torch.where(unit[2].abs() < 0.9, 2, 0)  # cross with z, or with x near the z axis
    x, y, z = unit
    zero = torch.zeros_like(x)
    cross_z = torch.stack([y, -x, zero])
    cross_x = torch.stack([zero, z, -y])
    out = torch.where(axis == 2, cross_z, cross_x)
    return out / norm(out).clamp_min(1e-12)


def separating_normal(
    offset: Tensor, velocity: Tensor, braking: Tensor | float, iterations: int = 16
) -> Tensor:
    """The unit normal ``w`` of the plane that leaves a moving point the most braking room (ours).

    Any unit ``w`` gives a valid row against a disc of radius ``D`` around ``c``: the half-space
    ``w . (x - c) >= D`` lies outside it, so :func:`braking_bound` along ``w`` keeps the point
    out of the disc. The row asks least of a point at ``offset = x - c`` moving at ``v`` along the
    ``w`` that maximises its braking invariant along ``w``,

        f(w) = w . offset - max(0, -w . v)^2 / (2 beta),

    concave on the ball ``||w|| <= 1``, so that the maximiser is its only point where
    ``w ~ offset + (s / beta) v`` with ``s = max(0, -w . v)`` (KKT). Moving away from ``c``
    (``offset . v >= 0``) it is the centre normal. Approaching, write ``w = cos(t) e + sin(t) l``
    (``e`` the centre normal, ``l`` the unit normal to it on ``v``'s side, any side if ``v`` is
    exactly head-on): ``offset + (s / beta) v`` turns monotonically from ``e`` toward ``v`` as
    ``s`` grows, so the KKT point is the only sign change of ``df/dt`` (positive, then negative)
    for ``t`` between 0 and the normal to ``v``. It is found by bisection on the angle:
    ``iterations`` halvings of at most a right angle, each the bisector of two unit vectors (no
    trigonometry). A point on a course that passes the disc gets a plane along its course and
    is not slowed; one heading at it gets a tilted plane and swerves. Because the maximum at the
    next state is at least the invariant along this step's plane, which the row keeps, each
    such row stays feasible with braking ``beta`` from step to step. Computed without gradient:
    the row's derivative holds ``w`` fixed, as the invariant's derivative at its maximum does.
    """
    with torch.no_grad():
        q, v = offset.detach(), velocity.detach()
        length = norm(q)
        unit = q / length.clamp_min(1e-12)
        along = dot(v, unit)
        lateral = v - along * unit
        lateral_speed = norm(lateral)
        aside = lateral_speed > 1e-9 * norm(v)  # else exactly head-on: pick a side
        side = torch.where(aside, lateral / lateral_speed.clamp_min(1e-30), _perpendicular(unit))
        side = side - dot(side, unit) * unit  # a tiny lateral is mostly rounding: keep it normal
        side = side / norm(side).clamp_min(1e-30)
        lateral_speed, speed = dot(v, side), norm(v).clamp_min(1e-30)
        # (cos, sin) of the angle from unit toward side; halved as the bisector of the two ends
        lo_c, lo_s = torch.ones_like(along), torch.zeros_like(along)
        hi_c, hi_s = lateral_speed / speed, -along / speed  # w normal to v
        for _ in range(iterations):
            c, s = lo_c + hi_c, lo_s + hi_s
            r = (c**2 + s**2).sqrt()
            c, s = c / r, s / r
            rate = along * c + lateral_speed * s  # w . v, <= 0 up to hi
            turn = lateral_speed * c - along * s  # d(w . v) / d angle
            rising = -length * s - rate * turn / braking > 0
            lo_c, lo_s = torch.where(rising, c, lo_c), torch.where(rising, s, lo_s)
            hi_c, hi_s = torch.where(rising, hi_c, c), torch.where(rising, hi_s, s)
        c, s = lo_c + hi_c, lo_s + hi_s
        r = (c**2 + s**2).sqrt().clamp_min(1e-30)
        approaching = along < 0
        c, s = torch.where(approaching, c / r, 1.0), torch.where(approaching, s / r, 0.0)
        return c * unit + s * side


def discrete_pair_barrier(
    dp: Tensor,
    dv: Tensor,
    distance: Tensor,
    braking: Tensor,
    dt: float,
    decay: float = 1.0,
    decay_distance: float = math.inf,
    best_plane: bool = False,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The exact discrete-time row of a pair (ours): :func:`braking_bound` along a unit ``w``,
    the centre normal ``dp / n`` or, with ``best_plane``, :func:`separating_normal`.

    ``w.dp - D`` lower-bounds ``n - D`` at every later time, so keeping the 1-D invariant along
    ``w`` over the step keeps the pair apart. Returns ``(row, rhs, gap, in_domain)`` like
    :func:`pair_barrier`: ``row = -w``, ``rhs = -alpha*`` on the relative acceleration, the gap
    along ``w`` and whether ``n - D > DOMAIN_EPS``.
    """
    n = norm(dp)
    if best_plane:
        w = separating_normal(dp, dv, braking)
        gap = dot(w, dp) - distance
    else:
        w, gap = dp / n.clamp_min(1e-12), n - distance
    bound = braking_bound(gap, dot(w, dv), braking, dt, decay, decay_distance)
    return -w, -bound, gap, n - distance > DOMAIN_EPS


def discrete_shared_barrier(
    dp: Tensor,
    velocity: Tensor,
    other_velocity: Tensor,
    distance: Tensor,
    braking: Tensor,
    dt: float,
    decay: float = 1.0,
    decay_distance: float = math.inf,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The exact discrete-time row of agent ``a`` against a cooperative neighbour ``b`` (ours).

    Each agent of the pair owns a share of the gap ``s = n - D`` along ``w = dp / n`` that it
    keeps with its own :func:`braking_bound` (braking ``beta`` of its own): its stopping
    excursion toward the other, ``E = max(0, approach speed)^2 / (2 beta)``, plus half of what
    is left, ``rho_a = (s + E_a - E_b) / 2`` (both agents compute the same split from the same
    states; the shares sum to ``s``). An agent moving away counts nothing on it: the neighbour
    may have to stop at any time (an obstacle behind it), so no share relies on it continuing.
    Returns ``(row, rhs, share, in_domain)`` like :func:`pair_barrier`, on ``a``'s acceleration.
    """
    n = norm(dp)
    w = dp / n.clamp_min(1e-12)
    rate, other_rate = dot(w, velocity), -dot(w, other_velocity)  # away from each other
    excursion = (rate.clamp(max=0) ** 2 - other_rate.clamp(max=0) ** 2) / (2 * braking)
    gap = n - distance
    share = (gap + excursion) / 2
    bound = braking_bound(share, rate, braking, dt, decay, decay_distance)
    return -w, -bound, share, gap > DOMAIN_EPS


def discrete_wall_barrier(
    normal: Tensor,
    gap: Tensor,
    velocity: Tensor,
    braking: Tensor,
    d_s: float,
    dt: float,
    decay: float = 1.0,
    decay_distance: float = math.inf,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The exact discrete-time row of a flat wall with outward unit ``normal`` (ours):
    ``normal . a <= -alpha*`` with :func:`braking_bound` of the gap beyond ``d_s``.

    Returns ``(row, rhs, gap, in_domain)`` like :func:`wall_barrier`.
    """
    slack = gap - d_s
    bound = braking_bound(slack, -dot(normal, velocity), braking, dt, decay, decay_distance)
    return (
        torch.broadcast_to(normal, (len(normal), *bound.shape)),
        -bound,
        slack,
        slack > DOMAIN_EPS,
    )


def discrete_wedge_barrier(
    rows: Tensor,
    planes: Tensor,
    velocity: Tensor,
    braking: Tensor,
    dt: float,
    decay: float = 1.0,
    decay_distance: float = math.inf,
) -> tuple[Tensor, Tensor]:
    """An agent's wedge row (ours): braking before the apex of two rows more than 90 degrees apart.

    ``rows`` ``[d, K, ...]`` are the agent's unit rows (toward each entity; 0 for a row not
    seen) and ``planes`` ``[K, ...]`` how far along each the agent may still go (the gap its
    :func:`braking_bound` keeps; ``inf`` for a row not seen). Two rows asking for braking ``beta``
    along directions at an angle ``theta`` need ``||a|| >= beta / cos(theta / 2)``, more than
    ``a_max`` for ``beta = a_max / 2`` beyond 120 degrees: an agent running into the wedge they
    form (a wall and a neighbour or an obstacle near it) finds them infeasible together. For
    every two rows more than 90 degrees apart, their planes ``r_i . x = g_i`` meet in an apex
    (for ``d = 3`` a line; its point nearest the agent): ``x = c_i r_i + c_j r_j`` with
    ``c_i = (g_i - cos g_j) / (1 - cos^2)``. The wedge row is :func:`braking_bound` toward the
    nearest apex point, the most demanding of all pairs: the agent brakes before it gets there.
    Not needed for the step's safety (the entities' rows are), the fallback relaxes it as much
    as a neighbour's row. Returns ``(row, rhs)`` ``[d, 1, ...]``, ``[1, ...]``; ``0 a <= 1``
    where no two seen rows are more than 90 degrees apart.
    """
    r_i, r_j = rows.unsqueeze(2), rows.unsqueeze(1)  # [d, K, K, ...]
    g_i, g_j = planes.unsqueeze(1), planes.unsqueeze(0)
    cos = dot(r_i, r_j)
    sin2 = 1 - cos**2
    pair = (cos < 0) & (sin2 > 1e-9) & (g_i >= 0) & (g_j >= 0) & (g_i < math.inf) & (g_j < math.inf)
    g_i, g_j, sin2 = (torch.where(pair, x, 1.0) for x in (g_i, g_j, sin2))
    apex = ((g_i - cos * g_j) / sin2) * r_i + ((g_j - cos * g_i) / sin2) * r_j  # [d, K, K, ...]
    distance = norm(apex)
    away = -apex / distance.clamp_min(1e-12)  # from the apex toward the agent
    need = braking_bound(
        distance, dot(away, velocity.unsqueeze(1).unsqueeze(1)), braking, dt, decay, decay_distance
    )
    need = torch.where(pair, need, -math.inf).flatten(0, 1)
    top, index = need.max(0, keepdim=True)
    row = torch.stack([-a.flatten(0, 1).gather(0, index) for a in away])
    some = top > -math.inf
    return torch.where(some, row, 0.0), torch.where(some, -top, 1.0)


def pair_barrier(
    dp: Tensor,
    dv: Tensor,
    distance: Tensor,
    braking: Tensor,
    gamma: float,
    barrier: str,
    dt: float | None = None,
    decay_distance: float = math.inf,
    best_plane: bool = False,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Pairwise barrier (eqs. 15-21) for relative state ``dp, dv`` ``[d, ...]``.

    ``barrier="discrete"`` gives :func:`discrete_pair_barrier` instead (step ``dt``, decay
    ``gamma`` within ``decay_distance``, ``best_plane``).

    Args:
        distance: ``D`` ``[...]``, required centre distance (radii + ``d_s`` + margin).
        braking: ``A_br`` ``[...]``, ``a_max,a + a_max,b`` (cooperative, eq. 14) or ``a_max,a``
            (static obstacle, eq. 18).

    Returns:
        ``(row, rhs, h, in_domain)``: the constraint ``row . (a_a - a_b) <= rhs`` with
        ``row = -dp``, the barrier value ``h``, and whether ``n - D > DOMAIN_EPS`` (outside the
        domain the square root is undefined; ``rhs`` and ``h`` are then finite placeholders).
    """
    if barrier == "discrete":
        return discrete_pair_barrier(
            dp, dv, distance, braking, _step(dt), gamma, decay_distance, best_plane
        )
    n = norm(dp)
    slack = n - distance
    in_domain = slack > DOMAIN_EPS
    safe_slack = torch.where(in_domain, slack, torch.ones_like(slack))
    safe_n = torch.where(in_domain, n, torch.ones_like(n))
    root = (2 * braking * safe_slack).sqrt()
    pv = dot(dp, dv)
    h = pv / safe_n + root
    rhs = (
        class_k(h, gamma, barrier) * safe_n + dot(dv, dv) - (pv / safe_n) ** 2 + braking * pv / root
    )
    return -dp, rhs, h, in_domain


def noncooperative_barrier(
    dp: Tensor,
    dv: Tensor,
    distance: Tensor,
    braking: Tensor,
    other_a_max: float,
    gamma: float,
    barrier: str,
    dt: float | None = None,
    decay_distance: float = math.inf,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Barrier against a moving entity that does not cooperate (ours, beyond the paper).

    Entity ``b`` has velocity ``v_b`` (in ``dv``) and an unknown acceleration with
    ``||a_b|| <= other_a_max = A_b``. Agent ``a`` alone must brake, against ``b`` accelerating
    towards it, so only ``A = braking - A_b`` is braking capacity:

        h = dp.dv / n + sqrt(2 A (n - D))

    Along ``p' = v, v' = a``, ``n dh/dt = dp.(a_a - a_b) + ||dv||^2 - (dp.dv)^2 / n^2
    + A dp.dv / sqrt(2 A (n - D))``. The worst ``a_b`` maximises ``dp.a_b`` at ``A_b n``, so
    ``dh/dt >= -alpha(h)`` holds for every admissible ``a_b`` iff

        -dp.a_a <= alpha(h) n + ||dv||^2 - (dp.dv)^2 / n^2 + A dp.dv / sqrt(2 A (n - D)) - A_b n

    which is :func:`pair_barrier`'s row with braking ``A`` and ``A_b n`` taken off its right side
    (``barrier="discrete"``: its unit row with ``A_b`` taken off, the same worst case per step).

    Feasibility: with ``h >= 0`` the approach speed is at most ``sqrt(2 A (n - D))``, so the
    right side is at least ``-(A + A_b) n = -braking n`` and full braking ``a_a = a_max dp / n``
    satisfies the row whenever ``braking <= a_max``. It needs ``A > 0``: the agent must have
    more braking authority than the pursuer has acceleration (``braking > A_b``).

    Raises:
        ValueError: if ``braking <= other_a_max`` somewhere (no braking capacity left).
    """
    capacity = braking - other_a_max
    if not bool((capacity > 0).all()):
        raise ValueError(
            f"noncooperative barrier needs braking capacity > the other's "
            f"acceleration bound {other_a_max}; got braking {braking}"
        )
    row, rhs, h, in_domain = pair_barrier(
        dp, dv, distance, capacity, gamma, barrier, dt, decay_distance
    )
    return row, rhs - other_a_max * norm(row), h, in_domain


def wall_barrier(
    normal: Tensor,
    gap: Tensor,
    velocity: Tensor,
    a_max: Tensor,
    d_s: float,
    gamma: float,
    barrier: str,
    dt: float | None = None,
    decay_distance: float = math.inf,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Barrier of a flat wall with outward unit ``normal`` ``[d, ...]`` and surface ``gap``.

    ``barrier="discrete"`` gives :func:`discrete_wall_barrier` (step ``dt``, decay ``gamma``).

    ``h = -w.v + sqrt(2 a_max (g - d_s))`` gives ``w.a <= alpha(h) - a_max w.v / sqrt(...)``
    (the obstacle barrier of eq. 18 with a plane instead of a disc).

    Returns ``(row, rhs, h, in_domain)`` like :func:`pair_barrier`, with ``row = normal``.
    """
    if barrier == "discrete":
        return discrete_wall_barrier(
            normal, gap, velocity, a_max, d_s, _step(dt), gamma, decay_distance
        )
    slack = gap - d_s
    in_domain = slack > DOMAIN_EPS
    root = (2 * a_max * torch.where(in_domain, slack, torch.ones_like(slack))).sqrt()
    wv = dot(normal, velocity)
    h = -wv + root
    rhs = class_k(h, gamma, barrier) - a_max * wv / root
    return torch.broadcast_to(normal, (len(normal), *wv.shape)), rhs, h, in_domain
