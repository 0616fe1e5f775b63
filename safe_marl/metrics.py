"""Per-episode accounting from rollouts: returns, collisions by kind, check-ins, shield use."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase


def episode_stats(rollout: TensorDictBase, checkin_agents: list[int]) -> dict[str, torch.Tensor]:
    """Statistics of complete episodes, from a rollout of batch shape ``[E, T]`` (one episode
    per env, ``T`` = episode length). Every value has shape ``[E]``.

    A *collision episode* has at least one step where some agent's gap is ``<= d_s`` (Table I).
    Rewards are the paper's (eqs. 19-20); ``training_reward`` adds the progress shaping.
    Violation counts are agent-steps by kind; check-ins are the last agent-wise
    ``targets_reached`` of the ``checkin_agents`` (Patrolman II), summed, and waypoints those
    of the other agents (Patrolman I), averaged over them.
    """
    nxt = rollout["next"]
    agents = nxt["agents"]
    reward = agents["task_reward"].squeeze(-1)  # [E, T, n], eqs. 19-20 without shaping
    stats = {
        "total_reward": reward.sum((1, 2)),
        "training_reward": agents["reward"].sum((1, 2, 3)),
        "collision": nxt["collision"].any(1).squeeze(-1),
        "collision_steps": nxt["collision"].sum((1, 2)),
    }
    for i in range(reward.shape[-1]):
        stats[f"reward_agent{i}"] = reward[..., i].sum(1)
    for kind in ("agent", "obstacle", "wall"):
        stats[f"violations_{kind}"] = agents[f"violation_{kind}"].sum((1, 2, 3))
    # the paper's collision episode: an agent within d_s of another agent or an obstacle
    stats["entity_collision"] = (stats["violations_agent"] + stats["violations_obstacle"]) > 0
    reached = agents["targets_reached"][:, -1, :, 0]  # [E, n] by the episode's end
    checkin = torch.zeros(reached.shape[-1], dtype=torch.bool, device=reached.device)
    checkin[list(checkin_agents)] = True
    stats["checkins"] = reached[:, checkin].sum(-1)
    # Patrolman I's random waypoints, per waypoint agent (0 when every agent checks in)
    stats["waypoints"] = reached[:, ~checkin].sum(-1) / max(int((~checkin).sum()), 1)
    if "shield_intervened" in agents.keys():
        stats["shield_interventions"] = agents["shield_intervened"].sum((1, 2, 3))
        stats["shield_infeasible"] = agents["shield_infeasible"].sum((1, 2, 3))
        # mean ||u_safe - u_nominal|| per agent-step
        stats["shield_correction"] = agents["shield_correction"].mean((1, 2, 3))
    return stats
