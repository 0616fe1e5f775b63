"""The yardstick of the update benchmark: the MADDPG update of ``safe_marl.algorithms.maddpg``
written in plain PyTorch, on the same networks (per-agent MLPs as batched matrix
products, a centralised critic per agent, target actor and critic), the same TD(0) target,
losses, joint gradient clip, Adam and soft target update, sampling from plain tensors; with a
:class:`~safe_marl.algorithms.maddpg.ProjectionLoss`, its term on the same solver."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from safe_marl.algorithms.maddpg import MADDPGConfig, ProjectionLoss, projection_distance


def _layers(n_agents: int, sizes: list[int]) -> list[Tensor]:
    out = []
    for fan_in, fan_out in zip(sizes[:-1], sizes[1:], strict=True):
        bound = fan_in**-0.5
        out.append(torch.empty(n_agents, fan_in, fan_out).uniform_(-bound, bound).requires_grad_())
        out.append(torch.empty(n_agents, 1, fan_out).uniform_(-bound, bound).requires_grad_())
    return out


def _mlp(layers: list[Tensor], x: Tensor, activation: Callable[[Tensor], Tensor]) -> Tensor:
    """``x [n_agents, B, in]`` through each agent's layers."""
    for i in range(0, len(layers), 2):
        x = torch.baddbmm(layers[i + 1], x, layers[i])
        if i < len(layers) - 2:
            x = activation(x)
    return x


class PlainMADDPG:
    """MADDPG on ``[B, n_agents, ...]`` transitions kept as plain tensors; with ``projection``,
    they carry their safe sets' rows (``"A"``, ``"b"``, ``"weight"``)."""

    def __init__(
        self,
        n_agents: int,
        obs_dim: int,
        act_dim: int,
        a_max: float,
        cfg: MADDPGConfig,
        transitions: dict[str, Tensor],
        projection: ProjectionLoss | None = None,
    ) -> None:
        hidden = [cfg.hidden] * cfg.depth
        self.n, self.a_max, self.cfg = n_agents, a_max, cfg
        self.activation = {"relu": torch.relu, "tanh": torch.tanh}[cfg.activation]
        self.actor = _layers(n_agents, [obs_dim, *hidden, act_dim])
        self.critic = _layers(n_agents, [n_agents * (obs_dim + act_dim), *hidden, 1])
        self.target_actor = [p.detach().clone() for p in self.actor]
        self.target_critic = [p.detach().clone() for p in self.critic]
        self.parameters = self.actor + self.critic
        self.optimiser = torch.optim.Adam(self.parameters, cfg.lr)
        self.data, self.projection = transitions, projection

    def _policy(self, layers: list[Tensor], obs: Tensor) -> Tensor:
        return self.a_max * torch.tanh(
            _mlp(layers, obs.transpose(0, 1), self.activation)
        ).transpose(0, 1)

    def _q(self, layers: list[Tensor], obs: Tensor, action: Tensor) -> Tensor:
        joint = torch.cat([obs, action], -1).flatten(1)
        return _mlp(layers, joint.expand(self.n, *joint.shape), self.activation).transpose(0, 1)

    def update(self) -> None:
        d, cfg = self.data, self.cfg
        i = torch.randint(len(d["obs"]), (cfg.batch_size,))
        obs, action, next_obs = d["obs"][i], d["action"][i], d["next_obs"][i]
        with torch.no_grad():
            next_q = self._q(
                self.target_critic, next_obs, self._policy(self.target_actor, next_obs)
            )
            target = d["reward"][i] + cfg.gamma * (~d["terminated"][i]) * next_q
        loss_value = (self._q(self.critic, obs, action) - target).pow(2).mean()
        critic = [p.detach() for p in self.critic]
        policy_action = self._policy(self.actor, obs)
        loss_actor = -self._q(critic, obs, policy_action).mean()
        if self.projection is not None:  # the project's term: the QP compiled, as training has it
            first, u = i[: self.projection.samples], policy_action[: self.projection.samples]
            projected = self.projection.project(
                u, d["A"][first], d["b"][first], d["weight"][first], compile=True
            )
            loss_actor = loss_actor + self.projection.weight * projection_distance(u, projected)
        (loss_actor + loss_value).backward()
        torch.nn.utils.clip_grad_norm_(self.parameters, cfg.max_grad_norm)
        self.optimiser.step()
        self.optimiser.zero_grad()
        with torch.no_grad():
            torch._foreach_lerp_(self.target_actor, self.actor, cfg.tau)
            torch._foreach_lerp_(self.target_critic, self.critic, cfg.tau)
