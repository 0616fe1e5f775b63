# Decentralized multiple CBFs (eq. 8) solved by the exact batched QP (eq. 9); every default is in
# safe_marl/config.py (ShieldConfig) and safe_marl/safety/constraints.py (BarrierConfig). What
# the shield knows of the env follows the env's settings:
barrier:
  d_s: ${env.d_s}
  dt: ${env.dt}
  margin: ${sampled_data_margin:${.barrier},${env.a_max},${env.dt}}  # 0 for discrete
  sensing_radius: ${env.sensing_radius}
  noncooperative_a_max: ${env.noncooperative_a_max}
# Training compiles the shield (the library's default is eager): repaid within a default run
# (docs/performance.md).
compile: true
# Training pulls the actor toward the shield's safe set (the projection loss, docs/learning.md):
# Patrolman II learns to check in where the default learner pushes into walls and stalls.
projection_loss: 10
