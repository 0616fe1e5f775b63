# The paper's shield: the inverse barrier B = 1/h with Gamma = 1 and the sampled-data margin
# (docs/safety.md). The committed paper and swarm reports were produced with it.
defaults:
  - cbf
  - _self_
barrier:
  barrier: inverse
  gamma: 1.0
  braking_fraction: 0.5
projection_loss: 0  # its committed reports were trained without the projection loss
