# @package _global_
# Beyond the paper: 8 agents (env.n_agents=16 for 16) with MADDPG-CBF. Agent 0 checks in, the
# others patrol random waypoints; each agent's QP keeps only its 4 nearest agents or obstacles
# (plus the walls), so its cost stays flat in the number of agents.
defaults:
  - override /env: patrol
  - override /shield: cbf_paper   # the paper's barrier; shield=cbf for the exact discrete one
env:
  n_agents: 8
  checkin_agents: [0]
  start_clearance: 0.02   # room for 16 agents' collision-free starts
shield:
  barrier:
    k_nearest: 4
train:
  episodes: 1000
