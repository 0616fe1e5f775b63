"""Structured (dataclass) configs: the schema Hydra validates every run's settings against."""

from __future__ import annotations

from dataclasses import dataclass, field

from hydra.core.config_store import ConfigStore

from safe_marl.envs.config import PatrolConfig
from safe_marl.safety.constraints import BarrierConfig


@dataclass
class ShieldConfig:
    """``enabled=false`` is the unshielded baseline."""

    enabled: bool = True
    bound: str = "norm"
    barrier: BarrierConfig = field(default_factory=BarrierConfig)


@dataclass
class RolloutConfig:
    """A random-policy rollout: collision statistics of uniformly random actions."""

    episodes: int = 1000
    num_envs: int = 250


@dataclass
class Config:
    seed: int = 0
    device: str = "cpu"
    env: PatrolConfig = field(default_factory=PatrolConfig)
    shield: ShieldConfig = field(default_factory=ShieldConfig)
    rollout: RolloutConfig = field(default_factory=RolloutConfig)


def register_configs() -> None:
    """Register the schema as ``schema`` so ``conf/config.yaml`` can extend it."""
    ConfigStore.instance().store(name="schema", node=Config)
