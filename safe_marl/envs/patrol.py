"""PatrolEnv: the paper's two-patrolmen task as a batched TorchRL multi-agent ``EnvBase``."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from safe_marl.compiling import compiled, dynamic_batch
from safe_marl.components import (
    clip_to_norm,
    component_first,
    from_components,
    norm,
    pairs_first,
    to_components,
)
from safe_marl.envs import patrol_task, physics
from safe_marl.envs.config import PatrolConfig

GROUP = "agents"


class PatrolEnv(EnvBase):
    """Batched patrol task (paper, Section V), data contract in the README ("Data contract").

    ``batch_size = [num_envs]``; per-agent entries live in the ``"agents"`` group. Dynamics are
    the exact zero-order-hold double integrator. Actions longer than ``a_max`` are scaled radially
    onto the ball ``||a|| <= a_max`` (the action spec is the enclosing box, so a uniformly random
    spec sample can exceed the ball); the applied acceleration is recorded in
    ``("agents", "applied_acceleration")``. The wall is rigid and inelastic
    (:func:`~safe_marl.envs.physics.wall_contact`).

    Each step also reports safety diagnostics: per agent the minimal surface gap to any entity or
    wall, violation flags by kind (gap ``<= d_s``) and targets reached so far in the episode
    (check-ins for Patrolman II, waypoints for Patrolman I); at the root ``"collision"`` (some
    agent violates) and ``"violating_pairs"`` (each unordered pair once).

    Args:
        num_envs: number of parallel arenas.
        config: task constants; keyword arguments override its fields, except ``compile``,
            which TorchRL's ``EnvBase`` takes for itself (``EnvBase.compile``): the env's own
            compiled step is ``config=PatrolConfig(compile=True)``.
        device: where every tensor lives.
        seed: seed of the env's own ``torch.Generator``.
    """

    def __init__(
        self,
        num_envs: int = 1,
        config: PatrolConfig | None = None,
        device: torch.device | str = "cpu",
        seed: int | None = None,
        **overrides,
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        base = vars(config).copy() if config is not None else {}
        self.config = cfg = PatrolConfig(**{**base, **overrides})
        super().__init__(batch_size=torch.Size([num_envs]), device=device)
        self.generator = torch.Generator(device=self.device)
        self._set_seed(seed)
        f = dict(device=self.device, dtype=torch.float32)
        n, m, d = cfg.n_agents, cfg.n_obstacles, cfg.dim
        self.checkin_points = torch.tensor(cfg.checkin_points, **f)
        self.is_checkin_agent = torch.zeros(n, dtype=torch.bool, device=self.device)
        self.is_checkin_agent[list(cfg.checkin_agents)] = True
        self.waypoint_agents = [i for i in range(n) if i not in cfg.checkin_agents]
        self.is_noncooperative = torch.zeros(n, dtype=torch.bool, device=self.device)
        self.is_noncooperative[list(cfg.noncooperative_agents)] = True
        fixed = cfg.obstacle_positions if not cfg.random_obstacles else [[0.0] * d] * m
        # batch-innermost in memory (safe_marl.components): the compiled step and the shield
        # then read contiguous [d, n, envs] blocks
        self.obstacle_position = component_first(
            torch.tensor(fixed, **f).reshape(m, d).expand(num_envs, m, d), 2
        )
        self.obstacle_radius = component_first(
            torch.full((num_envs, m), cfg.obstacle_radius, **f), 1
        )
        self.position, self.velocity, self.target = (
            component_first(torch.zeros(num_envs, n, d, **f), 2) for _ in range(3)
        )
        self.checkin_index = torch.zeros(num_envs, n, dtype=torch.long, device=self.device)
        self.targets_reached = torch.zeros(num_envs, n, dtype=torch.long, device=self.device)
        self.step_count = torch.zeros(num_envs, dtype=torch.long, device=self.device)
        self._transition, self._sense = (
            (compiled(transition), compiled(sense)) if cfg.compile else (transition, sense)
        )
        self._make_specs()
        #: TorchRL's multi-agent convention (as VmasEnv and PettingZooWrapper): group -> agents
        self.group_map = {GROUP: [f"agent_{i}" for i in range(cfg.n_agents)]}

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        cfg, B = self.config, self.batch_size
        n, m, d = cfg.n_agents, cfg.n_obstacles, cfg.dim
        obs_dim = 2 * d + d + 1 + (n - 1) * (2 * d + 1) + m * (d + 2)
        f = dict(device=self.device, dtype=torch.float32)
        flag = dict(n=1, device=self.device, dtype=torch.bool)
        agents = Composite(
            observation=Unbounded((*B, n, obs_dim), **f),
            position=Unbounded((*B, n, d), **f),
            velocity=Unbounded((*B, n, d), **f),
            # each agent's current target: Patrolman II's check-in point, Patrolman I's waypoint
            target=Unbounded((*B, n, d), **f),
            applied_acceleration=Unbounded((*B, n, d), **f),
            min_gap=Unbounded((*B, n, 1), **f),
            violation_agent=Binary(shape=(*B, n, 1), **flag),
            violation_obstacle=Binary(shape=(*B, n, 1), **flag),
            violation_wall=Binary(shape=(*B, n, 1), **flag),
            targets_reached=Unbounded((*B, n, 1), device=self.device, dtype=torch.long),
            # the step's eqs. 19-20 reward without the optional progress shaping (0 at reset)
            task_reward=Unbounded((*B, n, 1), **f),
            # scripted agents that ignore their actions (PatrolConfig.noncooperative_agents)
            noncooperative=Binary(shape=(*B, n, 1), **flag),
            shape=(*B, n),
        )
        obstacles = Composite(
            position=Unbounded((*B, m, d), **f), radius=Unbounded((*B, m), **f), shape=(*B, m)
        )
        self.observation_spec = Composite(
            {
                GROUP: agents,
                "obstacles": obstacles,
                "collision": Binary(shape=(*B, 1), **flag),
                "violating_pairs": Unbounded((*B, 1), device=self.device, dtype=torch.long),
            },
            shape=B,
        )
        self.action_spec = Composite(
            {
                GROUP: Composite(
                    action=Bounded(-cfg.a_max, cfg.a_max, (*B, n, d), **f), shape=(*B, n)
                )
            },
            shape=B,
        )
        self.reward_spec = Composite(
            {GROUP: Composite(reward=Unbounded((*B, n, 1), **f), shape=(*B, n))}, shape=B
        )
        done = {k: Binary(shape=(*B, 1), **flag) for k in ("done", "terminated", "truncated")}
        agent_done = {
            k: Binary(shape=(*B, n, 1), **flag) for k in ("done", "terminated", "truncated")
        }
        self.done_spec = Composite({**done, GROUP: Composite(agent_done, shape=(*B, n))}, shape=B)

    def to(self, device: torch.device | str) -> PatrolEnv:
        """Refused for another device: the env's state and its random generator live on the
        device it was made on; make ``PatrolEnv(..., device=...)`` there instead."""
        if torch.device(device) != torch.device(self.device):
            raise ValueError(
                f"PatrolEnv keeps its state on {self.device}: create it with device={device!r} "
                "instead of moving it"
            )
        return self

    # ------------------------------------------------------------------ rendering
    def render(self, pixels: int = 256) -> torch.Tensor:
        """Every env's arena, agents and targets as ``[*B, pixels, pixels, 3]`` ``uint8``
        frames (``safe_marl.envs.drawing``), for TorchRL's ``PixelRenderTransform`` and
        ``VideoRecorder``."""
        from safe_marl.envs.drawing import rgb_frame  # matplotlib only when rendering

        state = [
            x.reshape(-1, *x.shape[len(self.batch_size) :]).cpu()
            for x in (self.obstacle_position, self.obstacle_radius, self.position, self.target)
        ]
        frames = [
            rgb_frame(self.config, *(x[e].tolist() for x in state), pixels=pixels)
            for e in range(len(state[0]))
        ]
        return torch.from_numpy(np.stack(frames)).reshape(*self.batch_size, pixels, pixels, 3)

    # ------------------------------------------------------------------ seeding
    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            self.generator.seed()  # fresh entropy; never touches torch's global generator
        else:
            self.generator.manual_seed(int(seed) % 2**63)

    # ------------------------------------------------------------------ reset
    def _reset_mask(self, tensordict: TensorDictBase | None) -> torch.Tensor:
        all_envs = torch.ones(self.batch_size, dtype=torch.bool, device=self.device)
        if tensordict is None:
            return all_envs
        root = tensordict.get("_reset", None)
        if root is not None:
            return root.reshape(self.batch_size)
        group = tensordict.get((GROUP, "_reset"), None)
        if group is not None:
            return group.reshape(*self.batch_size, -1).any(-1)
        return all_envs

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        cfg = self.config
        mask = self._reset_mask(tensordict)
        count = int(mask.sum())
        if count:
            clearance = cfg.d_s + cfg.start_clearance
            if cfg.random_obstacles:
                # gap > clearance + r to check-in discs (radius d_c): an agent within d_c of a
                # check-in point clears every obstacle by > clearance. (+2r jammed 6 obstacles.)
                checkin_blockers = self.checkin_points.expand(count, *self.checkin_points.shape)
                self.obstacle_position[mask] = patrol_task.sample_clear_points(
                    self.generator,
                    count,
                    cfg.n_obstacles,
                    cfg.obstacle_radius,
                    clearance + cfg.agent_radius,
                    cfg.spawn,
                    checkin_blockers,
                    torch.full(checkin_blockers.shape[:-1], cfg.d_c, device=self.device),
                )
            obstacles_p, obstacles_r = self.obstacle_position[mask], self.obstacle_radius[mask]
            self.position[mask] = patrol_task.sample_clear_points(
                self.generator,
                count,
                cfg.n_agents,
                cfg.agent_radius,
                clearance,
                cfg.spawn,
                obstacles_p,
                obstacles_r,
            )
            self.velocity[mask] = 0.0
            self.checkin_index[mask] = 0
            self.targets_reached[mask] = 0
            self.step_count[mask] = 0
            self.target[mask] = self._new_targets(mask, obstacles_p, obstacles_r)
        zeros = torch.zeros_like(self.velocity)
        out = self._observe(zeros)
        false = torch.zeros((*self.batch_size, 1), dtype=torch.bool, device=self.device)
        out.update({"done": false, "terminated": false, "truncated": false})
        agent_false = false.unsqueeze(-2).expand(*self.batch_size, self.config.n_agents, 1)
        for k in ("done", "terminated", "truncated"):
            out.set((GROUP, k), agent_false.clone())
        return out

    def _new_targets(
        self, mask: torch.Tensor, obstacles_p: torch.Tensor, obstacles_r: torch.Tensor
    ) -> torch.Tensor:
        """Current check-in point for Patrolman II, a fresh random waypoint for Patrolman I."""
        cfg = self.config
        targets = self.checkin_points[self.checkin_index[mask] % len(self.checkin_points)]
        if self.waypoint_agents:  # only they are sampled: half the work with one of each
            targets[:, self.waypoint_agents] = patrol_task.sample_clear_points(
                self.generator,
                len(targets),
                len(self.waypoint_agents),
                cfg.d_c,
                cfg.agent_radius + cfg.d_s,
                cfg.spawn - cfg.agent_radius,
                obstacles_p,
                obstacles_r,
            )
        return targets

    # ------------------------------------------------------------------ step
    def _validated_action(self, tensordict: TensorDictBase) -> torch.Tensor:
        key = (GROUP, "action")
        action = tensordict.get(key, None)
        expected = (*self.batch_size, self.config.n_agents, self.config.dim)
        if action is None:
            raise ValueError(f"missing action entry {key}")
        if tuple(action.shape) != expected:
            raise ValueError(f"action {key} has shape {tuple(action.shape)}, expected {expected}")
        if not torch.isfinite(action).all():
            raise ValueError(f"action {key} contains NaN or inf")
        if not action.is_floating_point():
            raise TypeError(f"action {key} must be a float tensor, got {action.dtype}")
        # onto the bound in the action's own precision: a huge float64 action is inf in float32
        return clip_to_norm(action, self.config.a_max).to(self.position.dtype)

    def _batched_state(self) -> tuple[torch.Tensor, ...]:
        """The state tensors whose first dimension is the env batch."""
        return (
            self.position,
            self.velocity,
            self.target,
            self.obstacle_position,
            self.obstacle_radius,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        cfg = self.config
        scripted = self._scripted_acceleration() if cfg.noncooperative_agents else None
        action = self._validated_action(tensordict)
        if cfg.compile:
            dynamic_batch((*self._batched_state(), action, scripted))
        step = self._transition(
            cfg,
            self.position,
            self.velocity,
            self.target,
            action,
            scripted,
            self.is_noncooperative,
            self.obstacle_position,
            self.obstacle_radius,
            self.is_checkin_agent,
        )
        self.position, self.velocity = step.position, step.velocity
        self.step_count += 1
        self._advance_targets(step.distance, step.checked_in)

        out = self._observe(step.acceleration, step.gaps, step.task_reward)
        out.set((GROUP, "reward"), step.reward.unsqueeze(-1))
        truncated = (self.step_count >= cfg.max_steps).unsqueeze(-1)
        terminated = torch.zeros_like(truncated)
        out.update({"done": truncated, "terminated": terminated, "truncated": truncated})
        expand = (*self.batch_size, cfg.n_agents, 1)
        out.set((GROUP, "done"), truncated.unsqueeze(-1).expand(expand).clone())
        out.set((GROUP, "terminated"), terminated.unsqueeze(-1).expand(expand).clone())
        out.set((GROUP, "truncated"), truncated.unsqueeze(-1).expand(expand).clone())
        return out

    def _scripted_acceleration(self) -> torch.Tensor:
        """What the non-cooperative agents do instead of their actions."""
        cfg = self.config
        if cfg.noncooperative_policy == "pursuer":
            return patrol_task.pursuit_acceleration(
                self.position, self.velocity, self.is_noncooperative, cfg.noncooperative_a_max
            )
        return patrol_task.random_acceleration(
            self.generator,
            self.position.shape,
            cfg.noncooperative_a_max,
            self.position.dtype,
            self.device,
        )

    def _advance_targets(self, distance: torch.Tensor, checked_in: torch.Tensor) -> None:
        waypoint_reached = ~self.is_checkin_agent & (distance <= self.config.d_c)
        reached = checked_in | waypoint_reached
        self.targets_reached += reached
        self.checkin_index += checked_in
        envs = reached.any(-1)
        if envs.any():
            fresh = self._new_targets(
                envs, self.obstacle_position[envs], self.obstacle_radius[envs]
            )
            keep = ~reached[envs].unsqueeze(-1)
            self.target[envs] = torch.where(keep, self.target[envs], fresh)

    # ------------------------------------------------------------------ observation
    def _observe(
        self,
        acceleration: torch.Tensor,
        gaps: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
        task_reward: torch.Tensor | None = None,
    ) -> TensorDictBase:
        cfg = self.config
        if gaps is None:
            gaps = arena_gaps(cfg, self.position, self.obstacle_position, self.obstacle_radius)
        if cfg.compile:
            dynamic_batch((*self._batched_state(), *gaps))
        observation, min_gap, hit_agent, hit_obstacle, hit_wall, pairs = self._sense(
            cfg,
            self.position,
            self.velocity,
            self.target,
            self.is_checkin_agent,
            self.obstacle_position,
            self.obstacle_radius,
            gaps,
        )
        B, n, m = self.batch_size, cfg.n_agents, cfg.n_obstacles
        agents = TensorDict(
            observation=observation,
            position=self.position.clone(),
            velocity=self.velocity.clone(),
            target=self.target.clone(),
            applied_acceleration=acceleration,
            min_gap=min_gap,
            violation_agent=hit_agent.unsqueeze(-1),
            violation_obstacle=hit_obstacle.unsqueeze(-1),
            violation_wall=hit_wall.unsqueeze(-1),
            targets_reached=self.targets_reached.unsqueeze(-1).clone(),
            task_reward=(
                task_reward.unsqueeze(-1)
                if task_reward is not None
                else self.position.new_zeros(*B, n, 1)
            ),
            noncooperative=self.is_noncooperative.view(1, n, 1).expand(*B, n, 1).clone(),
            batch_size=(*B, n),
            device=self.device,
        )
        obstacles = TensorDict(
            position=self.obstacle_position.clone(),
            radius=self.obstacle_radius.clone(),
            batch_size=(*B, m),
            device=self.device,
        )
        return TensorDict(
            {
                GROUP: agents,
                "obstacles": obstacles,
                "collision": (hit_agent | hit_obstacle | hit_wall).any(-1, keepdim=True),
                "violating_pairs": pairs.unsqueeze(-1),
            },
            batch_size=B,
            device=self.device,
        )


# The step's arithmetic as pure functions (``PatrolConfig.compile`` runs them through
# ``torch.compile``); the env above keeps the state, the sampling and the TensorDicts.


def arena_gaps(
    cfg: PatrolConfig,
    position: torch.Tensor,
    obstacle_position: torch.Tensor,
    obstacle_radius: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Surface gaps of every agent to the other agents, the obstacles and the walls."""
    return (
        physics.agent_agent_gaps(position, cfg.agent_radius),
        physics.agent_obstacle_gaps(position, cfg.agent_radius, obstacle_position, obstacle_radius),
        physics.wall_gaps(position, cfg.agent_radius, cfg.arena_half_size),
    )


class Transition(NamedTuple):
    """What :func:`transition` returns (a NamedTuple: ``torch.compile`` returns it as is)."""

    position: torch.Tensor  #: ``[*B, n, d]``, batch-innermost
    velocity: torch.Tensor
    acceleration: torch.Tensor  #: the applied one
    gaps: tuple[torch.Tensor, torch.Tensor, torch.Tensor]  #: to agents, obstacles, walls
    distance: torch.Tensor  #: ``[*B, n]`` to each agent's target
    checked_in: torch.Tensor  #: ``[*B, n]`` bool
    task_reward: torch.Tensor  #: eqs. 19-20
    reward: torch.Tensor  #: with the progress shaping


def transition(
    cfg: PatrolConfig,
    position: torch.Tensor,
    velocity: torch.Tensor,
    target: torch.Tensor,
    action: torch.Tensor,
    scripted: torch.Tensor | None,
    is_noncooperative: torch.Tensor,
    obstacle_position: torch.Tensor,
    obstacle_radius: torch.Tensor,
    is_checkin_agent: torch.Tensor,
) -> Transition:
    """One step of the arena (eqs. 12-13) and its reward (eqs. 19-20, plus the progress
    shaping). The actions are scaled onto the ball, the non-cooperative agents' replaced by their
    ``scripted`` accelerations."""
    acceleration = clip_to_norm(action, cfg.a_max)
    if scripted is not None:
        acceleration = torch.where(is_noncooperative.unsqueeze(-1), scripted, acceleration)
    distance_before = _distances(position, target)
    p, v = physics.double_integrator_step(position, velocity, acceleration, cfg.dt)
    p, v = physics.wall_contact(p, v, cfg.arena_half_size, cfg.agent_radius)
    if cfg.v_max is not None:
        v = clip_to_norm(v, cfg.v_max)
    # the state leaves batch-innermost, as the env keeps it (see PatrolEnv)
    p, v = component_first(p, 2), component_first(v, 2)
    gaps = arena_gaps(cfg, p, obstacle_position, obstacle_radius)
    distance = _distances(p, target)
    checked_in = is_checkin_agent & (distance <= cfg.d_c)
    entity_gaps = from_components(torch.cat([to_components(g, 2) for g in gaps[:2]]), 2)
    task_reward = patrol_task.patrol_reward(
        entity_gaps,
        entity_gaps <= cfg.sensing_radius,
        checked_in,
        cfg.d_s,
        cfg.reward_collision,
        cfg.reward_safe,
        cfg.reward_checkin,
    )
    reward = task_reward + patrol_task.progress_reward(
        distance_before, distance, cfg.reward_progress
    )
    return Transition(p, v, acceleration, gaps, distance, checked_in, task_reward, reward)


def _distances(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """``||x_i - y_i||`` ``[*B, n]`` of ``[*B, n, d]`` points, component-first."""
    return from_components(norm(to_components(x - y, 2)), 1)


def sense(
    cfg: PatrolConfig,
    position: torch.Tensor,
    velocity: torch.Tensor,
    target: torch.Tensor,
    is_checkin_agent: torch.Tensor,
    obstacle_position: torch.Tensor,
    obstacle_radius: torch.Tensor,
    gaps: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
) -> tuple:
    """Each agent's local observation, its minimal gap, its violation flags by kind and the
    number of violating pairs per env."""
    gap_agents, gap_obstacles, gap_walls = gaps
    hit_agent, hit_obstacle, hit_wall, pairs = physics.violations(
        gap_agents, gap_obstacles, gap_walls, cfg.d_s
    )
    observation = patrol_task.local_observation(
        position,
        velocity,
        target,
        is_checkin_agent,
        obstacle_position,
        obstacle_radius,
        gap_agents,
        gap_obstacles,
        cfg.sensing_radius,
    )
    min_gap = torch.cat([pairs_first(g) for g in gaps], 1).amin(1)  # [n, *B]
    return (
        observation,
        from_components(min_gap, 1).unsqueeze(-1),
        hit_agent,
        hit_obstacle,
        hit_wall,
        pairs,
    )
