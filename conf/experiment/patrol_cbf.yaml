# @package _global_
# MADDPG-CBF on the patrol task: every executed action goes through the CBF shield (the exact
# discrete barrier; shield=cbf_paper for the paper's inverse barrier).
defaults:
  - override /env: patrol
  - override /shield: cbf
