"""MADDPG (and independent DDPG) from TorchRL parts, as in TorchRL's
``sota-implementations/multiagent/maddpg_iddpg.py``: decentralised per-agent actors, a
centralised critic per agent, ``DDPGLoss`` with TD(0) on a target actor and critic (MADDPG's
target policies; without the target actor the critic's loss would train the actor through the
TD target).
"""

from __future__ import annotations

import inspect
import types
from collections import Counter
from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from enum import StrEnum

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import Tensor, nn
from torchrl.data import ReplayBuffer
from torchrl.data.postprocs import MultiStep
from torchrl.envs import EnvBase
from torchrl.modules import (
    AdditiveGaussianModule,
    MultiAgentMLP,
    ProbabilisticActor,
    TanhDelta,
    ValueOperator,
)
from torchrl.objectives import DDPGLoss, SoftUpdate, ValueEstimators

from safe_marl.algorithms.networks import BatchedMLP
from safe_marl.checks import choice, require_finite
from safe_marl.compiling import FUSION_OPTIONS
from safe_marl.safety.qp import solve_safety_qp, unrepaired_solution

GROUP = "agents"


class Activation(StrEnum):
    """The hidden layers' activation (:attr:`MADDPGConfig.activation`)."""

    relu = "relu"
    tanh = "tanh"


ACTIVATIONS = {Activation.relu: nn.ReLU, Activation.tanh: nn.Tanh}


class Networks(StrEnum):
    """How the per-agent networks are computed (:attr:`MADDPGConfig.networks`)."""

    batched = "batched"
    multiagent_mlp = "multiagent_mlp"


@dataclass
class MADDPGConfig:
    """Defaults from openai/maddpg (gamma 0.95, batch 1024, 2 x 64 units, tau 0.01), adapted to
    vectorized collection from measurements on the patrol task: 300 updates per collected batch,
    lr 3e-3, 10-step TD targets; an annealed Gaussian exploration noise as in TorchRL's MADDPG
    example."""

    centralised_critic: bool = True  # false: independent DDPG
    share_parameters: bool = False  # one parameter set per agent (MADDPG)
    #: ``batched``: :class:`~safe_marl.algorithms.networks.BatchedMLP`; ``multiagent_mlp``:
    #: TorchRL's ``MultiAgentMLP`` (the same networks, vmapped; used with share_parameters)
    networks: Networks = Networks.batched
    #: run the update through torch.compile (compiles for ~15 s, then ~2x the eager rate)
    compile: bool = False
    hidden: int = 64  # openai/maddpg: 2 layers of 64 units
    depth: int = 2
    activation: Activation = Activation.tanh  # TorchRL MADDPG example (openai/maddpg: relu)
    #: openai/maddpg: 1e-2 at one update per 100 steps. Unshielded check-ins per final-evaluation
    #: episode after 1,500 episodes at 300 updates per batch, TD(0), seed 0: 0.28 (1e-3), 0.84
    #: (3e-3), 0.36 (1e-2) (``python train.py +experiment=patrol_maddpg train.episodes=1500
    #: algorithm.updates_per_batch=300 algorithm.n_steps=1 algorithm.lr=...``)
    lr: float = 3e-3
    gamma: float = 0.95  # openai/maddpg
    tau: float = 0.01  # openai/maddpg soft target update
    #: TD targets over this many steps (TorchRL's ``MultiStep`` on each collected batch,
    #: :func:`make_multi_step`); 1 is TD(0). 10 carries the check-in bonus and the progress
    #: shaping back to the steps that earned them (the ablation in docs/learning.md; 5 and 10
    #: at 1,500 shielded episodes, seed 0: 1.26 and 2.00 check-ins per evaluation)
    n_steps: int = 10
    batch_size: int = 1024  # openai/maddpg
    buffer_size: int = 1_000_000  # openai/maddpg
    #: gradient steps per collected batch of episodes: at 50 (openai/maddpg's one per 100 env
    #: steps) the actor does not learn to stop at its targets within 5,000 episodes
    updates_per_batch: int = 300
    max_grad_norm: float = 0.5  # openai/maddpg clips at 0.5
    #: rewards are multiplied by this before the loss: the patrol task pays ~200 per agent-step,
    #: and TD targets of ~4,000 under a gradient clip of 0.5 barely move the networks
    reward_scale: float = 0.01
    sigma_init: float = 0.9  # TorchRL MADDPG example: annealed Gaussian noise
    sigma_end: float = 0.1
    anneal_frames: int = 200_000

    def __post_init__(self) -> None:
        require_finite(self)
        self.networks = choice(Networks, self.networks, "algorithm.networks")
        self.activation = choice(Activation, self.activation, "algorithm.activation")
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
            "n_steps",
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

    #: one gradient step on a sampled batch; returns the losses (:func:`make_update`)
    update: Callable[[TensorDictBase], TensorDictBase]

    def learn(self, replay: ReplayBuffer, updates: int, batch_size: int) -> TensorDictBase:
        """``updates`` gradient steps on minibatches of ``replay``; returns the last losses.

        The minibatches are drawn in one call: the buffer does not change between the steps,
        so this is the same distribution as one draw per step, with one call's overhead."""
        batches = replay.sample(updates * batch_size).reshape(updates, batch_size)
        for batch in batches.unbind(0):
            losses = self.update(batch)
        return losses


#: where a replayed transition carries the rows of its safe set, for the projection loss:
#: ``A`` ``[n, K, d]`` on the action, ``b`` and the least-violation weights ``[n, K]``
#: (:meth:`~safe_marl.safety.CBFSafetyFilter.rows`, written once per transition)
SAFE_SET_KEYS = ((GROUP, "safe_set_rows"), (GROUP, "safe_set_rhs"), (GROUP, "safe_set_weight"))


@dataclass(frozen=True)
class ProjectionLoss:
    """The projection loss (beyond the paper): the actor's loss adds ``weight`` times
    :func:`projection_distance` of its action to the safe set, on a minibatch's first
    ``samples`` (``None``: all; uniform draws, so an unbiased estimate), the safe set being the
    rows each transition carries (:data:`SAFE_SET_KEYS`) and the action bound ``a_max``."""

    weight: float
    a_max: float
    samples: int | None = None

    def target(self, batch: TensorDictBase, action: Tensor, compile: bool = False) -> Tensor:
        """``P(u)``: the Euclidean projection (eq. 9) of ``action`` (the actor's on ``batch``'s
        first samples) onto their safe sets, without gradients."""
        A, b, weight = (batch.get(key)[: len(action)] for key in SAFE_SET_KEYS)
        return self.project(action, A, b, weight, compile)

    def unrepaired_target(self, batch: TensorDictBase, action: Tensor) -> tuple[Tensor, Tensor]:
        """:meth:`target` without the solver's rare repair, and whether some sample needs it
        (then :meth:`target` is the answer): for a compiled graph that holds the actor's loss
        (:func:`~safe_marl.safety.qp.unrepaired_solution`)."""
        A, b, _ = (batch.get(key)[: len(action)] for key in SAFE_SET_KEYS)  # no repair: no weights
        with torch.no_grad():
            return unrepaired_solution(action.detach(), A, b, self.a_max)

    def project(
        self, action: Tensor, A: Tensor, b: Tensor, weight: Tensor, compile: bool = False
    ) -> Tensor:
        """``P(u)`` of ``action`` onto the safe sets of rows ``A``, ``b`` (least-violation
        weights ``weight``, :data:`SAFE_SET_KEYS`' entries as plain tensors), without gradients."""
        with torch.no_grad():
            return solve_safety_qp(
                action.detach(), A, b, a_max=self.a_max, compile=compile, relax_weight=weight
            ).action


def projection_distance(action: Tensor, projected: Tensor) -> Tensor:
    """The projection loss: ``mean ||u - P(u)||^2`` over agents and samples, with ``P(u)`` the
    safe action for the actor's ``u`` (:meth:`ProjectionLoss.target`), held constant. Its
    gradient is the exact gradient of the squared distance to the safe set, ``2 (u - P(u))``
    (the gradient of a convex set's squared distance function), so the QP is solved but never
    differentiated."""
    return (action - projected.detach()).pow(2).sum(-1).mean()


def make_multi_step(gamma: float, n_steps: int) -> Callable[[TensorDictBase], TensorDictBase]:
    """n-step returns on a collected ``[envs, time]`` batch (TorchRL's ``MultiStep``): each
    transition's reward becomes the discounted sum of the next ``n_steps`` rewards of its agent,
    its next observation the one ``n_steps`` later (fewer at an episode's end), with
    ``(GROUP, "steps_to_next_obs")`` for the value estimator's ``gamma ** steps``."""
    multi_step = MultiStep(gamma, n_steps)
    multi_step.reward_keys = [(GROUP, "reward")]
    done_keys = ("done", "terminated", "truncated")
    multi_step.done_keys = [*done_keys, *((GROUP, key) for key in done_keys)]

    def n_step(batch: TensorDictBase) -> TensorDictBase:
        out = multi_step(batch)
        steps = out.get("steps_to_next_obs")
        reward = out.get(("next", GROUP, "reward"))
        return out.set((GROUP, "steps_to_next_obs"), steps[..., None, None].expand_as(reward))

    return n_step


#: the guards a compiled update keeps: which objects and closures it runs on, its tensors'
#: layouts and the global state; the Python values it reads (lr, tau, clip norm) are fixed for a
#: MADDPG's life, and the thousands of guards on them cost about a tenth of an update
_KEPT_GUARDS = frozenset(
    {
        "ID_MATCH",
        "CLOSURE_MATCH",
        "WEAKREF_ALIVE",
        "TENSOR_MATCH",
        "DUPLICATE_INPUT",
        "SHAPE_ENV",
        "GRAD_MODE",
        "GLOBAL_STATE",
        "DEFAULT_DEVICE",
        "TORCH_FUNCTION_STATE",
        "DETERMINISTIC_ALGORITHMS",
        "AUTOGRAD_SAVED_TENSORS_HOOKS",
    }
)


def _identity_and_tensor_guards(entries: list) -> list[bool]:
    return [entry.guard_type in _KEPT_GUARDS for entry in entries]


def _skipping_guards(skip: bool) -> AbstractContextManager:
    return torch.compiler.set_stance(skip_guard_eval_unsafe=True) if skip else nullcontext()


def _own_code(fn: Callable) -> Callable:
    """``fn`` with a copy of its code object: dynamo keeps compiled graphs per code object, and
    with guards skipped a compiled update with the projection loss, made after one without,
    ran that one's graph (``tests/test_maddpg.py``)."""
    return types.FunctionType(
        fn.__code__.replace(), fn.__globals__, fn.__name__, fn.__defaults__, fn.__closure__
    )


def make_update(
    loss: DDPGLoss,
    optimiser: torch.optim.Optimizer,
    target_updater: SoftUpdate,
    max_grad_norm: float,
    policy: TensorDictModuleBase | None = None,
    projection: ProjectionLoss | None = None,
    compile_options: dict | None = None,
) -> Callable[[TensorDictBase], TensorDictBase]:
    """One gradient step of actor and critic (one backward through both losses, clipped
    jointly), the optimiser step and the soft target update. With ``projection``, the actor's
    loss adds its term for ``policy``'s action on the batch's first samples. With
    ``compile_options``, the losses and the step are each one ``torch.compile`` call, the
    projection's QP in the losses' graph (a sample that needs the solver's repair makes it
    solve the minibatch again, compiled apart), and the backward runs between them; from the
    third call with a batch size, dynamo's guards are skipped."""
    parameters = list(loss.parameters())
    samples = None if projection is None else projection.samples
    fused = compile_options is not None and projection is not None

    def objective(
        batch: TensorDictBase,
    ) -> tuple[Tensor, TensorDictBase, Tensor | None, Tensor | None, Tensor | None]:
        losses = loss(batch)
        action = target = repair = None
        if projection is not None:
            # the actor's forward once more: DDPGLoss does not return the action it evaluated
            sub = batch.select(*policy.in_keys)[:samples]
            action = policy(sub).get(policy.out_keys[-1])
        if fused:  # one compiled call: the QP's own graphs cost more to call than to run here
            target, repair = projection.unrepaired_target(batch, action)
        total = losses["loss_actor"] + losses["loss_value"]
        return total, losses.select("loss_actor", "loss_value"), action, target, repair

    # the optimiser's own step: its wrappers run step hooks (this optimiser has none) and switch
    # the grad mode between graph breaks, which split a compiled step; no_grad switches it here
    optimiser_step = inspect.unwrap(type(optimiser).step)

    def step() -> None:
        torch.nn.utils.clip_grad_norm_(parameters, max_grad_norm)
        with torch.no_grad():
            optimiser_step(optimiser)
        for parameter in parameters:  # zero_grad(), which dynamo does not trace
            parameter.grad = None
        target_updater.step()

    if compile_options is not None:
        # compiled apart: a backward inside one compiled function is a graph break, at which
        # dynamo traces everything before it a second time
        objective_options = {**compile_options, **FUSION_OPTIONS} if fused else compile_options
        objective = torch.compile(_own_code(objective), options=objective_options)
        step = torch.compile(_own_code(step), options=compile_options)

    def update(batch: TensorDictBase, warm: bool = False) -> TensorDictBase:
        # warm: the two compiled calls skip their guards; the projection's own QP keeps them:
        # its graphs compile when a minibatch first needs the repair, however late
        with _skipping_guards(warm):
            total, losses, action, target, repair = objective(batch)
        if projection is not None:
            if target is None or repair:
                target = projection.target(batch, action, compile=compile_options is not None)
            distance = projection_distance(action, target)
            losses.set("loss_projection", distance)
            total = total + projection.weight * distance
        total.backward()
        with _skipping_guards(warm):
            step()
        return losses.detach()

    if compile_options is None:
        return update
    calls: Counter[tuple] = Counter()

    def compiled_update(batch: TensorDictBase) -> TensorDictBase:
        # two calls compile every graph of a batch size and grad mode; from then on nothing the
        # guards check changes (the update's tensors are its own, its batches one layout), so
        # they are skipped (4-5% of an update); a graph that is still missing raises
        signature = (batch.batch_size, torch.is_grad_enabled())
        losses = update(batch, warm=calls[signature] >= 2)
        calls[signature] += 1
        return losses

    return compiled_update


def _network(
    cfg: MADDPGConfig,
    n_agents: int,
    in_features: int,
    out_features: int,
    centralised: bool,
    device: torch.device,
) -> nn.Module:
    """One network per agent: :class:`BatchedMLP`, or TorchRL's ``MultiAgentMLP`` (which also
    shares parameters)."""
    if cfg.networks == Networks.batched and not cfg.share_parameters:
        return BatchedMLP(
            n_agents,
            in_features,
            out_features,
            cfg.hidden,
            cfg.depth,
            centralised,
            ACTIVATIONS[cfg.activation],
            device,
        )
    return MultiAgentMLP(
        n_agent_inputs=in_features,
        n_agent_outputs=out_features,
        n_agents=n_agents,
        centralised=centralised,
        share_params=cfg.share_parameters,
        device=device,
        depth=cfg.depth,
        num_cells=cfg.hidden,
        activation_class=ACTIVATIONS[cfg.activation],
    )


def make_maddpg(
    env: EnvBase,
    cfg: MADDPGConfig,
    safety_module: nn.Module | None = None,
    projection: ProjectionLoss | None = None,
) -> MADDPG:
    """Assemble MADDPG for ``env`` (its ``"agents"`` group, README "Data contract").

    Args:
        safety_module: if given (a :func:`~safe_marl.safety.make_safety_module`), the *loss*
            differentiates through it: the critic sees, and the actor's gradient flows through,
            the safe action ``safety(policy(obs))``.
        projection: the projection loss; each replayed transition then carries its safe set
            (:data:`SAFE_SET_KEYS`).
    """
    action_spec = env.full_action_spec_unbatched[GROUP, "action"]
    n_agents, act_dim = action_spec.shape
    obs_dim = env.full_observation_spec_unbatched[GROUP, "observation"].shape[-1]
    device = env.device

    actor_net = _network(cfg, n_agents, obs_dim, act_dim, False, device)
    policy = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=[(GROUP, "observation")], out_keys=[(GROUP, "param")]),
        spec=action_spec,
        in_keys=[(GROUP, "param")],
        out_keys=[(GROUP, "action")],
        distribution_class=TanhDelta,
        # safe=False: TanhDelta's clamped tanh refuses torch.compile; a deterministic actor
        # needs no atanh
        distribution_kwargs={
            "low": action_spec.space.low,
            "high": action_spec.space.high,
            "safe": False,
        },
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
    critic_net = _network(cfg, n_agents, obs_dim + act_dim, 1, cfg.centralised_critic, device)
    critic = ValueOperator(
        critic_net,
        in_keys=[(GROUP, "observation"), (GROUP, "action")],
        out_keys=[(GROUP, "state_action_value")],
    )
    loss_actor = policy if safety_module is None else TensorDictSequential(policy, safety_module)
    loss = DDPGLoss(
        actor_network=loss_actor,
        value_network=critic,
        delay_actor=True,
        delay_value=True,
        loss_function="l2",
    )
    loss.set_keys(
        state_action_value=(GROUP, "state_action_value"),
        reward=(GROUP, "reward"),
        done=(GROUP, "done"),
        terminated=(GROUP, "terminated"),
    )
    loss.make_value_estimator(ValueEstimators.TD0, gamma=cfg.gamma)
    # n-step targets discount the bootstrap by gamma ** steps, read per agent like the reward
    loss.value_estimator.set_keys(steps_to_next_obs=(GROUP, "steps_to_next_obs"))
    target_updater = SoftUpdate(loss, tau=cfg.tau)
    # foreach: one kernel per step for all parameters instead of one per parameter
    optimiser = torch.optim.Adam(loss.parameters(), cfg.lr, foreach=True)
    if cfg.compile and safety_module is not None:
        raise ValueError(
            "algorithm.compile=true cannot compile the update through the differentiable "
            "shield (shield.differentiable=true); set algorithm.compile=false"
        )
    options = {
        # tanh as 2 / (1 + exp(-2x)) - 1: inductor's CPU tanh is several times slower
        "cpp.use_decompose_tanh": True,
        "guard_filter_fn": _identity_and_tensor_guards,
    }
    update = make_update(
        loss,
        optimiser,
        target_updater,
        cfg.max_grad_norm,
        policy,
        projection,
        options if cfg.compile else None,
    )
    return MADDPG(policy, explore, loss, target_updater, optimiser, update)
