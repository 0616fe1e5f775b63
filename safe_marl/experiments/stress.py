"""Adversarial safety check: violations of PatrolEnv with and without the CBF shield.

    python -m safe_marl.experiments.stress --agent-steps 1000000
    python -m safe_marl.experiments.stress --grid      # every gain x agents x layout x policy
    python -m safe_marl.experiments.stress --liveness  # what the shield leaves of the task

Nominal policies (:data:`POLICIES`): ``nearest`` (every agent accelerates at ``a_max`` toward its
nearest agent or obstacle), ``wall`` (at ``a_max`` toward its nearest wall), ``random`` (uniform
in the ball), ``random3`` (uniform in the ball of radius ``3 a_max``: the shield and the env bound
it), ``reference`` (the go-to-target controller) and ``detour`` (the same controller steered along
the tangent of the first obstacle in its way, :func:`~safe_marl.controllers.around_obstacles`).
Layouts are random per episode unless ``--fixed-obstacles``. Prints one row per setting with
violating agent-steps by kind (from raw positions), the minimal gap seen and the shield's
fallback counts; ``--json`` writes the rows.
"""

from __future__ import annotations

import argparse
import json
import time

import torch
from tensordict import TensorDictBase

from safe_marl.builders import make_env
from safe_marl.config import ShieldConfig
from safe_marl.controllers import REFERENCE_GAINS, around_obstacles, go_to_target
from safe_marl.envs import PatrolConfig
from safe_marl.envs.patrol_task import random_acceleration
from safe_marl.envs.physics import agent_agent_gaps, agent_obstacle_gaps, wall_gaps
from safe_marl.safety import BarrierConfig
from safe_marl.safety.constraints import RowGroup, sampled_data_margin


def nearest_entity_policy(td: TensorDictBase, a_max: float) -> torch.Tensor:
    """``a_max`` toward each agent's nearest other agent or obstacle (by surface gap)."""
    p = td["agents", "position"]
    targets = torch.cat(
        [
            p.unsqueeze(-3).expand(*p.shape[:-1], *p.shape[-2:]),
            td["obstacles", "position"]
            .unsqueeze(-3)
            .expand(*p.shape[:-1], *td["obstacles", "position"].shape[-2:]),
        ],
        -2,
    )
    dist = (targets - p.unsqueeze(-2)).norm(dim=-1)
    n = p.shape[-2]
    dist[..., :n] += torch.where(torch.eye(n, dtype=torch.bool), float("inf"), 0.0)
    dist[..., n:] -= td["obstacles", "radius"].unsqueeze(-2)
    nearest = targets.gather(-2, dist.argmin(-1)[..., None, None].expand(*p.shape[:-1], 1, 2))
    direction = nearest.squeeze(-2) - p
    return a_max * direction / direction.norm(dim=-1, keepdim=True).clamp_min(1e-9)


def nearest_wall_policy(td: TensorDictBase, a_max: float, half_size: float) -> torch.Tensor:
    """``a_max`` toward each agent's nearest wall of the square ``[-L, L]^d``."""
    p = td["agents", "position"]
    distance = torch.cat([half_size - p, half_size + p], -1)  # +x, +y, ..., -x, -y, ...
    nearest = distance.argmin(-1)
    d = p.shape[-1]
    sign = torch.where(nearest < d, 1.0, -1.0).to(p.dtype)
    return a_max * sign.unsqueeze(-1) * torch.nn.functional.one_hot(nearest % d, d).to(p.dtype)


def random_policy(td: TensorDictBase, a_max: float, generator: torch.Generator) -> torch.Tensor:
    """Uniform in the ball ``||a|| <= a_max``."""
    p = td["agents", "position"]
    return random_acceleration(generator, p.shape, a_max, p.dtype, p.device)


POLICIES = ("reference", "detour", "nearest", "wall", "random", "random3")
#: what ``detour`` keeps beyond ``d_s`` from each obstacle when steering around it
DETOUR_CLEARANCE = 0.03
#: an agent slower than this, away from its target, whose action the shield changed, is stalled
STALL_SPEED = 0.02


def nominal_action(
    td: TensorDictBase,
    policy: str,
    env_cfg: PatrolConfig,
    generator: torch.Generator,
    gains: tuple[float, float] = REFERENCE_GAINS,
) -> torch.Tensor:
    """The nominal action of one of :data:`POLICIES` (``gains``: ``reference``'s and
    ``detour``'s ``(kp, kd)``)."""
    a_max, (kp, kd) = env_cfg.a_max, gains
    state = td["agents", "position"], td["agents", "velocity"], td["agents", "target"]
    if policy == "reference":
        return go_to_target(*state, kp, kd, a_max)
    if policy == "detour":
        clearance = env_cfg.agent_radius + env_cfg.d_s + DETOUR_CLEARANCE
        obstacles = td["obstacles", "position"], td["obstacles", "radius"] + clearance
        return around_obstacles(*state, *obstacles, kp, kd, a_max)
    if policy == "nearest":
        return nearest_entity_policy(td, a_max)
    if policy == "wall":
        return nearest_wall_policy(td, a_max, env_cfg.arena_half_size)
    if policy in ("random", "random3"):
        return random_policy(td, a_max * (3 if policy == "random3" else 1), generator)
    raise ValueError(f"policy must be one of {POLICIES}, got {policy!r}")


def measure(
    env_cfg: PatrolConfig,
    shield_cfg: ShieldConfig,
    policy: str,
    agent_steps: int,
    num_envs: int = 512,
    seed: int = 0,
) -> dict:
    """Run episodes until ``agent_steps`` agent-steps of the env's *cooperative* agents (those
    not in ``env_cfg.noncooperative_agents``); count their violating agent-steps by kind:
    ``agent`` (another cooperative agent), ``noncooperative`` (a non-cooperative agent),
    ``obstacle`` and ``wall``. Also the minimal gaps, the fastest cooperative agent and the
    shield's fallback counts."""
    env = make_env(env_cfg, shield_cfg, num_envs, seed)
    r, d_s = env_cfg.agent_radius, env_cfg.d_s
    cooperative = torch.ones(env_cfg.n_agents, dtype=torch.bool)
    cooperative[list(env_cfg.noncooperative_agents)] = False
    generator = torch.Generator().manual_seed(seed)
    kinds = ("agent", "noncooperative", "obstacle", "wall")
    totals = {k: 0 for k in (*kinds, "infeasible", "out_of_domain", "intervened")}
    steps, violating, start = 0, 0, time.perf_counter()
    min_gap = dict.fromkeys(kinds, float("inf"))
    max_speed = 0.0
    td = env.reset()
    while steps < agent_steps:
        td["agents", "action"] = nominal_action(td, policy, env_cfg, generator)
        td = env.step(td)
        nxt = td["next", "agents"]
        p = nxt["position"][..., cooperative, :]
        to_agents = agent_agent_gaps(nxt["position"], r)[..., cooperative, :]
        gaps = {
            "agent": to_agents[..., cooperative],
            "noncooperative": to_agents[..., ~cooperative],
            "obstacle": agent_obstacle_gaps(
                p, r, td["next", "obstacles", "position"], td["next", "obstacles", "radius"]
            ),
            "wall": wall_gaps(p, r, env_cfg.arena_half_size),
        }
        hit = torch.zeros(p.shape[:-1], dtype=torch.bool)
        for kind, gap in gaps.items():
            close = (gap <= d_s).any(-1)
            totals[kind] += int(close.sum())
            hit |= close
            if gap.numel():
                min_gap[kind] = min(min_gap[kind], float(gap.min()))
        if shield_cfg.enabled:
            for key in ("infeasible", "out_of_domain", "intervened"):
                totals[key] += int(nxt[f"shield_{key}"][..., cooperative, :].sum())
        violating += int(hit.sum())
        max_speed = max(max_speed, float(nxt["velocity"][..., cooperative, :].norm(dim=-1).max()))
        steps += hit.numel()
        td = env.step_mdp(td) if not td["next", "done"].any() else env.reset()
    return dict(
        n_agents=env_cfg.n_agents,
        policy=policy,
        shield=shield_cfg.enabled,
        agent_steps=steps,
        violating_agent_steps=violating,
        **{f"agent_{k}_steps": totals[k] for k in kinds},
        **{f"{k}_steps": totals[k] for k in ("infeasible", "out_of_domain", "intervened")},
        min_gap=min(min_gap.values()),
        **{f"min_gap_{k}": v for k, v in min_gap.items()},
        max_speed=max_speed,
        seconds=time.perf_counter() - start,
    )


def task_cost(
    env_cfg: PatrolConfig,
    shield_cfg: ShieldConfig,
    policy: str,
    episodes: int,
    num_envs: int = 200,
    seed: int = 0,
    gains: tuple[float, float] = REFERENCE_GAINS,
) -> dict:
    """What the shield leaves of the task: ``episodes`` episodes of the nominal ``policy``
    (one of :data:`POLICIES`) through the env, with the targets reached per episode by role
    (check-ins of Patrolman II, waypoints of Patrolman I), the share of Patrolman II's episodes
    that reach every check-in point, per point of the round the share of its episodes that check
    in there and the mean step at which they do (``None``: none did), the shield's intervention
    rate, mean correction, stalled agent-steps (slower than :data:`STALL_SPEED`, farther than
    ``d_c`` from the target, the action changed by the shield: agents held still by the shield,
    e.g. in a deadlock), infeasible and out-of-domain agent-steps, the minimal gap and the
    violating agent-steps."""
    env = make_env(env_cfg, shield_cfg, num_envs, seed)
    generator = torch.Generator().manual_seed(seed)

    def nominal(td: TensorDictBase) -> TensorDictBase:
        return td.set(("agents", "action"), nominal_action(td, policy, env_cfg, generator, gains))

    checkin = torch.zeros(env_cfg.n_agents, dtype=torch.bool)
    checkin[list(env_cfg.checkin_agents)] = True
    totals = dict.fromkeys(
        (
            "checkins",
            "waypoints",
            "intervened",
            "correction",
            "infeasible",
            "out_of_domain",
            "violating",
            "stalled",
        ),
        0.0,
    )
    points = len(env_cfg.checkin_points)
    arrivals, arrival_steps = torch.zeros(points), torch.zeros(points)
    agent_steps, min_gap, done = 0, float("inf"), 0
    while done < episodes:
        td = env.rollout(env_cfg.max_steps, nominal, break_when_any_done=False)
        nxt = td["next", "agents"]
        reached = nxt["targets_reached"][:, -1, :, 0].float()
        # [points, envs, steps, check-in agents]: the k-th check-in done by that step
        done_by = nxt["targets_reached"][..., checkin, 0] >= torch.arange(1, points + 1).view(
            -1, 1, 1, 1
        )
        arrived = done_by[:, :, -1]
        arrivals += arrived.flatten(1).sum(1)
        first_step = done_by.float().argmax(2) + 1  # steps count from 1
        arrival_steps += (first_step * arrived).flatten(1).sum(1)
        totals["checkins"] += float(reached[:, checkin].sum())
        totals["waypoints"] += float(reached[:, ~checkin].sum())
        hit = nxt["violation_agent"] | nxt["violation_obstacle"] | nxt["violation_wall"]
        totals["violating"] += int(hit.sum())
        min_gap = min(min_gap, float(nxt["min_gap"].min()))
        if shield_cfg.enabled:
            for key in ("intervened", "correction", "infeasible", "out_of_domain"):
                totals[key] += float(nxt[f"shield_{key}"].float().sum())
            slow = nxt["velocity"].norm(dim=-1) < STALL_SPEED
            away = (nxt["target"] - nxt["position"]).norm(dim=-1) > env_cfg.d_c
            totals["stalled"] += int((slow & away & nxt["shield_intervened"][..., 0]).sum())
        agent_steps += hit.numel()
        done += num_envs
    per_role = {
        "checkins": max(int(checkin.sum()), 1) * done,
        "waypoints": max(int((~checkin).sum()), 1) * done,
    }
    return dict(
        n_agents=env_cfg.n_agents,
        policy=policy,
        gains=list(gains),
        shield=shield_cfg.enabled,
        episodes=done,
        agent_steps=agent_steps,
        checkins_per_episode=totals["checkins"] / per_role["checkins"],
        all_points_rate=float(arrivals[-1]) / per_role["checkins"],
        checkin_shares=(arrivals / per_role["checkins"]).tolist(),
        checkin_steps=[
            float(t / a) if a > 0 else None for t, a in zip(arrival_steps, arrivals, strict=True)
        ],
        waypoints_per_episode=totals["waypoints"] / per_role["waypoints"],
        intervention_rate=totals["intervened"] / agent_steps,
        mean_correction=totals["correction"] / agent_steps,
        stalled_rate=totals["stalled"] / agent_steps,
        infeasible_steps=int(totals["infeasible"]),
        out_of_domain_steps=int(totals["out_of_domain"]),
        violating_agent_steps=int(totals["violating"]),
        min_gap=min_gap,
    )


def liveness_configs(n_agents: int, obstacles: bool = True) -> PatrolConfig:
    """The task-cost envs: the paper's patrol task (2 agents) or the swarm (agent 0 checks in,
    as ``+experiment=swarm_cbf``); ``obstacles=False`` removes the obstacles, so that what the
    shield costs apart from detours shows."""
    layout = {} if obstacles else dict(n_obstacles=0, obstacle_positions=[])
    if n_agents == 2:
        return PatrolConfig(**layout)
    return PatrolConfig(n_agents=n_agents, checkin_agents=[0], start_clearance=0.02, **layout)


def stress_configs(
    n_agents: int,
    shield: bool,
    barrier: BarrierConfig,
    random_obstacles: bool = True,
    right_hand_turn: float = ShieldConfig.right_hand_turn,
) -> tuple[PatrolConfig, ShieldConfig]:
    """The stress test's env (random or the paper's fixed obstacles, the last agent checks in)
    and shield."""
    return (
        PatrolConfig(
            n_agents=n_agents,
            checkin_agents=[n_agents - 1],
            random_obstacles=random_obstacles,
            start_clearance=0.05 if n_agents <= 6 else 0.02,
        ),
        ShieldConfig(enabled=shield, barrier=barrier, right_hand_turn=right_hand_turn),
    )


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agent-steps", type=int, default=1_000_000)
    parser.add_argument("--agents", type=int, nargs="+", default=[2, 6])
    parser.add_argument("--policies", nargs="+", default=["nearest", "random"], choices=POLICIES)
    parser.add_argument("--no-baseline", action="store_true", help="skip the unshielded runs")
    parser.add_argument(
        "--fixed-obstacles",
        action="store_true",
        help="the paper's obstacle layout instead of random ones",
    )
    parser.add_argument(
        "--grid",
        action="store_true",
        help="shielded only: every --gammas x agents x layout x policy",
    )
    parser.add_argument("--gammas", type=float, nargs="+", default=[0.01, 0.03, 0.1, 0.3, 1.0])
    parser.add_argument(
        "--agent-steps-16",
        type=int,
        default=100_000,
        help="agent-steps per grid cell with 16 agents or more",
    )
    parser.add_argument(
        "--liveness",
        action="store_true",
        help="measure what the shield leaves of the task instead (task_cost)",
    )
    parser.add_argument("--episodes", type=int, default=200, help="episodes per liveness row")
    parser.add_argument("--no-obstacles", action="store_true", help="liveness without obstacles")
    parser.add_argument(
        "--gains",
        type=float,
        nargs=2,
        default=REFERENCE_GAINS,
        metavar=("KP", "KD"),
        help="the liveness controllers' PD gains",
    )
    parser.add_argument("--gamma", type=float, default=BarrierConfig.gamma)
    parser.add_argument(
        "--margin",
        type=float,
        default=None,
        help="default: sampled_data_margin of the barrier (0 for discrete)",
    )
    parser.add_argument("--barrier", default=BarrierConfig.barrier)
    parser.add_argument("--braking-fraction", type=float, default=BarrierConfig.braking_fraction)
    parser.add_argument("--fallback-weight", type=float, default=BarrierConfig.fallback_weight)
    parser.add_argument(
        "--wedge-rows",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="BarrierConfig.wedge_rows (default: on for the discrete barrier)",
    )
    parser.add_argument(
        "--obstacle-plane", default=BarrierConfig.obstacle_plane, help="best or centre"
    )
    parser.add_argument(
        "--right-hand-turn", type=float, default=ShieldConfig.right_hand_turn, help="degrees"
    )
    parser.add_argument("--k-nearest", type=int, default=None)
    parser.add_argument(
        "--blind-to",
        nargs="*",
        default=[],
        choices=[group.value for group in RowGroup],
        help="BarrierConfig.blind_to: leave out these groups' rows (not safe; what they cost)",
    )
    parser.add_argument("--num-envs", type=int, default=512)
    parser.add_argument("--json", help="write the rows to this file")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--seed", type=int, default=0, help="layouts, starts and random actions")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    def barrier(gamma: float) -> BarrierConfig:
        env = PatrolConfig()
        margin = (
            sampled_data_margin(args.barrier, env.a_max, env.dt)
            if args.margin is None
            else args.margin
        )
        return BarrierConfig(
            d_s=env.d_s,
            gamma=gamma,
            margin=margin,
            barrier=args.barrier,
            braking_fraction=args.braking_fraction,
            fallback_weight=args.fallback_weight,
            wedge_rows=args.wedge_rows,
            obstacle_plane=args.obstacle_plane,
            k_nearest=args.k_nearest,
            blind_to=args.blind_to,
            dt=env.dt,
        )

    if args.liveness:
        return _print_liveness(args, barrier(args.gamma))
    if args.grid:
        cells = [
            (gamma, n, fixed, policy, True)
            for gamma in args.gammas
            for n in args.agents
            for fixed in (True, False)
            for policy in args.policies
        ]
    else:
        cells = [
            (args.gamma, n, args.fixed_obstacles, policy, shield)
            for n in args.agents
            for policy in args.policies
            for shield in ([False] if not args.no_baseline else []) + [True]
        ]
    print(f"barrier: {barrier(args.gamma)}")
    print(
        f"{'gamma':>6} {'agents':>6} {'layout':>6} {'policy':>9} {'shield':>6} "
        f"{'agent-steps':>11} {'violating':>9} {'a-a':>6} {'a-obs':>6} {'a-wall':>6} "
        f"{'min gap':>8} {'infeas.':>7} {'o.o.d.':>6} {'interv.':>8} {'s':>6}"
    )
    rows = []
    for gamma, n, fixed, policy, shield in cells:
        steps = args.agent_steps if n < 16 else min(args.agent_steps, args.agent_steps_16)
        r = measure(
            *stress_configs(n, shield, barrier(gamma), not fixed, args.right_hand_turn),
            policy,
            steps,
            args.num_envs,
            args.seed,
        )
        r.update(gamma=gamma, layout="fixed" if fixed else "random")
        rows.append(r)
        print(
            f"{gamma:>6g} {n:>6} {r['layout']:>6} {policy:>9} {str(shield):>6} "
            f"{r['agent_steps']:>11} {r['violating_agent_steps']:>9} "
            f"{r['agent_agent_steps']:>6} {r['agent_obstacle_steps']:>6} "
            f"{r['agent_wall_steps']:>6} {r['min_gap']:>8.4f} {r['infeasible_steps']:>7} "
            f"{r['out_of_domain_steps']:>6} {r['intervened_steps']:>8} {r['seconds']:>6.1f}",
            flush=True,
        )
        if args.json:  # after every cell: an interrupted grid keeps what it measured
            with open(args.json, "w") as f:
                json.dump(rows, f, indent=1)
    return rows


def _print_liveness(args: argparse.Namespace, barrier: BarrierConfig) -> list[dict]:
    policies = list(dict.fromkeys(["reference", *args.policies]))
    rows = []
    print(
        f"barrier: {barrier}\n{'agents':>6} {'policy':>9} {'shield':>6} {'check-ins':>9} "
        f"{'all five':>8} {'waypoints':>9} {'interv.':>7} {'corr.':>6} {'stalled':>7} "
        f"{'infeas.':>7} {'o.o.d.':>6} {'min gap':>8} {'violating':>9}  mean step of each "
        "check-in point (share of episodes)"
    )
    for n in args.agents:
        for policy in policies:
            for shield in ([False] if not args.no_baseline else []) + [True]:
                r = task_cost(
                    liveness_configs(n, not args.no_obstacles),
                    ShieldConfig(
                        enabled=shield, barrier=barrier, right_hand_turn=args.right_hand_turn
                    ),
                    policy,
                    args.episodes,
                    seed=args.seed,
                    gains=tuple(args.gains),
                )
                rows.append(r)
                print(
                    f"{n:>6} {policy:>9} {str(shield):>6} {r['checkins_per_episode']:>9.2f} "
                    f"{r['all_points_rate']:>8.1%} {r['waypoints_per_episode']:>9.2f} "
                    f"{r['intervention_rate']:>7.3f} {r['mean_correction']:>6.3f} "
                    f"{r['stalled_rate']:>7.3f} {r['infeasible_steps']:>7} "
                    f"{r['out_of_domain_steps']:>6} {r['min_gap']:>8.4f} "
                    f"{r['violating_agent_steps']:>9}  "
                    + " ".join(
                        f"{'-' if step is None else f'{step:.0f}'} ({share:.0%})"
                        for step, share in zip(r["checkin_steps"], r["checkin_shares"], strict=True)
                    ),
                    flush=True,
                )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return rows


if __name__ == "__main__":
    main()
