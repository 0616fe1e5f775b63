"""Reference controllers: the yardstick a shield's cost to the task is measured with."""

from __future__ import annotations

import torch
from tensordict import NestedKey
from tensordict.nn import TensorDictModule
from torch import Tensor, nn

from safe_marl.components import clip_to_norm

#: ``(kp, kd)`` of the patrol task's reference controller
REFERENCE_GAINS = (4.0, 3.0)


def go_to_target(
    position: Tensor, velocity: Tensor, target: Tensor, kp: float, kd: float, a_max: float
) -> Tensor:
    """The PD law ``a = kp (target - p) - kd v``, scaled radially onto ``||a|| <= a_max``."""
    return clip_to_norm(kp * (target - position) - kd * velocity, a_max)


def around_obstacles(
    position: Tensor,
    velocity: Tensor,
    target: Tensor,
    obstacle_position: Tensor,
    obstacle_radius: Tensor,
    kp: float,
    kd: float,
    a_max: float,
) -> Tensor:
    """:func:`go_to_target` with its position error turned onto the tangent of the first obstacle
    the straight line to the target crosses (the first leg of the shortest path around it), at
    the error's length; unblocked agents get the PD law itself.

    ``position``, ``velocity``, ``target`` ``[*B, n, d]``; ``obstacle_position`` ``[*B, m, d]``;
    ``obstacle_radius`` ``[*B, m]``, the distance the agent's centre must keep from each centre.
    """
    if obstacle_position.shape[-2] == 0:  # nothing to go around
        return go_to_target(position, velocity, target, kp, kd, a_max)
    error = target - position
    length = error.norm(dim=-1, keepdim=True)
    heading = error / length.clamp_min(1e-12)
    to_centre = obstacle_position.unsqueeze(-3) - position.unsqueeze(-2)  # [*B, n, m, d]
    along = (to_centre * heading.unsqueeze(-2)).sum(-1)
    miss = (to_centre - along.unsqueeze(-1) * heading.unsqueeze(-2)).norm(dim=-1)
    radius = obstacle_radius.unsqueeze(-2).expand_as(miss)
    blocked = (along > 0) & (along < length) & (miss < radius)
    first = along.masked_fill(~blocked, float("inf")).argmin(-1, keepdim=True)  # [*B, n, 1]
    centre = to_centre.gather(-2, first.unsqueeze(-1).expand(*first.shape, error.shape[-1]))
    centre, radius = centre.squeeze(-2), radius.gather(-1, first)
    distance = centre.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    e = centre / distance
    # the tangent lies in the plane of e and the heading, on the heading's side of e
    side = heading - (heading * e).sum(-1, keepdim=True) * e
    fallback = torch.zeros_like(e)
    fallback[..., 0], fallback[..., 1] = -e[..., 1], e[..., 0]  # target straight behind the centre
    side = torch.where(side.norm(dim=-1, keepdim=True) > 1e-9, side, fallback)
    side = side / side.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    sin = (radius / distance).clamp(max=1.0)
    tangent = (1 - sin**2).sqrt() * e + sin * side
    steered = torch.where(blocked.any(-1, keepdim=True), length * tangent, error)
    return go_to_target(position, velocity, position + steered, kp, kd, a_max)


class GoToTarget(nn.Module):
    """:func:`go_to_target` as a module (the gains are its configuration)."""

    def __init__(
        self, a_max: float, kp: float = REFERENCE_GAINS[0], kd: float = REFERENCE_GAINS[1]
    ) -> None:
        super().__init__()
        if not (0 < a_max < float("inf") and 0 <= kp < float("inf") and 0 <= kd < float("inf")):
            raise ValueError(
                f"GoToTarget needs finite a_max > 0, kp >= 0, kd >= 0; got {a_max}, {kp}, {kd}"
            )
        self.a_max, self.kp, self.kd = a_max, kp, kd

    def forward(self, position: Tensor, velocity: Tensor, target: Tensor) -> Tensor:
        return go_to_target(position, velocity, target, self.kp, self.kd, self.a_max)


def make_go_to_target_policy(
    a_max: float,
    kp: float = REFERENCE_GAINS[0],
    kd: float = REFERENCE_GAINS[1],
    group: str = "agents",
) -> TensorDictModule:
    """Every agent steers to its current ``(group, "target")``: a TorchRL policy writing
    ``(group, "action")`` (by default with :data:`REFERENCE_GAINS`)."""
    keys: list[NestedKey] = [(group, k) for k in ("position", "velocity", "target")]
    return TensorDictModule(GoToTarget(a_max, kp, kd), in_keys=keys, out_keys=[(group, "action")])
