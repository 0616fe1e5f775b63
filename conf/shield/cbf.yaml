# Decentralized multiple CBFs (eq. 8) solved by the exact batched QP (eq. 9).
enabled: true
bound: norm
learn_from: safe          # Algorithm 1: the critic learns from the applied (safe) action
differentiable: false     # true: the actor loss differentiates through the safety layer
compile: false            # true: torch.compile the barrier rows and the QP (faster at every batch)
noncooperative_barrier: true  # false: treat the env's non-cooperative agents as cooperative
sensing_delay: 0          # steps by which agents perceive each other late
barrier:
  d_s: ${env.d_s}
  barrier: discrete       # exact zero-order-hold rows (docs/safety.md); the paper's "inverse" B = 1/h, or "linear"
  gamma: 0.3              # discrete: decay in (0, 1] near each edge; inverse: Gamma of dB/dt <= Gamma / B (eq. 7)
  decay_distance: 0.05    # discrete: the stretch of each barrier's edge approached with the decay gamma
  dt: ${env.dt}
  margin: ${sampled_data_margin:${.barrier},${env.a_max},${env.dt}}  # 0 for discrete, else 2 a_max dt^2
  braking_fraction: 0.5   # share of a_max each barrier may use for braking
  cooperation: split      # Wang-Ames-Egerstedt responsibility split; "observed" uses a_b
  sensing_radius: ${env.sensing_radius}
  noncooperative_a_max: ${env.noncooperative_a_max}  # assumed bound of non-cooperative agents
  neighbour_lag: 0.0      # seconds of constant-velocity prediction of perceived neighbours
  neighbour_margin: 0.0   # extra distance to neighbours (absorbs the prediction error)
