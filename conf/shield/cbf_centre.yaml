# The discrete shield with its obstacle rows on the centre normal, no wedge rows and half the
# action bound counted on for braking (docs/safety.md compares it with the default); the studies
# of docs/learning.md and the README's "The policy learns safety" were measured with it.
defaults:
  - cbf
  - _self_
barrier:
  braking_fraction: 0.5
  obstacle_plane: centre
  wedge_rows: false
projection_loss: 0  # the studies measured with it had no projection loss
