# Root config. Every key is validated against safe_marl.config.Config (a wrong key or type
# fails at start). Experiments live in conf/experiment and are selected with +experiment=NAME.
defaults:
  - schema
  - env: patrol
  - shield: cbf
  - algorithm: maddpg
  - logger: csv
  - _self_

task: train
seed: 0
device: cpu
threads: 1
resume: null
train:
  episodes: 5000
  num_envs: 50
  eval_every: 500
  eval_episodes: 50
  checkpoint_every: 500
