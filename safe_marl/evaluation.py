"""``task=evaluate``: a trained run's deterministic policy on fresh episodes, its metrics, a
picture of its trajectories and an animation of its first episode."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from PIL import Image

from safe_marl.algorithms import make_maddpg
from safe_marl.builders import make_env, make_shield_module
from safe_marl.config import Config
from safe_marl.envs.drawing import AGENT_COLOURS, draw_arena, rgb_frame
from safe_marl.training import CHECKPOINT, check_settings, evaluate, load_checkpoint

#: the files an evaluation writes into the run folder
METRICS, TRAJECTORIES, ANIMATION = "evaluation.json", "evaluation.png", "evaluation.gif"


def evaluate_run(cfg: Config, run_dir: Path) -> dict[str, float]:
    """Load ``run_dir``'s checkpoint, run ``cfg.train.eval_episodes`` deterministic episodes on
    envs seeded apart from training and its evaluations, and write :data:`METRICS`,
    :data:`TRAJECTORIES` (every agent's path in the first episode) and :data:`ANIMATION`."""
    env = make_env(cfg.env, cfg.shield, 1, cfg.seed, cfg.device)
    differentiable = cfg.shield.enabled and cfg.shield.differentiable
    safety = make_shield_module(cfg.env, cfg.shield) if differentiable else None
    algo = make_maddpg(env, cfg.algorithm, safety)
    state = load_checkpoint(run_dir / CHECKPOINT)
    check_settings(state, cfg, ignore=("num_envs",))  # the policy does not depend on it
    algo.loss.load_state_dict(state["loss"])
    metrics, td = evaluate(cfg, algo.policy, cfg.train.eval_episodes, cfg.seed + 30_000)
    (run_dir / METRICS).write_text(json.dumps(metrics, indent=1))

    first = td[0]  # [T] steps of the first episode
    start = first["agents", "position"][:1]
    path = np.concatenate([start, first["next", "agents", "position"]]).astype(float)
    obstacles = first["obstacles", "position"][0].tolist(), first["obstacles", "radius"][0].tolist()
    fig = Figure(figsize=(5, 5))
    ax = fig.subplots()
    draw_arena(ax, cfg.env, *obstacles)
    for i in range(path.shape[1]):
        colour = AGENT_COLOURS[i % len(AGENT_COLOURS)]
        role = "checks in" if i in cfg.env.checkin_agents else "patrols"
        ax.plot(path[:, i, 0], path[:, i, 1], "-o", ms=2, color=colour, label=f"agent {i} ({role})")
    ax.legend(loc="upper right", fontsize=7)
    ax.set_title(f"{run_dir.name}: first evaluation episode")
    fig.savefig(run_dir / TRAJECTORIES, dpi=80)

    targets = first["next", "agents", "target"].tolist()
    frames = [
        Image.fromarray(rgb_frame(cfg.env, *obstacles, p, t))
        for p, t in zip(path[1:].tolist(), targets, strict=True)
    ]
    frames[0].save(
        run_dir / ANIMATION,
        save_all=True,
        append_images=frames[1:],
        duration=int(1000 * cfg.env.dt),
        loop=0,
    )
    return metrics
