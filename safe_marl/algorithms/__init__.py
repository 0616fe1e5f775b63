"""Algorithms assembled from TorchRL parts."""

from safe_marl.algorithms.maddpg import MADDPGConfig, make_maddpg

__all__ = ["MADDPGConfig", "make_maddpg"]
