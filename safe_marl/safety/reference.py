"""Per-instance reference solver for the safety QP (tests and benchmarks only).

Solves the same problem as :func:`safe_marl.safety.qp.solve_safety_qp`,

``min 1/2 ||u - u_hat||^2  s.t.  A u <= b,  ||u||_2 <= a_max``  (``bound="norm"``) or
``|u_i| <= a_max``  (``bound="box"``),

one instance at a time with an off-the-shelf solver, in float64:

- ``bound="box"``: a plain QP, handed to :func:`qpsolvers.solve_qp` with the box as
  ``lb``/``ub`` (``solver`` in ``"daqp"``, ``"quadprog"``, ``"clarabel"``). quadprog raising
  ``ValueError`` and the others returning ``None`` both count as infeasible. daqp runs with
  ``primal_tol = dual_tol = 1e-12``: its default ``primal_tol = 1e-6`` leaves rows violated by
  less than that out of the active set, which near the vertex of two near-parallel rows moves
  the solution by up to ``1e-6 / angle`` (``~5e-4`` measured at angles ``~1e-3``).
- ``bound="norm"``: qpsolvers has no second-order cone, so the problem goes straight to
  Clarabel's conic API (the ``clarabel`` package qpsolvers wraps) as
  ``min 1/2 u^T I u - u_hat^T u  s.t.  h - G u in K`` with ``G = [A; 0; -I]``,
  ``h = [b; a_max; 0]`` and ``K = R_+^k x SOC(d + 1)`` (``(a_max, u) in SOC`` is
  ``||u|| <= a_max``), at tight tolerances (``tol_gap_abs = tol_gap_rel = tol_feas = 1e-10``,
  ``verbose = False``). Status ``Solved``/``AlmostSolved`` counts as solved,
  ``PrimalInfeasible``/``AlmostPrimalInfeasible`` as infeasible; any other status raises
  ``RuntimeError``. Only ``solver="clarabel"`` is accepted with this bound.

An interior-point solution is only accurate to about ``sqrt(tol)`` (``~1e-5``) on *degenerate*
instances, where a constraint is active with a zero multiplier (e.g. ``u_hat`` exactly on a row or
on the sphere). Clarabel's solutions (either bound) are therefore *polished*: the active set is
read off the solution (dual larger than slack, or slack below a threshold), the projection onto
that active set is computed in closed form (SVD null space ``N``: ``c + N N^T u_hat`` with ``c``
the affine set's minimal-norm point or, with the norm bound active, the point of the affine set on
the sphere nearest ``u_hat``), and it replaces Clarabel's point only if it passes a KKT
certificate (primal feasibility, least-squares multipliers ``>= 0`` and zero stationarity
residual, all within ``1e-9`` on normalised rows), i.e. only if it provably is the optimum.
Otherwise the raw solver point is kept. daqp and quadprog are active-set solvers: no polishing.

Rows with ``row_mask`` ``False`` or a zero normal are dropped, as in ``solve_safety_qp``; the
other rows are normalised (which does not change the problem).
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import scipy.sparse as sp

_BOX_SOLVERS = ("daqp", "quadprog", "clarabel")
_TIGHT = {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10}
_DAQP_TIGHT = {"primal_tol": 1e-12, "dual_tol": 1e-12}
#: KKT certificate tolerance of a polished point (normalised rows)
_CERT_TOL = 1e-9
#: slack thresholds tried, after the dual-vs-slack rule, to guess the active set
_SLACK_THRESHOLDS = (1e-9, 1e-7, 1e-5)


def _as_float64(x: Any) -> np.ndarray:
    """``x`` (numpy array, torch tensor or nested sequence) as a float64 numpy array."""
    if hasattr(x, "detach"):  # torch tensor, without importing torch here
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def _dense_csc(shape: tuple[int, int]) -> sp.csc_matrix:
    """A CSC matrix storing every entry explicitly: refill ``.data`` (column-major) to reuse it.

    Building a scipy sparse matrix from a dense one costs more than the Clarabel solve itself
    for these tiny problems; Clarabel copies the data when the solver is built.
    """
    m, n = shape
    return sp.csc_matrix(
        (np.zeros(m * n), np.tile(np.arange(m), n), np.arange(0, m * n + 1, m)), shape=shape
    )


# --------------------------------------------------------------------------------------------
# polishing (module docstring)


def _project_active(
    u_hat: np.ndarray, A_S: np.ndarray, b_S: np.ndarray, radius: float | None
) -> np.ndarray | None:
    """Nearest point to ``u_hat`` of ``{A_S u = b_S}`` (on ``||u|| = radius`` if given)."""
    d = u_hat.shape[0]
    if len(A_S):
        left, sv, vt = np.linalg.svd(A_S)
        rank = int((sv > 1e-10 * max(sv[0], 1.0)).sum())
        # minimal-norm point of the affine set (pseudo-inverse from the same SVD)
        c = vt[:rank].T @ ((left[:, :rank].T @ b_S) / sv[:rank])
        if np.abs(A_S @ c - b_S).max() > _CERT_TOL:
            return None  # inconsistent equalities
        null = vt[rank:].T  # [d, d - rank] orthonormal basis of the null space
    else:
        c, null = np.zeros(d), np.eye(d)
    w = null.T @ u_hat
    if radius is None:
        return c + null @ w
    rho2 = radius**2 - c @ c
    if rho2 < -_CERT_TOL or null.shape[1] == 0:
        return None if rho2 < -_CERT_TOL else c
    w_norm = np.linalg.norm(w)
    if w_norm <= 1e-12:
        return None  # a whole circle is equally near: the optimum is not this active set
    return c + null @ (np.sqrt(max(rho2, 0.0)) * w / w_norm)


def _certify(
    u: np.ndarray,
    u_hat: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    radius: float | None,
    active: np.ndarray,
    norm_on: bool,
) -> bool:
    """``u`` is feasible and satisfies KKT with multipliers on ``active`` (+ the norm bound)."""
    if np.any(A @ u - b > _CERT_TOL):
        return False
    if radius is not None and np.linalg.norm(u) > radius + _CERT_TOL:
        return False
    M = np.concatenate([A[active].T] + ([u[:, None]] if norm_on else []), axis=1)
    g = u_hat - u  # stationarity: u_hat - u = A_S^T lambda + mu u
    if M.shape[1] == 0:
        return bool(np.abs(g).max() <= _CERT_TOL)
    mult = np.linalg.lstsq(M, g, rcond=None)[0]
    residual = np.abs(M @ mult - g).max()
    return bool(residual <= _CERT_TOL * (1 + np.abs(u_hat).max()) and mult.min() >= -_CERT_TOL)


def _polish(
    x: np.ndarray,
    u_hat: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    radius: float | None,
    dual: np.ndarray | None = None,
    dual_norm: float | None = None,
) -> np.ndarray:
    """The KKT-certified projection onto the active set guessed from ``x``, else ``x``.

    ``A`` ``[k, d]`` has unit rows, ``radius`` is ``None`` without a norm bound, ``dual`` ``[k]``
    and ``dual_norm`` are the solver's multipliers when known.
    """
    slack = b - A @ x
    norm_slack = np.inf if radius is None else radius - np.linalg.norm(x)
    guesses = []
    if dual is not None:
        guesses.append((dual > slack, dual_norm is not None and dual_norm > norm_slack))
    guesses += [(slack <= tau, norm_slack <= tau) for tau in _SLACK_THRESHOLDS]
    for active, norm_on in guesses:
        u = _project_active(u_hat, A[active], b[active], radius if norm_on else None)
        if u is not None and _certify(u, u_hat, A, b, radius, active, norm_on):
            return u
    return x


# --------------------------------------------------------------------------------------------
# the two problem kinds


class _NormSolver:
    """Clarabel's conic API for ``A u <= b, ||u|| <= a_max`` (module docstring)."""

    def __init__(self) -> None:
        import clarabel

        self.clarabel = clarabel
        self.settings = clarabel.DefaultSettings()
        self.settings.verbose = False
        for key, value in _TIGHT.items():
            setattr(self.settings, key, value)
        self.templates: dict[tuple[int, int], tuple[sp.csc_matrix, sp.csc_matrix, list]] = {}

    def _template(self, k: int, d: int) -> tuple[sp.csc_matrix, sp.csc_matrix, list]:
        if (k, d) not in self.templates:
            cones = [self.clarabel.NonnegativeConeT(k)] if k else []
            cones.append(self.clarabel.SecondOrderConeT(d + 1))
            self.templates[k, d] = (sp.csc_matrix(np.eye(d)), _dense_csc((k + 1 + d, d)), cones)
        return self.templates[k, d]

    def _run(
        self, u_hat: np.ndarray, A: np.ndarray, b: np.ndarray, a_max: float, equilibrate: bool
    ) -> Any:
        """One Clarabel solve; returns Clarabel's solution object."""
        k, d = A.shape
        P, G, cones = self._template(k, d)
        G.data[:] = np.concatenate([A, np.zeros((1, d)), -np.eye(d)]).T.ravel()
        h = np.concatenate([b, [a_max], np.zeros(d)])
        self.settings.equilibrate_enable = equilibrate
        return self.clarabel.DefaultSolver(P, -u_hat, G, h, cones, self.settings).solve()

    def __call__(
        self, u_hat: np.ndarray, A: np.ndarray, b: np.ndarray, a_max: float
    ) -> np.ndarray | None:
        status = self.clarabel.SolverStatus
        sol = self._run(u_hat, A, b, a_max, equilibrate=True)
        if sol.status not in (status.Solved, status.PrimalInfeasible):
            # Clarabel's equilibration occasionally makes it cycle (MaxIterations) or stall on
            # these tiny problems (cf. oxfordcontrol/Clarabel.rs#217): retry without it
            retry = self._run(u_hat, A, b, a_max, equilibrate=False)
            if retry.status in (status.Solved, status.PrimalInfeasible) or sol.status not in (
                status.AlmostSolved,
                status.AlmostPrimalInfeasible,
            ):
                sol = retry
        if sol.status in (status.PrimalInfeasible, status.AlmostPrimalInfeasible):
            return None
        if sol.status not in (status.Solved, status.AlmostSolved):
            raise RuntimeError(
                f"Clarabel ended with status {sol.status} on u_hat={u_hat.tolist()}"
                f", A={A.tolist()}, b={b.tolist()}, a_max={a_max}"
            )
        k = A.shape[0]
        z = np.asarray(sol.z)
        x = np.asarray(sol.x, dtype=np.float64)
        return _polish(x, u_hat, A, b, a_max, dual=z[:k], dual_norm=float(z[k]))


def _solve_box(
    u_hat: np.ndarray, A: np.ndarray, b: np.ndarray, a_max: float, solver: str
) -> np.ndarray | None:
    """One instance with the box bound through :func:`qpsolvers.solve_qp`; ``None`` if
    infeasible."""
    import qpsolvers

    d = u_hat.shape[0]
    P, G = np.eye(d), A
    kwargs: dict[str, Any] = {}
    if solver == "daqp":  # default primal_tol 1e-6 drops rows violated by less: ~1e-3 errors
        kwargs = dict(_DAQP_TIGHT)  # at the vertex of near-parallel rows
    if solver == "clarabel":  # sparse input (no conversion warning), tight tolerances
        P, G, kwargs = sp.csc_matrix(P), sp.csc_matrix(A), dict(_TIGHT)
    lb, ub = np.full(d, -a_max), np.full(d, a_max)
    with warnings.catch_warnings():  # solvers warn on infeasible problems: reported instead
        warnings.simplefilter("ignore")
        try:
            x = qpsolvers.solve_qp(P=P, q=-u_hat, G=G, h=b, lb=lb, ub=ub, solver=solver, **kwargs)
        except ValueError:  # quadprog: "constraints are inconsistent, no solution"
            return None
    if x is None:
        return None
    x = np.asarray(x, dtype=np.float64)
    if solver != "clarabel":
        return x
    eye = np.eye(d)  # the box as rows, for polishing
    return _polish(x, u_hat, np.concatenate([A, eye, -eye]), np.concatenate([b, ub, -lb]), None)


def solve_reference(
    u_hat: Any,
    A: Any,
    b: Any,
    row_mask: Any | None = None,
    a_max: float | Any = 1.0,
    bound: str = "norm",
    solver: str = "clarabel",
) -> tuple[np.ndarray, np.ndarray]:
    """Solve every instance of a batch with a reference solver, one at a time, in float64.

    Args:
        u_hat: ``[N, d]`` nominal actions (numpy array or torch tensor).
        A: ``[N, k, d]`` constraint rows.
        b: ``[N, k]`` right-hand sides.
        row_mask: ``[N, k]`` bool, ``False`` rows are dropped. Rows with a zero normal are
            dropped too (as in ``solve_safety_qp``).
        a_max: bound on the action, float or ``[N]``.
        bound: ``"norm"`` (``||u||_2 <= a_max``, Clarabel's conic API, see the module
            docstring) or ``"box"`` (``|u_i| <= a_max``, :func:`qpsolvers.solve_qp`).
        solver: ``"clarabel"`` (either bound) or, for ``bound="box"`` only, ``"daqp"`` or
            ``"quadprog"``.

    Returns:
        ``(actions, feasible)``: ``[N, d]`` float64 solutions with NaN rows where the reference
        reports the instance infeasible, and the ``[N]`` bool feasibility flags.

    Raises:
        ValueError: on an unknown ``bound`` or ``solver``, on ``bound="norm"`` with a solver
            other than Clarabel, or on inconsistent shapes.
        RuntimeError: when Clarabel ends with a status other than (almost) solved or (almost)
            primal infeasible.
    """
    if bound not in ("norm", "box"):
        raise ValueError(f"bound must be 'norm' or 'box', got {bound!r}")
    if solver not in _BOX_SOLVERS:
        raise ValueError(f"solver must be one of {_BOX_SOLVERS}, got {solver!r}")
    if bound == "norm" and solver != "clarabel":
        raise ValueError(
            f"bound='norm' is a second-order cone constraint, which qpsolvers "
            f"cannot express and {solver!r} does not support: use solver='clarabel'"
        )
    u_hat, A, b = _as_float64(u_hat), _as_float64(A), _as_float64(b)
    if u_hat.ndim != 2 or A.ndim != 3 or A.shape[::2] != u_hat.shape or b.shape != A.shape[:2]:
        raise ValueError(
            f"expected u_hat [N, d], A [N, k, d], b [N, k], got {u_hat.shape}, {A.shape}, {b.shape}"
        )
    N, k, _ = A.shape
    row_norm = np.linalg.norm(A, axis=-1)
    keep = row_norm > 0
    if row_mask is not None:
        keep &= np.broadcast_to(np.asarray(row_mask, dtype=bool), (N, k))
    scale = np.where(keep, row_norm, 1.0)
    A, b = A / scale[..., None], b / scale
    radius = np.broadcast_to(_as_float64(a_max), (N,))
    norm_solver = _NormSolver() if bound == "norm" else None

    actions = np.full(u_hat.shape, np.nan)
    feasible = np.zeros(N, dtype=bool)
    for i in range(N):
        rows = keep[i]
        if norm_solver is not None:
            x = norm_solver(u_hat[i], A[i, rows], b[i, rows], float(radius[i]))
        else:
            x = _solve_box(u_hat[i], A[i, rows], b[i, rows], float(radius[i]), solver)
        if x is not None:
            actions[i], feasible[i] = x, True
    return actions, feasible
