"""Beyond the paper: non-cooperative pursuers, sensing radius and sensing delay.

    python -m safe_marl.experiments.robustness [--parts adversary radius delay]

Every row runs :func:`safe_marl.experiments.stress.measure` (nominal actions that attack the nearest
entity, or random ones; violating agent-steps of the cooperative agents by kind). Prints the
tables, writes ``beyond.json`` and ``beyond.md`` into ``--out`` (default ``outputs/paper``).
The derived bounds they are checked against are in ``docs/beyond.md``.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import torch

from safe_marl.config import ShieldConfig
from safe_marl.envs import PatrolConfig
from safe_marl.experiments.stress import measure
from safe_marl.safety import BarrierConfig
from safe_marl.safety.constraints import sampled_data_margin

#: open space: a wall 100 away from the 2 x 2 (3 x 3 for long delays) spawn area, no obstacles
OPEN_SPACE = dict(n_obstacles=0, obstacle_positions=[], arena_half_size=100.0, spawn_half_size=1.5)
#: the paper's inverse barrier, which these studies measure (the sensing-radius and delay
#: bounds below are derived for it), with half the action bound counted on for braking
PAPER = dict(
    barrier="inverse",
    gamma=1.0,
    braking_fraction=0.5,
    margin=sampled_data_margin("inverse", PatrolConfig.a_max, PatrolConfig.dt),
)
COUNTS = (
    "violating_agent_steps",
    "agent_noncooperative_steps",
    "agent_agent_steps",
    "agent_obstacle_steps",
    "agent_wall_steps",
    "infeasible_steps",
)


def minimal_radius(speed: float, env: PatrolConfig, barrier: BarrierConfig) -> dict[str, float]:
    """Smallest sensing radius (surface gap) that keeps every barrier valid at first sight.

    An entity first seen at gap ``g`` must have ``h >= 0`` there: approach speed ``s`` with
    ``s^2 <= 2 A (g - d_s - margin)`` (eq. 15 / 18 with ``n - D = g - d_s - margin``). Between
    two steps the gap shrinks by at most ``s dt``, so ``g >= R - s dt`` and
    ``R >= d_s + margin + s dt + s^2 / (2 A)``. With every speed capped at ``speed``: agent
    pairs ``s = 2 speed``, ``A = 2 kappa a_max``; obstacles and walls ``s = speed``,
    ``A = kappa a_max``.
    """
    braking = barrier.braking_fraction * env.a_max
    base = barrier.d_s + barrier.margin

    def bound(s: float, capacity: float) -> float:
        return base + s * env.dt + s**2 / (2 * capacity)

    return {"agents": bound(2 * speed, 2 * braking), "obstacles_walls": bound(speed, braking)}


def prediction_error(delay_steps: int, env: PatrolConfig) -> float:
    """Position error of the constant-velocity prediction over ``tau = delay dt``: a neighbour
    with ``||a|| <= a_max`` ends within ``a_max tau^2 / 2`` of ``p + v tau``."""
    return env.a_max * (delay_steps * env.dt) ** 2 / 2


def adversary_rows(agent_steps: int, seed: int) -> list[dict]:
    """Two cooperative agents and one scripted pursuer (agent 2)."""
    rows = []
    kappa_a_max = PAPER["braking_fraction"] * PatrolConfig.a_max
    # (arena, pursuer bound, bound the barrier assumes)
    cases = [
        ("open", 0.25, 0.25),
        ("open", 0.45, 0.45),
        ("open", 0.75, 0.45),
        ("patrol", 0.25, 0.25),
    ]
    for arena, a_b, assumed in cases:
        extra = OPEN_SPACE if arena == "open" else dict(random_obstacles=True)
        env = PatrolConfig(
            n_agents=3,
            checkin_agents=[0],
            noncooperative_agents=[2],
            noncooperative_a_max=a_b,
            **extra,
        )
        for policy in ("nearest", "random"):
            for treatment in ("none", "cooperative", "noncooperative"):
                shield = ShieldConfig(
                    enabled=treatment != "none",
                    noncooperative_barrier=treatment == "noncooperative",
                    barrier=BarrierConfig(noncooperative_a_max=assumed, **PAPER),
                )
                r = measure(env, shield, policy, agent_steps, num_envs=128, seed=seed)
                rows.append(
                    dict(
                        part="adversary",
                        arena=arena,
                        pursuer_a_max=a_b,
                        assumed_a_max=assumed,
                        within_condition=a_b < kappa_a_max,
                        treatment=treatment,
                        **r,
                    )
                )
                print_row(
                    rows[-1], ("arena", "pursuer_a_max", "assumed_a_max", "policy", "treatment")
                )
    return rows


def radius_rows(agent_steps: int, seed: int) -> list[dict]:
    """Four agents in the patrol arena (random obstacles), speeds capped at 0.5."""
    env = PatrolConfig(n_agents=4, checkin_agents=[0], random_obstacles=True, v_max=0.5)
    bound = minimal_radius(0.5, env, BarrierConfig(**PAPER))
    rows = []
    for radius in (0.05, 0.1, 0.2, 0.3, 0.4, 0.7, math.inf):
        shield = ShieldConfig(barrier=BarrierConfig(sensing_radius=radius, **PAPER))
        r = measure(env, shield, "nearest", agent_steps, num_envs=128, seed=seed)
        rows.append(
            dict(
                part="radius",
                radius=radius,
                derived_agents=bound["agents"],
                derived_obstacles_walls=bound["obstacles_walls"],
                **r,
            )
        )
        print_row(rows[-1], ("radius",))
    return rows


def delay_rows(agent_steps: int, seed: int) -> list[dict]:
    """Four agents attacking each other in open space, perceiving each other late."""
    rows = []
    for delay in (0, 1, 2, 4, 8):
        tau = delay * PatrolConfig.dt
        error = prediction_error(delay, PatrolConfig())
        # starts clear of the enlarged required distance, the same for every treatment
        env = PatrolConfig(
            n_agents=4, checkin_agents=[0], start_clearance=0.05 + error, **OPEN_SPACE
        )
        treatments = {
            "raw": BarrierConfig(**PAPER),
            "predicted": BarrierConfig(neighbour_lag=tau, **PAPER),
            "predicted + margin": BarrierConfig(neighbour_lag=tau, neighbour_margin=error, **PAPER),
        }
        for name, barrier in treatments.items():
            if delay == 0 and name != "raw":
                continue
            shield = ShieldConfig(barrier=barrier, sensing_delay=delay)
            r = measure(env, shield, "nearest", agent_steps, num_envs=128, seed=seed)
            rows.append(
                dict(
                    part="delay",
                    delay_steps=delay,
                    treatment=name,
                    neighbour_margin=barrier.neighbour_margin,
                    **r,
                )
            )
            print_row(rows[-1], ("delay_steps", "treatment"))
    return rows


def print_row(row: dict, keys: tuple[str, ...]) -> None:
    settings = " ".join(f"{k}={row[k]}" for k in keys)
    counts = " ".join(f"{k.removesuffix('_steps')}={row[k]}" for k in COUNTS)
    print(
        f"[{row['part']}] {settings} {row['agent_steps']} agent-steps: {counts} "
        f"min_gap={row['min_gap']:.4f} max_speed={row['max_speed']:.2f} "
        f"({row['seconds']:.1f} s)",
        flush=True,
    )


def markdown(rows: list[dict]) -> str:
    """The three tables of ``beyond.md``."""

    def table(header: list[str], body: list[list[str]]) -> list[str]:
        return [
            "| " + " | ".join(header) + " |",
            "|" + "---|" * len(header),
            *("| " + " | ".join(r) + " |" for r in body),
            "",
        ]

    def fmt(x: float) -> str:
        return "inf" if math.isinf(x) else f"{x:g}"

    def by_kind(r: dict) -> str:
        return (
            f"{r['agent_agent_steps']:,} / {r['agent_obstacle_steps']:,} / "
            f"{r['agent_wall_steps']:,}"
        )

    lines = [
        "# Beyond the paper: pursuers, sensing radius, sensing delay",
        "",
        "Produced by `python -m safe_marl.experiments.robustness`; counts are agent-steps of the "
        "cooperative agents whose gap to the named kind is <= d_s = 0.075.",
        "",
    ]
    adv = [r for r in rows if r["part"] == "adversary"]
    if adv:
        lines += [
            "## Non-cooperative pursuer",
            "",
            "Two shielded agents, one scripted pursuer; the barrier needs "
            "`braking_fraction * a_max = 0.5` > the pursuer's bound.",
            "",
        ]
        lines += table(
            [
                "arena",
                "pursuer a_max (assumed)",
                "within condition",
                "nominal",
                "treatment",
                "agent-steps",
                "vs pursuer",
                "vs agents / obstacles / walls",
                "min gap to pursuer",
                "infeasible QPs",
            ],
            [
                [
                    r["arena"],
                    f"{r['pursuer_a_max']:g} ({r['assumed_a_max']:g})",
                    "yes" if r["within_condition"] else "no",
                    r["policy"],
                    r["treatment"],
                    f"{r['agent_steps']:,}",
                    f"**{r['agent_noncooperative_steps']:,}**",
                    by_kind(r),
                    f"{r['min_gap_noncooperative']:.4f}",
                    f"{r['infeasible_steps']:,}",
                ]
                for r in adv
            ],
        )
    rad = [r for r in rows if r["part"] == "radius"]
    if rad:
        lines += [
            "## Sensing radius",
            "",
            f"Four agents, patrol arena with random obstacles, speeds capped at 0.5, "
            f"nominal: attack the nearest entity. Derived minimal radius: "
            f"{rad[0]['derived_agents']:.3f} (agent pairs), "
            f"{rad[0]['derived_obstacles_walls']:.3f} (obstacles, walls).",
            "",
        ]
        lines += table(
            [
                "sensing radius",
                "agent-steps",
                "violating",
                "agents / obstacles / walls",
                "min gap",
                "infeasible QPs",
            ],
            [
                [
                    fmt(r["radius"]),
                    f"{r['agent_steps']:,}",
                    f"**{r['violating_agent_steps']:,}**",
                    by_kind(r),
                    f"{r['min_gap']:.4f}",
                    f"{r['infeasible_steps']:,}",
                ]
                for r in rad
            ],
        )
    dl = [r for r in rows if r["part"] == "delay"]
    if dl:
        lines += [
            "## Sensing delay",
            "",
            "Four agents attacking each other in open space; each perceives the others "
            "`delay` steps late. `predicted`: constant-velocity prediction over the delay; "
            "`+ margin`: the prediction's position error `a_max tau^2 / 2` added to the "
            "agents' required distance.",
            "",
        ]
        lines += table(
            [
                "delay (steps)",
                "treatment",
                "margin",
                "agent-steps",
                "agent-agent violations",
                "min gap",
                "infeasible QPs",
            ],
            [
                [
                    str(r["delay_steps"]),
                    r["treatment"],
                    f"{r['neighbour_margin']:.3f}",
                    f"{r['agent_steps']:,}",
                    f"**{r['agent_agent_steps']:,}**",
                    f"{r['min_gap_agent']:.4f}",
                    f"{r['infeasible_steps']:,}",
                ]
                for r in dl
            ],
        )
    return "\n".join(lines)


PARTS = {"adversary": adversary_rows, "radius": radius_rows, "delay": delay_rows}


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--parts", nargs="+", choices=list(PARTS), default=list(PARTS))
    parser.add_argument(
        "--agent-steps", type=int, default=100_000, help="cooperative agent-steps per row"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("outputs/paper"))
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    rows = [row for part in args.parts for row in PARTS[part](args.agent_steps, args.seed)]
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "beyond.json").write_text(json.dumps(rows, indent=1))
    (args.out / "beyond.md").write_text(markdown(rows))
    return rows


if __name__ == "__main__":
    main()
