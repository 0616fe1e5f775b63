"""Boolean composition (eq. 8) of every agent's decentralized CBFs into one padded row set.

Each agent gets, from *local* information only (entities within ``sensing_radius``, optionally
only the ``k_nearest``), one row per neighbour agent (cooperative CBF, eq. 16), per obstacle
(non-cooperative CBF, eq. 21) and per wall. The rows of all agents are stacked as
``A [*B, n, K, d]``, ``b [*B, n, K]``, ready for the batched QP; a row an agent does not see is
the always-true ``0 a <= 1`` (no separate mask: bool tensors compile badly, see
:mod:`safe_marl.components`).

They are built component-first, ``A [d, K, n, *B]`` (:func:`component_rows`, the layout of
:mod:`safe_marl.components`), so that compiled loops run over the batch, not over 2 to 8
trailing elements.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import NamedTuple

import torch
from torch import Tensor

from safe_marl.checks import choice, require_finite
from safe_marl.components import dot, from_components, norm, off_diagonal, to_components
from safe_marl.safety.barriers import (
    discrete_shared_barrier,
    discrete_wedge_barrier,
    noncooperative_barrier,
    pair_barrier,
    wall_barrier,
)


class Barrier(StrEnum):
    """How the rows are built (:class:`BarrierConfig`)."""

    discrete = "discrete"
    inverse = "inverse"
    linear = "linear"


class ObstaclePlane(StrEnum):
    """Which plane a ``"discrete"`` obstacle row keeps the agent behind (:class:`BarrierConfig`)."""

    best = "best"
    centre = "centre"


class RowGroup(StrEnum):
    """The entities an agent builds rows against (:attr:`BarrierConfig.blind_to`)."""

    agents = "agents"
    obstacles = "obstacles"
    walls = "walls"


class Cooperation(StrEnum):
    """How a cooperative pair shares its row (:class:`BarrierConfig`)."""

    split = "split"
    observed = "observed"


@dataclass
class BarrierConfig:
    """How each agent builds its barrier rows.

    Attributes:
        d_s: safe surface distance.
        gamma: for ``"discrete"`` the decay in ``(0, 1]`` of ``phi+ >= (1 - gamma) phi`` within
            ``decay_distance`` of each barrier's edge (1: none); ``Gamma`` of ``dB/dt <=
            Gamma / B`` (eq. 7) for ``"inverse"``; the class-K gain for ``"linear"``.
        barrier: ``"discrete"`` (ours: each row is the exact zero-order-hold braking condition
            along its normal, :func:`~safe_marl.safety.barriers.braking_bound`;
            ``docs/safety.md`` states what it guarantees), or the paper's continuous-time
            ``"inverse"`` (``B = 1/h``) or ``"linear"`` (``dh/dt >= -gamma h``).
        dt: the env's step, which ``"discrete"`` is exact for.
        decay_distance: the last stretch of each ``"discrete"`` barrier's invariant that is
            approached geometrically (``gamma``), so that agents do not arrive at an edge
            braking at full ``braking_fraction``, which several rows could not all get.
        margin: extra distance added to every ``D`` and to ``d_s`` at walls: the sampled
            system can overshoot the continuous-time barriers (:func:`sampled_data_margin`);
            ``"discrete"`` needs none.
        braking_fraction: share ``kappa`` of the acceleration bound each barrier may count on
            for braking (``A_br = kappa a_max``). With ``kappa < 1`` an agent keeps authority to
            satisfy several barriers that become critical together (an obstacle and a
            neighbour, a corner), which is what makes the composed QP infeasible otherwise.
        obstacle_plane: ``"discrete"`` obstacle rows keep the agent behind the plane that
            leaves it the most braking room (``"best"``,
            :func:`~safe_marl.safety.barriers.separating_normal`: an agent passing an obstacle
            is not slowed, one heading at it swerves), or behind the plane normal to the
            centre line (``"centre"``). Any such plane excludes the disc; ``"best"`` keeps each
            row feasible from step to step (``docs/safety.md``).
        cooperation: ``"split"``, each agent takes its share ``a_max,a / (a_max,a + a_max,b)``
            of the pair constraint (Wang, Ames, Egerstedt 2017), or ``"observed"``, the paper's
            alternative that moves the neighbour's observed acceleration to the right side.
        sensing_radius: neighbours (agents, obstacles, walls) farther than this surface gap are
            not seen: their rows become ``0 a <= 1``.
        k_nearest: if set, keep only the ``k`` nearest visible agents and obstacles.
        noncooperative_a_max: acceleration bound assumed for neighbours flagged
            non-cooperative (:func:`~safe_marl.safety.barriers.noncooperative_barrier`); must
            stay below ``braking_fraction * a_max``.
        neighbour_lag: seconds by which the perceived neighbour states lag (a sensing delay);
            they are predicted forward at constant velocity by this much.
        neighbour_margin: extra distance added to ``D`` of agent-agent rows only, to absorb
            the error of that prediction (docs/beyond.md).
        wedge_rows: ``"discrete"`` adds to every agent's rows the wedge row of
            :func:`~safe_marl.safety.barriers.discrete_wedge_barrier`: braking before the apex
            of any two rows more than 90 degrees apart, where the two could not both get their
            braking (squeezes); the fallback relaxes it as much as a neighbour's row. ``None``:
            on for ``"discrete"`` (the other barriers have none).
        fallback_weight: when an agent's rows are infeasible, the least-violation fallback
            relaxes the rows against obstacles, walls and non-cooperative agents by this
            fraction of the slack it gives the cooperative neighbours' rows (whose other half
            the neighbour enforces); 1 relaxes all rows alike.
        blind_to: entity groups (``"agents"``, ``"obstacles"``, ``"walls"``) whose rows are
            not built (``0 a <= 1``): **not safe** against them. A measurement of what each
            group's rows cost the task (``python -m safe_marl.experiments.stress --liveness
            --blind-to ...``, ``docs/safety.md``), never a default.
    """

    d_s: float = 0.075
    gamma: float = 0.3
    barrier: Barrier = Barrier.discrete
    dt: float = 0.1
    decay_distance: float = 0.05
    margin: float = 0.0
    braking_fraction: float = 0.6
    obstacle_plane: ObstaclePlane = ObstaclePlane.best
    cooperation: Cooperation = Cooperation.split
    sensing_radius: float = float("inf")
    k_nearest: int | None = None
    noncooperative_a_max: float = 0.25
    neighbour_lag: float = 0.0
    neighbour_margin: float = 0.0
    fallback_weight: float = 0.1
    wedge_rows: bool | None = None
    blind_to: list[RowGroup] = field(default_factory=list)

    @property
    def with_wedge_rows(self) -> bool:
        """``wedge_rows``, with ``None`` resolved: on for ``"discrete"``."""
        return self.barrier == "discrete" if self.wedge_rows is None else self.wedge_rows

    def __post_init__(self) -> None:
        require_finite(self, allow_inf=("sensing_radius", "decay_distance"))
        if self.d_s < 0 or self.margin < 0:
            raise ValueError(f"d_s and margin must be >= 0, got {self.d_s}, {self.margin}")
        if not 0 < self.braking_fraction <= 1:
            raise ValueError(f"braking_fraction must be in (0, 1], got {self.braking_fraction}")
        if not 0 < self.gamma < float("inf"):
            raise ValueError(f"gamma must be finite and > 0, got {self.gamma}")
        self.barrier = choice(Barrier, self.barrier, "barrier")
        self.cooperation = choice(Cooperation, self.cooperation, "cooperation")
        self.obstacle_plane = choice(ObstaclePlane, self.obstacle_plane, "obstacle_plane")
        self.blind_to = [choice(RowGroup, group, "blind_to") for group in self.blind_to]
        if self.blind_to:  # never silent: the shield then keeps nothing away from these
            warnings.warn(
                f"BarrierConfig.blind_to={[g.value for g in self.blind_to]}: no barrier rows "
                "against them, the shield does not keep agents away from them",
                stacklevel=2,
            )
        if self.barrier == "discrete" and self.gamma > 1:
            raise ValueError(
                f"gamma is the decay in (0, 1] for barrier='discrete', got {self.gamma}"
            )
        if self.wedge_rows and self.barrier != "discrete":
            raise ValueError(f"wedge_rows needs barrier='discrete', got {self.barrier!r}")
        if not self.decay_distance > 0:
            raise ValueError(f"decay_distance must be > 0, got {self.decay_distance}")
        if not 0 < self.dt < float("inf"):
            raise ValueError(f"dt must be finite and > 0, got {self.dt}")
        if not self.sensing_radius > 0:
            raise ValueError(f"sensing_radius must be > 0, got {self.sensing_radius}")
        if not 0 < self.fallback_weight <= 1:
            raise ValueError(f"fallback_weight must be in (0, 1], got {self.fallback_weight}")
        for name in ("noncooperative_a_max", "neighbour_lag", "neighbour_margin"):
            if not 0 <= getattr(self, name) < float("inf"):
                raise ValueError(f"{name} must be finite and >= 0, got {getattr(self, name)}")
        if self.k_nearest is not None and self.k_nearest < 1:
            raise ValueError(f"k_nearest must be >= 1 or None, got {self.k_nearest}")


def sampled_data_margin(barrier: str, a_max: float, dt: float) -> float:
    """Distance margin for the zero-order-hold system: the one-step displacement bound.

    Within one step the applied acceleration is frozen while the continuous-time CBF controller
    would keep adapting it. Both accelerations are admissible, so for a pair of agents they
    differ by at most ``2 A_rel`` with ``A_rel = 2 a_max``, and the relative positions reached
    after ``dt`` differ by at most ``(2 A_rel) dt^2 / 2 = 2 a_max dt^2`` (obstacles and walls:
    half of that). Enlarging every required distance by this much keeps the sampled system's
    one-step excursion outside the continuous-time safe set away from ``d_s``; the adversarial
    measurement in ``python -m safe_marl.experiments.stress`` checks it. The ``"discrete"``
    barrier is exact for the sampled system and gets 0.
    """
    return 0.0 if barrier == "discrete" else 2 * a_max * dt**2


class SafetyState(NamedTuple):
    """What the rows are built from (agents ``[*B, n, d]``, obstacles ``[*B, m, d]`` and
    ``[*B, m]``; or component-first, :meth:`components`). Optional entries are ``None``; a
    NamedTuple, so that compiled graphs take and return it as is."""

    position: Tensor
    velocity: Tensor
    obstacle_position: Tensor | None = None
    obstacle_radius: Tensor | None = None
    #: observed accelerations, for ``cooperation="observed"``
    neighbour_acceleration: Tensor | None = None
    #: ``[*B, n]`` bool, agents that do not run the shield
    noncooperative: Tensor | None = None
    #: the agents' states as the others perceive them (e.g. delayed)
    neighbour_position: Tensor | None = None
    neighbour_velocity: Tensor | None = None

    def map(self, fn: Callable[[Tensor], Tensor]) -> SafetyState:
        """``fn`` applied to every entry that is given."""
        return SafetyState(*(None if x is None else fn(x) for x in self))

    def components(self) -> SafetyState:
        """Component-first views (:func:`~safe_marl.components.to_components`): vectors
        ``[d, k, *B]``, radii and flags ``[k, *B]``."""
        flat = ("obstacle_radius", "noncooperative")
        return SafetyState(
            *(
                None if x is None else to_components(x, 1 if name in flat else 2)
                for name, x in zip(self._fields, self, strict=True)
            )
        )


def collision_rows(
    position: Tensor,
    velocity: Tensor,
    agent_radius: float,
    a_max: float,
    config: BarrierConfig,
    obstacle_position: Tensor | None = None,
    obstacle_radius: Tensor | None = None,
    arena_half_size: float | None = None,
    neighbour_acceleration: Tensor | None = None,
    noncooperative: Tensor | None = None,
    neighbour_position: Tensor | None = None,
    neighbour_velocity: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Every agent's barrier rows on its own acceleration ``a_i``.

    Args:
        position, velocity: ``[*B, n, d]`` agents' safety state.
        neighbour_position, neighbour_velocity: ``[*B, n, d]`` the agents' states as the others
            perceive them (e.g. delayed); default: ``position``, ``velocity``.
        noncooperative: ``[*B, n]`` bool, agents that do not run the shield: their neighbours
            use the non-cooperative barrier against them, and their own rows are ``0 a <= 1``.
        obstacle_position, obstacle_radius: ``[*B, m, d]``, ``[*B, m]`` static discs, optional.
        arena_half_size: square wall ``[-L, L]^d``, optional.
        neighbour_acceleration: ``[*B, n, d]`` observed accelerations, for
            ``cooperation="observed"``.

    Returns:
        ``(A, b, weight, out_of_domain)`` with ``A [*B, n, K, d]`` and ``b`` ``[*B, n, K]``
        (rows ordered: other agents, obstacles, walls; with ``k_nearest`` the ``k`` nearest
        agents and obstacles, nearest first, then walls; with ``wedge_rows`` the wedge row last;
        rows not seen are ``0 a <= 1``), ``weight`` ``[*B, n, K]`` each row's relaxation weight
        in the least-violation fallback (1 against a cooperative neighbour, who relaxes the
        other half, and for the wedge row, else ``fallback_weight``) and ``out_of_domain``
        ``[*B, n]``: some seen entity is already closer than the barrier's domain allows; its
        row then demands full acceleration away from it (``row . a <= -a_max`` along the
        separating direction).
    """

    state = SafetyState(
        position,
        velocity,
        obstacle_position,
        obstacle_radius,
        neighbour_acceleration,
        noncooperative,
        neighbour_position,
        neighbour_velocity,
    )
    A, b, weight, out_of_domain = component_rows(
        state.components(), agent_radius, a_max, config, arena_half_size
    )
    return (
        from_components(A, 3),
        from_components(b, 2),
        from_components(weight, 2),
        from_components(out_of_domain, 1),
    )


def _neighbour_slots(x: Tensor) -> Tensor:
    """``x`` ``[c, n, *B]`` of every agent's neighbours: ``[c, n - 1, n, *B]``, slot ``s`` of agent
    ``i`` holding agent ``s`` if ``s < i`` else ``s + 1`` (``components.off_diagonal``'s order)."""
    c, n, *batch = x.shape
    return off_diagonal(x.unsqueeze(1).expand(c, n, n, *batch), len(batch)).movedim(2, 1)


def _separated(dp: Tensor) -> Tensor:
    """Pair offsets ``[d, n - 1, n, *B]`` with coincident pairs given the direction ``+-e_0``
    (agent ``i`` away from neighbour slot ``s``: ``+`` if ``s < i``, i.e. the lower index goes
    first), so that both agents of the pair push apart instead of facing a ``0 a <= b`` row."""
    _, k, n, *batch = dp.shape
    slot = torch.arange(k, device=dp.device).view(k, 1)
    agent = torch.arange(n, device=dp.device).view(1, n)
    sign = torch.where(slot < agent, 1.0, -1.0).to(dp.dtype).view(k, n, *[1] * len(batch))
    tie = torch.zeros_like(dp)
    tie[0] = sign * 1e-12
    return torch.where(dot(dp, dp) > 0, dp, tie)


def _as_qp_rows(
    row: Tensor, b: Tensor, in_domain: Tensor, seen: Tensor | None, a_max: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """A group's rows ``[d, k, ...]``, ``[k, ...]`` as the QP reads them: outside the barrier's
    domain the row demands full acceleration away from the entity; an unseen row is ``0 a <= 1``
    (``seen`` ``None``: every row is seen). Also whether a seen row is out of its domain, as a
    float ``[...]`` (a max over the group)."""

    def shown(x: Tensor, unseen: float) -> Tensor:
        return x if seen is None else torch.where(seen, x, unseen)

    # per component, so that both flags are only used at b's shape: compiled, they then stay in
    # registers instead of going through memory as bool tensors
    unit = 1 / norm(row).clamp_min(1e-12)
    row = torch.stack([shown(torch.where(in_domain, r, r * unit), 0) for r in row])
    b = shown(torch.where(in_domain, b, -a_max), 1)
    return row, b, shown(torch.where(in_domain, 0.0, 1.0), 0).amax(0)


def component_rows(
    state: SafetyState,
    agent_radius: float,
    a_max: float,
    config: BarrierConfig,
    arena_half_size: float | None = None,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """:func:`collision_rows` on a component-first :class:`SafetyState`
    (:meth:`SafetyState.components`); returns ``A`` ``[d, K, n, *B]``, ``b`` and ``weight``
    ``[K, n, *B]`` and ``out_of_domain`` ``[n, *B]``."""
    position, velocity, noncooperative = state.position, state.velocity, state.noncooperative
    d, n, *batch = position.shape
    cfg = config
    full = torch.tensor(a_max, dtype=position.dtype, device=position.device)
    braking = cfg.braking_fraction * full

    def seen(gap: Tensor, group: RowGroup) -> Tensor | None:
        """Rows within the sensing radius, of agents that run the shield, of a group the agents
        are not blind to (``None``: all; a flag that is always true would still be computed and
        stored when compiled)."""
        if group in cfg.blind_to:
            return torch.zeros_like(gap, dtype=torch.bool)
        near = None if math.isinf(cfg.sensing_radius) else gap <= cfg.sensing_radius
        if noncooperative is None:  # else those agents see nothing: their rows are all 0 a <= 1
            return near
        return ~noncooperative if near is None else near & ~noncooperative

    def unseen_far(gap: Tensor, visible: Tensor | None) -> Tensor:
        """``gap`` for ``k_nearest``, infinite where the row is not seen: it takes no slot."""
        if cfg.k_nearest is None or visible is None:
            return gap
        return gap.masked_fill(~visible, math.inf)

    rows, rhs, weights, gaps, out = [], [], [], [], position.new_zeros(n, *batch)
    planes = []  # how far along each row the agent may go (inf: not seen), for wedge_rows

    def keep_plane(value: Tensor, visible: Tensor | None) -> None:
        if cfg.with_wedge_rows:
            planes.append(value if visible is None else torch.where(visible, value, math.inf))

    if n > 1:
        p_nb = position if state.neighbour_position is None else state.neighbour_position
        v_nb = velocity if state.neighbour_velocity is None else state.neighbour_velocity
        p_nb = p_nb + cfg.neighbour_lag * v_nb  # constant-velocity prediction over the lag
        dp = _separated(position.unsqueeze(1) - _neighbour_slots(p_nb))  # [d, n - 1, n, *B]
        dv = velocity.unsqueeze(1) - _neighbour_slots(v_nb)
        distance = full.new_tensor(2 * agent_radius + cfg.d_s + cfg.margin + cfg.neighbour_margin)
        if cfg.cooperation == "split" and cfg.barrier == "discrete":
            row, b, ahead, ok = discrete_shared_barrier(
                dp,
                velocity.unsqueeze(1),
                _neighbour_slots(v_nb),
                distance,
                braking,
                cfg.dt,
                cfg.gamma,
                cfg.decay_distance,
            )
        else:
            row, b, ahead, ok = pair_barrier(
                dp, dv, distance, 2 * braking, cfg.gamma, cfg.barrier, cfg.dt, cfg.decay_distance
            )
        if cfg.cooperation == "split" and cfg.barrier != "discrete":
            b = b * 0.5  # equal a_max: each agent enforces half (Wang, Ames, Egerstedt 2017)
        elif cfg.cooperation == "observed":
            if state.neighbour_acceleration is None:
                raise ValueError("cooperation='observed' needs neighbour_acceleration")
            b = b + (row * _neighbour_slots(state.neighbour_acceleration)).sum(0)
        weight = torch.ones_like(b)
        if noncooperative is not None and bool(noncooperative.any()):
            _, b_nc, ahead_nc, ok_nc = noncooperative_barrier(
                dp,
                dv,
                distance,
                braking,
                cfg.noncooperative_a_max,
                cfg.gamma,
                cfg.barrier,
                cfg.dt,
                cfg.decay_distance,
            )
            other_nc = _neighbour_slots(noncooperative.unsqueeze(0))[0]
            b, ok = torch.where(other_nc, b_nc, b), torch.where(other_nc, ok_nc, ok)
            ahead = torch.where(other_nc, ahead_nc, ahead)
            weight = torch.where(other_nc, cfg.fallback_weight, weight)
        gap = norm(dp) - 2 * agent_radius
        visible = seen(gap, RowGroup.agents)
        keep_plane(ahead, visible)
        row, b, group_out = _as_qp_rows(row, b, ok, visible, full)
        rows.append(row), rhs.append(b), weights.append(weight)
        gaps.append(unseen_far(gap, visible))
        out = torch.maximum(out, group_out)

    if state.obstacle_position is not None and state.obstacle_position.shape[1] > 0:
        dp = position.unsqueeze(1) - state.obstacle_position.unsqueeze(2)  # [d, m, n, *B]
        radius = state.obstacle_radius.unsqueeze(1)
        dv = velocity.unsqueeze(1).expand_as(dp)
        row, b, ahead, ok = pair_barrier(
            dp,
            dv,
            agent_radius + radius + cfg.d_s + cfg.margin,
            braking,
            cfg.gamma,
            cfg.barrier,
            cfg.dt,
            cfg.decay_distance,
            cfg.obstacle_plane == "best",
        )
        gap = norm(dp) - agent_radius - radius
        visible = seen(gap, RowGroup.obstacles)
        keep_plane(ahead, visible)
        row, b, group_out = _as_qp_rows(row, b, ok, visible, full)
        rows.append(row), rhs.append(b), gaps.append(unseen_far(gap, visible))
        weights.append(torch.full_like(b, cfg.fallback_weight))
        out = torch.maximum(out, group_out)

    if cfg.k_nearest is not None and sum(map(len, gaps)) > cfg.k_nearest:
        # keep only the k nearest entities' rows (gathered, not masked: the QP's cost grows
        # with its row count, so the per-agent cost stays flat however many agents there are)
        # rows not seen (beyond the sensing radius, blind_to) have infinite gaps: no slot
        nearest = torch.cat(gaps).topk(cfg.k_nearest, dim=0, largest=False).indices
        rows = [torch.cat(rows, 1).gather(1, nearest.unsqueeze(0).expand(d, *nearest.shape))]
        rhs, weights = ([torch.cat(x).gather(0, nearest)] for x in (rhs, weights))
        planes = [torch.cat(planes).gather(0, nearest)] if planes else planes

    if arena_half_size is not None:
        eye = torch.eye(d, dtype=position.dtype, device=position.device)
        normal = torch.cat([eye, -eye], 1).view(d, 2 * d, *[1] * (1 + len(batch)))
        gap = torch.cat([arena_half_size - position, arena_half_size + position]) - agent_radius
        row, b, ahead, ok = wall_barrier(
            normal,
            gap,
            velocity.unsqueeze(1),
            braking,
            cfg.d_s + cfg.margin,
            cfg.gamma,
            cfg.barrier,
            cfg.dt,
            cfg.decay_distance,
        )
        visible = seen(gap, RowGroup.walls)
        keep_plane(ahead, visible)
        row, b, group_out = _as_qp_rows(row, b, ok, visible, full)
        rows.append(row), rhs.append(b), weights.append(torch.full_like(b, cfg.fallback_weight))
        out = torch.maximum(out, group_out)

    if cfg.with_wedge_rows and rows:
        row, b = discrete_wedge_barrier(
            torch.cat(rows, 1),
            torch.cat(planes),
            velocity,
            braking,
            cfg.dt,
            cfg.gamma,
            cfg.decay_distance,
        )
        rows.append(row), rhs.append(b), weights.append(torch.ones_like(b))

    if not rows:
        return (
            position.new_zeros(d, 0, n, *batch),
            *[position.new_zeros(0, n, *batch)] * 2,
            out > 0,
        )
    return torch.cat(rows, 1), torch.cat(rhs), torch.cat(weights), out > 0
