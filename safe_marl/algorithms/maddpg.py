"""MADDPG (and independent DDPG) from TorchRL parts, as in TorchRL's
``sota-implementations/multiagent/maddpg_iddpg.py``: decentralised ``MultiAgentMLP`` actors,
a centralised ``MultiAgentMLP`` critic, ``DDPGLoss`` with target networks and TD(0).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.envs import EnvBase
from torchrl.modules import (
    AdditiveGaussianModule,
    MultiAgentMLP,
    ProbabilisticActor,
    TanhDelta,
    ValueOperator,
)
from torchrl.objectives import DDPGLoss, SoftUpdate, ValueEstimators

from safe_marl.checks import require_finite

GROUP = "agents"


@dataclass
class MADDPGConfig:
    """Defaults from openai/maddpg (lr 1e-2, gamma 0.95, batch 1024, 2 x 64 units, tau 0.01),
    adapted to vectorized collection: lr 1e-3 (many updates per collected batch), and an
    annealed Gaussian exploration noise as in TorchRL's MADDPG example."""

    centralised_critic: bool = True  # false: independent DDPG
    share_parameters: bool = False  # one parameter set per agent (MADDPG)
    hidden: int = 64  # openai/maddpg: 2 layers of 64 units
    depth: int = 2
    lr: float = 1e-3  # openai/maddpg: 1e-2 at one update per 100 steps
    gamma: float = 0.95  # openai/maddpg
    tau: float = 0.01  # openai/maddpg soft target update
    batch_size: int = 1024  # openai/maddpg
    buffer_size: int = 1_000_000  # openai/maddpg
    updates_per_batch: int = 50  # gradient steps per collected batch of episodes
    max_grad_norm: float = 0.5  # openai/maddpg clips at 0.5
    #: rewards are multiplied by this before the loss: the patrol task pays ~200 per agent-step,
    #: and TD targets of ~4,000 under a gradient clip of 0.5 barely move the networks
    reward_scale: float = 0.01
    sigma_init: float = 0.9  # TorchRL MADDPG example: annealed Gaussian noise
    sigma_end: float = 0.1
    anneal_frames: int = 200_000

    def __post_init__(self) -> None:
        require_finite(self)
        for name in ("lr", "gamma", "tau", "max_grad_norm", "sigma_init", "reward_scale"):
            if not getattr(self, name) > 0:
                raise ValueError(f"algorithm.{name} must be > 0, got {getattr(self, name)}")
        if not self.gamma < 1 or not self.tau <= 1:
            raise ValueError("algorithm.gamma must be < 1 and algorithm.tau <= 1")
        for name in (
            "hidden",
            "depth",
            "batch_size",
            "buffer_size",
            "updates_per_batch",
            "anneal_frames",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"algorithm.{name} must be >= 1, got {getattr(self, name)}")


@dataclass
class MADDPG:
    """What the training loop needs: the deterministic policy, the exploring policy, the loss,
    the target updater and the optimiser."""

    policy: ProbabilisticActor
    explore: TensorDictSequential
    loss: DDPGLoss
    target_updater: SoftUpdate
    optimiser: torch.optim.Optimizer


def make_maddpg(env: EnvBase, cfg: MADDPGConfig, safety_module: nn.Module | None = None) -> MADDPG:
    """Assemble MADDPG for ``env`` (its ``"agents"`` group, README "Data contract").

    Args:
        safety_module: if given (a :func:`~safe_marl.safety.make_safety_module`), the *loss*
            differentiates through it: the critic sees, and the actor's gradient flows through,
            the safe action ``safety(policy(obs))``.
    """
    action_spec = env.full_action_spec_unbatched[GROUP, "action"]
    n_agents, act_dim = action_spec.shape
    obs_dim = env.full_observation_spec_unbatched[GROUP, "observation"].shape[-1]
    device = env.device

    actor_net = MultiAgentMLP(
        n_agent_inputs=obs_dim,
        n_agent_outputs=act_dim,
        n_agents=n_agents,
        centralised=False,
        share_params=cfg.share_parameters,
        device=device,
        depth=cfg.depth,
        num_cells=cfg.hidden,
        activation_class=nn.Tanh,
    )
    policy = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=[(GROUP, "observation")], out_keys=[(GROUP, "param")]),
        spec=action_spec,
        in_keys=[(GROUP, "param")],
        out_keys=[(GROUP, "action")],
        distribution_class=TanhDelta,
        distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high},
        return_log_prob=False,
    )
    explore = TensorDictSequential(
        policy,
        AdditiveGaussianModule(
            spec=action_spec,
            sigma_init=cfg.sigma_init,
            sigma_end=cfg.sigma_end,
            annealing_num_steps=cfg.anneal_frames,
            action_key=(GROUP, "action"),
            device=device,
        ),
    )
    critic_net = MultiAgentMLP(
        n_agent_inputs=obs_dim + act_dim,
        n_agent_outputs=1,
        n_agents=n_agents,
        centralised=cfg.centralised_critic,
        share_params=cfg.share_parameters,
        device=device,
        depth=cfg.depth,
        num_cells=cfg.hidden,
        activation_class=nn.Tanh,
    )
    critic = ValueOperator(
        critic_net,
        in_keys=[(GROUP, "observation"), (GROUP, "action")],
        out_keys=[(GROUP, "state_action_value")],
    )
    loss_actor = policy if safety_module is None else TensorDictSequential(policy, safety_module)
    loss = DDPGLoss(
        actor_network=loss_actor, value_network=critic, delay_value=True, loss_function="l2"
    )
    loss.set_keys(
        state_action_value=(GROUP, "state_action_value"),
        reward=(GROUP, "reward"),
        done=(GROUP, "done"),
        terminated=(GROUP, "terminated"),
    )
    loss.make_value_estimator(ValueEstimators.TD0, gamma=cfg.gamma)
    target_updater = SoftUpdate(loss, tau=cfg.tau)
    optimiser = torch.optim.Adam(loss.parameters(), cfg.lr)
    return MADDPG(policy, explore, loss, target_updater, optimiser)
