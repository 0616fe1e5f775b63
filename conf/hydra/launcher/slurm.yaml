# @package hydra.launcher
# Slurm through submitit, for users with a cluster:
#   pip install -e ".[cluster]"
#   python train.py -m hydra/launcher=slurm +experiment=patrol_cbf,patrol_maddpg seed=0,1,2,3,4
# (hydra/launcher=submitit_slurm works too, with the plugin's defaults.) One job per run; a
# 5,000-episode run needs about 2 cores and 2 GB.
defaults:
  - submitit_slurm

timeout_min: 60
cpus_per_task: 2
mem_gb: 4
nodes: 1
tasks_per_node: 1
partition: null
array_parallelism: 32
