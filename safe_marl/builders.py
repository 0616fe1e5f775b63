"""Build the environments and safety layers a run needs from its config."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.envs import Compose, EnvBase, TransformedEnv

from safe_marl.algorithms.maddpg import SAFE_SET_KEYS
from safe_marl.config import ShieldConfig
from safe_marl.envs import PatrolConfig, PatrolEnv
from safe_marl.safety import (
    CBFSafetyFilter,
    CBFShield,
    delayed_states,
    filter_keys,
    make_safety_module,
)

#: the neighbours' accelerations ``cooperation="observed"`` reads: last step's applied ones
NEIGHBOUR_ACCELERATION = ("agents", "applied_acceleration")


def make_safety_filter(env_cfg: PatrolConfig, shield_cfg: ShieldConfig) -> CBFSafetyFilter:
    """The patrol task's CBF filter: its agents, walls and action bound."""
    if shield_cfg.bound != "norm":
        raise ValueError(
            "shield.bound must be 'norm' for PatrolEnv: the env scales every action "
            "onto ||a|| <= a_max, which would move a box-bounded safe action"
        )
    return CBFSafetyFilter(
        env_cfg.agent_radius,
        env_cfg.a_max,
        shield_cfg.barrier,
        env_cfg.arena_half_size,
        bound=shield_cfg.bound,
        right_hand_turn=shield_cfg.right_hand_turn,
        compile=shield_cfg.compile,
    )


def shield_state_keys(env_cfg: PatrolConfig, shield_cfg: ShieldConfig) -> dict[str, NestedKey]:
    """The optional entries the shield reads, as :func:`~safe_marl.safety.filter_keys` keywords."""
    keys: dict[str, NestedKey] = {}
    if shield_cfg.barrier.cooperation == "observed":
        keys["neighbour_acceleration_key"] = NEIGHBOUR_ACCELERATION
    if env_cfg.noncooperative_agents and shield_cfg.noncooperative_barrier:
        keys["noncooperative_key"] = ("agents", "noncooperative")
    if shield_cfg.sensing_delay:
        keys["neighbour_position_key"] = ("agents", "perceived_position")
        keys["neighbour_velocity_key"] = ("agents", "perceived_velocity")
    return keys


def make_env(
    env_cfg: PatrolConfig, shield_cfg: ShieldConfig, num_envs: int, seed: int, device: str = "cpu"
) -> EnvBase:
    """``PatrolEnv``, wrapped in the ``CBFShield`` when ``shield_cfg.enabled``."""
    env = PatrolEnv(num_envs=num_envs, config=env_cfg, device=device, seed=seed)
    if not shield_cfg.enabled:
        return env
    shield = CBFShield(
        make_safety_filter(env_cfg, shield_cfg), **shield_state_keys(env_cfg, shield_cfg)
    )
    if shield_cfg.sensing_delay:
        return TransformedEnv(env, Compose(delayed_states(shield_cfg.sensing_delay), shield))
    return TransformedEnv(env, shield)


def make_shield_module(env_cfg: PatrolConfig, shield_cfg: ShieldConfig) -> TensorDictModule:
    """The same safety layer as a ``TensorDictModule`` on batches (differentiable: the actor
    loss may train through it)."""
    return make_safety_module(
        make_safety_filter(env_cfg, shield_cfg), **shield_state_keys(env_cfg, shield_cfg)
    )


def make_safe_set_rows(
    env_cfg: PatrolConfig, shield_cfg: ShieldConfig
) -> Callable[[TensorDictBase], TensorDictBase]:
    """What the projection loss measures the actor's distance to, written into collected
    transitions at :data:`~safe_marl.algorithms.maddpg.SAFE_SET_KEYS`: the shield's rows at each
    transition's state (:meth:`~safe_marl.safety.CBFSafetyFilter.rows`), every required
    distance ``shield_cfg.projection_margin`` larger. Once per transition, not per replay."""
    barrier = shield_cfg.barrier
    tighter = dataclasses.replace(barrier, margin=barrier.margin + shield_cfg.projection_margin)
    safety_filter = make_safety_filter(
        env_cfg, dataclasses.replace(shield_cfg, barrier=tighter, compile=False)
    )
    state_keys, _ = filter_keys(**shield_state_keys(env_cfg, shield_cfg))
    del state_keys["action"]

    def with_safe_set(transitions: TensorDictBase) -> TensorDictBase:
        with torch.no_grad():
            rows = safety_filter.rows(**{k: transitions.get(v) for k, v in state_keys.items()})
        for key, value in zip(SAFE_SET_KEYS, rows, strict=True):
            transitions.set(key, value)
        return transitions

    return with_safe_set
