# @package _global_
# MADDPG-CBF whose actor loss differentiates through the safety layer (beyond the paper).
defaults:
  - override /env: patrol
  - override /shield: cbf
shield:
  differentiable: true
