# MADDPG (Algorithm 1) from TorchRL parts: every default and its source is in
# safe_marl/algorithms/maddpg.py (MADDPGConfig); algorithm.centralised_critic=false gives
# independent DDPG.
{}
