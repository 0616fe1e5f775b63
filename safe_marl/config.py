"""Structured (dataclass) configs: the schema Hydra validates every run's settings against."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from enum import StrEnum

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from safe_marl.algorithms.maddpg import MADDPGConfig
from safe_marl.checks import choice
from safe_marl.envs.config import PatrolConfig
from safe_marl.safety.constraints import BarrierConfig, sampled_data_margin


class Bound(StrEnum):
    """The action bound: ``||u|| <= a_max`` (the paper) or ``|u_i| <= a_max``."""

    norm = "norm"
    box = "box"


class LearnFrom(StrEnum):
    """What the critic learns from: the applied ``safe`` action (Algorithm 1) or the
    ``nominal`` one."""

    safe = "safe"
    nominal = "nominal"


class LoggerBackend(StrEnum):
    """A ``torchrl.record.loggers.get_logger`` type."""

    csv = "csv"
    tensorboard = "tensorboard"
    wandb = "wandb"


class Task(StrEnum):
    """What ``train.py`` does."""

    train = "train"
    random_rollout = "random_rollout"
    #: the deterministic policy of the run at ``resume`` (safe_marl.evaluation)
    evaluate = "evaluate"


@dataclass
class ShieldConfig:
    """``enabled=false`` is the unshielded baseline."""

    enabled: bool = True
    bound: Bound = Bound.norm
    barrier: BarrierConfig = field(default_factory=BarrierConfig)
    #: what the critic learns from: the applied ``safe`` action (Algorithm 1) or the ``nominal``
    learn_from: LearnFrom = LearnFrom.safe
    #: the actor loss differentiates through the safety layer
    differentiable: bool = False
    #: degrees by which an agent's nominal action is turned clockwise before the projection
    #: while it pushes into a neighbour's barrier row, so that agents that block each other pass
    #: on their right instead of stopping (0: the plain projection of eq. 9; docs/safety.md)
    right_hand_turn: float = 0.0
    #: run the QP search through torch.compile (faster on large batches; compiles for ~10-30 s)
    compile: bool = False
    #: use the non-cooperative barrier against the env's non-cooperative agents (false: treat
    #: them as cooperative, the comparison in docs/beyond.md)
    noncooperative_barrier: bool = True
    #: steps by which each agent perceives the other agents' states late (0: no delay)
    sensing_delay: int = 0
    #: beyond the paper: each agent's training reward loses this times its correction
    #: ``||u_safe - u_nominal||^p`` per step (0: off), so the policy learns to need the shield less
    correction_penalty: float = 0.0
    #: ``p`` of the correction penalty: 2 charges small corrections almost nothing, 1 charges
    #: every intervention in proportion to its size
    correction_penalty_power: float = 2.0
    #: beyond the paper: the actor's loss adds this times ``||u - P(u)||^2``, the squared
    #: distance of its action ``u`` on replayed states to the shield's safe action ``P(u)``
    #: (0: off), so that the actor learns to propose what the shield would let through
    projection_loss: float = 0.0
    #: extra distance of the projection loss's safe set beyond the shield's (added to the
    #: barrier's ``margin``): the actor learns to keep this much further from every entity than
    #: the shield requires, so that small errors of its action leave the shield nothing to do
    projection_margin: float = 0.0
    #: the projection loss on this many samples of each minibatch (its first, so uniform draws
    #: too), the QP's cost growing with them; ``None``: all ``algorithm.batch_size``
    projection_samples: int | None = None

    def __post_init__(self) -> None:
        self.learn_from = choice(LearnFrom, self.learn_from, "shield.learn_from")
        if not 0 <= self.correction_penalty < float("inf"):
            raise ValueError(
                f"shield.correction_penalty must be finite and >= 0, got {self.correction_penalty}"
            )
        unused = [n for n in ("correction_penalty", "projection_loss") if getattr(self, n)]
        if not self.enabled and unused:
            raise ValueError(
                f"shield.{unused[0]} trains against the shield, but shield.enabled=false"
            )
        if not 0 <= self.projection_loss < float("inf"):
            raise ValueError(
                f"shield.projection_loss must be finite and >= 0, got {self.projection_loss}"
            )
        if self.projection_samples is not None and self.projection_samples < 1:
            raise ValueError(
                f"shield.projection_samples must be >= 1 (or null: all), got "
                f"{self.projection_samples}"
            )
        if self.projection_samples is not None and not self.projection_loss:
            raise ValueError(
                "shield.projection_samples sets the projection loss's samples, but "
                "shield.projection_loss=0"
            )
        if not 0 <= self.projection_margin < float("inf"):
            raise ValueError(
                f"shield.projection_margin must be finite and >= 0, got {self.projection_margin}"
            )
        if not 0 < self.correction_penalty_power < float("inf"):
            raise ValueError(
                "shield.correction_penalty_power must be finite and > 0, got "
                f"{self.correction_penalty_power}"
            )
        self.bound = choice(Bound, self.bound, "shield.bound")
        if self.learn_from == "nominal" and self.differentiable:
            raise ValueError(
                "shield.learn_from=nominal with shield.differentiable=true would fit "
                "the critic on nominal actions but train the actor at safe ones"
            )
        if self.sensing_delay < 0:
            raise ValueError(f"shield.sensing_delay must be >= 0 steps, got {self.sensing_delay}")


@dataclass
class RolloutConfig:
    """A random-policy rollout: collision statistics of uniformly random actions."""

    episodes: int = 1000
    num_envs: int = 250


@dataclass
class TrainConfig:
    """Episodes are collected ``num_envs`` at a time; every env runs one full episode per
    collected batch, so each batch holds exactly ``num_envs`` complete training episodes."""

    episodes: int = 5000  # the paper: 5,000 episodes per run
    num_envs: int = 50
    eval_every: int = 500  # episodes between evaluations (0: only the final one)
    eval_episodes: int = 50
    checkpoint_every: int = 500  # episodes between checkpoints

    def __post_init__(self) -> None:
        for name in ("episodes", "num_envs", "eval_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"train.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("eval_every", "checkpoint_every"):
            if getattr(self, name) < 0:
                raise ValueError(f"train.{name} must be >= 0, got {getattr(self, name)}")


class LoggerMode(StrEnum):
    """Whether a wandb run syncs to the server (``online``) or stays in the run folder."""

    online = "online"
    offline = "offline"


@dataclass
class LoggerConfig:
    """The TorchRL logger of a run; ``tensorboard`` and ``wandb`` need their extras
    (``pip install -e ".[tensorboard]"`` / ``".[wandb]"``)."""

    backend: LoggerBackend = LoggerBackend.csv
    #: the wandb project
    project: str = "safe_marl"
    #: the experiment's name (default: the run folder's name)
    run_name: str | None = None
    #: wandb only
    mode: LoggerMode = LoggerMode.offline

    def __post_init__(self) -> None:
        self.backend = choice(LoggerBackend, self.backend, "logger.backend")
        self.mode = choice(LoggerMode, self.mode, "logger.mode")


@dataclass
class Config:
    #: ``train`` (MADDPG / MADDPG-CBF) or ``random_rollout`` (collision statistics)
    task: Task = Task.train
    seed: int = 0
    device: str = "cpu"
    #: torch intra-op threads, at most this job's share of the cores (:func:`thread_share`): 2
    #: makes a default run ~30% faster than 1 on 2 cores (docs/performance.md)
    threads: int = 2
    #: a previous run folder to continue from (its checkpoint; the replay buffer is not saved)
    resume: str | None = None
    env: PatrolConfig = field(default_factory=PatrolConfig)
    shield: ShieldConfig = field(default_factory=ShieldConfig)
    algorithm: MADDPGConfig = field(default_factory=MADDPGConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    rollout: RolloutConfig = field(default_factory=RolloutConfig)

    def __post_init__(self) -> None:
        self.task = choice(Task, self.task, "task")
        if self.threads < 1:
            raise ValueError(f"threads must be >= 1, got {self.threads}")
        samples = self.shield.projection_samples
        if samples is not None and samples > self.algorithm.batch_size:
            raise ValueError(
                f"shield.projection_samples={samples} exceeds the minibatch, "
                f"algorithm.batch_size={self.algorithm.batch_size}"
            )
        if self.task == Task.evaluate and not self.resume:
            raise ValueError("task=evaluate needs resume=<run folder> (the run to evaluate)")


def thread_share(threads: int, parallel_jobs: int, cores: int) -> int:
    """``threads``, at most ``cores // parallel_jobs`` (at least 1): jobs of a parallel sweep
    (``hydra/launcher=joblib hydra.launcher.n_jobs=2``) would otherwise contend for the cores,
    which makes each small kernel many times slower. ``parallel_jobs <= 0`` counts as joblib
    does: ``-1`` all cores, ``-2`` all but one."""
    if parallel_jobs <= 0:
        parallel_jobs = max(1, cores + 1 + parallel_jobs)
    return max(1, min(threads, cores // parallel_jobs))


def register_configs() -> None:
    """Register the schema as ``schema`` so ``conf/config.yaml`` can extend it, and the
    ``sampled_data_margin`` resolver the shield config uses to follow ``env.a_max``/``env.dt``."""
    ConfigStore.instance().store(name="schema", node=Config)
    if not OmegaConf.has_resolver("sampled_data_margin"):
        OmegaConf.register_new_resolver("sampled_data_margin", sampled_data_margin)


def to_config(dict_cfg: DictConfig) -> Config:
    """The run's :class:`Config` from Hydra's composed config; every dataclass validates its
    settings. Keys the schema does not know (Hydra's ``+key=value`` adds any) are an error
    naming them: ``OmegaConf.to_object`` would drop them silently."""
    unknown = _unknown_keys(dict_cfg, Config)
    if unknown:
        raise ValueError(f"unknown settings {unknown}: not in the schema (safe_marl/config.py)")
    return OmegaConf.to_object(dict_cfg)


def _unknown_keys(node: DictConfig, schema: type, prefix: str = "") -> list[str]:
    fields = {f.name: f for f in dataclasses.fields(schema)}
    unknown = []
    for key in node.keys():
        if key not in fields:
            unknown.append(f"{prefix}{key}")
            continue
        child = OmegaConf.get_type(node, key)
        if dataclasses.is_dataclass(child) and isinstance(node[key], DictConfig):
            unknown += _unknown_keys(node[key], child, f"{prefix}{key}.")
    return unknown
