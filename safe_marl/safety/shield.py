"""The CBF safety layer as a ``TensorDictModule`` and as a TorchRL ``Transform``.

:class:`CBFSafetyFilter` is the differentiable map *(nominal action, safety state) -> safe
action, diagnostics* (eq. 9 with the rows of eq. 8). :func:`make_safety_module` wraps it as a
``TensorDictModule`` for use inside an actor; :class:`CBFShield` is the thin ``Transform`` that
applies it to every action before the base env steps.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import Tensor, nn
from torchrl.data import Binary, Composite, Unbounded
from torchrl.envs import CatFrames, Compose, Transform, UnsqueezeTransform

from safe_marl.compiling import compiled, dynamic_batch
from safe_marl.components import clip_to_norm, dot, norm, to_components
from safe_marl.safety.constraints import (
    BarrierConfig,
    SafetyState,
    component_rows,
    sampled_data_margin,
)
from safe_marl.safety.qp import screened_instances
from safe_marl.safety.qp.solver import batch_pass, bounded, repaired, to_repair, unrolls

#: diagnostics written next to the action, in the action's group, each ``[*B, n, 1]``
DIAGNOSTICS = {
    "shield_intervened": torch.bool,  # the safe action differs from the nominal one
    "shield_correction": torch.float32,  # ||u_safe - u_nominal||
    "shield_infeasible": torch.bool,  # no action satisfied every row: least-violation fallback
    "shield_active_rows": torch.long,  # barrier rows active at the solution
    "shield_out_of_domain": torch.bool,  # some entity already inside the barrier's domain edge
}


class CBFSafetyFilter(nn.Module):
    """Decentralized multiple-CBF safety filter for double-integrator agents.

    The QP variable is the *action* ``u``; the agent's acceleration is
    ``a = action_scale * u - drag * v`` (``drag = 0``, ``action_scale = 1`` for
    :class:`~safe_marl.envs.PatrolEnv`; a VMAS holonomic agent has linear drag and a force
    multiplier). Rows on ``a`` become rows on ``u``: ``A a <= b  <=>  (action_scale A) u <= b +
    drag A v``. Braking capacity in the barriers is ``action_scale * a_max`` (drag only helps).

    Args:
        agent_radius: radius of every agent.
        a_max: bound on the action norm (``"norm"``) or on each component (``"box"``).
        barrier: how rows are built (:class:`BarrierConfig`).
        arena_half_size: square wall ``[-L, L]^d`` or ``None`` for no walls.
        action_scale, drag: the dynamics above.
        bound: ``"norm"`` (the paper) or ``"box"``.
        right_hand_turn: degrees by which an agent's nominal action is turned clockwise (in
            the x-y plane) before the projection while it pushes into a neighbour's row
            (:func:`turned_right`; 0: the plain projection of eq. 9). Not with ``k_nearest``.
        compile: build the rows and solve the QP through ``torch.compile`` (see
            :func:`solve_safety_qp`).
    """

    def __init__(
        self,
        agent_radius: float,
        a_max: float,
        barrier: BarrierConfig | None = None,
        arena_half_size: float | None = None,
        action_scale: float = 1.0,
        drag: float = 0.0,
        bound: str = "norm",
        right_hand_turn: float = 0.0,
        compile: bool = False,
    ) -> None:
        super().__init__()
        if not 0 <= right_hand_turn < 180:
            raise ValueError(f"right_hand_turn must be in [0, 180) degrees, got {right_hand_turn}")
        if not a_max > 0 or not action_scale > 0 or drag < 0 or agent_radius < 0:
            raise ValueError(
                "CBFSafetyFilter needs a_max > 0, action_scale > 0, drag >= 0, "
                f"agent_radius >= 0; got {a_max}, {action_scale}, {drag}, "
                f"{agent_radius}"
            )
        self.agent_radius, self.a_max = agent_radius, a_max
        self.barrier = barrier or BarrierConfig()
        b = self.barrier
        if b.k_nearest is not None and b.barrier == "discrete" and b.cooperation == "split":
            raise ValueError(
                "k_nearest with barrier='discrete': each pair splits its gap, so both agents must "
                "see each other, which keeping only the k nearest does not ensure (unsafe); use "
                "sensing_radius, or barrier='inverse'"
            )
        if right_hand_turn and b.k_nearest is not None:
            raise ValueError(
                "right_hand_turn with k_nearest: the turn reads each neighbour's row, which "
                "keeping only the k nearest entities reorders; use sensing_radius"
            )
        self.arena_half_size = arena_half_size
        self.action_scale, self.drag, self.bound = action_scale, drag, bound
        self.turn_radians = math.radians(right_hand_turn)
        self.compile = compile

    @classmethod
    def for_env(
        cls,
        dt: float,
        a_max: float,
        agent_radius: float,
        d_s: float,
        arena_half_size: float | None = None,
        bound: str = "norm",
        right_hand_turn: float = 0.0,
        **barrier: object,
    ) -> CBFSafetyFilter:
        """The filter for an env of double-integrator agents stepped every ``dt`` with actions
        bounded by ``a_max`` (``bound``): what depends on them is derived, the barrier's ``dt``
        and, for the continuous-time barriers, the sampled-data margin (with a box bound, of the
        corner acceleration ``sqrt(d) a_max``; ``d = 2`` assumed). ``right_hand_turn`` as in the
        constructor; ``barrier`` holds any other :class:`BarrierConfig` setting."""
        kind = str(barrier.get("barrier", BarrierConfig.barrier))
        corner = a_max * (2**0.5 if bound == "box" else 1.0)
        config = BarrierConfig(
            d_s=d_s, dt=dt, margin=sampled_data_margin(kind, corner, dt), **barrier
        )
        return cls(
            agent_radius,
            a_max,
            config,
            arena_half_size,
            bound=bound,
            right_hand_turn=right_hand_turn,
        )

    def forward(
        self,
        action: Tensor,
        position: Tensor,
        velocity: Tensor,
        obstacle_position: Tensor | None = None,
        obstacle_radius: Tensor | None = None,
        neighbour_acceleration: Tensor | None = None,
        noncooperative: Tensor | None = None,
        neighbour_position: Tensor | None = None,
        neighbour_velocity: Tensor | None = None,
    ) -> tuple[Tensor, ...]:
        """Safe actions ``[*B, n, d]`` and the :data:`DIAGNOSTICS`, each ``[*B, n, 1]``.

        The nominal action is first brought within the action bound (radially for ``"norm"``,
        as :class:`~safe_marl.envs.PatrolEnv` does); corrections are measured from there.
        ``noncooperative`` is ``[*B, n, 1]`` bool. ``neighbour_position``/``_velocity`` are the
        states the agents perceive of each other, ``[*B, n, d]``, or a frame history
        ``[*B, n, N, d]`` (``CatFrames``' layout, :func:`delayed_states`) whose oldest frame is
        used.
        """
        if action.shape != position.shape or velocity.shape != position.shape:
            raise ValueError(
                f"action, position and velocity must share shape [*B, n, d]; got "
                f"{tuple(action.shape)}, {tuple(position.shape)}, "
                f"{tuple(velocity.shape)}"
            )
        if action.dtype not in (torch.float32, torch.float64):
            raise TypeError(
                f"CBFSafetyFilter needs float32 or float64 actions, got "
                f"{action.dtype}: cast the policy's output to the env's float dtype"
            )
        dtype = action.dtype
        *batch, n, d = position.shape
        state = _flat_state(
            position,
            velocity,
            obstacle_position,
            obstacle_radius,
            neighbour_acceleration,
            noncooperative,
            neighbour_position,
            neighbour_velocity,
        )
        envs = len(state.position)
        action = action.reshape(envs, n, d)
        searched, outputs = (
            (compiled(_searched_instances), compiled(_agent_outputs))
            if self.compile
            else (_searched_instances, _agent_outputs)
        )
        if self.compile:
            dynamic_batch((action, *state))
        nominal, prepared, weight, out_of_domain, degenerate, solution, fix, result = searched(
            action, state, self, dtype, self.compile
        )
        if fix.any():  # rare: the pass's outputs are final on the usual step
            k_lin = len(weight)
            solution = repaired(solution, prepared, fix, k_lin, weight, compile=self.compile)
            result = outputs(solution, nominal, prepared, k_lin, degenerate, out_of_domain, dtype)
        # the env batch is restored outside the graphs, which then serve every batch shape
        return tuple(x.view(*batch, *x.shape[1:]) for x in result)

    def rows(
        self,
        position: Tensor,
        velocity: Tensor,
        obstacle_position: Tensor | None = None,
        obstacle_radius: Tensor | None = None,
        neighbour_acceleration: Tensor | None = None,
        noncooperative: Tensor | None = None,
        neighbour_position: Tensor | None = None,
        neighbour_velocity: Tensor | None = None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """The linear rows of the QP (eq. 9) that :meth:`forward` solves at a safety state (its
        arguments without the action): ``A`` ``[*B, n, K, d]`` on the action, ``b`` and the
        least-violation weights ``[*B, n, K]``. With the action bound ``a_max``,
        :func:`~safe_marl.safety.solve_safety_qp` on them is the Euclidean projection onto the
        filter's safe set (without :func:`turned_right`'s turn). Eager."""
        *batch, n, d = position.shape
        state = _flat_state(
            position,
            velocity,
            obstacle_position,
            obstacle_radius,
            neighbour_acceleration,
            noncooperative,
            neighbour_position,
            neighbour_velocity,
        )
        A, b, weight, _ = _action_rows(state, self, position.dtype)  # [d, K, n, envs], [K, ...]
        return A.permute(3, 2, 1, 0).reshape(*batch, n, -1, d), *(
            x.permute(2, 1, 0).reshape(*batch, n, -1) for x in (b, weight)
        )


def _flat_state(
    position: Tensor,
    velocity: Tensor,
    obstacle_position: Tensor | None,
    obstacle_radius: Tensor | None,
    neighbour_acceleration: Tensor | None,
    noncooperative: Tensor | None,
    neighbour_position: Tensor | None,
    neighbour_velocity: Tensor | None,
) -> SafetyState:
    """:meth:`CBFSafetyFilter.forward`'s safety state with its batch flattened to ``[envs, ...]``
    and, of a perceived-state history, its oldest frame."""
    batch = position.shape[:-2]
    state = SafetyState(
        position,
        velocity,
        obstacle_position,
        obstacle_radius,
        neighbour_acceleration,
        None if noncooperative is None else noncooperative.squeeze(-1),
        neighbour_position,
        neighbour_velocity,
    ).map(lambda x: x.reshape(math.prod(batch), *x.shape[len(batch) :]))
    return state._replace(
        **{
            name: x[..., 0, :]
            for name, x in (
                ("neighbour_position", state.neighbour_position),
                ("neighbour_velocity", state.neighbour_velocity),
            )
            if x is not None and x.dim() > 3
        }
    )


def _agent_outputs(
    solution: Sequence[Tensor],
    nominal: Tensor,
    prepared: Sequence[Tensor],
    k_lin: int,
    degenerate: Tensor,
    out_of_domain: Tensor,
    dtype: torch.dtype,
) -> tuple[Tensor, ...]:
    """:meth:`CBFSafetyFilter.forward`'s outputs, each ``[envs, n, ...]``, from the repaired
    solution's agent-major fields (instance ``i * envs + e``: action ``[N, d]``, flags ``[N]``)
    of the ``prepared`` instances and ``out_of_domain`` ``[n, envs]``, every action within the
    bound (:func:`~safe_marl.safety.qp.solver.bounded`), corrections measured from ``nominal``
    ``[d, N]``: one graph under ``compile``."""
    action, infeasible, active_rows, _, _ = solution
    action, flagged = bounded(action, prepared, k_lin, degenerate)
    n = out_of_domain.shape[0]
    # component-first norms: a norm over a trailing dimension of 2 is scalar code
    correction = norm(action.T - nominal)
    intervened = correction > 1e-6 * (1 + norm(nominal))

    def per_agent(x: Tensor) -> Tensor:  # [n * envs, ...] agent-major -> [envs, n, ...]
        return x.view(n, -1, *x.shape[1:]).transpose(0, 1).reshape(-1, n, x[0].numel())

    return (
        per_agent(action).to(dtype),
        per_agent(intervened),
        per_agent(correction.detach().float()),
        per_agent(infeasible.bool() | flagged),
        per_agent(active_rows),
        per_agent(out_of_domain.flatten()),
    )


def _searched_instances(
    action: Tensor,
    state: SafetyState,
    shield: CBFSafetyFilter,
    dtype: torch.dtype,
    compile: bool,
) -> tuple[
    Tensor, tuple[Tensor, ...], Tensor, Tensor, Tensor, list[Tensor], Tensor, tuple[Tensor, ...]
]:
    """:func:`_prepared_instances` and the solver's pass over them
    (:func:`~safe_marl.safety.qp.solver.batch_pass`, its search unrolled when ``compile``d and
    small): the solution's fields, the instances to solve again
    (:func:`~safe_marl.safety.qp.solver.to_repair`) and :func:`_agent_outputs` of the pass,
    final when there are none. One graph under ``compile``."""
    nominal, prepared, weight, out_of_domain, degenerate = _prepared_instances(
        action, state, shield, dtype
    )
    k_lin = len(weight)
    unroll = compile and unrolls(k_lin, action.shape[-1], shield.bound)
    *solution, repair = batch_pass(*prepared, unroll=unroll)
    fix = to_repair(solution[0], repair, prepared, k_lin, degenerate)
    result = _agent_outputs(solution, nominal, prepared, k_lin, degenerate, out_of_domain, dtype)
    return nominal, prepared, weight, out_of_domain, degenerate, solution, fix, result


def _prepared_instances(
    action: Tensor, state: SafetyState, shield: CBFSafetyFilter, dtype: torch.dtype
) -> tuple[Tensor, tuple[Tensor, ...], Tensor, Tensor, Tensor]:
    """The nominal actions ``[d, N]`` and :func:`_qp_instances` as the solver's search reads
    them (:func:`~safe_marl.safety.qp.prepare_instances`), their relaxation weights,
    ``out_of_domain`` and the degenerate instances: one graph under ``compile``."""
    nominal, A, b, weight, out_of_domain = _qp_instances(action, state, shield, dtype)
    u = nominal
    if shield.turn_radians and state.position.shape[1] > 1:
        neighbours = state.position.shape[1] - 1  # the first rows (component_rows)
        u = turned_right(nominal, A[:, :neighbours], b[:neighbours], shield.turn_radians)
    radius = u.new_full(u.shape[1:], shield.a_max)
    *prepared, degenerate = screened_instances(u, A, b, None, radius, shield.bound)
    return nominal, tuple(prepared), weight, out_of_domain, degenerate


def turned_right(u: Tensor, A: Tensor, b: Tensor, angle: float) -> Tensor:
    """Nominal actions ``u`` ``[d, N]`` turned clockwise by ``angle`` (radians, in the plane of
    the first two components) where they violate one of the rows ``A u <= b`` (``[d, k, N]``,
    ``[k, N]``: the neighbours'). Two agents pushing into each other both turn to their right
    and pass; an agent whose way is blocked slides around instead of stopping (the right-hand
    rule against deadlocks of multi-robot CBFs, Wang, Ames and Egerstedt 2017). The rows of the
    QP are unchanged, so is what the shield guarantees; the turned action is only the point the
    QP projects."""
    pushes = (dot(A, u.unsqueeze(1)) - b).amax(0) > 0
    c, s = math.cos(angle), math.sin(angle)
    turned = torch.stack([c * u[0] + s * u[1], c * u[1] - s * u[0], *u[2:]])
    return torch.where(pushes, turned, u)


def _action_rows(
    state: SafetyState, shield: CBFSafetyFilter, dtype: torch.dtype
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The rows on the action of flattened envs (``[envs, ...]`` entries, see
    :meth:`CBFSafetyFilter.forward`), component-first: ``A`` ``[d, K, n, envs]``, right sides
    and relaxation weights ``[K, n, envs]``, and ``out_of_domain`` ``[n, envs]``."""
    state = state.map(lambda x: x.to(dtype) if x.is_floating_point() else x).components()
    A, b, weight, out_of_domain = component_rows(
        state,
        shield.agent_radius,
        shield.action_scale * shield.a_max,
        shield.barrier,
        shield.arena_half_size,
    )
    if shield.drag:
        b = b + shield.drag * dot(A, state.velocity.unsqueeze(1))
    return shield.action_scale * A, b, weight, out_of_domain


def _qp_instances(
    action: Tensor, state: SafetyState, shield: CBFSafetyFilter, dtype: torch.dtype
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """The QP instances of ``envs`` flattened envs (``action`` ``[envs, n, d]``, the
    :class:`~safe_marl.safety.constraints.SafetyState` likewise, see
    :meth:`CBFSafetyFilter.forward`) component-first, agent-major (instance ``i * envs + e`` is
    agent ``i`` of env ``e``): nominal actions ``[d, N]``, rows on the action ``[d, K, N]``,
    right sides and relaxation weights ``[K, N]``, and ``out_of_domain`` ``[n, envs]``. One graph
    under ``compile``: inputs are read once, transposed, and every row is computed in place."""
    A, b, weight, out_of_domain = _action_rows(state, shield, dtype)
    # the bound first, as the env applies it: "intervened" then means a barrier acted
    nominal = action.to(dtype)
    nominal = (
        clip_to_norm(nominal, shield.a_max)
        if shield.bound == "norm"
        else nominal.clamp(-shield.a_max, shield.a_max)
    )
    return (
        to_components(nominal, 2).flatten(1),
        A.flatten(2),
        b.flatten(1),
        weight.flatten(1),
        out_of_domain,
    )


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    return tuple(key) if isinstance(key, tuple) else (key,)


def _group(key: NestedKey) -> tuple[str, ...]:
    return tuple(key[:-1]) if isinstance(key, tuple) else ()


def filter_keys(
    action_key: NestedKey = ("agents", "action"),
    position_key: NestedKey = ("agents", "position"),
    velocity_key: NestedKey = ("agents", "velocity"),
    obstacle_position_key: NestedKey | None = ("obstacles", "position"),
    obstacle_radius_key: NestedKey | None = ("obstacles", "radius"),
    neighbour_acceleration_key: NestedKey | None = None,
    noncooperative_key: NestedKey | None = None,
    neighbour_position_key: NestedKey | None = None,
    neighbour_velocity_key: NestedKey | None = None,
    out_action_key: NestedKey | None = None,
) -> tuple[dict[str, NestedKey], list[NestedKey]]:
    """Where the filter reads each argument of :meth:`CBFSafetyFilter.forward` (``{argument:
    key}``; optional keys left ``None`` are not read) and where it writes the safe action
    (``out_action_key``, default: in place of the nominal one) and the diagnostics (beside it).
    """
    in_keys = {"action": action_key, "position": position_key, "velocity": velocity_key}
    if obstacle_position_key is not None:
        in_keys["obstacle_position"] = obstacle_position_key
        in_keys["obstacle_radius"] = obstacle_radius_key
    optional = {
        "neighbour_acceleration": neighbour_acceleration_key,
        "noncooperative": noncooperative_key,
        "neighbour_position": neighbour_position_key,
        "neighbour_velocity": neighbour_velocity_key,
    }
    in_keys.update({name: key for name, key in optional.items() if key is not None})
    group = _group(action_key)
    return in_keys, [out_action_key or action_key] + [(*group, name) for name in DIAGNOSTICS]


def make_safety_module(
    safety_filter: CBFSafetyFilter, **keys: NestedKey | None
) -> TensorDictModule:
    """The filter as a ``TensorDictModule`` reading and writing the keys of
    :func:`filter_keys` (its keyword arguments).

    Differentiable: put it after an actor to train through the safety layer.
    """
    in_keys, out_keys = filter_keys(**keys)
    return TensorDictModule(safety_filter, in_keys=in_keys, out_keys=out_keys)


class CBFShield(Transform):
    """Replace the policy's action by the CBF-safe action before the base env steps.

    Reads only tensordict entries (never the env object), so it works under ``ParallelEnv``,
    collectors and on replay-buffer samples. The nominal action stays at ``action_key`` in the
    root tensordict (TorchRL runs ``inv`` on a shallow copy); the step output records it as
    ``shield_nominal_action``, the action the env executed as ``shield_action`` and the
    :data:`DIAGNOSTICS`, all in the action's group and declared in the observation spec.

    Args:
        safety_filter: the :class:`CBFSafetyFilter`.
        action_key: the action to rewrite.
        state_keys: where the safety state lives, the keyword arguments of
            :func:`filter_keys` (``position_key``, ``velocity_key``,
            ``obstacle_position_key``, ``obstacle_radius_key``, ``neighbour_acceleration_key``,
            ``noncooperative_key``, ``neighbour_position_key``, ``neighbour_velocity_key``).
    """

    def __init__(
        self,
        safety_filter: CBFSafetyFilter,
        action_key: NestedKey = ("agents", "action"),
        **state_keys: NestedKey | None,
    ) -> None:
        # lists, not bare tuples: a tuple key would be split into several keys
        super().__init__(
            in_keys=[], out_keys=[], in_keys_inv=[action_key], out_keys_inv=[action_key]
        )
        self.action_key = action_key
        group = _group(action_key)
        self.nominal_key, self.applied_key = (
            (*group, "shield_nominal_action"),
            (*group, "shield_action"),
        )
        self.diagnostic_keys = [(*group, name) for name in DIAGNOSTICS]
        self.safety_filter = safety_filter
        # the filter is called directly, not through make_safety_module's TensorDictModule: that
        # writes each output through ``TensorDict.from_any``, which looks pandas up on the
        # filesystem every time
        self.filter_in_keys, self.filter_out_keys = filter_keys(action_key, **state_keys)

    @property
    def recorded_keys(self) -> Sequence[NestedKey]:
        return [self.nominal_key, self.applied_key, *self.diagnostic_keys]

    def _check_keys(self, present: set, where: str) -> None:
        """Every key the shield was given must exist: a missing one would switch a barrier off."""
        for name, key in {"action": self.action_key, **self.filter_in_keys}.items():
            if _as_tuple(key) not in present:
                raise KeyError(
                    f"CBFShield's {name} key {key!r} is not in the {where}; it has "
                    f"{sorted(map(str, present))}"
                )

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        inputs = {name: tensordict.get(key) for name, key in self.filter_in_keys.items()}
        action = tensordict.get(self.action_key)
        if action is None or any(x is None for x in inputs.values()):  # a missing key: name it
            self._check_keys({_as_tuple(k) for k in tensordict.keys(True, True)}, "tensordict")
        tensordict.set(self.nominal_key, action)
        with torch.no_grad():
            outputs = self.safety_filter(**inputs)
        for key, value in zip(self.filter_out_keys, outputs, strict=True):
            tensordict.set(key, value)
        return tensordict.set(self.applied_key, tensordict.get(self.action_key))

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict.update(tensordict.select(*self.recorded_keys))

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        for key, spec in self._recorded_specs().items():
            tensordict_reset.set(key, spec.zero())
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        specs = [observation_spec, self.parent.full_action_spec, self.parent.full_state_spec]
        self._check_keys(
            {_as_tuple(k) for spec in specs for k in spec.keys(True, True)}, "env's specs"
        )
        for key, spec in self._recorded_specs().items():
            observation_spec[key] = spec
        return observation_spec

    def _recorded_specs(self) -> dict[NestedKey, Unbounded | Binary]:
        action_spec = self.parent.full_action_spec[self.action_key]
        shape, device = action_spec.shape, action_spec.device
        flag_shape = (*shape[:-1], 1)
        specs = {
            key: Unbounded(shape, device=device, dtype=action_spec.dtype)
            for key in (self.nominal_key, self.applied_key)
        }
        for key, dtype in zip(self.diagnostic_keys, DIAGNOSTICS.values(), strict=True):
            specs[key] = (
                Binary(n=1, shape=flag_shape, device=device, dtype=dtype)
                if dtype is torch.bool
                else Unbounded(flag_shape, device=device, dtype=dtype)
            )
        return specs


def delayed_states(
    delay: int,
    state_keys: Sequence[NestedKey] = (("agents", "position"), ("agents", "velocity")),
    out_keys: Sequence[NestedKey] = (
        ("agents", "perceived_position"),
        ("agents", "perceived_velocity"),
    ),
) -> Compose:
    """Transforms that record the last ``delay + 1`` frames of each state entry at
    ``out_keys`` (``[*B, n, delay + 1, d]``, oldest first, the first frame repeated after a
    reset): point the shield's ``neighbour_position_key``/``neighbour_velocity_key`` at them
    and each agent sees the others ``delay`` steps late. TorchRL's ``CatFrames`` keeps the
    history; the filter reads its oldest frame.
    """
    if delay < 0:
        raise ValueError(f"delay must be >= 0 steps, got {delay}")
    state_keys, out_keys = list(state_keys), list(out_keys)
    return Compose(
        UnsqueezeTransform(-2, in_keys=state_keys, out_keys=out_keys),
        CatFrames(N=delay + 1, dim=-2, in_keys=out_keys, out_keys=out_keys, reset_key="_reset"),
    )
