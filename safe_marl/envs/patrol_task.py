"""The patrol task of the paper's Section V as batched tensor functions.

Rewards (eqs. 19-20), local observations and collision-free sampling. Pure functions over
tensors; the constants come in as arguments (from :class:`~safe_marl.envs.config.PatrolConfig`).
"""

from __future__ import annotations

import torch
from torch import Tensor

from safe_marl.envs.physics import off_diagonal


def patrol_reward(
    entity_gaps: Tensor,
    nearby: Tensor,
    checked_in: Tensor,
    d_s: float,
    reward_collision: float,
    reward_safe: float,
    reward_checkin: float,
) -> Tensor:
    """Per-agent reward, eqs. 19 (Patrolman I) and 20 (Patrolman II).

    Each nearby entity ``l`` (another agent or an obstacle; walls are not entities in the paper)
    contributes ``reward_collision`` (-50) if its gap ``d^l <= d_s``, else ``reward_checkin``
    (100) if the agent is a check-in agent within ``d_c`` of its check-in point, else
    ``reward_safe`` (50).

    Args:
        entity_gaps: ``[*B, n, E]`` surface gaps to the other entities.
        nearby: ``[*B, n, E]`` bool, the ``k`` entities within the sensing radius.
        checked_in: ``[*B, n]`` bool, check-in agent within ``d_c`` of its target (always
            ``False`` for Patrolman I, which makes eq. 20 reduce to eq. 19).

    Returns:
        ``[*B, n]`` rewards.
    """
    safe_value = torch.where(checked_in, reward_checkin, reward_safe).unsqueeze(-1)
    per_entity = torch.where(entity_gaps <= d_s, reward_collision, safe_value)
    return (per_entity * nearby).sum(-1)


def progress_reward(distance_before: Tensor, distance_after: Tensor, scale: float) -> Tensor:
    """Shaping term added to eqs. 19-20 (ours, not the paper's): ``scale`` times the distance an
    agent closed to its current target during the step.

    Over a leg to one target it sums to ``scale`` times the net distance closed (the undiscounted
    potential-based shaping of Ng, Harada and Russell, 1999, with potential ``-scale * distance``),
    so it guides agents towards their targets without paying for detours or loops. Eq. 20's
    check-in bonus stays the only reward for reaching one.
    """
    return scale * (distance_before - distance_after)


def pursuit_acceleration(
    position: Tensor, velocity: Tensor, pursuer: Tensor, a_max: float, lead: float = 0.5
) -> Tensor:
    """A scripted non-cooperative agent: full acceleration ``a_max`` towards the nearest agent
    that is not a pursuer, steered by ``dp + lead dv`` (relative position and velocity of the
    target) so that it closes in instead of orbiting.

    Args:
        position, velocity: ``[*B, n, d]``.
        pursuer: ``[n]`` bool, which agents pursue (at least one agent must not).

    Returns:
        ``[*B, n, d]`` accelerations (rows of non-pursuers are zero).
    """
    rel_p = position.unsqueeze(-3) - position.unsqueeze(-2)  # [*B, i, j, d]: p_j - p_i
    rel_v = velocity.unsqueeze(-3) - velocity.unsqueeze(-2)
    distance = rel_p.norm(dim=-1).masked_fill(pursuer, float("inf"))  # only non-pursuers
    nearest = distance.argmin(-1)[..., None, None].expand(*position.shape[:-1], 1,
                                                          position.shape[-1])
    aim = (rel_p.gather(-2, nearest) + lead * rel_v.gather(-2, nearest)).squeeze(-2)
    accel = a_max * aim / aim.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    return accel * pursuer.unsqueeze(-1)


def random_acceleration(generator: torch.Generator, shape: torch.Size, a_max: float,
                        dtype: torch.dtype, device: torch.device) -> Tensor:
    """Accelerations uniform in the ball ``||a|| <= a_max``, ``shape = [*B, n, d]``."""
    direction = torch.randn(shape, generator=generator, dtype=dtype, device=device)
    radius = torch.rand(*shape[:-1], 1, generator=generator, dtype=dtype,
                        device=device) ** (1 / shape[-1])
    return a_max * radius * direction / direction.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def local_observation(
    position: Tensor,
    velocity: Tensor,
    target: Tensor,
    is_checkin_agent: Tensor,
    obstacle_position: Tensor,
    obstacle_radius: Tensor,
    gap_agents: Tensor,
    gap_obstacles: Tensor,
    sensing_radius: float,
) -> Tensor:
    """Each agent's local observation, ``[*B, n, 7 + 5 (n - 1) + 4 m]``.

    Layout: own position (d), own velocity (d), target relative to self (d), check-in role flag;
    then for every other agent: relative position, relative velocity, visible flag; then for every
    obstacle: relative position, radius, visible flag. Entities whose gap exceeds
    ``sensing_radius`` are zeroed (padded) and their flag is 0 (masked).
    """
    n = position.shape[-2]
    batch = position.shape[:-2]
    state = torch.cat([position, velocity], -1)
    # [*B, n, n - 1, 2d]: relative position and velocity of every other agent
    rel = off_diagonal(state.unsqueeze(-3) - state.unsqueeze(-2), features=1)
    seen_agents = (off_diagonal(gap_agents) <= sensing_radius).unsqueeze(-1).to(position.dtype)
    agent_part = torch.cat([rel * seen_agents, seen_agents], -1)

    obs_rel = obstacle_position.unsqueeze(-3) - position.unsqueeze(-2)
    obs_r = obstacle_radius.unsqueeze(-2).expand(obs_rel.shape[:-1]).unsqueeze(-1)
    seen_obstacles = (gap_obstacles <= sensing_radius).unsqueeze(-1).to(position.dtype)
    obstacle_part = torch.cat([obs_rel, obs_r], -1) * seen_obstacles
    obstacle_part = torch.cat([obstacle_part, seen_obstacles], -1)

    own = torch.cat(
        [position, velocity, target - position,
         is_checkin_agent.to(position.dtype).expand(*batch, n).unsqueeze(-1)],
        -1,
    )
    return torch.cat([own, agent_part.flatten(-2), obstacle_part.flatten(-2)], -1)


def sample_clear_points(
    generator: torch.Generator,
    batch: int,
    count: int,
    radius: float,
    clearance: float,
    half_size: float,
    blocker_position: Tensor,
    blocker_radius: Tensor,
    tries: int = 200,
    restarts: int = 50,
) -> Tensor:
    """Place ``count`` discs per batch element, uniformly, all gaps greater than ``clearance``.

    Discs are placed one after the other by batched rejection sampling (``tries`` draws each):
    each new disc must clear the walls, the ``blockers`` (``[batch, k, d]`` centres,
    ``[batch, k]`` radii; ``k`` may be 0) and the discs already placed. A batch element that
    reaches a dead end starts over, up to ``restarts`` times.

    Raises:
        ValueError: if some batch element found no placement, i.e. the configuration leaves no
            room for a collision-free start.
    """
    d = blocker_position.shape[-1]
    limit = half_size - radius - clearance
    if limit <= 0:
        raise ValueError(
            f"no room for a collision-free placement: a disc of radius {radius} with clearance "
            f"{clearance} does not fit in the arena of half size {half_size}"
        )
    out = blocker_position.new_zeros(batch, count, d)
    todo = torch.ones(batch, dtype=torch.bool, device=out.device)
    for _ in range(restarts):
        idx = todo.nonzero().squeeze(-1)
        points, ok = _place_discs(generator, count, radius, clearance, limit,
                                  blocker_position[idx], blocker_radius[idx], tries)
        out[idx[ok]] = points[ok]
        todo[idx[ok]] = False
        if not todo.any():
            return out
    raise ValueError(
        f"no room for a collision-free placement: {int(todo.sum())} of {batch} envs found no "
        f"spot for {count} discs of radius {radius} with gap > {clearance}; reduce the number "
        "of agents or obstacles, their radii or d_s"
    )


def _place_discs(
    generator: torch.Generator, count: int, radius: float, clearance: float, limit: float,
    placed_p: Tensor, placed_r: Tensor, tries: int,
) -> tuple[Tensor, Tensor]:
    """One sequential placement attempt; returns the discs and which batch elements succeeded."""
    batch, _, d = placed_p.shape
    first = placed_p.shape[-2]
    ok = torch.ones(batch, dtype=torch.bool, device=placed_p.device)
    for _ in range(count):
        point = placed_p.new_zeros(batch, d)
        todo = torch.ones_like(ok)
        for _ in range(tries):
            draw = torch.rand(batch, d, generator=generator, device=placed_p.device,
                              dtype=placed_p.dtype)
            point = torch.where(todo.unsqueeze(-1), (draw * 2 - 1) * limit, point)
            gap = (point.unsqueeze(-2) - placed_p).norm(dim=-1) - placed_r - radius
            todo = (gap <= clearance).any(-1)
            if not todo.any():
                break
        ok &= ~todo
        placed_p = torch.cat([placed_p, point.unsqueeze(-2)], -2)
        placed_r = torch.cat([placed_r, placed_r.new_full((batch, 1), radius)], -1)
    return placed_p[:, first:], ok
