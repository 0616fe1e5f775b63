"""Batched point-mass physics of the patrol arena (paper, Section IV, eqs. 12-13).

Pure tensor functions, no TensorDict and no config: every shape is ``[*B, n, d]`` for agents,
``[*B, m, d]`` for obstacles. A "gap" is the surface-to-surface distance. Distances, gaps and
violations are computed component-first and returned batch-innermost in memory (views, see
:mod:`safe_marl.components`).
"""

from __future__ import annotations

import torch
from torch import Tensor

from safe_marl.components import from_components, norm, pairs_first, to_components


def double_integrator_step(
    position: Tensor, velocity: Tensor, acceleration: Tensor, dt: float
) -> tuple[Tensor, Tensor]:
    """Exact zero-order-hold discretisation of ``p' = v, v' = a`` (eqs. 12-13).

    ``p+ = p + v dt + a dt^2 / 2`` and ``v+ = v + a dt``: no Euler error.
    """
    return position + velocity * dt + 0.5 * acceleration * dt**2, velocity + acceleration * dt


def wall_contact(
    position: Tensor, velocity: Tensor, half_size: float, radius: float
) -> tuple[Tensor, Tensor]:
    """Rigid, inelastic square wall ``[-half_size, half_size]^d``.

    A body whose surface would pass the wall is put back on it and loses the velocity component
    that points out of the arena; a body inside the arena is untouched.
    """
    limit = half_size - radius
    clamped = position.clamp(-limit, limit)
    outward = ((position > limit) & (velocity > 0)) | ((position < -limit) & (velocity < 0))
    return clamped, torch.where(outward, torch.zeros_like(velocity), velocity)


def agent_agent_gaps(position: Tensor, radius: float) -> Tensor:
    """Surface gaps between all agent pairs, ``[*B, n, n]``, with ``+inf`` on the diagonal."""
    gaps = to_components(centre_distances(position, position) - 2 * radius, 2)  # [n, n, *B]
    n, batch = position.shape[-2], position.dim() - 2
    eye = torch.eye(n, dtype=torch.bool, device=position.device).view(n, n, *[1] * batch)
    return from_components(gaps.masked_fill(eye, float("inf")), 2)


def agent_obstacle_gaps(
    position: Tensor, radius: float, obstacle_position: Tensor, obstacle_radius: Tensor
) -> Tensor:
    """Surface gaps from every agent to every circular obstacle, ``[*B, n, m]``."""
    centre = centre_distances(position, obstacle_position)
    return centre - radius - obstacle_radius.unsqueeze(-2)


def centre_distances(x: Tensor, y: Tensor) -> Tensor:
    """``||x_i - y_j||`` ``[*B, n, m]`` of ``x`` ``[*B, n, d]``, ``y`` ``[*B, m, d]``: elementwise,
    unlike ``torch.cdist``, so it fuses under ``torch.compile``, and exactly symmetric."""
    difference = to_components(x, 2).unsqueeze(1) - to_components(y, 2).unsqueeze(2)
    return from_components(norm(difference), 2)  # [d, m, n, *B] -> [m, n, *B] -> [*B, n, m]


def wall_gaps(position: Tensor, radius: float, half_size: float) -> Tensor:
    """Surface gaps to the ``2 d`` walls, ``[*B, n, 2d]``: the ``+x_i`` walls, then ``-x_i``."""
    p = to_components(position, 2)
    return from_components(torch.cat([half_size - p - radius, half_size + p - radius]), 2)


def violations(
    gap_agents: Tensor, gap_obstacles: Tensor, gap_walls: Tensor, d_s: float
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Safety violations (gap ``<= d_s``) of one step.

    Returns per-agent flags ``(agent, obstacle, wall)``, each ``[*B, n]``, and the number of
    violating pairs ``[*B]``: each unordered agent pair counts once (never an agent with itself),
    each agent-obstacle and agent-wall pair once. Reduced pairs-first (``[n, k, *B]``, outputs
    batch-innermost, see :mod:`safe_marl.components`).
    """
    # pairs-first 0/1 integers [n, k, *B]: bool tensors compile badly (safe_marl.components)
    close = [pairs_first((g <= d_s).int()) for g in (gap_agents, gap_obstacles, gap_walls)]
    n = gap_agents.shape[-1]
    above_diagonal = torch.ones(n, n, dtype=torch.int, device=gap_agents.device).triu(1)
    unordered = close[0] * above_diagonal.view(n, n, *[1] * (gap_agents.dim() - 2))
    pairs = unordered.sum((0, 1)) + close[1].sum((0, 1)) + close[2].sum((0, 1))  # int64
    return *(from_components(c.sum(1) > 0, 1) for c in close), pairs
