"""The safety layer: barrier rows, the exact batched QP and the CBF shield."""

from safe_marl.safety.constraints import BarrierConfig, collision_rows
from safe_marl.safety.qp import QPSolution, solve_safety_qp
from safe_marl.safety.shield import (
    CBFSafetyFilter,
    CBFShield,
    delayed_states,
    filter_keys,
    make_safety_module,
)

__all__ = [
    "BarrierConfig",
    "CBFSafetyFilter",
    "CBFShield",
    "QPSolution",
    "collision_rows",
    "delayed_states",
    "filter_keys",
    "make_safety_module",
    "solve_safety_qp",
]
