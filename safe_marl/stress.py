"""Adversarial safety check: violations of PatrolEnv with and without the CBF shield.

    python -m safe_marl.stress --agent-steps 1000000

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
from safe_marl.envs import PatrolConfig
from safe_marl.envs.physics import clip_to_norm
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
    shape = td["agents", "position"].shape
    a = torch.randn(shape, generator=generator)
    radius = torch.rand(*shape[:-1], 1, generator=generator) ** (1 / shape[-1])
    return a_max * radius * a / a.norm(dim=-1, keepdim=True)


def measure(n_agents: int, policy: str, shield: bool, agent_steps: int, barrier: BarrierConfig,
            num_envs: int = 512, seed: int = 0) -> dict:
    """Run episodes until ``agent_steps`` agent-steps; count violating agent-steps by kind."""
    env_cfg = PatrolConfig(n_agents=n_agents, checkin_agents=[n_agents - 1], random_obstacles=True)
    env = make_env(env_cfg, ShieldConfig(enabled=shield, barrier=barrier), num_envs, seed)
    a_max = env_cfg.a_max
    generator = torch.Generator().manual_seed(seed)
    totals = dict(agent_agent=0, agent_obstacle=0, agent_wall=0, infeasible=0, out_of_domain=0,
                  intervened=0)
    steps, violating, min_gap, start = 0, 0, float("inf"), time.perf_counter()
    td = env.reset()
    while steps < agent_steps:
        action = (nearest_entity_policy(td, a_max) if policy == "nearest"
                  else random_policy(td, a_max, generator))
        td["agents", "action"] = clip_to_norm(action, a_max)
        td = env.step(td)
        nxt = td["next", "agents"]
        for kind in ("agent", "obstacle", "wall"):
            totals[f"agent_{kind}"] += int(nxt[f"violation_{kind}"].sum())
        if shield:
            totals["infeasible"] += int(nxt["shield_infeasible"].sum())
            totals["out_of_domain"] += int(nxt["shield_out_of_domain"].sum())
            totals["intervened"] += int(nxt["shield_intervened"].sum())
        violating += (nxt["violation_agent"] | nxt["violation_obstacle"]
                      | nxt["violation_wall"]).sum()
        min_gap = min(min_gap, float(nxt["min_gap"].min()))
        steps += nxt.numel()
        td = env.step_mdp(td) if not td["next", "done"].any() else env.reset()
    return dict(n_agents=n_agents, policy=policy, shield=shield, agent_steps=steps,
                violating_agent_steps=int(violating),
                **{f"{k}_steps": v for k, v in totals.items()}, min_gap=min_gap,
                seconds=time.perf_counter() - start)


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agent-steps", type=int, default=1_000_000)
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
                            braking_fraction=args.braking_fraction)
    rows = []
    header = (f"{'agents':>6} {'policy':>8} {'shield':>6} {'agent-steps':>11} {'violating':>9} "
              f"{'a-a':>6} {'a-obs':>6} {'a-wall':>6} {'min gap':>8} {'infeas.':>7} "
              f"{'o.o.d.':>6} {'interv.':>8} {'s':>6}")
    print(f"barrier: {barrier}\n{header}")
    for n in args.agents:
        for policy in args.policies:
            for shield in ([False] if not args.no_baseline else []) + [True]:
                r = measure(n, policy, shield, args.agent_steps, barrier, args.num_envs)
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


if __name__ == "__main__":
    main()
