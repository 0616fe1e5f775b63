# MADDPG (Algorithm 1) from TorchRL parts; defaults and their sources in
# safe_marl/algorithms/maddpg.py (MADDPGConfig). centralised_critic=false gives independent DDPG.
centralised_critic: true
share_parameters: false
hidden: 64              # openai/maddpg
depth: 2                # openai/maddpg
lr: 1.0e-3              # openai/maddpg uses 1e-2 at one update per 100 env steps
gamma: 0.95             # openai/maddpg
tau: 0.01               # openai/maddpg
batch_size: 1024        # openai/maddpg
buffer_size: 1000000    # openai/maddpg
updates_per_batch: 50
max_grad_norm: 0.5      # openai/maddpg
sigma_init: 0.9         # TorchRL's MADDPG example
sigma_end: 0.1
anneal_frames: 200000
reward_scale: 0.01        # patrol rewards ~200 per step: O(1) TD targets under the 0.5 clip
