"""safe_marl: safe multi-agent RL with decentralized multiple control barrier functions."""

__version__ = "0.1.0"
