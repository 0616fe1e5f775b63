"""The exact batched safety QP (eq. 9): :func:`solve_safety_qp` and the stages the shield's
compiled graphs run (:mod:`safe_marl.safety.qp.solver`)."""

from safe_marl.safety.qp.solver import (
    QPSolution,
    batch_pass,
    degenerate_instances,
    finish,
    prepare_instances,
    screened_instances,
    solve_components,
    solve_prepared,
    solve_safety_qp,
    unrepaired_solution,
    unrolls,
)

__all__ = [
    "QPSolution",
    "batch_pass",
    "degenerate_instances",
    "finish",
    "prepare_instances",
    "screened_instances",
    "solve_components",
    "solve_prepared",
    "solve_safety_qp",
    "unrepaired_solution",
    "unrolls",
]
