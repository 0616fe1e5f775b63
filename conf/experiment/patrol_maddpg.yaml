# @package _global_
# The unshielded baseline on the same task.
defaults:
  - override /env: patrol
  - override /shield: none
