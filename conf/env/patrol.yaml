# The paper's patrol task (Section V); defaults in safe_marl.envs.config.PatrolConfig.
n_agents: 2
n_obstacles: 3
a_max: 1.0
dt: 0.1
max_steps: 100
d_s: 0.075
d_c: 0.05
