# Root config. Every key is validated against safe_marl.config.Config (a wrong key or type
# fails at start). Experiments live in conf/experiment and are selected with +experiment=NAME.
defaults:
  - schema
  - env: patrol
  - shield: cbf
  - algorithm: maddpg
  - logger: csv
  - _self_
