# @package _global_
# The unshielded baseline of swarm_cbf: the same 8-agent task without the shield.
defaults:
  - swarm_cbf
  - override /shield: none
