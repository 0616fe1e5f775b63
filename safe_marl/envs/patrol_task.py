"""The patrol task of the paper's Section V as batched tensor functions.

Rewards (eqs. 19-20), local observations and collision-free sampling. Pure functions over
tensors; the constants come in as arguments (from :class:`~safe_marl.envs.config.PatrolConfig`).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from safe_marl.components import from_components, norm, off_diagonal, pairs_first, to_components

#: candidate points drawn per round of :func:`_place_discs`
_DRAWS_AT_ONCE = 16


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
    nearest = distance.argmin(-1)[..., None, None].expand(
        *position.shape[:-1], 1, position.shape[-1]
    )
    aim = (rel_p.gather(-2, nearest) + lead * rel_v.gather(-2, nearest)).squeeze(-2)
    accel = a_max * aim / aim.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    return accel * pursuer.unsqueeze(-1)


def random_acceleration(
    generator: torch.Generator,
    shape: torch.Size,
    a_max: float,
    dtype: torch.dtype,
    device: torch.device,
) -> Tensor:
    """Accelerations uniform in the ball ``||a|| <= a_max``, ``shape = [*B, n, d]``."""
    direction = torch.randn(shape, generator=generator, dtype=dtype, device=device)
    radius = torch.rand(*shape[:-1], 1, generator=generator, dtype=dtype, device=device) ** (
        1 / shape[-1]
    )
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
    batch = position.shape[:-2]
    # feature-first [F, n, *B] (see safe_marl.components): every slice is a contiguous block;
    # the observation is returned as a batch-innermost view
    p, v, goal = (to_components(x, 2) for x in (position, velocity, target))  # [d, n, *B]
    obstacles, radius = to_components(obstacle_position, 2), to_components(obstacle_radius, 1)
    n, trailing = p.shape[1], len(batch)
    role = is_checkin_agent.to(p.dtype).view(1, n, *[1] * trailing).expand(1, *p.shape[1:])
    own = torch.cat([p, v, goal - p, role])
    # [2d, n, n - 1, *B]: relative position and velocity of every other agent
    state = torch.cat([p, v])
    rel = off_diagonal(state.unsqueeze(1) - state.unsqueeze(2), features=trailing)
    seen_agents = (
        off_diagonal(pairs_first(gap_agents) <= sensing_radius, features=trailing)
        .to(p.dtype)
        .unsqueeze(0)
    )  # [1, n, n - 1, *B]
    agent_part = torch.cat([rel * seen_agents, seen_agents])
    obstacle_rel = obstacles.unsqueeze(1) - p.unsqueeze(2)  # [d, n, m, *B]
    seen_obstacles = (pairs_first(gap_obstacles) <= sensing_radius).to(p.dtype)
    seen_obstacles = seen_obstacles.unsqueeze(0)  # [1, n, m, *B]
    obstacle_part = torch.cat([obstacle_rel, radius.expand_as(seen_obstacles)])
    obstacle_part = torch.cat([obstacle_part * seen_obstacles, seen_obstacles])
    # entity-major features: [c, n, k, *B] -> [k c, n, *B]
    parts = [x.movedim(2, 0).flatten(0, 1) for x in (agent_part, obstacle_part)]
    return from_components(torch.cat([own, *parts]), 2)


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

    Discs are placed one after the other by batched rejection sampling (up to ``tries`` draws
    each, rounded up to whole rounds of :data:`_DRAWS_AT_ONCE`):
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
        points, ok = _place_discs(
            generator,
            count,
            radius,
            clearance,
            limit,
            blocker_position[idx],
            blocker_radius[idx],
            tries,
        )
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
    generator: torch.Generator,
    count: int,
    radius: float,
    clearance: float,
    limit: float,
    placed_p: Tensor,
    placed_r: Tensor,
    tries: int,
) -> tuple[Tensor, Tensor]:
    """One sequential placement attempt; returns the discs and which batch elements succeeded.

    Each disc takes the first clear one of up to ``tries`` uniform draws, drawn
    :data:`_DRAWS_AT_ONCE` at a time (still uniform on the clear region). The gaps
    ``[batch, draws, k]`` are summed component by component: as ``[batch, draws, k, d]``
    broadcasts these small eager operations would run over 2 or 3 trailing elements at a time,
    and one draw per round would cost a host sync per round."""
    batch, first, d = placed_p.shape
    placed = list(placed_p.movedim(-1, 0))  # components, each [batch, k]
    ok = torch.ones(batch, dtype=torch.bool, device=placed_p.device)
    for _ in range(count):
        point = [placed_p.new_zeros(batch) for _ in range(d)]
        todo = torch.ones_like(ok)
        for _ in range(math.ceil(tries / _DRAWS_AT_ONCE)):
            draw = torch.rand(
                d,
                batch,
                _DRAWS_AT_ONCE,
                generator=generator,
                device=placed_p.device,
                dtype=placed_p.dtype,
            )
            candidates = (draw * 2 - 1) * limit
            centre = norm(
                [c.unsqueeze(-1) - p.unsqueeze(-2) for c, p in zip(candidates, placed, strict=True)]
            )
            clear = (centre - placed_r.unsqueeze(-2) - radius > clearance).all(-1)
            first_clear = clear.int().argmax(-1, keepdim=True)  # the first clear draw
            found = todo & clear.any(-1)
            point = [
                torch.where(found, c.gather(1, first_clear).squeeze(1), x)
                for c, x in zip(candidates, point, strict=True)
            ]
            todo = todo & ~found
            if not todo.any():
                break
        ok &= ~todo
        placed = [torch.cat([p, x.unsqueeze(-1)], -1) for p, x in zip(placed, point, strict=True)]
        placed_r = torch.cat([placed_r, placed_r.new_full((batch, 1), radius)], -1)
    return torch.stack(placed, -1)[:, first:], ok
