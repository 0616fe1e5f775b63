# @package _global_
# MADDPG-CBF on the patrol task: every executed action goes through the CBF shield.
defaults:
  - override /env: patrol
  - override /shield: cbf_paper   # the paper's barrier; shield=cbf for the exact discrete one
