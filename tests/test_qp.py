"""Tests of the exact batched safety QP :func:`safe_marl.safety.qp.solve_safety_qp`.

- Against the per-instance reference :func:`safe_marl.safety.reference.solve_reference`
  (Clarabel's conic API for ``bound="norm"``, daqp for ``bound="box"``) on 10,000 random
  instances per case with ``d = 2`` and 1,000 with ``d = 3``, in float64 and float32 (the float32
  solve sees the float32 cast of the instance and is compared with the float64 reference).
  Our solver runs once over the whole batch; only the reference loops.
- Hypothesis properties: feasibility of the result, minimal interference (bit-for-bit), KKT
  conditions, leading batch shapes, masked rows.
- ``torch.autograd.gradcheck`` on instances with a stable active set, finite gradients on a batch
  mixing every case, and input validation.

Feasibility-flag tolerance band: our solver accepts a point violating a (normalised) row or the
bound by up to its tolerance ``_TOL[dtype] * (1 + ||u_hat|| + a_max)`` (``1e-9``, ``2e-5``), and
Clarabel's infeasibility certificate has its own tolerance, so on instances within that distance
of the feasibility boundary the two may disagree. A disagreement is accepted only inside the band
``BAND[dtype] * (1 + ||u_hat|| + a_max)``: an instance we flag infeasible while the reference
solves it needs a relaxation ``t <= band``; an instance we solve while the reference calls it
infeasible needs our action to violate the (float64, normalised) instance by at most the band.

Accuracy limit of the solver found here: accepting candidates feasible within the tolerance
bounds the error near two rows at an angle ``a`` only by ``tol / a`` (``~5e-6`` at
``a = 1e-3``): the seeded "near_parallel" sweep measures 5.7e-7. (A float32 instance is searched
in float32 and its active rows are solved in float64: near-parallel rows cancel catastrophically
in float32.)
"""

from __future__ import annotations

import functools
import time
from typing import NamedTuple

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy.optimize import nnls

from safe_marl.safety import qp
from safe_marl.safety.qp import (
    closed_form,
    least_violation,
    prepare_instances,
    solve_safety_qp,
    tolerances,
    unrepaired_solution,
)
from safe_marl.safety.qp.search import _search
from safe_marl.safety.reference import solve_reference

F64, F32 = torch.float64, torch.float32
#: max abs error against the float64 reference where it is feasible
ERR = {F64: 1e-6, F32: 1e-4}
#: feasibility-flag disagreement band (module docstring), times ``1 + ||u_hat|| + a_max``
BAND = {F64: 1e-8, F32: 1e-4}
REFERENCE_SOLVER = {"norm": "clarabel", "box": "daqp"}
CASES = ("feasible", "single", "near_parallel", "many", "through_nominal", "infeasible")
N_INSTANCES = {2: 10_000, 3: 1_000}
HYPOTHESIS = settings(
    max_examples=60,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Tiny elementwise kernels: on a shared 2-core machine, torch's intra-op threads contend and
    run the search ~10x slower than one thread."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


REFERENCE_PARAMS = [
    pytest.param(bound, case, d, dtype, id=f"{bound}-{case}-d{d}-{str(dtype)[-7:]}")
    for bound in ("norm", "box")
    for case in CASES
    for d in (2, 3)
    for dtype in (F64, F32)
]


# --------------------------------------------------------------------------------------------
# random instances


class Instances(NamedTuple):
    u_hat: np.ndarray  # [N, d]
    A: np.ndarray  # [N, k, d]
    b: np.ndarray  # [N, k]
    a_max: np.ndarray  # [N]
    ref: np.ndarray  # [N, d] reference solution, NaN where infeasible
    feasible: np.ndarray  # [N] reference feasibility
    seconds: float  # reference solve time


def _unit(rng: np.random.Generator, *shape: int) -> np.ndarray:
    v = rng.normal(size=shape)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _inside(
    rng: np.random.Generator, n: int, d: int, bound: str, a_max: np.ndarray, frac: float
) -> np.ndarray:
    """Uniform points of the bound set scaled by ``frac``."""
    if bound == "norm":
        radius = frac * a_max * rng.uniform(0, 1, n) ** (1 / d)
        return _unit(rng, n, d) * radius[:, None]
    return rng.uniform(-frac, frac, (n, d)) * a_max[:, None]


def _support(rows: np.ndarray, bound: str) -> np.ndarray:
    """``max n.u`` over the unit bound set: ``||n||_2`` (norm) or ``||n||_1`` (box)."""
    return np.linalg.norm(rows, ord=2 if bound == "norm" else 1, axis=-1)


def make_instances(case: str, bound: str, d: int, n: int, seed: int) -> tuple[np.ndarray, ...]:
    """``(u_hat, A, b, a_max)`` of one case; rows get random scales in ``[0.1, 10]``."""
    rng = np.random.default_rng(seed)
    a_max = rng.uniform(0.5, 2.0, n)
    am = a_max[:, None]
    if case == "feasible":  # nominal inside everything: must come back unchanged
        u = _inside(rng, n, d, bound, a_max, 0.95)
        A = _unit(rng, n, 3, d)
        b = np.einsum("nkd,nd->nk", A, u) + rng.uniform(0.01, 1.0, (n, 3)) * am
    elif case == "single":
        u = rng.normal(size=(n, d)) * am
        A = _unit(rng, n, 1, d)
        b = rng.uniform(-0.9, 0.9, (n, 1)) * am  # the row always cuts the bound set
    elif case == "near_parallel":  # normals at an angle 1e-3..1e-2, meeting inside the bound
        n1 = _unit(rng, n, d)
        t = rng.normal(size=(n, d))
        t -= (t * n1).sum(-1, keepdims=True) * n1
        t /= np.linalg.norm(t, axis=-1, keepdims=True)
        delta = np.exp(rng.uniform(np.log(1e-3), np.log(1e-2), n)) * rng.choice([-1, 1], n)
        n2 = np.cos(delta)[:, None] * n1 + np.sin(delta)[:, None] * t
        p = _inside(rng, n, d, bound, a_max, 0.8)
        A = np.stack([n1, n2], 1)
        b = np.einsum("nkd,nd->nk", A, p)
        alpha, beta = rng.uniform(-0.3, 1.0, (2, n, 1)) * am
        u = p + alpha * n1 + beta * n2 + 0.05 * am * rng.normal(size=(n, d))
    elif case == "many":  # k = 16 rows around a common feasible point
        p = _inside(rng, n, d, bound, a_max, 0.5)
        A = _unit(rng, n, 16, d)
        b = np.einsum("nkd,nd->nk", A, p) + rng.uniform(0.0, 0.6, (n, 16)) * am
        u = rng.normal(size=(n, d)) * 1.5 * am
    elif case == "through_nominal":  # row 0 passes exactly through u_hat
        u = _inside(rng, n, d, bound, a_max, 1.0) * rng.choice([1.0, 1.3], (n, 1))
        A = _unit(rng, n, 3, d)
        b = np.einsum("nkd,nd->nk", A, u) + rng.uniform(-0.3, 0.5, (n, 3)) * am
    elif case == "infeasible":  # a row missing the bound set, or two rows with a gap
        u = rng.normal(size=(n, d)) * am
        A = _unit(rng, n, 3, d)
        b = rng.uniform(0.0, 1.0, (n, 3)) * am
        gap = rng.uniform(0.02, 0.5, n) * a_max
        outside = rng.random(n) < 0.5
        b[outside, 0] = -(_support(A[outside, 0], bound) * a_max[outside] + gap[outside])
        pair = ~outside
        c = rng.uniform(-0.5, 0.5, n) * a_max
        A[pair, 1] = -A[pair, 0]
        b[pair, 0], b[pair, 1] = c[pair] - gap[pair] / 2, -c[pair] - gap[pair] / 2
    else:
        raise ValueError(case)
    scale = np.exp(rng.uniform(np.log(0.1), np.log(10.0), b.shape))
    A, b = A * scale[..., None], b * scale
    if case == "through_nominal":  # exactly through u_hat after scaling, too
        b[:, 0] = np.einsum("nd,nd->n", A[:, 0], u)
    return u, A, b, a_max


@functools.cache
def reference_case(case: str, bound: str, d: int) -> Instances:
    """A case's instances and their reference solutions (computed once per session)."""
    seed = 1000 * CASES.index(case) + 10 * d + (bound == "box")
    u, A, b, a_max = make_instances(case, bound, d, N_INSTANCES[d], seed)
    start = time.perf_counter()
    ref, feasible = solve_reference(
        u, A, b, a_max=a_max, bound=bound, solver=REFERENCE_SOLVER[bound]
    )
    return Instances(u, A, b, a_max, ref, feasible, time.perf_counter() - start)


def violation(
    u: np.ndarray, A: np.ndarray, b: np.ndarray, a_max: np.ndarray, bound: str
) -> np.ndarray:
    """Max violation ``[N]`` of the normalised rows and the bound at ``u`` (float64)."""
    norm = np.linalg.norm(A, axis=-1)
    rows = (np.einsum("nkd,nd->nk", A, u) - b) / np.where(norm > 0, norm, 1)
    rows = np.where(norm > 0, rows, -np.inf).max(-1, initial=-np.inf)
    size = np.linalg.norm(u, axis=-1) if bound == "norm" else np.abs(u).max(-1)
    return np.maximum(rows, size - a_max)


def _torch(*arrays: np.ndarray, dtype: torch.dtype = F64) -> list[torch.Tensor]:
    return [torch.as_tensor(np.asarray(x), dtype=dtype) for x in arrays]


# --------------------------------------------------------------------------------------------
# against the reference


@pytest.mark.parametrize(("bound", "case", "d", "dtype"), REFERENCE_PARAMS)
def test_against_reference(bound: str, case: str, d: int, dtype: torch.dtype) -> None:
    """Finite actions; feasibility flags agree with the reference outside the band; relaxation
    ``> 0`` exactly on flagged instances; max abs error ``<= ERR[dtype]`` where the reference is
    feasible; "feasible" returns ``u_hat`` bit-for-bit, "infeasible" is flagged throughout."""
    inst = reference_case(case, bound, d)
    u, A, b, a_max = _torch(inst.u_hat, inst.A, inst.b, inst.a_max, dtype=dtype)
    start = time.perf_counter()
    sol = solve_safety_qp(u, A, b, a_max=a_max, bound=bound)
    ours_s = time.perf_counter() - start
    action, flagged = sol.action.double().numpy(), sol.infeasible.numpy()
    relaxation = sol.relaxation.double().numpy()
    assert np.isfinite(action).all()
    scale = 1 + np.linalg.norm(inst.u_hat, axis=-1) + inst.a_max
    band = BAND[dtype] * scale

    # feasibility flags agree with the reference, outside the tolerance band
    false_alarm = flagged & inst.feasible
    missed = ~flagged & ~inst.feasible
    viol = violation(action, inst.A, inst.b, inst.a_max, bound)
    bad_alarm = false_alarm & (relaxation > band)
    bad_miss = missed & (viol > band)
    for i in np.flatnonzero(bad_alarm | bad_miss)[:3]:
        print(
            f"flag disagreement {i}: u_hat={inst.u_hat[i].tolist()} A={inst.A[i].tolist()} "
            f"b={inst.b[i].tolist()} a_max={inst.a_max[i]} ours={action[i]} "
            f"relaxation={relaxation[i]} viol={viol[i]} ref={inst.ref[i]}"
        )
    assert not bad_alarm.any() and not bad_miss.any()
    assert (relaxation[~flagged] == 0).all() and (relaxation[flagged] > 0).all()

    # where the reference is feasible: the same point (also where we flag within the band)
    err = np.abs(action - inst.ref).max(-1)
    err = np.where(inst.feasible, err, 0.0)
    worst = int(err.argmax())
    print(
        f"\n[{bound} {case} d={d} {dtype}] N={len(err)} ref-feasible={inst.feasible.sum()} "
        f"flagged={flagged.sum()} max err={err.max():.3g} p99.9="
        f"{np.quantile(err[inst.feasible], 0.999) if inst.feasible.any() else 0:.3g} "
        f"band disagreements={false_alarm.sum()}+{missed.sum()} "
        f"ours {ours_s:.2f}s ref {inst.seconds:.2f}s"
    )
    if case == "feasible":  # minimal interference, bit-for-bit in either precision
        assert inst.feasible.all() and not flagged.any()
        assert torch.equal(sol.action, u)
        assert (sol.active_rows == 0).all() and not sol.norm_active.any()
    if case == "infeasible":  # the generator's infeasibility has a margin: no band needed
        assert not inst.feasible.any() and flagged.all()
    else:
        assert inst.feasible.mean() > 0.5  # the case tests solutions, not the fallback
    if err.max() > ERR[dtype]:
        raise AssertionError(
            f"{(err > ERR[dtype]).sum()} instances above {ERR[dtype]}; worst {worst}: "
            f"u_hat={inst.u_hat[worst].tolist()} A={inst.A[worst].tolist()} "
            f"b={inst.b[worst].tolist()} a_max={inst.a_max[worst]}: ours={action[worst]} "
            f"reference={inst.ref[worst]}"
        )


def test_reference_solvers_agree() -> None:
    """The reference itself: its box solvers agree; norm needs Clarabel; known solutions."""
    u, A, b, a_max = make_instances("many", "box", 2, 200, seed=7)
    runs = [
        solve_reference(u, A, b, a_max=a_max, bound="box", solver=s)
        for s in ("daqp", "quadprog", "clarabel")
    ]
    for x, feasible in runs[1:]:
        np.testing.assert_array_equal(feasible, runs[0][1])
        np.testing.assert_allclose(x, runs[0][0], atol=1e-9)
    with pytest.raises(ValueError, match="second-order cone"):
        solve_reference(u, A, b, bound="norm", solver="daqp")
    with pytest.raises(ValueError):
        solve_reference(u, A, b, bound="box", solver="osqp")
    # projection onto the unit disc / the box, a row through the vertex, an infeasible row
    u = np.array([[3.0, 4.0], [3.0, 4.0], [0.2, 0.1], [0.0, 0.0]])
    A = np.array([[[0.0, 1.0]], [[0.0, 1.0]], [[1.0, 0.0]], [[1.0, 0.0]]])
    b = np.array([[9.0], [0.5], [0.2], [-1.5]])
    x, feasible = solve_reference(u, A, b)
    np.testing.assert_allclose(x[:3], [[0.6, 0.8], [np.sqrt(0.75), 0.5], [0.2, 0.1]], atol=1e-12)
    assert feasible.tolist() == [True, True, True, False] and np.isnan(x[3]).all()
    x, feasible = solve_reference(u, A, b, bound="box", solver="quadprog")
    np.testing.assert_allclose(x[:3], [[1.0, 1.0], [1.0, 0.5], [0.2, 0.1]], atol=1e-12)
    assert feasible.tolist() == [True, True, True, False]
    x, _ = solve_reference(u, A, b, row_mask=np.zeros((4, 1), bool))
    np.testing.assert_allclose(x, [[0.6, 0.8], [0.6, 0.8], [0.2, 0.1], [0.0, 0.0]], atol=1e-12)


# --------------------------------------------------------------------------------------------
# properties


#: row and rhs entries: 0 or ``1e-3 <= |x| <= 2`` (a row of norm 1e-158 normalises to a rhs of
#: 1e158, which no reference solver digests)
finite = st.one_of(st.just(0.0), st.floats(1e-3, 2.0), st.floats(-2.0, -1e-3))


@st.composite
def qp_instances(draw, max_rows: int = 6) -> tuple:
    """A random single instance ``(u_hat, A, b, a_max, bound)`` in float64 numpy arrays."""
    d = draw(st.sampled_from([2, 3]))
    k = draw(st.integers(0, max_rows))
    u = draw(hnp.arrays(np.float64, d, elements=st.floats(-3.0, 3.0, allow_subnormal=False)))
    A = draw(hnp.arrays(np.float64, (k, d), elements=finite))
    b = draw(hnp.arrays(np.float64, k, elements=finite))
    a_max = draw(st.floats(0.3, 2.0))
    return u, A, b, a_max, draw(st.sampled_from(["norm", "box"]))


def _never_satisfiable(A: np.ndarray, b: np.ndarray) -> bool:
    """A zero row with a negative right side: the solver flags the instance (action 0)."""
    return bool(((np.abs(A).sum(-1) == 0) & (b < 0)).any())


def _bound_rows(A: np.ndarray, b: np.ndarray, relaxation: float, a_max: float, bound: str):
    """The problem the solver solved as normalised rows (the relaxation added to the linear
    ones), with the box appended as rows for ``bound="box"``; the norm radius (``None`` for
    the box)."""
    norm = np.linalg.norm(A, axis=-1)
    keep = norm > 0
    A, b = A[keep] / norm[keep, None], b[keep] / norm[keep] + relaxation
    if bound == "box":
        eye = np.eye(A.shape[-1])
        box = np.full(2 * len(eye), a_max)
        return np.concatenate([A, eye, -eye]), np.concatenate([b, box]), None
    return A, b, a_max


@HYPOTHESIS
@given(qp_instances())
def test_result_is_feasible(instance) -> None:
    """Feasible instance: the action satisfies every row and the bound; else relaxed rows."""
    u, A, b, a_max, bound = instance
    sol = solve_safety_qp(*_torch(u, A, b), a_max=a_max, bound=bound)
    action = sol.action.numpy()
    assert np.isfinite(action).all()
    if _never_satisfiable(A, b):
        assert sol.infeasible and (action == 0).all()
        return
    _, feasible = solve_reference(
        u[None], A[None], b[None], a_max=a_max, bound=bound, solver=REFERENCE_SOLVER[bound]
    )
    scale = 1 + np.linalg.norm(u) + a_max
    tol = 1e-8 * scale
    relaxation = float(sol.relaxation)
    if feasible[0]:
        assert not sol.infeasible or relaxation <= BAND[F64] * scale
    else:
        assert (
            sol.infeasible
            or violation(action[None], A[None], b[None], np.array([a_max]), bound)[0]
            <= BAND[F64] * scale
        )
    assert (
        violation(
            action[None],
            A[None],
            b[None] + relaxation * np.linalg.norm(A, axis=-1),
            np.array([a_max]),
            bound,
        )[0]
        <= tol
    )


@st.composite
def feasible_nominals(draw) -> tuple:
    """``u_hat`` inside the bound and rows it satisfies, some exactly (slack 0)."""
    d = draw(st.sampled_from([2, 3]))
    k = draw(st.integers(0, 6))
    bound = draw(st.sampled_from(["norm", "box"]))
    a_max = draw(st.floats(0.3, 2.0))
    u = draw(hnp.arrays(np.float64, d, elements=st.floats(-1.0, 1.0))) * a_max
    if bound == "norm" and np.linalg.norm(u) > a_max:
        u = u / np.linalg.norm(u) * a_max * draw(st.floats(0.0, 1.0))
    A = draw(hnp.arrays(np.float64, (k, d), elements=finite))
    slack = draw(hnp.arrays(np.float64, k, elements=st.one_of(st.just(0.0), st.floats(0, 2))))
    dtype = draw(st.sampled_from([F64, F32]))
    return u, A, A @ u + slack, a_max, bound, dtype


@HYPOTHESIS
@given(feasible_nominals())
def test_minimal_interference(instance) -> None:
    """A nominal action satisfying every row and the bound comes back bit-for-bit unchanged."""
    u, A, b, a_max, bound, dtype = instance
    u_t, A_t, b_t = _torch(u, A, b, dtype=dtype)
    sol = solve_safety_qp(u_t, A_t, b_t, a_max=a_max, bound=bound)
    assert torch.equal(sol.action, u_t)
    assert not sol.infeasible and sol.active_rows == 0 and not sol.norm_active


def _kkt_multipliers(G: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares multipliers ``z`` of ``G^T z = g`` and the residual; NNLS when the
    least-squares ones are not all ``>= 0`` (degenerate active sets have many)."""
    if G.shape[0] == 0:
        return np.zeros(0), float(np.abs(g).max())
    z = np.linalg.lstsq(G.T, g, rcond=None)[0]
    if z.min() < -1e-9:
        z = nnls(G.T, g)[0]
    return z, float(np.abs(G.T @ z - g).max())


@HYPOTHESIS
@given(qp_instances())
def test_kkt_conditions(instance) -> None:
    """Stationarity ``u - u_hat + A_S^T lambda + mu u = 0`` with ``lambda, mu >= 0`` on the
    active set ``S`` (least squares), primal feasibility and complementary slackness; for a
    flagged instance, of the relaxed problem the solver reports."""
    u_hat, A, b, a_max, bound = instance
    sol = solve_safety_qp(*_torch(u_hat, A, b), a_max=a_max, bound=bound)
    u = sol.action.numpy()
    if _never_satisfiable(A, b):
        assert sol.infeasible and (u == 0).all()
        return
    norms = np.linalg.norm(A, axis=-1)
    # a row touching the ball leaves one point, where no multipliers exist (no constraint
    # qualification): test_degenerate_rows checks that point
    assume(bound == "box" or not (np.abs(b[norms > 0] / norms[norms > 0] + a_max) < 1e-6).any())
    rows, rhs, radius = _bound_rows(A, b, float(sol.relaxation), a_max, bound)
    scale = 1 + np.linalg.norm(u_hat) + a_max
    tol = 1e-8 * scale
    slack = rhs - rows @ u
    assert slack.min(initial=np.inf) >= -tol  # primal feasibility
    assert radius is None or np.linalg.norm(u) <= radius + tol
    active = slack <= tol
    norm_on = radius is not None and np.linalg.norm(u) >= radius - tol
    G = np.concatenate([rows[active]] + ([u[None]] if norm_on else []))
    z, residual = _kkt_multipliers(G, u_hat - u)
    assert residual <= 1e-7 * scale, f"stationarity residual {residual}, multipliers {z}"
    assert z.min(initial=0.0) >= -1e-9  # dual feasibility
    # complementary slackness: slack constraints carry no multiplier (only the tight ones entered
    # G), and the constraints the solver reports active are tight
    assert int(sol.active_rows) <= active.sum()
    assert not sol.norm_active or (radius is not None and abs(np.linalg.norm(u) - radius) <= tol)


@settings(HYPOTHESIS, max_examples=12)
@given(st.data())
def test_batch_shapes_and_row_mask(data) -> None:
    """A ``[3, 4, 5, d]`` batch (``a_max`` ``[3, 1, 5]``) equals the flat ``[60, d]`` batch and
    single-instance solves; masked rows are ignored: same result as dropping them, to ``1e-9``
    (the feasibility tolerance; the mask also reorders the rows the incremental search visits)
    and to ``1e-6`` on flagged instances (the relaxed set is a ``~1e-12`` sliver whose projection
    moves with the row order by up to 8.5e-7, the worst of 18,000 such instances in d = 3)."""
    d = data.draw(st.sampled_from([2, 3]))
    bound = data.draw(st.sampled_from(["norm", "box"]))
    k = data.draw(st.integers(0, 4))
    seed = data.draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(3, 4, 5, d))
    A = rng.normal(size=(3, 4, 5, k, d))
    b = rng.normal(size=(3, 4, 5, k)) * 0.5 + 0.2  # a few infeasible instances, not many
    a_max = rng.uniform(0.5, 2.0, (3, 1, 5))  # broadcast to the batch
    a_max_t = torch.as_tensor(a_max)
    sol = solve_safety_qp(*_torch(u, A, b), a_max=a_max_t, bound=bound)
    assert sol.action.shape == (3, 4, 5, d) and sol.infeasible.shape == (3, 4, 5)
    flat = solve_safety_qp(
        *_torch(u.reshape(60, d), A.reshape(60, k, d), b.reshape(60, k)),
        a_max=a_max_t.expand(3, 4, 5).reshape(60),
        bound=bound,
    )
    torch.testing.assert_close(sol.action.reshape(60, d), flat.action, rtol=0, atol=1e-12)
    assert torch.equal(sol.infeasible.reshape(60), flat.infeasible)
    for i, j, m in [(0, 0, 0), (2, 3, 4)]:
        one = solve_safety_qp(
            *_torch(u[i, j, m], A[i, j, m], b[i, j, m]), a_max=float(a_max[i, 0, m]), bound=bound
        )
        torch.testing.assert_close(sol.action[i, j, m], one.action, rtol=0, atol=1e-12)
        assert sol.infeasible[i, j, m] == one.infeasible

    # junk rows (some violated, some huge) hidden by the mask, at random positions
    n_junk = data.draw(st.integers(1, 3))
    junk_A = rng.normal(size=(3, 4, 5, n_junk, d)) * 10
    junk_b = rng.normal(size=(3, 4, 5, n_junk)) * 10 - 5
    order = rng.permutation(k + n_junk)
    A_all = np.concatenate([A, junk_A], -2)[..., order, :]
    b_all = np.concatenate([b, junk_b], -1)[..., order]
    mask = torch.as_tensor(order < k).expand(3, 4, 5, k + n_junk)
    masked = solve_safety_qp(*_torch(u, A_all, b_all), row_mask=mask, a_max=a_max_t, bound=bound)
    assert torch.equal(masked.infeasible, sol.infeasible)
    ok = ~sol.infeasible
    torch.testing.assert_close(masked.action[ok], sol.action[ok], rtol=0, atol=1e-9)
    torch.testing.assert_close(masked.action, sol.action, rtol=0, atol=1e-6)


# --------------------------------------------------------------------------------------------
# gradients


def _vertex_case(normals, scales, p, alpha, offset, a_max=1.0, bound="norm", extra=()):
    """``u_hat = p + sum_i alpha_i n_i + offset`` with rows ``scale_i n_i . u <= scale_i n_i . p``
    (``offset`` orthogonal to the normals): the solution is ``p + offset``, every row is active
    with multiplier ``alpha_i / scale_i > 0``. ``extra`` rows are appended as given."""
    normals = [np.asarray(n, dtype=np.float64) / np.linalg.norm(n) for n in normals]
    p, offset = np.asarray(p, dtype=np.float64), np.asarray(offset, dtype=np.float64)
    u = p + sum(a * n for a, n in zip(alpha, normals, strict=True)) + offset
    A = [s * n for s, n in zip(scales, normals, strict=True)] + [np.asarray(r) for r, _ in extra]
    b = [s * n @ p for s, n in zip(scales, normals, strict=True)] + [c for _, c in extra]
    return u, np.array(A).reshape(len(A), len(p)), np.array(b), a_max, bound


SLACK_ROW = (([-1.0, -1.0], 1.5),)  # inactive in every case below
SLACK_ROW_3 = (([-1.0, -1.0, -1.0], 1.5),)
SPHERE_POINT = np.array([np.sqrt(0.75), 0.5])  # where u_2 <= 0.5 meets the unit circle
GRADCHECK_CASES = {  # name: (instance, active_rows, norm_active)
    "0 active": (_vertex_case([], [], [0.2, -0.1], [], [0.0, 0.0], extra=SLACK_ROW), 0, False),
    "1 active": (
        _vertex_case([[0.6, 0.8]], [2.0], [0.18, 0.24], [0.4], [-0.16, 0.12], extra=SLACK_ROW),
        1,
        False,
    ),
    "2 active": (
        _vertex_case(
            [[1.0, 0.0], [0.6, 0.8]],
            [1.0, 1.5],
            [0.2, 0.1],
            [0.5, 0.4],
            [0.0, 0.0],
            extra=SLACK_ROW,
        ),
        2,
        False,
    ),
    "norm active": (([1.5, 0.8], [[-1.0, -1.0]], [1.5], 1.0, "norm"), 0, True),
    "norm + 1 row": (
        ((1.4 * SPHERE_POINT + [0.0, 0.3]).tolist(), [[0.0, 2.0]], [1.0], 1.0, "norm"),
        1,
        True,
    ),
    "box + 1 row": (([1.6, 0.9], [[0.0, 1.0]], [0.5], 1.0, "box"), 2, False),
    "d=3, 1 active": (
        _vertex_case(
            [[1.0, 2.0, 2.0]], [3.0], [0.1, 0.2, -0.1], [0.5], [0.2, -0.1, 0.0], extra=SLACK_ROW_3
        ),
        1,
        False,
    ),
    "d=3, 2 active": (
        _vertex_case(
            [[1.0, 2.0, 2.0], [0.0, 0.0, 1.0]],
            [1.0, 3.0],
            [0.1, 0.2, -0.1],
            [0.3, 0.4],
            [0.2, -0.1, 0.0],
            extra=SLACK_ROW_3,
        ),
        2,
        False,
    ),
}


@pytest.mark.parametrize("name", list(GRADCHECK_CASES))
def test_gradcheck(name: str) -> None:
    """Gradients w.r.t. ``u_hat``, ``A``, ``b`` and ``a_max`` match finite differences."""
    (u, A, b, a_max, bound), n_active, norm_active = GRADCHECK_CASES[name]
    u, A, b, a_max = (
        torch.tensor(np.asarray(x, dtype=np.float64), requires_grad=True) for x in (u, A, b, a_max)
    )
    sol = solve_safety_qp(u, A, b, a_max=a_max, bound=bound)
    assert not sol.infeasible
    assert int(sol.active_rows) == n_active and bool(sol.norm_active) == norm_active

    def f(u, A, b, a_max):
        return solve_safety_qp(u, A, b, a_max=a_max, bound=bound).action

    assert torch.autograd.gradcheck(f, (u, A, b, a_max), eps=1e-6, atol=1e-7)


def test_gradients_finite_on_mixed_batch() -> None:
    """No NaN/inf in the solution or its gradients on a batch mixing every case, including
    infeasible instances, masked junk rows, zero rows, duplicate and parallel rows."""
    c = np.sqrt(0.5)
    rows = [  # (u_hat, 4 rows, 4 right-hand sides, mask)
        ([0.1, 0.2], [[1, 0], [0, 1], [0, 0], [0, 0]], [0.5, 0.5, 0, 0], [1, 1, 0, 0]),  # feasible
        ([0.9, 0.2], [[1, 0], [0, 1], [0, 0], [0, 0]], [0.5, 0.5, 0, 0], [1, 1, 0, 0]),  # 1 row
        ([0.9, 0.9], [[1, 0], [0, 1], [0, 0], [0, 0]], [0.5, 0.5, 0, 0], [1, 1, 1, 1]),  # vertex
        ([2.0, 1.0], [[-1, 0], [0, -1], [0, 0], [0, 0]], [1, 1, 0, 0], [1, 1, 1, 1]),  # norm
        ([2.0, 2.0], [[0, 1], [1, 0], [0, 0], [0, 0]], [0.5, 2, 0, 0], [1, 1, 0, 0]),  # norm+row
        ([0.0, 0.0], [[1, 0], [0, 0], [0, 0], [0, 0]], [-3, 0, 0, 0], [1, 1, 1, 1]),  # infeasible
        ([0.3, 0.0], [[1, 0], [-1, 0], [0, 1], [0, 0]], [-0.2, -0.2, 1, 0], [1, 1, 1, 0]),  # gap
        ([0.5, 0.5], [[1, 0], [1, 0], [2, 0], [0, 1]], [0.2, 0.2, 0.4, 0.3], [1, 1, 1, 1]),  # dup
        ([0.4, 0.1], [[1, 0], [0, 1], [1, 1], [0, 0]], [0.4, 0.5, 9, 0], [1, 1, 1, 1]),  # through
        ([c, c], [[1, 0], [0, 0], [0, 0], [0, 0]], [2, 0, 0, 0], [1, 0, 0, 0]),  # on the sphere
        ([0.0, 0.0], [[7, -3], [5, 5], [-2, 9], [0, 0]], [-9, -8, -7, 0], [0, 0, 0, 0]),  # masked
        ([0.8, 0.0], [[1, 0], [1, 1e-9], [0, 0], [0, 0]], [0.5, 0.5, 0, 0], [1, 1, 1, 1]),  # ~par
    ]
    for dtype in (F64, F32):
        for bound in ("norm", "box"):
            u = torch.tensor([r[0] for r in rows], dtype=dtype, requires_grad=True)
            A = torch.tensor([r[1] for r in rows], dtype=dtype, requires_grad=True)
            b = torch.tensor([r[2] for r in rows], dtype=dtype, requires_grad=True)
            mask = torch.tensor([r[3] for r in rows], dtype=torch.bool)
            a_max = torch.ones(len(rows), dtype=dtype, requires_grad=True)
            sol = solve_safety_qp(u, A, b, row_mask=mask, a_max=a_max, bound=bound)
            assert torch.isfinite(sol.action).all()
            assert sol.infeasible[5] and sol.infeasible[6] and not sol.infeasible[:5].any()
            weights = torch.linspace(-1, 1, sol.action.numel(), dtype=dtype).view_as(sol.action)
            grads = torch.autograd.grad((sol.action * weights).sum(), (u, A, b, a_max))
            for name, g in zip("u_hat A b a_max".split(), grads, strict=True):
                assert torch.isfinite(g).all(), (dtype, bound, name, g)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(u_hat=torch.zeros(4), A=torch.zeros(1, 4), b=torch.zeros(1)),  # d = 4
        dict(u_hat=torch.zeros(1), A=torch.zeros(1, 1), b=torch.zeros(1)),  # d = 1
        dict(u_hat=torch.zeros(2, dtype=torch.int64), A=torch.zeros(1, 2), b=torch.zeros(1)),
        dict(u_hat=torch.zeros(2, dtype=torch.float16), A=torch.zeros(1, 2), b=torch.zeros(1)),
        dict(u_hat=torch.zeros(2), A=torch.zeros(1, 3), b=torch.zeros(1)),  # A's d
        dict(u_hat=torch.zeros(2), A=torch.zeros(2, 2), b=torch.zeros(3)),  # b's k
        dict(u_hat=torch.zeros(5, 2), A=torch.zeros(4, 1, 2), b=torch.zeros(4, 1)),  # batch
        dict(u_hat=torch.zeros(5, 2), A=torch.zeros(5, 1, 2), b=torch.zeros(5, 2)),
        dict(
            u_hat=torch.zeros(2),
            A=torch.zeros(1, 2),
            b=torch.zeros(1),
            row_mask=torch.ones(3, dtype=torch.bool),
        ),  # mask's k
        dict(u_hat=torch.zeros(2), A=torch.zeros(1, 2), b=torch.zeros(1), a_max=0.0),
        dict(u_hat=torch.zeros(2), A=torch.zeros(1, 2), b=torch.zeros(1), a_max=-1.0),
        dict(
            u_hat=torch.zeros(3, 2),
            A=torch.zeros(3, 1, 2),
            b=torch.zeros(3, 1),
            a_max=torch.tensor([1.0, 0.0, 1.0]),
        ),
        dict(u_hat=torch.zeros(2), A=torch.zeros(1, 2), b=torch.zeros(1), bound="foo"),
        dict(
            u_hat=torch.zeros(2), A=torch.zeros(1, 2), b=torch.zeros(1), relax_weight=torch.zeros(1)
        ),
        dict(
            u_hat=torch.zeros(2), A=torch.zeros(1, 2), b=torch.zeros(1), relax_weight=torch.ones(2)
        ),
    ],
    ids=[
        "d=4",
        "d=1",
        "int",
        "float16",
        "A-d",
        "b-k",
        "batch",
        "b-batch",
        "mask-k",
        "a_max=0",
        "a_max<0",
        "a_max-entry=0",
        "bound=foo",
        "weight=0",
        "weight-k",
    ],
)
def test_bad_input(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        solve_safety_qp(**kwargs)


@pytest.mark.parametrize("bound", ["norm", "box"])
def test_relax_weight_decides_which_row_gives_way(bound: str) -> None:
    """u_x <= -1 (weight 1) against u_x >= 1 (weight w): the smallest t with
    -1 + t >= 1 - w t is t = 2 / (1 + w), so u_x = 1 - w t; w = 1 meets in the middle."""
    A = torch.tensor([[1.0, 0.0], [-1.0, 0.0]], dtype=F64)
    b = torch.tensor([-1.0, -1.0], dtype=F64)
    for w in (1.0, 0.1):
        sol = solve_safety_qp(
            torch.zeros(2, dtype=F64),
            A,
            b,
            a_max=2.0,
            bound=bound,
            relax_weight=torch.tensor([1.0, w], dtype=F64),
        )
        t = 2 / (1 + w)
        assert sol.infeasible
        assert float(sol.relaxation) == pytest.approx(t, abs=1e-6)
        assert float(sol.action[0]) == pytest.approx(1 - w * t, abs=1e-6)


def test_degenerate_least_violation_is_bisected() -> None:
    """u_x <= -1 + t against -u_x <= -1.5 + t in 3-D: every point of the plane u_x = 0.25 within
    the ball is optimal (t = 1.25), a flat valley none of the candidate points lies in (their best
    is u = 0, t = 1.5); the certificate rejects that bound and the bisection finds t."""
    A = torch.tensor([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]], dtype=F64)
    b = torch.tensor([-1.0, -1.5], dtype=F64)
    radius, lin = torch.full((1,), 2.0, dtype=F64), torch.ones(2, 1, dtype=F64)
    bound = least_violation._violation_bound(
        A.T.unsqueeze(-1),
        b.unsqueeze(-1),
        radius,
        lin,
        torch.full((1,), 1e-9, dtype=F64),
        1 << 20,
        True,
    )
    assert float(bound) == pytest.approx(1.5)
    sol = solve_safety_qp(torch.tensor([0.0, 0.3, 0.0], dtype=F64), A, b, a_max=2.0)
    assert sol.infeasible
    assert float(sol.relaxation) == pytest.approx(1.25, abs=1e-6)
    assert sol.action.tolist() == pytest.approx([0.25, 0.3, 0.0], abs=1e-6)


def test_least_violation_within_tolerance_is_certified() -> None:
    """An empty instance from a shielded rollout (agent 0 at 4,096 envs, prepared rows): the
    candidates' bound is the least violation up to rounding, ~1e-9 above the bisection's. It is
    certified as it is, without the bisection (which took ~15 ms eagerly), and within the
    feasibility tolerance of the bisected value."""
    u = torch.tensor([[-0.6941800713539124], [-0.7198013663291931]], dtype=F64)
    A = torch.tensor(
        [
            [
                -0.3326462035954023,
                -0.9161156117293103,
                0.9141785376631617,
                -0.12417163658649599,
                1.0,
                0.0,
                -1.0,
                -0.0,
            ],
            [
                0.9430516626984513,
                0.4009139281059646,
                0.40531170551695084,
                -0.9922607205150129,
                0.0,
                1.0,
                -0.0,
                -1.0,
            ],
        ],
        dtype=F64,
    ).unsqueeze(-1)
    b = torch.tensor(
        [
            -0.038901619858947356,
            0.30884510749116245,
            0.02053461878093721,
            -0.019647193748302705,
            0.529438316822052,
            0.9242631793022156,
            1.0985981225967407,
            0.6625853776931763,
        ],
        dtype=F64,
    ).unsqueeze(-1)
    radius = torch.ones(1, dtype=F64)
    lin = torch.tensor([1.0] + [0.10000000149011612] * 7, dtype=F64).unsqueeze(-1)
    _, _, empty, t, missed, fine = least_violation._least_violation(
        u, A, b, radius, lin, 1 << 20, True
    )
    assert empty.item() and not missed.item()
    bisected = least_violation._bisect_violation(A, b, radius, lin, fine, t + 1e-6)
    assert abs(float(t - bisected)) <= float(tolerances._tolerance(u, radius, tolerances._TOL[F64]))


@pytest.mark.parametrize(
    ("d", "bound", "k"), [(2, "norm", 8), (2, "box", 8), (3, "norm", 6), (3, "box", 4)]
)
def test_least_violation_candidates_match_bisection(d: int, bound: str, k: int) -> None:
    """The least violation read off the candidate points equals the bisection's on random
    infeasible instances, and the certificate accepts it for every one of them."""
    gen = torch.Generator().manual_seed(d * k)
    M = 300
    u, A = (torch.randn(*shape, generator=gen, dtype=F64) for shape in [(d, M), (d, k, M)])
    b = torch.randn(k, M, generator=gen, dtype=F64) * 0.8 - 0.3
    weight = torch.where(torch.rand(k, M, generator=gen) < 0.5, 1.0, 0.1).to(F64)
    u, A, b, radius = qp.prepare_instances(u, A, b, None, torch.ones(M, dtype=F64), bound)
    lin = torch.cat([weight, weight.new_zeros(A.shape[1] - k, M)])
    _, _, empty, t, missed, fine = least_violation._least_violation(
        u, A, b, radius, lin, 1 << 20, bound == "norm"
    )
    e = empty.nonzero().squeeze(-1)
    assert len(e) > M / 2 and not missed.any()
    start = ((-b[:, e]).clamp_min(0) / torch.where(lin[:, e] > 0, lin[:, e], 1)).amax(0) + 1e-9
    bisected = least_violation._bisect_violation(
        A[..., e], b[:, e], radius[e], lin[:, e], fine[e], start
    )
    torch.testing.assert_close(t[e] - 2 * fine[e], bisected, rtol=0, atol=1e-9)
    bound_t = least_violation._violation_bound(
        A,
        b,
        radius,
        lin,
        tolerances._tolerance(u, radius, tolerances._TOL[F64]),
        1 << 20,
        bound == "norm",
    )
    torch.testing.assert_close(bound_t[e] + 2 * fine[e], t[e], rtol=0, atol=0)


def test_no_rows() -> None:
    """``k = 0``: the projection onto the bound alone, for either bound and batch shape."""
    for shape in [(), (4,)]:
        u = torch.full((*shape, 2), 3.0, dtype=F64)
        A, b = torch.zeros(*shape, 0, 2, dtype=F64), torch.zeros(*shape, 0, dtype=F64)
        norm = solve_safety_qp(u, A, b, a_max=2.0).action
        box = solve_safety_qp(u, A, b, a_max=2.0, bound="box").action
        torch.testing.assert_close(norm, torch.full_like(u, np.sqrt(2.0)))
        torch.testing.assert_close(box, torch.full_like(u, 2.0))


def _eager_and_compiled(inst: list[torch.Tensor]) -> tuple[list, list]:
    """Eager and compiled solutions of ``inst`` (``u_hat, A, b, a_max``) and the gradients of
    a fixed weighting of each one's actions w.r.t. ``u_hat, A, b``."""
    solutions, grads = [], []
    for compile in (False, True):
        u, A, b = (x.clone().requires_grad_() for x in inst[:3])
        sol = solve_safety_qp(u, A, b, a_max=inst[3], compile=compile)
        weights = torch.linspace(-1, 1, sol.action.numel()).view_as(sol.action)
        (sol.action * weights).sum().backward()
        solutions.append(sol)
        grads.append([u.grad, A.grad, b.grad])
    return solutions, grads


@pytest.mark.slow
@pytest.mark.parametrize("rows", [8, 16])
def test_compiled_solver_matches_eager(rows: int) -> None:
    """``compile=True`` runs the same search, closed form and certificate through
    ``torch.compile``: same active sets and flags, actions equal to float32 round-off, gradients
    equal (d = 2; 8 rows: the unrolled plane search, 16: the batched one)."""
    inst = [torch.as_tensor(x, dtype=F32) for x in make_instances("many", "norm", 2, 2_000, seed=7)]
    inst[1], inst[2] = inst[1][:, :rows], inst[2][:, :rows]
    (eager, compiled), grads = _eager_and_compiled(inst)
    assert torch.equal(eager.infeasible, compiled.infeasible)
    assert torch.equal(eager.active_rows, compiled.active_rows)
    assert torch.equal(eager.norm_active, compiled.norm_active)
    assert (eager.active_rows > 0).float().mean() > 0.5  # the search had work to do
    torch.testing.assert_close(compiled.action, eager.action, rtol=0, atol=1e-5)
    for g_eager, g_compiled in zip(*grads, strict=True):
        assert g_eager.abs().sum() > 0
        torch.testing.assert_close(g_compiled, g_eager, rtol=0, atol=1e-5)


@pytest.mark.slow
def test_compiled_repair_matches_eager() -> None:
    """Compiled, the infeasible instances are repaired in padded buckets of 8 (five here, the
    last half padding): the same relaxations and flags as eager, and the same gradients. A
    padded duplicate that passed its gradient on would double its instance's."""
    inst = [
        torch.as_tensor(x, dtype=F32) for x in make_instances("infeasible", "norm", 2, 36, seed=3)
    ]
    (eager, compiled), grads = _eager_and_compiled(inst)
    assert eager.infeasible.all()
    for field in ("infeasible", "active_rows", "norm_active"):
        assert torch.equal(getattr(eager, field), getattr(compiled, field))
    torch.testing.assert_close(compiled.relaxation, eager.relaxation)
    torch.testing.assert_close(compiled.action, eager.action, rtol=0, atol=1e-5)
    for g_eager, g_compiled in zip(*grads, strict=True):  # gradients reach ~1e5 here
        torch.testing.assert_close(g_compiled, g_eager, rtol=1e-4, atol=1e-3)


def test_the_unrepaired_solution_is_the_solvers_or_says_it_is_not() -> None:
    """``unrepaired_solution`` (the projection loss's pass inside the compiled update) returns
    ``solve_safety_qp``'s actions when no instance needs the repair, and flags a batch in which
    one does (an infeasible instance), so that the caller solves it again."""
    g = torch.Generator().manual_seed(0)
    u = torch.rand(50, 2, 2, generator=g) * 4 - 2
    A = torch.randn(50, 2, 8, 2, generator=g)
    A = A / A.norm(dim=-1, keepdim=True)
    b = torch.rand(50, 2, 8, generator=g) * 0.8 + 0.1  # every set holds a disc around 0
    action, repair = unrepaired_solution(u, A, b, 1.0)
    assert not repair
    solved = solve_safety_qp(u, A, b, a_max=1.0)
    assert (solved.active_rows > 0).float().mean() > 0.5  # the rows were at work
    torch.testing.assert_close(action, solved.action, rtol=0, atol=1e-6)
    b[7, 1, 0], A[7, 1, 0] = -2.0, torch.tensor([1.0, 0.0])  # u_x <= -2 misses the bound
    assert solve_safety_qp(u, A, b, a_max=1.0).infeasible[7, 1]
    assert unrepaired_solution(u, A, b, 1.0)[1]


def test_action_layout_does_not_depend_on_repairs() -> None:
    """Repaired instances are written into the pass's layout: a caller compiled on the action's
    strides (the shield's outputs graph, the env's step) then compiles once, not once more for
    the steps where some agent's rows were infeasible."""
    solutions = [
        solve_safety_qp(
            *(torch.as_tensor(x, dtype=F32) for x in inst[:3]),
            a_max=torch.as_tensor(inst[3], dtype=F32),
        )
        for inst in (make_instances(case, "norm", 2, 40, seed=3) for case in ("many", "infeasible"))
    ]
    assert not solutions[0].infeasible.any() and solutions[1].infeasible.all()
    assert solutions[0].action.shape == solutions[1].action.shape
    assert solutions[0].action.stride() == solutions[1].action.stride()


@pytest.mark.parametrize("case", ["many", "near_parallel", "infeasible"])
@pytest.mark.parametrize("dtype", [F64, F32])
def test_unrolled_plane_search_finds_the_same_active_sets(case: str, dtype: torch.dtype) -> None:
    """The plane search written for ``torch.compile`` (one restricted problem per row, on
    ``[N]`` components) and the batched one pick the same active set, sphere flag and emptiness
    on every instance: the float32 certificate would otherwise hide a wrong set behind its
    float64 re-search (eager here: it is the same code either way)."""
    u, A, b, a_max = (
        torch.as_tensor(x, dtype=dtype) for x in make_instances(case, "norm", 2, 2_000, seed=11)
    )
    args = [
        x.to(dtype) for x in prepare_instances(u.T, A.permute(2, 1, 0), b.T, None, a_max, "norm")
    ]
    batched, unrolled = _search(*args, 1e-9), _search(*args, 1e-9, unroll=True)
    assert (batched[0] < A.shape[1]).any(0).float().mean() > 0.5  # rows were active
    for x, y in zip(batched, unrolled, strict=True):
        assert torch.equal(x, y)


def test_certificate_multipliers_reject_inactive_rows_and_sphere() -> None:
    """The float32 certificate reads the KKT multipliers off the closed form: it accepts a row
    or the sphere active where it is (the nominal action violates it) and rejects either where
    it is not, whose closed form then has a negative multiplier (a primal check alone would
    pass the row's: its projection is feasible here)."""
    g = torch.Generator().manual_seed(0)
    N = 2_000
    direction = torch.randn(2, N, generator=g, dtype=F64)
    direction = direction / direction.norm(dim=0)
    a = torch.randn(2, 1, N, generator=g, dtype=F64)
    a = a / a.norm(dim=0)
    margin = 0.05 + 0.4 * torch.rand(1, N, generator=g, dtype=F64)
    radius = torch.ones(N, dtype=F64)
    row, no_row = torch.zeros(2, N, dtype=torch.long), torch.ones(2, N, dtype=torch.long)
    row[1] = 1  # slot 1 padding (k = 1)
    no, yes = torch.zeros(N, dtype=torch.bool), torch.ones(N, dtype=torch.bool)

    def certified(
        u_hat: torch.Tensor, b: torch.Tensor, sets: torch.Tensor, sphere: torch.Tensor
    ) -> torch.Tensor:
        return closed_form._closed_form(u_hat, a, b, radius, sets, sphere, certify=True)[1]

    inside = 0.5 * direction  # |u_hat| = 0.5
    a_dot = (a[:, 0] * inside).sum(0, keepdim=True)
    assert certified(inside, a_dot - margin, row, no).all()  # violated: the row is active
    assert not certified(inside, a_dot + margin, row, no).any()  # satisfied: it is not
    assert not certified(inside, a_dot + margin, no_row, yes).any()  # inside: no sphere
    assert certified(3 * direction, a_dot + 10, no_row, yes).all()  # outside: the sphere


def _weighted_violation(
    action: torch.Tensor, A: torch.Tensor, b: torch.Tensor, w: torch.Tensor
) -> torch.Tensor:
    """The max weighted violation ``t`` ``[*B]`` of ``action`` ``[*B, d]`` on the normalised rows
    ``A`` ``[*B, k, d]``, ``b``, weights ``w`` ``[*B, k]``, all in float64."""
    A, b, w, action = A.double(), b.double(), w.double(), action.double()
    n = A.norm(dim=-1)
    return (((A @ action.unsqueeze(-1)).squeeze(-1) - b) / n / w).amax(-1)


def test_float32_least_violation_of_a_tangent_row() -> None:
    """A float32 instance (from a shielded rollout): both rows demand more than the ball, the
    least violation relaxes row 1 (weight 0.1) until it touches the ball at ``u = -a_1``, t =
    12.1589734 (Clarabel's SOCP). Its prepared rows are unit only to float32 precision (row 1:
    ``1 - 1.7e-8``) and the float64 repair took them as unit: the certificate rejected the exact
    ``t``, the bisection settled 1.7e-7 below it and the answer was ``-a_0`` (t = 19.8). The
    bisection itself, from the exact rows, lands within the ball."""
    u = torch.tensor([-0.8392095, -0.5438082])
    A = torch.tensor([[0.57486403, 0.818249], [-0.65840864, 0.75266063]])
    b, w = torch.tensor([-2.8919828, -2.2158973]), torch.tensor([1.0, 0.1])
    solutions = [
        solve_safety_qp(u.to(dtype), A.to(dtype), b.to(dtype), relax_weight=w.to(dtype))
        for dtype in (F32, F64)
    ]
    for sol in solutions:
        assert sol.infeasible and float(sol.action.double().norm()) <= 1 + 1e-6
        assert float(_weighted_violation(sol.action, A, b, w)) == pytest.approx(
            12.1589734, abs=1e-5
        )
    # the bisection (degenerate optima) on the same instance, its float32 rows prepared
    prepared = prepare_instances(
        u.view(2, 1), A.T.unsqueeze(-1), b.view(2, 1), None, torch.ones(1), "norm"
    )
    x, lin = least_violation._gathered(prepared, w.view(2, 1), torch.tensor([0]), 2)
    fine = tolerances._tolerance(x[0], x[3], tolerances._TOL[F64] * 1e-3)
    t, sets, sphere = least_violation._bisected(
        *x, lin, torch.full((1,), 20.0, dtype=F64), fine, 1 << 20
    )
    action = closed_form._closed_form(x[0], x[1], x[2] + t * lin, x[3], sets, sphere)
    assert float(t) == pytest.approx(12.1589734, abs=1e-5)
    assert float(action.norm()) <= 1 + 1e-9


def test_float32_least_violation_matches_float64() -> None:
    """Random infeasible float32 instances, rows past the ball among them, and copies perturbed
    by 1e-5: the float32 answer's max weighted violation is the float64 one's (1e-6 apart; before
    the float64 repair renormalised the rows, ~2% were off by up to 20)."""
    gen = torch.Generator().manual_seed(0)
    M, k = 1_000, 4
    u, A = torch.randn(M, 2, generator=gen), torch.randn(M, k, 2, generator=gen)
    A = A / A.norm(dim=-1, keepdim=True)
    b = torch.randn(M, k, generator=gen) - 1
    w = torch.where(torch.rand(M, k, generator=gen) < 0.5, 1.0, 0.1)
    for b_e in (b, b + 1e-5 * torch.randn(M, k, generator=gen)):
        sol32, sol64 = (
            solve_safety_qp(u.to(dtype), A.to(dtype), b_e.to(dtype), relax_weight=w.to(dtype))
            for dtype in (F32, F64)
        )
        e = sol64.infeasible
        assert e.sum() > M / 2 and torch.equal(sol32.infeasible, e)
        torch.testing.assert_close(
            _weighted_violation(sol32.action, A, b_e, w)[e],
            _weighted_violation(sol64.action, A, b_e, w)[e],
            rtol=0,
            atol=1e-5,
        )
