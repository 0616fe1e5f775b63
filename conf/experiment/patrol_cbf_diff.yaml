# @package _global_
# MADDPG-CBF whose actor loss differentiates through the safety layer (beyond the paper).
defaults:
  - override /env: patrol
  - override /shield: cbf_paper   # the paper's barrier; shield=cbf for the exact discrete one
shield:
  differentiable: true
  compile: false  # its backward graphs compile for minutes
algorithm:
  compile: false  # the update cannot compile through the differentiable shield
  # every update runs the QP's backward eagerly: 300 updates per batch would take hours
  updates_per_batch: 50
  lr: 1e-3
  n_steps: 1
