"""Random-policy rollouts: the collision statistics the shield must bring to zero."""

from __future__ import annotations

import torch
from tqdm import tqdm

from safe_marl.builders import make_env
from safe_marl.config import Config
from safe_marl.metrics import episode_stats


def random_rollout(cfg: Config) -> dict[str, torch.Tensor]:
    """``cfg.rollout.episodes`` episodes of uniformly random actions (the action spec's box;
    the env scales them onto the ball ``||a|| <= a_max``), ``cfg.rollout.num_envs`` at a time.

    Returns the :func:`~safe_marl.metrics.episode_stats` of every episode, concatenated.
    """
    env = make_env(cfg.env, cfg.shield, cfg.rollout.num_envs, cfg.seed, cfg.device)
    torch.manual_seed(cfg.seed)  # the action spec's random sampling
    parts: list[dict[str, torch.Tensor]] = []
    done = 0
    with tqdm(total=cfg.rollout.episodes, desc="episodes", unit="ep") as bar:
        while done < cfg.rollout.episodes:
            td = env.rollout(cfg.env.max_steps, break_when_any_done=False)
            stats = episode_stats(td, cfg.env.checkin_agents)
            take = min(cfg.rollout.num_envs, cfg.rollout.episodes - done)
            parts.append({k: v[:take] for k, v in stats.items()})
            done += take
            bar.update(take)
            collisions = sum(int(p["collision"].sum()) for p in parts)
            bar.set_postfix(collision_episodes=collisions)
    return {k: torch.cat([p[k] for p in parts]) for k in parts[0]}


def summary(stats: dict[str, torch.Tensor]) -> dict[str, float]:
    """Totals and means of :func:`random_rollout`'s per-episode statistics."""
    n = len(stats["collision"])
    out = {"episodes": n, "collision_episodes": int(stats["collision"].sum())}
    out["collision_episode_rate"] = out["collision_episodes"] / n
    for key, value in stats.items():
        if key.startswith(("violations_", "shield_")):
            out[key] = int(value.sum())
    out["mean_total_reward"] = float(stats["total_reward"].float().mean())
    out["mean_checkins"] = float(stats["checkins"].float().mean())
    return out
