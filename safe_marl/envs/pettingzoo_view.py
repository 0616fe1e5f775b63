"""PatrolParallelEnv: a PettingZoo ``ParallelEnv`` view over the batched :class:`PatrolEnv`.

The view owns one ``PatrolEnv(num_envs=1)`` and only converts between per-agent numpy / python
values and the env's tensordicts, so both share the exact same dynamics, rewards and seeding.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv
from tensordict import TensorDict

from safe_marl.envs.config import PatrolConfig
from safe_marl.envs.drawing import rgb_frame
from safe_marl.envs.patrol import GROUP, PatrolEnv

AGENT_PREFIX = "patrolman"
#: per-agent entries of the env's tensordict copied into every agent's info dict
INFO_KEYS = (
    "min_gap",
    "violation_agent",
    "violation_obstacle",
    "violation_wall",
    "targets_reached",
)


class PatrolParallelEnv(ParallelEnv):
    """The patrol task through PettingZoo's parallel API (numpy in, numpy out).

    Agents are named ``"patrolman_0"``, ``"patrolman_1"``, ... in the order of the batched env's
    ``"agents"`` group. Observations are ``float32`` vectors, actions ``float32`` accelerations in
    the box ``[-a_max, a_max]^d`` (longer ones are scaled onto the ball ``||a|| <= a_max`` by the
    underlying env). Episodes end by truncation after ``max_steps`` steps; the task never
    terminates. Every agent's info dict carries its safety diagnostics: ``min_gap`` (float),
    ``violation_agent`` / ``violation_obstacle`` / ``violation_wall`` (bool) and
    ``targets_reached`` (int, this episode).

    Args:
        config: task constants; keyword ``overrides`` replace its fields (as in
            :class:`PatrolEnv`, which also accepts ``device`` and ``seed`` here).
        render_mode: ``None`` or ``"rgb_array"``.
    """

    metadata = {"name": "patrol_v0", "render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        config: PatrolConfig | None = None,
        render_mode: str | None = None,
        **overrides: Any,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"unknown render_mode {render_mode!r}; expected None or one of "
                f"{self.metadata['render_modes']}"
            )
        self.render_mode = render_mode
        self._env = PatrolEnv(num_envs=1, config=config, **overrides)
        self.config = cfg = self._env.config
        self.possible_agents = [f"{AGENT_PREFIX}_{i}" for i in range(cfg.n_agents)]
        self.agents: list[str] = []
        obs_dim = self._env.observation_spec[GROUP, "observation"].shape[-1]
        self._observation_spaces = {
            a: spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32) for a in self.possible_agents
        }
        self._action_spaces = {
            a: spaces.Box(-cfg.a_max, cfg.a_max, (cfg.dim,), np.float32)
            for a in self.possible_agents
        }
        self._was_reset = False

    # ------------------------------------------------------------------ spaces
    def observation_space(self, agent: str) -> spaces.Box:
        """The (cached, unbounded ``float32``) observation space of ``agent``."""
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        """The (cached) action space of ``agent``: the box ``[-a_max, a_max]^d``."""
        return self._action_spaces[agent]

    # ------------------------------------------------------------------ API
    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        """Start a new episode; with ``seed`` the env's generator is reseeded first.

        ``options`` is accepted for API compatibility and ignored.
        """
        if seed is not None:
            self._env.set_seed(int(seed))
        td = self._env.reset()
        self.agents = list(self.possible_agents)
        self._was_reset = True
        return self._observations(td), self._infos(td)

    def step(
        self, actions: dict[str, np.ndarray]
    ) -> tuple[
        dict[str, np.ndarray],
        dict[str, float],
        dict[str, bool],
        dict[str, bool],
        dict[str, dict[str, Any]],
    ]:
        """Step every live agent with its action; returns obs, rewards, terms, truncs, infos."""
        if not self.agents:
            raise RuntimeError("the episode is over (or never started): call reset() first")
        missing = [a for a in self.agents if a not in actions]
        extra = [a for a in actions if a not in self.agents]
        if missing or extra:
            raise ValueError(
                f"actions must have exactly one entry per live agent; missing "
                f"{missing}, unexpected {extra}"
            )
        action = torch.stack([self._to_tensor(agent, actions[agent]) for agent in self.agents])
        td = TensorDict(
            {GROUP: {"action": action.unsqueeze(0)}}, batch_size=[1], device=self._env.device
        )
        out = self._env.step(td)["next"]
        rewards = out[GROUP, "reward"][0, :, 0].tolist()
        terminated = out[GROUP, "terminated"][0, :, 0].tolist()
        truncated = out[GROUP, "truncated"][0, :, 0].tolist()
        agents = self.agents
        result = (
            self._observations(out),
            {a: float(r) for a, r in zip(agents, rewards, strict=True)},
            {a: bool(t) for a, t in zip(agents, terminated, strict=True)},
            {a: bool(t) for a, t in zip(agents, truncated, strict=True)},
            self._infos(out),
        )
        if any(terminated) or any(truncated):
            self.agents = []
        return result

    def render(self) -> np.ndarray | None:
        """Draw the arena as an ``HxWx3`` ``uint8`` image (``render_mode="rgb_array"``).

        Shows the wall, obstacles with their dashed safe-distance ring (radius ``+ d_s``), the
        numbered check-in points, agents in distinct colours and each agent's current target
        (a cross of the agent's colour, joined to it by a dotted line).
        """
        if self.render_mode is None:
            gymnasium.logger.warn(
                "render() called without a render_mode; pass "
                "render_mode='rgb_array' to the constructor"
            )
            return None
        if not self._was_reset:
            raise RuntimeError("call reset() before render()")
        return self._draw()

    def close(self) -> None:
        """Release the underlying env."""
        self._env.close(raise_if_closed=False)

    # ------------------------------------------------------------------ helpers
    def _to_tensor(self, agent: str, value: Any) -> torch.Tensor:
        array = np.asarray(value, dtype=np.float32)
        expected = self.action_space(agent).shape
        if array.shape != expected:
            raise ValueError(f"action of {agent} has shape {array.shape}, expected {expected}")
        return torch.as_tensor(array, device=self._env.device)

    def _observations(self, td: TensorDict) -> dict[str, np.ndarray]:
        obs = td[GROUP, "observation"][0].detach().cpu().numpy().astype(np.float32, copy=False)
        return {a: obs[i].copy() for i, a in enumerate(self.possible_agents) if a in self.agents}

    def _infos(self, td: TensorDict) -> dict[str, dict[str, Any]]:
        columns = {k: td[GROUP, k][0, :, 0].tolist() for k in INFO_KEYS}
        infos = {}
        for i, agent in enumerate(self.possible_agents):
            if agent in self.agents:
                infos[agent] = {
                    "min_gap": float(columns["min_gap"][i]),
                    "violation_agent": bool(columns["violation_agent"][i]),
                    "violation_obstacle": bool(columns["violation_obstacle"][i]),
                    "violation_wall": bool(columns["violation_wall"][i]),
                    "targets_reached": int(columns["targets_reached"][i]),
                }
        return infos

    def _draw(self) -> np.ndarray:
        env = self._env
        return rgb_frame(
            self.config,
            env.obstacle_position[0].tolist(),
            env.obstacle_radius[0].tolist(),
            env.position[0].tolist(),
            env.target[0].tolist(),
            pixels=400,
        )
