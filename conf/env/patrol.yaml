# The paper's patrol task (Section V); defaults in safe_marl.envs.config.PatrolConfig.
n_agents: 2
n_obstacles: 3
a_max: 1.0
dt: 0.1
max_steps: 100
d_s: 0.075
d_c: 0.05
# Ours, not the paper's: shaping that pays 300 per unit of distance closed to the current target
# (30 per step at speed 1 against ~200 from eqs. 19-20). Eq. 20's bonus alone, only within
# d_c = 0.05, left check-ins at ~0.01 per episode after 5,000 episodes; 0 restores the paper.
reward_progress: 300.0
# true: torch.compile the step's arithmetic (2x faster at 4,096 envs; a ~20 s compile first).
compile: false
