"""Environments: the batched patrol task and its PettingZoo view."""

from safe_marl.envs.config import PatrolConfig
from safe_marl.envs.patrol import PatrolEnv
from safe_marl.envs.pettingzoo_view import PatrolParallelEnv

__all__ = ["PatrolConfig", "PatrolEnv", "PatrolParallelEnv"]
