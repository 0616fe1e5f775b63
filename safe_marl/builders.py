"""Build the environments a run needs from its config."""

from __future__ import annotations

from torchrl.envs import EnvBase, TransformedEnv

from safe_marl.config import ShieldConfig
from safe_marl.envs import PatrolConfig, PatrolEnv
from safe_marl.safety import CBFSafetyFilter, CBFShield


def make_safety_filter(env_cfg: PatrolConfig, shield_cfg: ShieldConfig) -> CBFSafetyFilter:
    """The patrol task's CBF filter: its agents, walls and action bound."""
    return CBFSafetyFilter(env_cfg.agent_radius, env_cfg.a_max, shield_cfg.barrier,
                           env_cfg.arena_half_size, bound=shield_cfg.bound)


def make_env(env_cfg: PatrolConfig, shield_cfg: ShieldConfig, num_envs: int, seed: int,
             device: str = "cpu") -> EnvBase:
    """``PatrolEnv``, wrapped in the ``CBFShield`` when ``shield_cfg.enabled``."""
    env = PatrolEnv(num_envs=num_envs, config=env_cfg, device=device, seed=seed)
    if not shield_cfg.enabled:
        return env
    return TransformedEnv(env, CBFShield(make_safety_filter(env_cfg, shield_cfg)))
