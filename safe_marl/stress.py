"""Adversarial safety check: violations of PatrolEnv with and without the CBF shield.

    python -m safe_marl.stress --agent-steps 1000000
    python -m safe_marl.stress --liveness         # what the shield leaves of the task

Nominal policies: ``nearest`` (every agent accelerates at ``a_max`` toward its nearest agent or
obstacle) and ``random`` (uniform in the ball). Layouts are random per episode. Prints one row
per (agents, policy, shield) with violating steps by kind, the minimal gap seen and the shield's
fallback counts; ``--json`` writes the same table.
"""

from __future__ import annotations

import argparse
import json
import time

import torch
from tensordict import TensorDictBase

from safe_marl.builders import make_env
from safe_marl.config import ShieldConfig
from safe_marl.controllers import go_to_target
from safe_marl.envs import PatrolConfig
from safe_marl.envs.patrol_task import random_acceleration
from safe_marl.envs.physics import agent_agent_gaps, agent_obstacle_gaps, clip_to_norm, wall_gaps
from safe_marl.safety import BarrierConfig


def nearest_entity_policy(td: TensorDictBase, a_max: float) -> torch.Tensor:
    """``a_max`` toward each agent's nearest other agent or obstacle (by surface gap)."""
    p = td["agents", "position"]
    targets = torch.cat([p.unsqueeze(-3).expand(*p.shape[:-1], *p.shape[-2:]),
                         td["obstacles", "position"].unsqueeze(-3).expand(
                             *p.shape[:-1], *td["obstacles", "position"].shape[-2:])], -2)
    dist = (targets - p.unsqueeze(-2)).norm(dim=-1)
    n = p.shape[-2]
    dist[..., :n] += torch.where(torch.eye(n, dtype=torch.bool), float("inf"), 0.0)
    dist[..., n:] -= td["obstacles", "radius"].unsqueeze(-2)
    nearest = targets.gather(-2, dist.argmin(-1)[..., None, None].expand(*p.shape[:-1], 1, 2))
    direction = nearest.squeeze(-2) - p
    return a_max * direction / direction.norm(dim=-1, keepdim=True).clamp_min(1e-9)


def random_policy(td: TensorDictBase, a_max: float, generator: torch.Generator) -> torch.Tensor:
    """Uniform in the ball ``||a|| <= a_max``."""
    p = td["agents", "position"]
    return random_acceleration(generator, p.shape, a_max, p.dtype, p.device)


def measure(env_cfg: PatrolConfig, shield_cfg: ShieldConfig, policy: str, agent_steps: int,
            num_envs: int = 512, seed: int = 0) -> dict:
    """Run episodes until ``agent_steps`` agent-steps of the env's *cooperative* agents (those
    not in ``env_cfg.noncooperative_agents``); count their violating agent-steps by kind:
    ``agent`` (another cooperative agent), ``noncooperative`` (a non-cooperative agent),
    ``obstacle`` and ``wall``. Also the minimal gaps, the fastest cooperative agent and the
    shield's fallback counts."""
    env = make_env(env_cfg, shield_cfg, num_envs, seed)
    a_max, r, d_s = env_cfg.a_max, env_cfg.agent_radius, env_cfg.d_s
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
        action = (nearest_entity_policy(td, a_max) if policy == "nearest"
                  else random_policy(td, a_max, generator))
        td["agents", "action"] = clip_to_norm(action, a_max)
        td = env.step(td)
        nxt = td["next", "agents"]
        p = nxt["position"][..., cooperative, :]
        to_agents = agent_agent_gaps(nxt["position"], r)[..., cooperative, :]
        gaps = {"agent": to_agents[..., cooperative],
                "noncooperative": to_agents[..., ~cooperative],
                "obstacle": agent_obstacle_gaps(p, r, td["next", "obstacles", "position"],
                                                td["next", "obstacles", "radius"]),
                "wall": wall_gaps(p, r, env_cfg.arena_half_size)}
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
    return dict(n_agents=env_cfg.n_agents, policy=policy, shield=shield_cfg.enabled,
                agent_steps=steps, violating_agent_steps=violating,
                **{f"agent_{k}_steps": totals[k] for k in kinds},
                **{f"{k}_steps": totals[k] for k in ("infeasible", "out_of_domain", "intervened")},
                min_gap=min(min_gap.values()),
                **{f"min_gap_{k}": v for k, v in min_gap.items()}, max_speed=max_speed,
                seconds=time.perf_counter() - start)


def task_cost(env_cfg: PatrolConfig, shield_cfg: ShieldConfig, policy: str, episodes: int,
              num_envs: int = 200, seed: int = 0) -> dict:
    """What the shield leaves of the task: ``episodes`` episodes of the nominal ``policy``
    (``reference``: :func:`~safe_marl.controllers.go_to_target` with kp 4, kd 3; ``nearest``;
    ``random``) through the env, with the targets reached per episode by role (check-ins of
    Patrolman II, waypoints of Patrolman I), the shield's intervention rate, mean correction,
    infeasible and out-of-domain agent-steps, the minimal gap and the violating agent-steps."""
    env = make_env(env_cfg, shield_cfg, num_envs, seed)
    generator = torch.Generator().manual_seed(seed)
    a_max = env_cfg.a_max

    def nominal(td: TensorDictBase) -> TensorDictBase:
        agents = td["agents"]
        if policy == "reference":
            action = go_to_target(agents["position"], agents["velocity"], agents["target"],
                                  4.0, 3.0, a_max)
        elif policy == "nearest":
            action = nearest_entity_policy(td, a_max)
        else:
            action = random_policy(td, a_max, generator)
        return td.set(("agents", "action"), action)

    checkin = torch.zeros(env_cfg.n_agents, dtype=torch.bool)
    checkin[list(env_cfg.checkin_agents)] = True
    totals = dict.fromkeys(("checkins", "waypoints", "intervened", "correction", "infeasible",
                            "out_of_domain", "violating"), 0.0)
    agent_steps, min_gap, done = 0, float("inf"), 0
    while done < episodes:
        td = env.rollout(env_cfg.max_steps, nominal, break_when_any_done=False)
        nxt = td["next", "agents"]
        reached = nxt["targets_reached"][:, -1, :, 0].float()
        totals["checkins"] += float(reached[:, checkin].sum())
        totals["waypoints"] += float(reached[:, ~checkin].sum())
        hit = nxt["violation_agent"] | nxt["violation_obstacle"] | nxt["violation_wall"]
        totals["violating"] += int(hit.sum())
        min_gap = min(min_gap, float(nxt["min_gap"].min()))
        if shield_cfg.enabled:
            for key in ("intervened", "correction", "infeasible", "out_of_domain"):
                totals[key] += float(nxt[f"shield_{key}"].float().sum())
        agent_steps += hit.numel()
        done += num_envs
    per_role = {"checkins": max(int(checkin.sum()), 1) * done,
                "waypoints": max(int((~checkin).sum()), 1) * done}
    return dict(n_agents=env_cfg.n_agents, policy=policy, shield=shield_cfg.enabled,
                episodes=done, agent_steps=agent_steps,
                checkins_per_episode=totals["checkins"] / per_role["checkins"],
                waypoints_per_episode=totals["waypoints"] / per_role["waypoints"],
                intervention_rate=totals["intervened"] / agent_steps,
                mean_correction=totals["correction"] / agent_steps,
                infeasible_steps=int(totals["infeasible"]),
                out_of_domain_steps=int(totals["out_of_domain"]),
                violating_agent_steps=int(totals["violating"]), min_gap=min_gap)


def liveness_configs(n_agents: int) -> PatrolConfig:
    """The task-cost envs: the paper's patrol task (2 agents) or the swarm (agent 0 checks in,
    as ``+experiment=swarm_cbf``)."""
    if n_agents == 2:
        return PatrolConfig()
    return PatrolConfig(n_agents=n_agents, checkin_agents=[0], start_clearance=0.02)


def stress_configs(n_agents: int, shield: bool, barrier: BarrierConfig
                   ) -> tuple[PatrolConfig, ShieldConfig]:
    """The stress test's env (random obstacles, the last agent checks in) and shield."""
    return (PatrolConfig(n_agents=n_agents, checkin_agents=[n_agents - 1], random_obstacles=True),
            ShieldConfig(enabled=shield, barrier=barrier))


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agent-steps", type=int, default=1_000_000)
    parser.add_argument("--liveness", action="store_true",
                        help="measure what the shield leaves of the task instead (task_cost)")
    parser.add_argument("--episodes", type=int, default=200, help="episodes per liveness row")
    parser.add_argument("--k-nearest", type=int, default=None)
    parser.add_argument("--agents", type=int, nargs="+", default=[2, 6])
    parser.add_argument("--policies", nargs="+", default=["nearest", "random"])
    parser.add_argument("--no-baseline", action="store_true", help="skip the unshielded runs")
    parser.add_argument("--gamma", type=float, default=BarrierConfig.gamma)
    parser.add_argument("--margin", type=float, default=BarrierConfig.margin)
    parser.add_argument("--barrier", default=BarrierConfig.barrier)
    parser.add_argument("--braking-fraction", type=float, default=BarrierConfig.braking_fraction)
    parser.add_argument("--num-envs", type=int, default=512)
    parser.add_argument("--json", help="write the rows to this file")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    barrier = BarrierConfig(d_s=0.075, gamma=args.gamma, margin=args.margin, barrier=args.barrier,
                            braking_fraction=args.braking_fraction, k_nearest=args.k_nearest)
    if args.liveness:
        return _print_liveness(args, barrier)
    rows = []
    header = (f"{'agents':>6} {'policy':>8} {'shield':>6} {'agent-steps':>11} {'violating':>9} "
              f"{'a-a':>6} {'a-obs':>6} {'a-wall':>6} {'min gap':>8} {'infeas.':>7} "
              f"{'o.o.d.':>6} {'interv.':>8} {'s':>6}")
    print(f"barrier: {barrier}\n{header}")
    for n in args.agents:
        for policy in args.policies:
            for shield in ([False] if not args.no_baseline else []) + [True]:
                r = measure(*stress_configs(n, shield, barrier), policy, args.agent_steps,
                            args.num_envs)
                rows.append(r)
                print(f"{n:>6} {policy:>8} {str(shield):>6} {r['agent_steps']:>11} "
                      f"{r['violating_agent_steps']:>9} {r['agent_agent_steps']:>6} "
                      f"{r['agent_obstacle_steps']:>6} {r['agent_wall_steps']:>6} "
                      f"{r['min_gap']:>8.4f} {r['infeasible_steps']:>7} "
                      f"{r['out_of_domain_steps']:>6} {r['intervened_steps']:>8} "
                      f"{r['seconds']:>6.1f}", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return rows


def _print_liveness(args: argparse.Namespace, barrier: BarrierConfig) -> list[dict]:
    policies = list(dict.fromkeys(["reference", *args.policies]))
    rows = []
    print(f"barrier: {barrier}\n{'agents':>6} {'policy':>9} {'shield':>6} {'check-ins':>9} "
          f"{'waypoints':>9} {'interv.':>7} {'corr.':>6} {'infeas.':>7} {'o.o.d.':>6} "
          f"{'min gap':>8} {'violating':>9}")
    for n in args.agents:
        for policy in policies:
            for shield in ([False] if not args.no_baseline else []) + [True]:
                r = task_cost(liveness_configs(n), ShieldConfig(enabled=shield, barrier=barrier),
                              policy, args.episodes)
                rows.append(r)
                print(f"{n:>6} {policy:>9} {str(shield):>6} {r['checkins_per_episode']:>9.2f} "
                      f"{r['waypoints_per_episode']:>9.2f} {r['intervention_rate']:>7.3f} "
                      f"{r['mean_correction']:>6.3f} {r['infeasible_steps']:>7} "
                      f"{r['out_of_domain_steps']:>6} {r['min_gap']:>8.4f} "
                      f"{r['violating_agent_steps']:>9}", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return rows


if __name__ == "__main__":
    main()
