"""Collision-avoidance control barrier functions as linear constraints ``A a <= b`` (Section IV).

For agent ``a`` and entity ``b`` with ``dp = p_a - p_b``, ``dv = v_a - v_b``, ``n = ||dp||``,
required centre distance ``D`` and braking capacity ``A_br``:

    h = dp.dv / n + sqrt(2 A_br (n - D))                         (eqs. 15 / 18)
    B = 1 / h,   dB/dt <= Gamma / B   <=>   dh/dt >= -Gamma h^3  (eqs. 7, 16, 17)

which is linear in the relative acceleration ``a_a - a_b`` (eqs. 16, 21):

    -dp.(a_a - a_b) <= alpha(h) n + ||dv||^2 - (dp.dv)^2 / n^2 + A_br dp.dv / sqrt(2 A_br (n - D))

with ``alpha(h) = Gamma h^3`` (the paper's inverse barrier) or ``gamma h`` (linear class-K).
Pure tensor functions on component-first vectors ``[d, ...]`` (:mod:`~safe_marl.safety.components`),
batched over any trailing shape.
"""

from __future__ import annotations

import torch
from torch import Tensor

from safe_marl.components import dot, norm

#: minimal ``n - D`` (and wall ``g - d_s``) treated as inside the barrier's domain
DOMAIN_EPS = 1e-6


def class_k(h: Tensor, gamma: float, barrier: str) -> Tensor:
    """``alpha(h)``: ``gamma h^3`` for the inverse barrier ``B = 1/h`` (eq. 7), else ``gamma h``."""
    if barrier == "inverse":
        return gamma * h**3
    if barrier == "linear":
        return gamma * h
    raise ValueError(f"barrier must be 'inverse' or 'linear', got {barrier!r}")


def pair_barrier(
    dp: Tensor, dv: Tensor, distance: Tensor, braking: Tensor, gamma: float, barrier: str
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Pairwise barrier (eqs. 15-21) for relative state ``dp, dv`` ``[d, ...]``.

    Args:
        distance: ``D`` ``[...]``, required centre distance (radii + ``d_s`` + margin).
        braking: ``A_br`` ``[...]``, ``a_max,a + a_max,b`` (cooperative, eq. 14) or ``a_max,a``
            (static obstacle, eq. 18).

    Returns:
        ``(row, rhs, h, in_domain)``: the constraint ``row . (a_a - a_b) <= rhs`` with
        ``row = -dp``, the barrier value ``h``, and whether ``n - D > DOMAIN_EPS`` (outside the
        domain the square root is undefined; ``rhs`` and ``h`` are then finite placeholders).
    """
    n = norm(dp)
    slack = n - distance
    in_domain = slack > DOMAIN_EPS
    safe_slack = torch.where(in_domain, slack, torch.ones_like(slack))
    safe_n = torch.where(in_domain, n, torch.ones_like(n))
    root = (2 * braking * safe_slack).sqrt()
    pv = dot(dp, dv)
    h = pv / safe_n + root
    rhs = (class_k(h, gamma, barrier) * safe_n + dot(dv, dv) - (pv / safe_n) ** 2
           + braking * pv / root)
    return -dp, rhs, h, in_domain


def noncooperative_barrier(
    dp: Tensor, dv: Tensor, distance: Tensor, braking: Tensor, other_a_max: float, gamma: float,
    barrier: str,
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

    which is :func:`pair_barrier`'s row with braking ``A`` and ``A_b n`` taken off its right side.

    Feasibility: with ``h >= 0`` the approach speed is at most ``sqrt(2 A (n - D))``, so the
    right side is at least ``-(A + A_b) n = -braking n`` and full braking ``a_a = a_max dp / n``
    satisfies the row whenever ``braking <= a_max``. It needs ``A > 0``: the agent must have
    more braking authority than the pursuer has acceleration (``braking > A_b``).

    Raises:
        ValueError: if ``braking <= other_a_max`` somewhere (no braking capacity left).
    """
    capacity = braking - other_a_max
    if not bool((capacity > 0).all()):
        raise ValueError(f"noncooperative barrier needs braking capacity > the other's "
                         f"acceleration bound {other_a_max}; got braking {braking}")
    row, rhs, h, in_domain = pair_barrier(dp, dv, distance, capacity, gamma, barrier)
    return row, rhs - other_a_max * norm(dp), h, in_domain


def wall_barrier(
    normal: Tensor, gap: Tensor, velocity: Tensor, a_max: Tensor, d_s: float, gamma: float,
    barrier: str,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Barrier of a flat wall with outward unit ``normal`` ``[d, ...]`` and surface ``gap``.

    ``h = -w.v + sqrt(2 a_max (g - d_s))`` gives ``w.a <= alpha(h) - a_max w.v / sqrt(...)``
    (the obstacle barrier of eq. 18 with a plane instead of a disc).

    Returns ``(row, rhs, h, in_domain)`` like :func:`pair_barrier`, with ``row = normal``.
    """
    slack = gap - d_s
    in_domain = slack > DOMAIN_EPS
    root = (2 * a_max * torch.where(in_domain, slack, torch.ones_like(slack))).sqrt()
    wv = dot(normal, velocity)
    h = -wv + root
    rhs = class_k(h, gamma, barrier) - a_max * wv / root
    return torch.broadcast_to(normal, (len(normal), *wv.shape)), rhs, h, in_domain
