"""Every constant of the patrol task, in one validated dataclass (also the Hydra schema)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum

from safe_marl.checks import choice, require_finite


class NoncooperativePolicy(StrEnum):
    """What the scripted agents do: chase the nearest cooperative agent, or accelerate at
    random."""

    pursuer = "pursuer"
    random = "random"


@dataclass
class PatrolConfig:
    """The patrol task of the paper's Section V.

    Defaults follow the paper where it gives a value (side-2 square wall, 2 agents, 3 obstacles,
    5 check-in points, ``a_max = 1``, ``d_s = 0.075``, ``d_c = 0.05``) and the design notes where it
    does not (``dt = 0.1``, 100-step episodes, a sensing radius covering the whole arena so that
    all 4 other entities are "nearby", which gives the paper's ~40,000 total reward).
    """

    n_agents: int = 2
    #: agents doing Patrolman II's check-in task; the others patrol random waypoints (Patrolman I)
    checkin_agents: list[int] = field(default_factory=lambda: [1])
    n_obstacles: int = 3
    #: fixed obstacle centres, used unless ``random_obstacles`` (then they are drawn per episode)
    obstacle_positions: list[list[float]] = field(
        default_factory=lambda: [[-0.45, 0.3], [0.45, 0.25], [0.0, -0.4]]
    )
    obstacle_radius: float = 0.15
    random_obstacles: bool = False
    #: Patrolman II visits these in order, then starts over
    checkin_points: list[list[float]] = field(
        default_factory=lambda: [
            [-0.75, -0.75],
            [0.75, -0.75],
            [0.75, 0.75],
            [-0.75, 0.75],
            [0.0, 0.05],
        ]
    )
    arena_half_size: float = 1.0
    #: agents, obstacles and waypoints are placed in ``[-s, s]^d`` (default: the whole arena);
    #: a large arena around a small spawn area is open space
    spawn_half_size: float | None = None
    agent_radius: float = 0.05
    a_max: float = 1.0
    #: speed cap (velocities longer than this are scaled down after each step, like VMAS's
    #: ``max_speed``); ``None``: the paper's uncapped double integrator
    v_max: float | None = None
    dt: float = 0.1
    max_steps: int = 100
    d_s: float = 0.075
    d_c: float = 0.05
    sensing_radius: float = 3.0
    reward_collision: float = -50.0
    reward_safe: float = 50.0
    reward_checkin: float = 100.0
    #: progress shaping (not in the paper): this times the distance an agent closed to its
    #: current target in the step is added to its training reward (30 a step at speed 1 against
    #: ~200 from eqs. 19-20, whose check-in bonus alone was too sparse to learn from); 0 gives
    #: eqs. 19-20 alone (``task_reward`` always holds them)
    reward_progress: float = 300.0
    #: extra gap, beyond ``d_s``, of random initial positions and waypoints
    start_clearance: float = 0.05
    #: agents that ignore their actions and follow a scripted policy (beyond the paper):
    #: ``pursuer`` chases the nearest cooperative agent, ``random`` accelerates at random
    noncooperative_agents: list[int] = field(default_factory=list)
    noncooperative_policy: NoncooperativePolicy = NoncooperativePolicy.pursuer
    #: acceleration bound of the non-cooperative agents
    noncooperative_a_max: float = 0.25
    #: run the step's arithmetic through ``torch.compile`` (faster from ~1,000 envs; one
    #: compile of ~20 s on the first step; needs a C++ compiler on CPU)
    compile: bool = False

    def __post_init__(self) -> None:
        self.validate()

    @property
    def spawn(self) -> float:
        """Half size of the placement area."""
        return self.arena_half_size if self.spawn_half_size is None else self.spawn_half_size

    @property
    def dim(self) -> int:
        return len(self.checkin_points[0])

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first impossible setting."""
        require_finite(self)
        positive = (
            "a_max",
            "dt",
            "d_c",
            "sensing_radius",
            "arena_half_size",
            "obstacle_radius",
            "agent_radius",
        )
        for name in positive:
            if not getattr(self, name) > 0 or not math.isfinite(getattr(self, name)):
                raise ValueError(
                    f"PatrolConfig.{name} must be a finite number > 0, got {getattr(self, name)!r}"
                )
        if self.v_max is not None and not 0 < self.v_max < math.inf:
            raise ValueError(
                f"PatrolConfig.v_max must be a finite number > 0 or None, got {self.v_max!r}"
            )
        if (
            self.spawn_half_size is not None
            and not 0 < self.spawn_half_size <= self.arena_half_size
        ):
            raise ValueError(
                f"PatrolConfig.spawn_half_size must be in (0, arena_half_size], "
                f"got {self.spawn_half_size!r}"
            )
        for name in ("d_s", "start_clearance"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"PatrolConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        if not math.isfinite(self.reward_progress):
            raise ValueError(
                f"PatrolConfig.reward_progress must be finite, got {self.reward_progress!r}"
            )
        for name in ("n_agents", "max_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"PatrolConfig.{name} must be >= 1, got {getattr(self, name)!r}")
        if self.n_obstacles < 0:
            raise ValueError(f"PatrolConfig.n_obstacles must be >= 0, got {self.n_obstacles}")
        if any(not 0 <= i < self.n_agents for i in self.checkin_agents):
            raise ValueError(
                f"PatrolConfig.checkin_agents {list(self.checkin_agents)} must index "
                f"agents 0..{self.n_agents - 1}"
            )
        if len(set(self.checkin_agents)) != len(self.checkin_agents):
            raise ValueError(
                f"PatrolConfig.checkin_agents {list(self.checkin_agents)} has duplicates"
            )
        if any(not 0 <= i < self.n_agents for i in self.noncooperative_agents):
            raise ValueError(
                f"PatrolConfig.noncooperative_agents "
                f"{list(self.noncooperative_agents)} must index agents "
                f"0..{self.n_agents - 1}"
            )
        if len(set(self.noncooperative_agents)) >= self.n_agents:
            raise ValueError(
                "PatrolConfig.noncooperative_agents must leave at least one cooperative agent"
            )
        self.noncooperative_policy = choice(
            NoncooperativePolicy, self.noncooperative_policy, "PatrolConfig.noncooperative_policy"
        )
        if not 0 < self.noncooperative_a_max < math.inf:
            raise ValueError(
                f"PatrolConfig.noncooperative_a_max must be a finite number > 0, "
                f"got {self.noncooperative_a_max!r}"
            )
        if not self.checkin_points or len({len(p) for p in self.checkin_points}) != 1:
            raise ValueError(
                "PatrolConfig.checkin_points must be a non-empty list of equal-length points"
            )
        inner = self.arena_half_size - self.agent_radius
        if any(abs(c) > inner for p in self.checkin_points for c in p):
            raise ValueError(
                f"PatrolConfig.checkin_points must lie within +-{inner} (arena minus agent radius)"
            )
        if not self.random_obstacles:
            if len(self.obstacle_positions) != self.n_obstacles:
                raise ValueError(
                    f"PatrolConfig.obstacle_positions has {len(self.obstacle_positions)} entries "
                    f"but n_obstacles={self.n_obstacles}; give one centre per obstacle or set "
                    "random_obstacles=true"
                )
            if any(len(p) != self.dim for p in self.obstacle_positions):
                raise ValueError(f"PatrolConfig.obstacle_positions must be {self.dim}-d points")
            self._validate_layout()
        free_area = (2 * self.spawn) ** self.dim
        disc = math.pi * (self.agent_radius + self.d_s + self.start_clearance) ** 2
        blocked = self.n_obstacles * math.pi * (self.obstacle_radius + self.d_s) ** 2
        if self.n_agents * disc + blocked >= 0.5 * free_area:
            raise ValueError(
                "no room for a collision-free start: n_agents, n_obstacles, the radii and d_s "
                f"cover {(self.n_agents * disc + blocked) / free_area:.0%} of the arena (max 50%)"
            )

    def _validate_layout(self) -> None:
        """The fixed obstacles lie inside the arena, apart, and clear of every check-in point."""
        r, inner = self.obstacle_radius, self.arena_half_size - self.obstacle_radius
        centres = self.obstacle_positions
        for i, c in enumerate(centres):
            if any(abs(x) > inner for x in c):
                raise ValueError(
                    f"PatrolConfig.obstacle_positions[{i}] = {c} puts the obstacle "
                    f"outside the arena (centres must lie within +-{inner})"
                )
            for j in range(i):
                if math.dist(c, centres[j]) < 2 * r:
                    raise ValueError(f"PatrolConfig.obstacle_positions[{j}] and [{i}] overlap")
            for k, p in enumerate(self.checkin_points):
                if math.dist(c, p) <= r + self.agent_radius + self.d_s:
                    raise ValueError(
                        f"PatrolConfig.checkin_points[{k}] = {p} is within d_s of "
                        f"obstacle {i} at {c}: it could never be reached safely"
                    )
