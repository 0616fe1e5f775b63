"""The paper's Table I and Figs. 4-7 from a Hydra multirun of ``train.py``.

    python -m safe_marl.experiments.report <multirun folder> [--window 100] [--out DIR]

Reads every run's ``.hydra/config.yaml``, ``episodes.csv`` and ``final_eval.pt`` and writes
``report.md``, ``fig4_reward.png``, ``fig5_trajectories.png``, ``fig6_segment_agents.png`` and
``fig7_segment_obstacle.png`` into the folder (or ``--out``). Fig. 5 shows the first MADDPG-CBF
run's late training episode with the most check-ins (``late_episode.pt``), Figs. 6-7 segments of
its first final-evaluation episode (deterministic policy).
"""

from __future__ import annotations

import argparse
import csv
import json
import warnings
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import numpy as np  # noqa: E402
import torch  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402

from safe_marl.envs import PatrolConfig  # noqa: E402
from safe_marl.envs.drawing import draw_arena  # noqa: E402

COUNTED = (
    "collision",
    "violations_agent",
    "violations_obstacle",
    "violations_wall",
    "shield_interventions",
    "shield_infeasible",
)


@dataclass
class Run:
    label: str
    seed: int
    folder: Path
    config: dict
    columns: dict[str, np.ndarray]  # one value per training episode


def last_tenth(x: np.ndarray) -> np.ndarray:
    """The last 10% of a per-episode series (at least one episode): "late in training"."""
    return x[-max(1, len(x) // 10) :]


def algorithm_label(config: dict) -> str:
    """``MADDPG``, ``MADDPG-CBF`` or ``MADDPG-CBF (differentiable)`` from a run's config."""
    shield = config["shield"]
    if not shield["enabled"]:
        return "MADDPG"
    return "MADDPG-CBF (differentiable)" if shield.get("differentiable") else "MADDPG-CBF"


#: overrides that do not make a different configuration (or are one already in the label)
_NOT_A_SETTING = ("seed", "experiment", "resume", "hydra")


def run_label(config: dict, overrides: list[str]) -> str:
    """:func:`algorithm_label` and every overridden setting but the seed, e.g.
    ``MADDPG-CBF (shield.barrier.gamma=4)``: the runs of a sweep over a setting form one row
    per value."""
    settings = [
        o.lstrip("+~")
        for o in overrides
        if o.lstrip("+~").split("=")[0].split(".")[0] not in _NOT_A_SETTING
    ]
    label = algorithm_label(config)
    return f"{label} ({', '.join(settings)})" if settings else label


def load_runs(folder: Path) -> list[Run]:
    """Every finished run below ``folder`` (an ``episodes.csv`` and a ``final_eval.pt``; an
    unfinished or crashed run is skipped with a warning naming it), sorted by label and seed."""
    runs = []
    for table in sorted(folder.rglob("episodes.csv")):
        if not (table.parent / "final_eval.pt").exists():
            warnings.warn(
                f"skipping {table.parent}: no final_eval.pt (crashed or unfinished)", stacklevel=2
            )
            continue
        hydra = table.parent / ".hydra"
        config = OmegaConf.to_container(OmegaConf.load(hydra / "config.yaml"), resolve=False)
        overrides = (
            list(OmegaConf.load(hydra / "overrides.yaml"))
            if (hydra / "overrides.yaml").exists()
            else []
        )
        with open(table, newline="") as f:
            rows = list(csv.DictReader(f))
        columns = {k: np.array([float(r[k]) for r in rows]) for k in rows[0]} if rows else {}
        runs.append(
            Run(run_label(config, overrides), int(config["seed"]), table.parent, config, columns)
        )
    if not runs:
        raise ValueError(f"no finished run below {folder}: is it a multirun folder of train.py?")
    return sorted(runs, key=lambda r: (r.label, r.seed))


def table_one(runs: list[Run]) -> dict[str, dict[str, float]]:
    """Table I per algorithm over all its seeds: collision episodes, episodes, ratio, and the
    summed violation steps by kind, shield interventions and infeasible steps.

    ``collision`` counts an episode with any gap ``<= d_s``, walls included; ``entity_collision``
    only agent-agent and agent-obstacle violations, the paper's definition of ``d_s``."""
    table: dict[str, dict[str, float]] = {}
    for run in runs:
        row = table.setdefault(
            run.label,
            {"episodes": 0, "seeds": 0, "entity_collision": 0.0, **{k: 0.0 for k in COUNTED}},
        )
        row["episodes"] += len(run.columns["episode"])
        row["seeds"] += 1
        column = {key: run.columns.get(key, np.zeros(1)) for key in COUNTED}
        for key in COUNTED:
            row[key] += float(column[key].sum())
        entity_steps = column["violations_agent"] + column["violations_obstacle"]
        row["entity_collision"] += float((entity_steps > 0).sum())
    for row in table.values():
        row["collision_ratio"] = row["collision"] / row["episodes"]
        row["entity_collision_ratio"] = row["entity_collision"] / row["episodes"]
    return table


def moving_average(x: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over the last ``window`` values (fewer at the start)."""
    c = np.cumsum(np.insert(x, 0, 0.0))
    idx = np.arange(1, len(x) + 1)
    lo = np.maximum(idx - window, 0)
    return (c[idx] - c[lo]) / (idx - lo)


def reward_curves(runs: list[Run], window: int) -> dict[str, dict[str, np.ndarray]]:
    """Per algorithm: the per-episode total reward averaged over seeds (``raw``), its moving
    average (``smooth``) and the spread over seeds of the smoothed curves (``std``)."""
    curves = {}
    for label in sorted({r.label for r in runs}):
        rewards = [r.columns["total_reward"] for r in runs if r.label == label]
        n = min(len(x) for x in rewards)
        stack = np.stack([x[:n] for x in rewards])
        smooth = np.stack([moving_average(x, window) for x in stack])
        curves[label] = {"raw": stack.mean(0), "smooth": smooth.mean(0), "std": smooth.std(0)}
    return curves


def stabilisation_episode(curve: np.ndarray, tolerance: float = 0.01) -> int:
    """First episode from which the curve stays within ``tolerance`` (relative) of its final
    level, the mean of its last 10%."""
    final = last_tenth(curve).mean()
    outside = np.abs(curve - final) > tolerance * abs(final)
    return int(np.nonzero(outside)[0][-1] + 1) if outside.any() else 0


def closest_window(distance: np.ndarray, half: int = 10) -> slice:
    """The steps around the minimum of ``distance`` ``[T]``."""
    t = int(distance.argmin())
    return slice(max(0, t - half), min(len(distance), t + half + 1))


def first_eval_episode(run: Run) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Agent positions ``[T + 1, n, d]`` (initial state first), obstacle centres and radii of
    the run's first final-evaluation episode."""
    td = torch.load(run.folder / "final_eval.pt", weights_only=False)
    positions = torch.cat([td["agents", "position"][0, :1], td["next", "agents", "position"][0]])
    return (
        positions.numpy(),
        td["obstacles", "position"][0, 0].numpy(),
        td["obstacles", "radius"][0, 0].numpy(),
    )


def late_training_episode(run: Run) -> tuple[np.ndarray, np.ndarray, np.ndarray, str] | None:
    """The run's saved late training episode with the most check-ins (``late_episode.pt``):
    positions, obstacles, radii and a caption; ``None`` if the run has none."""
    path = run.folder / "late_episode.pt"
    if not path.exists():
        return None
    saved = torch.load(path, weights_only=False)
    caption = (
        f"{run.label}, seed {run.seed}: training episode {saved['episode']:,}, "
        f"{saved['checkins']:.0f} check-ins"
    )
    return (
        saved["position"].numpy(),
        saved["obstacle_position"].numpy(),
        saved["obstacle_radius"].numpy(),
        caption,
    )


def trajectory_figure(
    run: Run,
    path: Path,
    window: slice | None = None,
    title: str = "",
    episode: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> None:
    """Both patrolmen's paths in ``episode`` (default: the first final-evaluation episode),
    optionally a segment."""
    positions, obstacles, radii = episode or first_eval_episode(run)
    p = positions[window] if window is not None else positions
    fig = Figure(figsize=(5, 5))
    ax = fig.subplots()
    draw_arena(ax, PatrolConfig(**run.config["env"]), obstacles, radii)
    for i in range(p.shape[1]):
        name = f"Patrolman {'I' * (i + 1)}" if p.shape[1] == 2 else f"agent {i}"
        ax.plot(p[:, i, 0], p[:, i, 1], "-o", ms=2, label=name)
    if window is not None:
        lo, hi = p.reshape(-1, 2).min(0) - 0.2, p.reshape(-1, 2).max(0) + 0.2
        ax.set_xlim(lo[0], hi[0]), ax.set_ylim(lo[1], hi[1])
    ax.legend(loc="upper right", fontsize=7)
    ax.set_title(title or f"{run.label}, seed {run.seed}")
    fig.savefig(path, dpi=80)


def shield_off_table(runs: list[Run]) -> list[str]:
    """Markdown: per label, over its seeds, training collision episodes, Patrolman II check-ins
    and the intervention rate over the last 10% of training, and the final evaluation without
    the shield (``summary.json``'s ``final_eval_shield_off_*``; an unshielded run's own final
    evaluation): collision episodes the paper's way (agents and obstacles), wall violation steps
    and check-ins per episode. Empty unless some run has a shield-off evaluation."""
    summaries = {
        r.folder: json.loads((r.folder / "summary.json").read_text())
        for r in runs
        if (r.folder / "summary.json").exists()
    }
    if not any("final_eval_shield_off_collision" in x for x in summaries.values()):
        return []
    lines = [
        "",
        "| | training collision episodes | check-ins, last 10% | interventions, last 10% | "
        "without the shield: collision episodes (agents, obstacles) | agent and obstacle "
        "violation steps | wall violation steps | check-ins |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for label in sorted({r.label for r in runs}):
        own = [r for r in runs if r.label == label]
        last = [slice(-max(1, len(r.columns["checkins"]) // 10), None) for r in own]
        checkins = np.concatenate(
            [r.columns["checkins"][t] for r, t in zip(own, last, strict=True)]
        )
        interventions = ""
        if "shield_interventions" in own[0].columns:
            env = own[0].config["env"]
            per_step = np.concatenate(
                [r.columns["shield_interventions"][t] for r, t in zip(own, last, strict=True)]
            ) / (env["max_steps"] * env["n_agents"])
            interventions = f"{per_step.mean():.1%}"
        final = [summaries[r.folder] for r in own if r.folder in summaries]
        prefix = (
            "final_eval_shield_off_"
            if "final_eval_shield_off_collision" in final[0]
            else ("final_eval_")
        )
        off = [
            np.mean([x[f"{prefix}{k}"] for x in final])
            for k in (
                "entity_collision",
                "violations_agent",
                "violations_obstacle",
                "violations_wall",
                "checkins",
            )
        ]
        lines.append(
            f"| {label} | {sum(int(r.columns['collision'].sum()) for r in own):,} | "
            f"{checkins.mean():.2f} | {interventions} | {off[0]:.0%} | {off[1] + off[2]:.1f} | "
            f"{off[3]:.1f} | {off[4]:.2f} |"
        )
    return lines


def shield_use_figure(runs: list[Run], window: int, path: Path) -> bool:
    """Per shielded label, averaged over its seeds: the shield's intervention rate (of
    agent-steps) and its mean correction ``||u_safe - u_nominal||`` per agent-step over
    training, moving averages over ``window`` episodes. Returns whether there was one to draw."""
    drawn = [r for r in runs if r.config["shield"]["enabled"] and "shield_correction" in r.columns]
    shielded = sorted({r.label for r in drawn})
    if not shielded:
        return False
    fig = Figure(figsize=(10, 4))
    rate_ax, correction_ax = fig.subplots(1, 2)
    for label in shielded:
        own = [r for r in drawn if r.label == label]
        n = min(len(r.columns["episode"]) for r in own)
        env = own[0].config["env"]
        rate = np.mean([r.columns["shield_interventions"][:n] for r in own], 0)
        rate = rate / (env["max_steps"] * env["n_agents"])
        correction = np.mean([r.columns["shield_correction"][:n] for r in own], 0)
        rate_ax.plot(moving_average(rate, window), label=label)
        correction_ax.plot(moving_average(correction, window), label=label)
    rate_ax.set_xlabel("episode"), rate_ax.set_ylabel("interventions per agent-step")
    correction_ax.set_xlabel("episode")
    correction_ax.set_ylabel("mean ||u_safe - u_nominal|| per agent-step")
    rate_ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    return True


def all_five_late(runs: list[Run], labels: Iterable[str], last: int = 500) -> str:
    """Per label: how many of the last ``last`` training episodes of its runs had all five
    check-ins, e.g. ``MADDPG-CBF: 12 of 2,500``."""
    parts = []
    for label in labels:
        late = [r.columns["checkins"][-last:] for r in runs if r.label == label]
        hits = sum(int((x >= 5).sum()) for x in late)
        parts.append(f"{label}: {hits:,} of {sum(map(len, late)):,}")
    return "; ".join(parts)


def per_seed_late(runs: list[Run], labels: Iterable[str]) -> str:
    """Per label: each seed's Patrolman II check-ins per episode over its last 10% of training,
    e.g. ``MADDPG-CBF: 3.01 (seed 0), 2.92 (seed 1)``: a mean over seeds hides a failed seed."""
    parts = []
    for label in labels:
        own = [r for r in runs if r.label == label]
        late = [last_tenth(r.columns["checkins"]) for r in own]
        seeds = ", ".join(f"{x.mean():.2f} (seed {r.seed})" for r, x in zip(own, late, strict=True))
        parts.append(f"{label}: {seeds}")
    return "; ".join(parts)


def write_report(folder: Path, window: int = 100, out: Path | None = None) -> Path:
    """Table I, Figs. 4-7 and the summary of the runs below ``folder`` into ``out`` (default:
    ``folder``); returns the Markdown path."""
    runs = load_runs(folder)
    out = out or folder
    out.mkdir(parents=True, exist_ok=True)
    table, curves = table_one(runs), reward_curves(runs, window)
    fig = Figure(figsize=(7, 4))
    ax = fig.subplots()
    for label, c in curves.items():
        x = np.arange(len(c["raw"]))
        ax.plot(x, c["raw"], alpha=0.15)
        ax.plot(x, c["smooth"], label=label, color=ax.lines[-1].get_color())
        ax.fill_between(
            x,
            c["smooth"] - c["std"],
            c["smooth"] + c["std"],
            alpha=0.2,
            color=ax.lines[-1].get_color(),
        )
    ax.set_xlabel("episode"), ax.set_ylabel("total reward of all agents"), ax.legend()
    fig.savefig(out / "fig4_reward.png", dpi=80)

    shielded = [r for r in runs if r.label.startswith("MADDPG-CBF")] or runs
    run = shielded[0]
    positions, obstacles, _ = first_eval_episode(run)
    pair = np.linalg.norm(positions[:, 0] - positions[:, 1], axis=-1)
    obstacle = np.linalg.norm(positions[:, :, None] - obstacles[None, None], axis=-1).min((1, 2))
    late_episode = late_training_episode(run)
    if late_episode is None:
        trajectory_figure(run, out / "fig5_trajectories.png")
    else:
        *episode, caption = late_episode
        trajectory_figure(run, out / "fig5_trajectories.png", title=caption, episode=episode)
    trajectory_figure(
        run,
        out / "fig6_segment_agents.png",
        closest_window(pair),
        "closest approach of the two agents",
    )
    trajectory_figure(
        run,
        out / "fig7_segment_obstacle.png",
        closest_window(obstacle),
        "closest approach to an obstacle",
    )

    seeds = {label: sorted(r.seed for r in runs if r.label == label) for label in table}
    lines = [
        "# Table I and Figs. 4-7",
        "",
        "Runs: " + "; ".join(f"{k}: seeds {v}" for k, v in seeds.items()) + ".",
        "",
        "| | " + " | ".join(table) + " |",
        "|---|" + "---|" * len(table),
    ]
    rows = [
        ("Number of collision episodes (walls included)", "collision", "{:,.0f}"),
        ("Number of episodes", "episodes", "{:,.0f}"),
        ("Collision ratio (walls included)", "collision_ratio", "{:.3%}"),
        (
            "Collision episodes, agents and obstacles only (the paper's `d_s`)",
            "entity_collision",
            "{:,.0f}",
        ),
        ("Collision ratio, agents and obstacles only", "entity_collision_ratio", "{:.3%}"),
        ("Agent-agent violation steps", "violations_agent", "{:,.0f}"),
        ("Agent-obstacle violation steps", "violations_obstacle", "{:,.0f}"),
        ("Agent-wall violation steps", "violations_wall", "{:,.0f}"),
        ("Shield interventions (agent-steps)", "shield_interventions", "{:,.0f}"),
        ("Shield infeasible steps", "shield_infeasible", "{:,.0f}"),
    ]
    for name, key, fmt in rows:
        lines.append(f"| {name} | " + " | ".join(fmt.format(t[key]) for t in table.values()) + " |")
    lines += [
        "",
        "| algorithm | Patrolman II check-ins per episode: first 10% → last 10% (all) | "
        "Patrolman I waypoints per episode, last 10% | reward stabilises at episode | "
        "final reward level |",
        "|---|---|---|---|---|",
    ]
    for label, c in curves.items():
        own = [r for r in runs if r.label == label]
        checkins = [r.columns["checkins"] for r in own]
        tenth = [max(1, len(x) // 10) for x in checkins]
        first = np.concatenate([x[:t] for x, t in zip(checkins, tenth, strict=True)])
        last = np.concatenate([x[-t:] for x, t in zip(checkins, tenth, strict=True)])
        waypoints = ""  # an episodes.csv without the column gets an empty cell
        if all("waypoints" in r.columns for r in own):
            late = [r.columns["waypoints"][-t:] for r, t in zip(own, tenth, strict=True)]
            waypoints = f"{np.concatenate(late).mean():.3f}"
        level = last_tenth(c["smooth"]).mean()
        lines.append(
            f"| {label} | {first.mean():.3f} → {last.mean():.3f} "
            f"({np.concatenate(checkins).mean():.3f}) | {waypoints} | "
            f"{stabilisation_episode(c['smooth'])} | {level:,.0f} |"
        )
    lines += [
        "",
        f"Patrolman II check-ins per episode, last 10%, per seed: {per_seed_late(runs, curves)}.",
    ]
    lines += shield_off_table(runs)
    if shield_use_figure(runs, window, out / "fig8_shield_use.png"):
        lines += ["", "![Shield use over training](fig8_shield_use.png)"]
    lines += [
        "",
        "Episodes of the last 500 of each run in which Patrolman II checked in at all five "
        f"points: {all_five_late(runs, curves)}.",
    ]
    fig5 = (
        f"Fig. 5: {late_episode[3]} (the late training episode with the most check-ins); "
        "Figs. 6-7: segments of its first final-evaluation episode."
        if late_episode
        else "Figs. 5-7: its first final-evaluation episode."
    )
    lines += [
        "",
        fig5,
        "",
        "![Fig. 4](fig4_reward.png) ![Fig. 5](fig5_trajectories.png)",
        "![Fig. 6](fig6_segment_agents.png) ![Fig. 7](fig7_segment_obstacle.png)",
        "",
    ]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Table I and Figs. 4-7 of a train.py multirun")
    parser.add_argument("folder", type=Path)
    parser.add_argument("--window", type=int, default=100, help="moving-average episodes")
    parser.add_argument("--out", type=Path, help="where to write (default: the folder itself)")
    args = parser.parse_args(argv)
    print(write_report(args.folder, args.window, args.out).read_text())


if __name__ == "__main__":
    main()
