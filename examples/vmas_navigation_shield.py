"""CBF shield on TorchRL's ``VmasEnv`` (VMAS navigation): collisions with and without it.

Rolls out a nominal policy in the navigation scenario twice, with the same seed, once on the
plain env (adapter only) and once behind :class:`~safe_marl.safety.CBFShield`, and prints the
agent-agent collision count (pair-steps: each unordered pair once per step, collision = surface
gap <= 0.005, the scenario's own criterion), the env-steps with any collision, the smallest
centre distance and the shield's intervention rate. The shield reads positions and velocities
from tensordict entries written by :class:`~safe_marl.vmas.VmasSafetyState`.

    python examples/vmas_navigation_shield.py --num-envs 32 --steps 100 --agents 4 \
        --policy adversarial
"""

from __future__ import annotations

import argparse
import time

import torch
from tensordict.nn import TensorDictModule

from safe_marl.vmas import (
    GROUP,
    colliding_pairs,
    make_shielded_vmas_env,
    min_pair_distance,
    pursuit_action,
)


def make_policy(kind: str, u_range: float) -> TensorDictModule:
    """Nominal policy on the adapter's entries (and the observation for the goal)."""
    keys = [(GROUP, "position"), (GROUP, "velocity"), (GROUP, "observation")]

    def act(position: torch.Tensor, velocity: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        if kind == "adversarial":
            return pursuit_action(position, u_range)
        if kind == "goal":  # PD towards the goal; obs[..., 4:6] is pos - goal_pos
            return (-2.0 * obs[..., 4:6] - 1.0 * velocity).clamp(-u_range, u_range)
        return (torch.rand_like(position) * 2 - 1) * u_range  # uniform random

    return TensorDictModule(act, in_keys=keys, out_keys=[(GROUP, "action")])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-envs", type=int, default=32)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--agents", type=int, default=4)
    parser.add_argument("--policy", choices=("goal", "adversarial", "random"), default="goal")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    for shield in (False, True):
        torch.manual_seed(args.seed)
        env = make_shielded_vmas_env(
            args.num_envs, n_agents=args.agents, shield=shield, seed=args.seed
        )
        params = env.vmas_filter_params
        policy = make_policy(args.policy, params.a_max)
        start = time.perf_counter()
        with torch.no_grad():
            rollout = env.rollout(args.steps, policy, break_when_any_done=False)
        elapsed = time.perf_counter() - start
        position = rollout["next", GROUP, "position"]
        pairs = colliding_pairs(position, params.agent_radius)
        line = (
            f"{'shield' if shield else 'no shield':>9}: collision pair-steps "
            f"{int(pairs.sum()):6d}, env-steps with a collision {int((pairs > 0).sum()):5d}"
            f" / {pairs.numel()}, min centre distance "
            f"{float(min_pair_distance(position).min()):.3f} (2r = "
            f"{2 * params.agent_radius:.3f})"
        )
        if shield:
            group = rollout["next", GROUP]
            line += (
                f", intervention rate {float(group['shield_intervened'].float().mean()):.3f}"
                f", infeasible QPs {int(group['shield_infeasible'].sum())}"
            )
        print(f"{line}  [{elapsed:.1f}s]")


if __name__ == "__main__":
    main()
