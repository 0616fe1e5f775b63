"""CBFShield: barrier formulas, transform contract, TorchRL integration and measured safety."""

import pickle

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import Compose, ParallelEnv, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs

from safe_marl.components import clip_to_norm
from safe_marl.envs import PatrolEnv
from safe_marl.experiments.stress import measure, stress_configs
from safe_marl.safety import BarrierConfig, CBFSafetyFilter, CBFShield, make_safety_module
from safe_marl.safety.barriers import noncooperative_barrier, pair_barrier, wall_barrier
from safe_marl.safety.constraints import collision_rows


def patrol_filter(env: PatrolEnv, **barrier) -> CBFSafetyFilter:
    cfg = env.config
    return CBFSafetyFilter(
        cfg.agent_radius, cfg.a_max, BarrierConfig(d_s=cfg.d_s, **barrier), cfg.arena_half_size
    )


def shielded(num_envs: int = 4, seed: int = 0, **env_kwargs) -> TransformedEnv:
    env = PatrolEnv(num_envs=num_envs, seed=seed, **env_kwargs)
    return TransformedEnv(env, CBFShield(patrol_filter(env)))


# ---------------------------------------------------------------- barrier formulas
@pytest.mark.parametrize("barrier", ["inverse", "linear"])
def test_pair_row_is_the_barrier_derivative(barrier):
    """-dp.da <= rhs  <=>  dh/dt >= -alpha(h): rhs - (-dp.da) == n (dh/dt + alpha(h))."""
    g = torch.Generator().manual_seed(0)
    dp = torch.randn(500, 2, generator=g, dtype=torch.float64) * 0.3
    dp[:, 0] += 1.5  # centre distance well above D
    dv = torch.randn(500, 2, generator=g, dtype=torch.float64) * 0.3
    da = torch.randn(500, 2, generator=g, dtype=torch.float64)
    D, A = torch.tensor(0.3, dtype=torch.float64), torch.tensor(2.0, dtype=torch.float64)
    gamma = 0.7
    # the barrier functions take component-first vectors [d, ...]
    row, rhs, h, ok = pair_barrier(dp.T, dv.T, D, A, gamma, barrier)
    row = row.T
    assert ok.all()
    eps = 1e-6  # central difference of h along p' = v, v' = a
    h_of = lambda p, v: pair_barrier(p.T, v.T, D, A, gamma, barrier)[2]  # noqa: E731
    h_dot = (h_of(dp + eps * dv, dv + eps * da) - h_of(dp - eps * dv, dv - eps * da)) / (2 * eps)
    alpha = gamma * h**3 if barrier == "inverse" else gamma * h
    n = dp.norm(dim=-1)
    torch.testing.assert_close(rhs - (row * da).sum(-1), n * (h_dot + alpha), atol=1e-6, rtol=1e-6)


def test_noncooperative_row_holds_for_every_admissible_other_acceleration():
    """Row slack <= n (dh/dt + alpha(h)) for all ||a_b|| <= A_b (finite differences of h along
    the true relative dynamics), with equality when b accelerates straight at a."""
    g = torch.Generator().manual_seed(2)
    f64 = dict(generator=g, dtype=torch.float64)
    dp = torch.randn(400, 2, **f64) * 0.3
    dp[:, 0] += 1.5
    dv, a_a = torch.randn(400, 2, **f64) * 0.3, torch.randn(400, 2, **f64)
    D, braking, A_b, gamma = (
        torch.tensor(0.3, dtype=torch.float64),
        torch.tensor(1.0, dtype=torch.float64),
        0.4,
        0.7,
    )
    row, rhs, h, ok = noncooperative_barrier(dp.T, dv.T, D, braking, A_b, gamma, "inverse")
    row = row.T
    assert ok.all()
    n = dp.norm(dim=-1, keepdim=True)
    h_of = lambda p, v: noncooperative_barrier(p.T, v.T, D, braking, A_b, gamma, "inverse")[2]  # noqa: E731
    direction = torch.randn(400, 2, **f64)
    random_b = A_b * torch.rand(400, 1, **f64) * direction / direction.norm(dim=-1, keepdim=True)
    for a_b, tight in ((random_b, False), (A_b * dp / n, True)):
        da, eps = a_a - a_b, 1e-6
        h_dot = (h_of(dp + eps * dv, dv + eps * da) - h_of(dp - eps * dv, dv - eps * da)) / (
            2 * eps
        )
        truth, slack = n[:, 0] * (h_dot + gamma * h**3), rhs - (row * a_a).sum(-1)
        if tight:
            torch.testing.assert_close(slack, truth, atol=1e-6, rtol=1e-6)
        else:
            assert (slack <= truth + 1e-6).all() and (slack < truth - 1e-3).any()
    # feasibility: where h >= 0, full braking away from b (a_max = braking here) meets the row
    full_brake = braking * dp / n
    assert (h >= 0).sum() > 100
    assert ((row * full_brake).sum(-1)[h >= 0] <= rhs[h >= 0] + 1e-9).all()
    with pytest.raises(ValueError, match="braking capacity"):
        noncooperative_barrier(dp.T, dv.T, D, braking, 1.0, gamma, "inverse")


def test_wall_row_is_the_barrier_derivative():
    g = torch.Generator().manual_seed(1)
    normal = torch.tensor([1.0, 0.0], dtype=torch.float64).unsqueeze(-1)  # [d, 1]
    p = torch.rand(300, 2, generator=g, dtype=torch.float64) * 0.5
    v = torch.randn(300, 2, generator=g, dtype=torch.float64) * 0.3
    a = torch.randn(300, 2, generator=g, dtype=torch.float64)
    amax, d_s, gamma, L = torch.tensor(1.0, dtype=torch.float64), 0.05, 2.0, 1.0

    def h_of(p, v):
        return wall_barrier(normal, L - p[..., 0], v.T, amax, d_s, gamma, "inverse")[2]

    row, rhs, h, ok = wall_barrier(normal, L - p[..., 0], v.T, amax, d_s, gamma, "inverse")
    row = row.T
    eps = 1e-6
    h_dot = (h_of(p + eps * v, v + eps * a) - h_of(p - eps * v, v - eps * a)) / (2 * eps)
    torch.testing.assert_close(rhs - (row * a).sum(-1), h_dot + gamma * h**3, atol=1e-6, rtol=1e-6)


@pytest.mark.slow
def test_compiled_filter_matches_the_eager_one():
    """``compile=True`` (rows, preparation and QP as compiled graphs, masks folded into rows,
    flags leaving as int32) gives the eager filter's actions and diagnostics, on states with
    interventions, active walls, obstacles and neighbours."""
    env = PatrolEnv(num_envs=256, seed=3)
    td = env.reset()
    g = torch.Generator().manual_seed(3)
    cfg = env.config
    velocity = torch.randn(td["agents", "velocity"].shape, generator=g) * 0.8
    action = torch.randn(velocity.shape, generator=g) * 1.5
    state = (
        td["agents", "position"],
        velocity,
        td["obstacles", "position"],
        td["obstacles", "radius"],
    )
    outputs = [
        CBFSafetyFilter(
            cfg.agent_radius,
            cfg.a_max,
            BarrierConfig(d_s=cfg.d_s),
            cfg.arena_half_size,
            compile=compile,
        )(action, *state)
        for compile in (False, True)
    ]
    (eager_action, *eager_flags), (compiled_action, *compiled_flags) = outputs
    torch.testing.assert_close(compiled_action, eager_action, atol=1e-5, rtol=1e-5)
    for eager_flag, compiled_flag in zip(eager_flags, compiled_flags, strict=True):
        if eager_flag.dtype == torch.bool or eager_flag.dtype == torch.long:
            assert torch.equal(eager_flag, compiled_flag)
        else:
            torch.testing.assert_close(compiled_flag, eager_flag, atol=1e-5, rtol=1e-5)
    intervened, _, _, active_rows, _ = eager_flags
    assert intervened.float().mean() > 0.2 and (active_rows >= 2).any()


def test_out_of_domain_commands_full_separation_without_nan():
    # two agents overlapping the required distance: rows demand a_max straight apart
    p = torch.tensor([[[0.0, 0.0], [0.1, 0.0]]])
    v = torch.tensor([[[0.5, 0.0], [-0.5, 0.0]]])
    A, b, _, ood = collision_rows(p, v, 0.05, 1.0, BarrierConfig())
    assert ood.all() and torch.isfinite(A).all() and torch.isfinite(b).all()
    safe = CBFSafetyFilter(0.05, 1.0)(torch.zeros(1, 2, 2), p, v)
    torch.testing.assert_close(
        safe[0], torch.tensor([[[-1.0, 0.0], [1.0, 0.0]]]), atol=1e-4, rtol=0
    )
    assert safe[5].all()


def test_split_and_observed_cooperation_agree_when_the_neighbour_brakes_its_share():
    p = torch.tensor([[[0.0, 0.0], [0.6, 0.1]]])
    v = torch.tensor([[[0.8, 0.0], [-0.8, 0.0]]])
    paper = dict(barrier="inverse", gamma=1.0, margin=0.02)
    split = collision_rows(p, v, 0.05, 1.0, BarrierConfig(cooperation="split", **paper))
    b_half = split[1][0, 0, 0]
    dp = p[0, 0] - p[0, 1]
    # agent 1 applies exactly its half: -dp_10 . a_1 = dp . a_1 = b / 2
    a_1 = b_half * dp / dp.square().sum()
    acc = torch.stack([torch.zeros(2), a_1]).unsqueeze(0)
    observed = collision_rows(
        p, v, 0.05, 1.0, BarrierConfig(cooperation="observed", **paper), neighbour_acceleration=acc
    )
    torch.testing.assert_close(observed[1][0, 0, 0], b_half, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(observed[0], split[0])


def test_sensing_radius_masks_rows_and_k_nearest_keeps_k():
    p = torch.tensor([[[0.0, 0.0], [0.5, 0.0], [-0.9, 0.0]]])
    v = torch.zeros_like(p)
    A, b, _, _ = collision_rows(p, v, 0.05, 1.0, BarrierConfig(sensing_radius=0.5))
    # agent 0 sees agent 1 (gap 0.4) but not agent 2 (gap 0.8), whose row is 0 a <= 1
    assert (A[0, 0, 0] != 0).any() and b[0, 0, 0] != 1
    assert A[0, 0, 1].eq(0).all() and b[0, 0, 1] == 1
    # k nearest: only their rows are kept (gathered), so the row count is k, not n - 1
    A_all, b_all, _, _ = collision_rows(p, v, 0.05, 1.0, BarrierConfig(barrier="inverse"))
    A, b, _, _ = collision_rows(p, v, 0.05, 1.0, BarrierConfig(k_nearest=1, barrier="inverse"))
    assert A.shape == (1, 3, 1, 2) and (A != 0).any(-1).all()
    # every agent's nearest is the first of its others: agent 1 for 0, agent 0 for 1 and 2
    torch.testing.assert_close(A[..., 0, :], A_all[..., 0, :])
    torch.testing.assert_close(b[..., 0], b_all[..., 0])


def test_blind_to_leaves_out_a_group_and_its_k_nearest_slots():
    p = torch.tensor([[[0.0, 0.0], [0.3, 0.0]]])
    v = torch.zeros_like(p)
    obstacles = torch.tensor([[[0.0, 0.3]]]), torch.tensor([[0.1]])
    with pytest.warns(UserWarning, match="blind_to"):
        rows = {
            blind: collision_rows(
                p, v, 0.05, 1.0, BarrierConfig(blind_to=list(blind)), *obstacles, 1.0
            )
            for blind in ((), ("agents",), ("obstacles", "walls"))
        }
    A, b, _, _ = rows[()]
    A_agents, b_agents, _, _ = rows[("agents",)]
    # rows: the other agent, the obstacle, 4 walls, the wedge row
    assert A_agents[..., 0, :].eq(0).all() and b_agents[..., 0].eq(1).all()
    torch.testing.assert_close(A_agents[..., 1:6, :], A[..., 1:6, :])
    A_blind, b_blind, _, _ = rows[("obstacles", "walls")]
    assert A_blind[..., 1:6, :].eq(0).all() and b_blind[..., 1:6].eq(1).all()
    torch.testing.assert_close(A_blind[..., 0, :], A[..., 0, :])
    # with k_nearest = 1, a row left out takes no slot: agent 0's nearest is then agent 1
    with pytest.warns(UserWarning, match="blind_to"):
        cfg = BarrierConfig(blind_to=["obstacles"], k_nearest=1, wedge_rows=False)
    A_k, _, _, _ = collision_rows(p, v, 0.05, 1.0, cfg, *obstacles)
    torch.testing.assert_close(A_k[0, 0, 0], A[0, 0, 0])


def test_blind_to_names_a_bad_group_and_warns_of_a_good_one():
    with pytest.raises(ValueError, match="blind_to must be one of"):
        BarrierConfig(blind_to=["agent"])
    with pytest.warns(UserWarning, match=r"blind_to=\['walls'\].*does not keep"):
        BarrierConfig(blind_to=["walls"])


# ---------------------------------------------------------------- the transform
def test_specs_and_recorded_entries():
    env = shielded(num_envs=4)
    check_env_specs(env)
    check_env_specs(shielded(num_envs=3, n_agents=5, n_obstacles=6, random_obstacles=True))
    td = env.rollout(30, break_when_any_done=False)
    nxt = td["next", "agents"]
    torch.testing.assert_close(nxt["shield_nominal_action"], td["agents", "action"])
    torch.testing.assert_close(nxt["shield_action"], nxt["applied_acceleration"])
    bounded = clip_to_norm(nxt["shield_nominal_action"], 1.0)  # the bound comes first
    moved = (nxt["shield_action"] - bounded).norm(dim=-1, keepdim=True)
    torch.testing.assert_close(moved, nxt["shield_correction"], atol=1e-5, rtol=1e-5)
    assert torch.equal(
        nxt["shield_intervened"], moved > 1e-6 * (1 + bounded.norm(dim=-1, keepdim=True))
    )


def test_minimal_interference_far_from_everything():
    env = shielded(num_envs=1, n_obstacles=0, obstacle_positions=[])
    td = env.reset()
    env.base_env.position[:] = torch.tensor([[-0.5, 0.0], [0.5, 0.0]])
    td = env.base_env._observe(torch.zeros(1, 2, 2)).update(
        td.select("done", "terminated", "truncated")
    )
    td["agents", "action"] = torch.tensor([[[0.0, 0.3], [0.0, -0.3]]])
    out = env.step(td)
    assert torch.equal(out["next", "agents", "shield_action"], td["agents", "action"])
    assert not out["next", "agents", "shield_intervened"].any()


def test_works_in_compose_with_collector_and_batch_shapes():
    env = PatrolEnv(num_envs=4, seed=3)
    tenv = TransformedEnv(env, Compose(CBFShield(patrol_filter(env)), StepCounter()))
    collector = Collector(tenv, policy=None, frames_per_batch=40, total_frames=80)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2
    assert not batches[-1]["next", "collision"].any()
    assert ("next", "agents", "shield_action") in batches[-1].keys(True)
    # the filter itself on an extra leading batch shape equals the flat result
    g = torch.Generator().manual_seed(0)
    p = torch.rand(3, 5, 2, 2, generator=g) * 1.6 - 0.8
    v = torch.randn(3, 5, 2, 2, generator=g) * 0.5
    u = torch.randn(3, 5, 2, 2, generator=g)
    f = CBFSafetyFilter(0.05, 1.0, arena_half_size=1.0)
    batched = f(u, p, v)[0]
    flat = f(u.reshape(15, 2, 2), p.reshape(15, 2, 2), v.reshape(15, 2, 2))[0]
    torch.testing.assert_close(batched.reshape(15, 2, 2), flat)


def test_pickles_and_runs_in_parallel_env():
    tenv = shielded(num_envs=2)
    clone = pickle.loads(pickle.dumps(tenv.transform))
    assert isinstance(clone, CBFShield)
    penv = ParallelEnv(2, shielded, mp_start_method="fork")
    try:
        td = penv.rollout(5)
    finally:
        penv.close()
    assert td["next", "agents", "shield_action"].shape == (2, 4, 5, 2, 2)  # workers, envs, t


def test_safety_module_is_differentiable_end_to_end():
    torch.manual_seed(0)
    env = PatrolEnv(num_envs=64, seed=0)
    td = env.reset()
    actor = torch.nn.Linear(td["agents", "observation"].shape[-1], 2)
    module = make_safety_module(patrol_filter(env), out_action_key=("agents", "safe_action"))
    td["agents", "action"] = 3 * torch.tanh(actor(td["agents", "observation"]))
    module(td)
    loss = td["agents", "safe_action"].square().sum()
    loss.backward()
    assert torch.isfinite(actor.weight.grad).all() and actor.weight.grad.abs().sum() > 0


# ---------------------------------------------------------------- measured safety
@pytest.mark.parametrize("n_agents", [2, 6])
def test_adversarial_nominal_actions_never_violate(n_agents):
    """CI-sized ``python -m safe_marl.experiments.stress`` (>= 50,000 agent-steps in total)."""
    barrier = BarrierConfig()
    shielded_run = measure(
        *stress_configs(n_agents, True, barrier), "nearest", 25_000, num_envs=256, seed=7
    )
    baseline = measure(
        *stress_configs(n_agents, False, barrier), "nearest", 25_000, num_envs=256, seed=7
    )
    assert shielded_run["violating_agent_steps"] == 0, shielded_run
    assert shielded_run["min_gap"] > 0.075
    assert baseline["violating_agent_steps"] > 1000, baseline


# ---------------------------------------------------------------- the right-hand turn
def head_on(turn: float, steps: int = 150) -> tuple[float, float]:
    """Two agents swap places along one line under a PD law through the default filter
    (no walls, no obstacles): the distance each ends from its target and the least
    centre-to-centre distance on the way."""
    radius, a_max, dt, d_s = 0.05, 1.0, 0.1, 0.05
    shield = CBFSafetyFilter.for_env(dt, a_max, radius, d_s, right_hand_turn=turn)
    target = torch.tensor([[[0.6, 0.0], [-0.6, 0.0]]])
    p, v = -target.clone(), torch.zeros_like(target)
    closest = float("inf")
    for _ in range(steps):
        nominal = clip_to_norm(4 * (target - p) - 3 * v, a_max)
        a = shield(nominal, p, v)[0]
        p, v = p + v * dt + a * dt**2 / 2, v + a * dt
        closest = min(closest, float((p[0, 0] - p[0, 1]).norm()))
    return float((target - p).norm(dim=-1).max()), closest


def test_agents_that_block_each_other_pass_on_their_right():
    required = 2 * 0.05 + 0.05
    stuck, closest = head_on(turn=0.0)
    assert stuck > 0.5 and closest >= required  # the plain projection: both stop, face to face
    arrived, closest = head_on(turn=90.0)
    assert arrived < 0.02 and closest >= required


def test_the_turn_moves_only_the_point_the_qp_projects():
    # agent 0 pushes into its neighbour's row, agent 1 moves away: only agent 0's nominal
    # turns, and the correction is measured from the nominal the policy gave
    shield = CBFSafetyFilter(0.05, 1.0, BarrierConfig(d_s=0.05, dt=0.1), right_hand_turn=90.0)
    p = torch.tensor([[[0.0, 0.0], [0.16, 0.0]]])
    nominal = torch.tensor([[[1.0, 0.0], [1.0, 0.0]]])
    action, intervened, correction = shield(nominal, p, torch.zeros_like(p))[:3]
    torch.testing.assert_close(action[0, 1], nominal[0, 1])
    assert action[0, 0, 0] <= 1e-6 and action[0, 0, 1] < -0.9  # turned right, down the y axis
    assert intervened[0, :, 0].tolist() == [True, False]
    torch.testing.assert_close(
        correction[0, 0], (action[0, 0] - nominal[0, 0]).norm(dim=-1, keepdim=True)
    )
    with pytest.raises(ValueError, match="right_hand_turn"):
        CBFSafetyFilter(0.05, 1.0, right_hand_turn=180.0)
    with pytest.raises(ValueError, match="right_hand_turn with k_nearest"):
        CBFSafetyFilter(
            0.05, 1.0, BarrierConfig(barrier="inverse", k_nearest=4), right_hand_turn=90
        )
