"""Put :class:`~safe_marl.safety.CBFShield` on TorchRL's ``VmasEnv`` (VMAS ``navigation``).

Three pieces:

- :class:`VmasSafetyState`, a ``Transform`` that copies each agent's position and velocity out
  of the VMAS observation into ``("agents", "position")`` / ``("agents", "velocity")`` on reset
  and on every step (declared in the observation spec). It reads tensordict entries only, never
  ``env.world``, so the shield downstream of it sees exactly what a policy could see.
- :func:`vmas_filter_params` (with :func:`vmas_agent_constants`), the map from VMAS's simulator
  constants to the :class:`~safe_marl.safety.CBFSafetyFilter` arguments; the derivation is in
  its docstring.
- :func:`make_shielded_vmas_env`, ``VmasEnv("navigation", continuous_actions=True)`` + the adapter
  + (optionally) the shield, and :func:`colliding_pairs`, the agent-agent collision count.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import torch
from tensordict import NestedKey, TensorDictBase
from torch import Tensor
from torchrl.data import Composite, Unbounded
from torchrl.envs import Compose, Transform, TransformedEnv

from safe_marl.safety.constraints import BarrierConfig, sampled_data_margin
from safe_marl.safety.shield import CBFSafetyFilter, CBFShield

GROUP = "agents"
#: the navigation scenario penalises a pair when its surface gap is <= this (``Scenario.
#: min_collision_distance`` in ``vmas/scenarios/navigation.py``)
VMAS_NAVIGATION_COLLISION_GAP = 0.005


class VmasSafetyState(Transform):
    """Write agent positions and velocities, sliced from the VMAS observation, as entries.

    The VMAS ``navigation`` observation of an agent is ``cat([pos (2), vel (2), pos - goal_pos
    (2), lidar...])`` (``Scenario.observation``), i.e. ``obs[..., 0:2]`` is the position and
    ``obs[..., 2:4]`` the velocity, both after the step, in world coordinates and noise-free
    (``Agent.obs_noise`` is 0 in that scenario). Other scenarios with the same leading layout can
    use this transform unchanged; the slices are arguments.

    Args:
        observation_key: the group's observation.
        position_key, velocity_key: where to write the ``[*B, n, 2]`` entries.
        position_slice, velocity_slice: ``(start, stop)`` of each in the observation's last dim.
    """

    def __init__(
        self,
        observation_key: NestedKey = (GROUP, "observation"),
        position_key: NestedKey = (GROUP, "position"),
        velocity_key: NestedKey = (GROUP, "velocity"),
        position_slice: tuple[int, int] = (0, 2),
        velocity_slice: tuple[int, int] = (2, 4),
    ) -> None:
        # lists, not bare tuples: a tuple key would be split into several keys
        super().__init__(in_keys=[observation_key], out_keys=[position_key, velocity_key])
        self.observation_key, self.position_key, self.velocity_key = (
            observation_key,
            position_key,
            velocity_key,
        )
        self.position_slice, self.velocity_slice = position_slice, velocity_slice

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        obs = next_tensordict.get(self.observation_key)
        next_tensordict.set(self.position_key, obs[..., slice(*self.position_slice)].clone())
        next_tensordict.set(self.velocity_key, obs[..., slice(*self.velocity_slice)].clone())
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Apply to a stored tensordict (e.g. a replay-buffer sample)."""
        return self._call(tensordict)

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        obs = observation_spec[self.observation_key]
        for key, (start, stop) in (
            (self.position_key, self.position_slice),
            (self.velocity_key, self.velocity_slice),
        ):
            observation_spec[key] = Unbounded(
                (*obs.shape[:-1], stop - start), device=obs.device, dtype=obs.dtype
            )
        return observation_spec


@dataclasses.dataclass(frozen=True)
class VmasAgentConstants:
    """The simulator constants that fix a VMAS holonomic agent's dynamics (VMAS defaults)."""

    dt: float = 0.1  #: ``World.dt``, the env step
    substeps: int = 2  #: ``World.substeps`` (navigation uses 2)
    drag: float = 0.25  #: ``agent.drag`` or else ``World.drag`` (``vmas.simulator.utils.DRAG``)
    mass: float = 1.0  #: ``agent.mass``
    u_multiplier: float = 1.0  #: ``agent.u_multiplier`` (action -> force)
    u_range: float = 1.0  #: ``agent.u_range``, per-component action bound
    agent_radius: float = 0.1  #: ``agent.shape.radius``
    max_speed: float | None = None  #: ``agent.max_speed`` (norm clamp after each substep)
    linear_friction: float = 0.0  #: ``agent.linear_friction`` or else ``World.linear_friction``


def vmas_agent_constants(env: Any, agent_index: int = 0) -> VmasAgentConstants:
    """Read :class:`VmasAgentConstants` once, at construction, from a ``VmasEnv`` / VMAS env.

    This is the only place that looks at ``world``; it reads constants, never state. It checks
    that every agent shares them (the filter has one set of parameters) and that the dynamics
    are the ones :func:`vmas_filter_params` models (holonomic, no force clamp, no ``v_range``).
    """
    world = getattr(env, "_env", env).world
    agents = world.agents

    def constants(agent: Any) -> VmasAgentConstants:
        return VmasAgentConstants(
            dt=float(world.dt),
            substeps=int(world._substeps),
            drag=float(agent.drag if agent.drag is not None else world._drag),
            mass=float(agent.mass),
            u_multiplier=float(agent.u_multiplier),
            u_range=float(agent.u_range),
            agent_radius=float(agent.shape.radius),
            max_speed=None if agent.max_speed is None else float(agent.max_speed),
            linear_friction=float(
                agent.linear_friction
                if agent.linear_friction is not None
                else world._linear_friction
            ),
        )

    reference = constants(agents[agent_index])
    for agent in agents:
        if constants(agent) != reference:
            raise ValueError(
                f"agents have different dynamics constants: {constants(agent)} vs "
                f"{reference}; one CBFSafetyFilter cannot model both"
            )
        if type(agent.dynamics).__name__ != "Holonomic":
            raise ValueError(
                f"{agent.name} has {type(agent.dynamics).__name__} dynamics; only "
                "Holonomic is modelled"
            )
        if agent.max_f is not None or agent.f_range is not None or agent.v_range is not None:
            raise ValueError(
                f"{agent.name} clamps force or velocity (max_f / f_range / v_range); not modelled"
            )
    return reference


@dataclasses.dataclass(frozen=True)
class VmasFilterParams:
    """:class:`CBFSafetyFilter` arguments for a VMAS agent and the quantities behind them."""

    agent_radius: float
    a_max: float  #: action bound (``u_range``)
    action_scale: float  #: ``u_multiplier / mass``
    drag: float  #: linear drag rate in the filter: 0 or ``c / dt`` (1/s, per-step Euler)
    bound: str  #: ``"box"``: VMAS bounds each action component
    margin: float  #: distance margin for the sampled-data mismatch
    max_speed: float  #: speed bound used for ``margin`` (terminal speed or ``max_speed``)

    def make_filter(self, d_s: float = 0.01, **barrier_kwargs: Any) -> CBFSafetyFilter:
        """The filter, with ``BarrierConfig(d_s=d_s, margin=self.margin, **barrier_kwargs)``; the
        paper's ``"inverse"`` barrier with ``Gamma = 1`` unless given: VMAS integrates with drag,
        which the ``"discrete"`` barrier's exact zero-order hold does not model."""
        barrier = BarrierConfig(
            d_s=d_s, margin=self.margin, **{"barrier": "inverse", "gamma": 1.0, **barrier_kwargs}
        )
        return CBFSafetyFilter(
            self.agent_radius,
            self.a_max,
            barrier,
            arena_half_size=None,
            action_scale=self.action_scale,
            drag=self.drag,
            bound=self.bound,
        )


def vmas_filter_params(
    constants: VmasAgentConstants | None = None, model_drag: bool = False
) -> VmasFilterParams:
    """Map VMAS holonomic dynamics onto the filter's model ``a = action_scale * u - drag * v``.

    What VMAS 1.5.2 does with an action (``Environment._set_action``, ``Holonomic.
    process_action``, ``World.step`` / ``_integrate_state``), per env step of length ``dt``
    split into ``S`` substeps of ``h = dt / S``:

    1. ``u`` is clamped per component to ``[-u_range, u_range]`` (with ``clamp_actions=True``;
       otherwise VMAS asserts it) and multiplied by ``u_multiplier``: the force is
       ``f = u_multiplier * u``, constant over the step (zero-order hold).
    2. At substep 0 only, the velocity is damped: ``v <- (1 - c) v`` with ``c = drag``
       (0.25 by default), i.e. the damping is once per env step, not per substep.
    3. Every substep: ``v <- v + (f / mass) h``, then ``v`` is norm-clamped to ``max_speed`` if
       set (``None`` in navigation), then ``p <- p + v h`` (semi-implicit Euler). Collision
       penalty forces (only on contact) and linear friction (0 by default) are added to ``f``.

    Hence, over one env step (no contact, no speed clamp),
    ``v' = (1 - c) v + (f / m) dt = v + dt (f / m - (c / dt) v)`` and
    ``p' = p + (1 - c) v dt + (S + 1) / (2 S) (f / m) dt^2``. The velocity update is *exactly*
    one forward-Euler step of ``dv/dt = action_scale u - drag v`` with

    - ``action_scale = u_multiplier / mass`` and ``drag = c / dt`` (2.5 /s by default);
    - ``a_max = u_range`` with ``bound="box"``: the action set is VMAS's box; the braking capacity
      the barriers assume, ``action_scale * u_range``, is the box's inscribed disc, so it is
      available in every direction (conservative), and drag is ignored in it (the filter
      never counts drag as braking).

    Approximations: VMAS's damping is a discrete factor, not continuous linear drag (the
    continuous rate with the same one-step decay, ``-ln(1 - c) / dt`` = 2.88 /s, is larger than
    ``c / dt``; the Euler rate is the one that makes the step's velocity update exact), and the
    filter enforces the continuous-time CBF condition at the samples only (zero-order hold).

    Conservative choices:

    - ``model_drag=False`` (the default) gives the filter ``drag = 0``: drag is ignored in the
      rows too, not only in the braking capacity. Along a closing direction (radial speed
      ``r' < 0``) drag only slows the approach, so ignoring it is conservative; along a
      separating one (``r' >= 0``) it slows the separation, but there ``h = r' + sqrt(2 A (r -
      D)) >= sqrt(...) > 0`` whatever drag does, and drag alone (it scales the relative velocity
      towards 0) cannot turn ``r'`` negative. Over one step drag moves a body by ``-c v dt``
      relative to the drag-free model, i.e. against its own velocity. ``model_drag=True`` uses
      ``drag = c / dt`` (exact Euler, credits drag both ways). Measured, 32 envs x 100 steps,
      4 agents pursuing each other: both give 0 collisions, but ``model_drag=True`` hits 96
      infeasible QPs (162 when all agents head for the centroid) against 0 without.
    - ``margin`` is the repo's one-step sampled-data bound ``2 a dt^2``
      (:func:`~safe_marl.safety.constraints.sampled_data_margin`) with ``a`` the largest action
      acceleration, ``sqrt(2) action_scale u_range`` (box corner): 0.028 by default, so with
      ``d_s = 0.01`` the barrier's centre distance ``D = 2 r + d_s + margin = 0.238`` stays below
      the navigation spawn separation ``2 r + 0.05 = 0.25`` (no agent starts outside the
      barrier's domain). ``max_speed`` (reported) is ``agent.max_speed`` or the terminal speed
      ``sqrt(2) action_scale u_range dt / c`` (0.566 by default).
    """
    k = constants or VmasAgentConstants()
    if k.linear_friction:
        raise ValueError("linear friction (Coulomb-like) is not modelled")
    if not 0 <= k.drag < 1:
        raise ValueError(f"VMAS drag must be in [0, 1), got {k.drag}")
    scale = k.u_multiplier / k.mass
    corner = math.sqrt(2) * scale * k.u_range
    terminal = corner * k.dt / k.drag if k.drag > 0 else math.inf
    v_max = min(terminal, k.max_speed if k.max_speed is not None else math.inf)
    if not math.isfinite(v_max):
        raise ValueError("no speed bound: set drag > 0 or max_speed")
    drag_rate = k.drag / k.dt
    margin = sampled_data_margin("inverse", corner, k.dt)
    return VmasFilterParams(
        agent_radius=k.agent_radius,
        a_max=k.u_range,
        action_scale=scale,
        drag=drag_rate if model_drag else 0.0,
        bound="box",
        margin=margin,
        max_speed=v_max,
    )


def make_shielded_vmas_env(
    num_envs: int,
    n_agents: int = 4,
    scenario: str = "navigation",
    shield: bool = True,
    seed: int = 0,
    device: str | torch.device = "cpu",
    d_s: float = 0.01,
    barrier_kwargs: dict[str, Any] | None = None,
    model_drag: bool = False,
    margin: float | None = None,
    **scenario_kwargs: Any,
) -> TransformedEnv:
    """``VmasEnv(scenario)`` with :class:`VmasSafetyState` and, if ``shield``, a
    :class:`CBFShield` built from :func:`vmas_filter_params` (any scenario of holonomic point
    agents; :func:`vmas_agent_constants` refuses the others). The shield sees the agents only:
    VMAS landmarks and walls are not modelled.

    Navigation has no walls (``enforce_bounds=False``) and no obstacles, so the shield gets
    neither. ``clamp_actions=True`` makes VMAS clip actions to the box instead of asserting on
    float round-off of the QP solution. VMAS reports ``done`` only at the root; the transforms
    here do not need a group-level one. The returned env carries the derived parameters as
    ``env.vmas_filter_params`` (also without the shield, for collision counting).

    Args:
        num_envs, n_agents, seed, device: passed to ``VmasEnv``.
        shield: add the shield (``False``: same env with the adapter only, the baseline).
        d_s: the barrier's safe surface distance (>= the scenario's 0.005 collision gap).
        barrier_kwargs: further :class:`BarrierConfig` fields (``gamma``, ``barrier``, ...).
        model_drag: see :func:`vmas_filter_params`.
        margin: override the derived sampled-data margin (``None``: keep it).
        scenario: the VMAS scenario's name (``navigation``, ``simple_spread``, ``passage``, ...).
        scenario_kwargs: the scenario's / ``VmasEnv``'s keywords (``agent_radius``, ...).
    """
    from torchrl.envs.libs.vmas import VmasEnv

    scenario_kwargs.setdefault("clamp_actions", True)
    base = VmasEnv(
        scenario,
        num_envs=num_envs,
        n_agents=n_agents,
        continuous_actions=True,
        seed=seed,
        device=device,
        **scenario_kwargs,
    )
    params = vmas_filter_params(vmas_agent_constants(base), model_drag=model_drag)
    if margin is not None:
        params = dataclasses.replace(params, margin=margin)
    transforms: list[Transform] = [VmasSafetyState()]
    if shield:
        safety_filter = params.make_filter(d_s=d_s, **(barrier_kwargs or {}))
        transforms.append(
            CBFShield(
                safety_filter,
                action_key=(GROUP, "action"),
                position_key=(GROUP, "position"),
                velocity_key=(GROUP, "velocity"),
                obstacle_position_key=None,
                obstacle_radius_key=None,
            )
        )
    env = TransformedEnv(base, Compose(*transforms))
    env.vmas_filter_params = params
    return env


def colliding_pairs(
    position: Tensor, agent_radius: float, tolerance: float = VMAS_NAVIGATION_COLLISION_GAP
) -> Tensor:
    """Number of unordered agent pairs with centre distance ``<= 2 agent_radius + tolerance``.

    Args:
        position: ``[*B, n, d]`` agent positions.
        agent_radius: every agent's radius.
        tolerance: surface gap counted as a collision; the default is the navigation
            scenario's own collision criterion (gap ``<= 0.005``), ``0`` is strict overlap.

    Returns:
        ``[*B]`` long, each unordered pair counted once. A *collision step* of an env is one
        with a nonzero count.
    """
    n = position.shape[-2]
    distance = (position.unsqueeze(-2) - position.unsqueeze(-3)).norm(dim=-1)
    upper = torch.triu(torch.ones(n, n, dtype=torch.bool, device=position.device), diagonal=1)
    return ((distance <= 2 * agent_radius + tolerance) & upper).sum((-1, -2))


def min_pair_distance(position: Tensor) -> Tensor:
    """``[*B]`` smallest centre distance between two agents (``inf`` for one agent)."""
    n = position.shape[-2]
    distance = (position.unsqueeze(-2) - position.unsqueeze(-3)).norm(dim=-1)
    eye = torch.eye(n, dtype=torch.bool, device=position.device)
    return distance.masked_fill(eye, float("inf")).amin((-1, -2))


def pursuit_action(position: Tensor, u_range: float = 1.0, gain: float = 5.0) -> Tensor:
    """Adversarial nominal action: every agent accelerates towards its nearest neighbour.

    ``clamp(gain * (p_nearest - p), -u_range, u_range)``, ``[*B, n, 2]``; with a high gain it is
    the box corner (full thrust) until the pair is close, the worst case for collisions.
    """
    n = position.shape[-2]
    distance = (position.unsqueeze(-2) - position.unsqueeze(-3)).norm(dim=-1)
    eye = torch.eye(n, dtype=torch.bool, device=position.device)
    nearest = distance.masked_fill(eye, float("inf")).argmin(-1)
    target = torch.gather(position, -2, nearest.unsqueeze(-1).expand_as(position))
    return (gain * (target - position)).clamp(-u_range, u_range)
