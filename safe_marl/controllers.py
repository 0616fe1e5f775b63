"""Reference controllers: the yardstick a shield's cost to the task is measured with."""

from __future__ import annotations

from tensordict import NestedKey
from tensordict.nn import TensorDictModule
from torch import Tensor, nn

from safe_marl.components import clip_to_norm


def go_to_target(
    position: Tensor, velocity: Tensor, target: Tensor, kp: float, kd: float, a_max: float
) -> Tensor:
    """The PD law ``a = kp (target - p) - kd v``, scaled radially onto ``||a|| <= a_max``."""
    return clip_to_norm(kp * (target - position) - kd * velocity, a_max)


class GoToTarget(nn.Module):
    """:func:`go_to_target` as a module (the gains are its configuration)."""

    def __init__(self, a_max: float, kp: float = 4.0, kd: float = 3.0) -> None:
        super().__init__()
        if not (0 < a_max < float("inf") and 0 <= kp < float("inf") and 0 <= kd < float("inf")):
            raise ValueError(
                f"GoToTarget needs finite a_max > 0, kp >= 0, kd >= 0; got {a_max}, {kp}, {kd}"
            )
        self.a_max, self.kp, self.kd = a_max, kp, kd

    def forward(self, position: Tensor, velocity: Tensor, target: Tensor) -> Tensor:
        return go_to_target(position, velocity, target, self.kp, self.kd, self.a_max)


def make_go_to_target_policy(
    a_max: float, kp: float = 4.0, kd: float = 3.0, group: str = "agents"
) -> TensorDictModule:
    """Every agent steers to its current ``(group, "target")``: a TorchRL policy writing
    ``(group, "action")`` (kp 4, kd 3: the patrol task's reference gains)."""
    keys: list[NestedKey] = [(group, k) for k in ("position", "velocity", "target")]
    return TensorDictModule(GoToTarget(a_max, kp, kd), in_keys=keys, out_keys=[(group, "action")])
