"""CBFShield on a small custom TorchRL env with its own key names.

Four robots in a square room (``("robots", "pos")``, ``("robots", "vel")``, acceleration actions
at ``("robots", "action")``), every robot driven at full thrust toward the room's centre. Prints
the collision counts with and without the shield::

    python examples/custom_env_shield.py
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase, TransformedEnv

from safe_marl.safety import CBFSafetyFilter, CBFShield

N, RADIUS, HALF, DT, A_MAX, D_S = 4, 0.05, 1.0, 0.1, 1.0, 0.05


class Robots(EnvBase):
    """``N`` double-integrator robots in ``[-HALF, HALF]^2``, batched over ``num_envs``."""

    def __init__(self, num_envs: int, seed: int = 0) -> None:
        super().__init__(batch_size=(num_envs,))
        self.generator = torch.Generator().manual_seed(seed)
        robots = dict(shape=(num_envs, N))
        self.observation_spec = Composite(
            robots=Composite(
                pos=Unbounded((num_envs, N, 2)), vel=Unbounded((num_envs, N, 2)), **robots
            ),
            shape=(num_envs,),
        )
        self.action_spec = Composite(
            robots=Composite(action=Bounded(-A_MAX, A_MAX, (num_envs, N, 2)), **robots),
            shape=(num_envs,),
        )
        self.reward_spec = Composite(reward=Unbounded((num_envs, 1)), shape=(num_envs,))

    def _state(self) -> TensorDict:
        return TensorDict(
            robots=TensorDict(
                pos=self.pos.clone(), vel=self.vel.clone(), batch_size=(*self.batch_size, N)
            ),
            batch_size=self.batch_size,
        )

    def _reset(self, tensordict=None, **kwargs) -> TensorDict:
        # on a ring, at rest
        angle = torch.arange(N) * 2 * torch.pi / N + torch.rand(
            *self.batch_size, 1, generator=self.generator
        )
        self.pos = 0.6 * torch.stack([angle.cos(), angle.sin()], -1)
        self.vel = torch.zeros_like(self.pos)
        return self._state()

    def _step(self, tensordict: TensorDict) -> TensorDict:
        a = tensordict["robots", "action"]
        a = a / (a.norm(dim=-1, keepdim=True) / A_MAX).clamp_min(1)
        self.pos = (self.pos + self.vel * DT + a * DT**2 / 2).clamp(-HALF + RADIUS, HALF - RADIUS)
        self.vel = self.vel + a * DT
        out = self._state()
        out.set("reward", torch.zeros(*self.batch_size, 1))
        out.set("done", torch.zeros(*self.batch_size, 1, dtype=torch.bool))
        return out

    def _set_seed(self, seed: int | None) -> None:
        self.generator.manual_seed(seed or 0)


def to_the_centre(td: TensorDict) -> TensorDict:
    """Full thrust toward the room's centre: the robots meet there without a shield."""
    p = td["robots", "pos"]
    return td.set(("robots", "action"), -A_MAX * p / p.norm(dim=-1, keepdim=True).clamp_min(1e-9))


def collisions(env: EnvBase, steps: int = 60) -> int:
    """Robot-pair steps closer than ``D_S`` (surface to surface)."""
    p = env.rollout(steps, to_the_centre)["next", "robots", "pos"]
    gap = (p.unsqueeze(-2) - p.unsqueeze(-3)).norm(dim=-1) - 2 * RADIUS
    return int((gap <= D_S).sum() - gap.shape[:-2].numel() * N) // 2  # without the diagonal


def shielded(num_envs: int) -> TransformedEnv:
    safety = CBFSafetyFilter.for_env(
        dt=DT, a_max=A_MAX, agent_radius=RADIUS, d_s=D_S, arena_half_size=HALF
    )
    return TransformedEnv(
        Robots(num_envs),
        CBFShield(
            safety,
            action_key=("robots", "action"),
            position_key=("robots", "pos"),
            velocity_key=("robots", "vel"),
            obstacle_position_key=None,
        ),
    )


def main(num_envs: int = 64) -> tuple[int, int]:
    counts = collisions(Robots(num_envs)), collisions(shielded(num_envs))
    print(f"colliding robot-pair steps: unshielded {counts[0]}, shielded {counts[1]}")
    return counts


if __name__ == "__main__":
    main()
