# MADDPG (Algorithm 1) from TorchRL parts: every default and its source is in
# safe_marl/algorithms/maddpg.py (MADDPGConfig); algorithm.centralised_critic=false gives
# independent DDPG.
# Training compiles the update (the library's default is eager): its ~15 s of compile are repaid
# within a default run (docs/performance.md).
compile: true
