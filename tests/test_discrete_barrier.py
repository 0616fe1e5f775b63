"""The exact discrete-time braking barrier (``barrier="discrete"``) and the reference controller."""

import math

import torch
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from safe_marl.builders import make_env
from safe_marl.components import dot, norm
from safe_marl.config import ShieldConfig
from safe_marl.controllers import around_obstacles, go_to_target, make_go_to_target_policy
from safe_marl.envs import PatrolConfig
from safe_marl.experiments.stress import task_cost
from safe_marl.safety import BarrierConfig
from safe_marl.safety.barriers import braking_bound, discrete_pair_barrier, separating_normal

DT, BETA = 0.1, 0.5


def phi(gap, rate, beta=BETA, dt=DT):
    return gap - beta * dt**2 / 2 - rate.clamp(max=0) ** 2 / (2 * beta)


def zoh(gap, rate, alpha, t):
    return gap + rate * t + alpha * t**2 / 2, rate + alpha * t


@settings(max_examples=300, deadline=None)
@given(
    gap=st.floats(0.0, 2.0),
    rate=st.floats(-3.0, 3.0),
    extra=st.floats(0.0, 2.0),
    beta=st.floats(0.05, 2.0),
    dt=st.floats(0.01, 0.5),
)
def test_braking_bound_is_exact_and_keeps_the_invariant(gap, rate, extra, beta, dt):
    g, r = torch.tensor(gap, dtype=torch.float64), torch.tensor(rate, dtype=torch.float64)
    bound = braking_bound(g, r, beta, dt)
    # any alpha >= alpha* keeps phi >= 0 after the step and the gap >= 0 within it
    alpha = bound + extra
    g1, r1 = zoh(g, r, alpha, dt)
    assert phi(g1, r1, beta, dt) >= -1e-9
    if phi(g, r, beta, dt) >= 0:
        assert bound <= beta + 1e-9  # braking at beta is always admissible from the invariant
        t = torch.linspace(0, dt, 101, dtype=torch.float64)
        assert zoh(g, r, alpha, t)[0].min() >= -1e-9
    # and alpha* is the least such acceleration: just below it the invariant is lost
    g0, r0 = zoh(g, r, bound - 1e-6, dt)
    assert phi(g0, r0, beta, dt) < 1e-9


def room(w, offset, velocity, beta):
    """The braking invariant along ``w`` of a point at ``offset`` from a disc's centre."""
    return dot(w, offset) - (-dot(w, velocity)).clamp_min(0) ** 2 / (2 * beta)


@settings(max_examples=300, deadline=None)
@given(
    offset=st.tuples(st.floats(-2.0, 2.0), st.floats(-2.0, 2.0)),
    velocity=st.tuples(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0)),
    beta=st.floats(0.05, 2.0),
)
def test_the_best_plane_leaves_the_most_braking_room(offset, velocity, beta):
    """separating_normal maximises the braking invariant over every unit normal (against 7,201
    angles), and is odd: the two sides of a pair get the same plane."""
    q = torch.tensor(offset, dtype=torch.float64).view(2, 1)
    v = torch.tensor(velocity, dtype=torch.float64).view(2, 1)
    assume(float(norm(q)) > 1e-3)
    w = separating_normal(q, v, beta)
    angles = torch.linspace(-math.pi, math.pi, 7201, dtype=torch.float64)
    grid = torch.stack([angles.cos(), angles.sin()])
    assert abs(float(norm(w)) - 1) < 1e-9
    assert float(room(w, q, v, beta)) >= float(room(grid, q, v, beta).max()) - 1e-5
    assert torch.equal(separating_normal(-q, -v, beta), -w)


def test_the_best_plane_does_not_slow_an_agent_passing_an_obstacle():
    """An agent on a course 0.35 beside an obstacle's centre (D = 0.275) at speed 1: the row
    behind the best plane lets it coast; the centre normal's row makes it brake."""
    dp, dv = torch.tensor([[-1.0], [0.35]]), torch.tensor([[1.0], [0.0]])
    for best_plane, coasts in ((True, True), (False, False)):
        _, rhs, _, _ = discrete_pair_barrier(
            dp, dv, torch.tensor(0.275), torch.tensor(BETA), DT, 0.3, 0.05, best_plane
        )
        assert bool(rhs[0] >= 0) == coasts  # row . 0 <= rhs: no acceleration needed


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(
    x=st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4),
    nominal=st.lists(st.floats(-3.0, 3.0), min_size=2, max_size=2),
    decay=st.sampled_from([1.0, 0.3, 0.01]),
)
def test_an_agent_stays_behind_the_best_plane_from_any_invariant_state(x, nominal, decay):
    """One agent anywhere in the best plane's invariant around an obstacle, any nominal action:
    the shielded step is feasible, the agent stays outside the obstacle throughout the step, and
    the next state is in the invariant again (each obstacle row stays feasible forever)."""
    from safe_marl.safety import CBFSafetyFilter

    r, d_s, radius, c = 0.05, 0.075, 0.15, BETA * DT**2 / 2
    D = r + radius + d_s
    p = torch.tensor(x[:2], dtype=torch.float64).view(1, 1, 2) * 1.5
    v = torch.tensor(x[2:], dtype=torch.float64).view(1, 1, 2) * 1.5
    centre, size = torch.zeros(1, 1, 2, dtype=torch.float64), torch.full((1, 1), radius)

    def best_room(p, v):
        q, u = p.view(2, 1), v.view(2, 1)
        return float(room(separating_normal(q, u, BETA), q, u, BETA)) - D - c

    assume(float(p.norm()) > D and best_room(p, v) >= 0)
    shield = CBFSafetyFilter(
        r, 1.0, BarrierConfig(gamma=decay, dt=DT, braking_fraction=BETA, wedge_rows=False)
    )
    safe, *diagnostics = shield(
        torch.tensor(nominal, dtype=torch.float64).view(1, 1, 2), p, v, centre, size.double()
    )
    assert not diagnostics[2].any()  # infeasible
    t = torch.linspace(0, DT, 51, dtype=torch.float64).view(-1, 1, 1)
    assert (p + v * t + safe * t**2 / 2).norm(dim=-1).min() > D - 1e-9
    assert best_room(p + v * DT + safe * DT**2 / 2, v + safe * DT) >= -1e-9


def test_discrete_rows_hold_at_any_gain_where_the_inverse_barrier_overshoots():
    """One agent at full thrust into the wall, shielded, no margin: the paper's inverse barrier
    at a high gain lets the sampled system through d_s; the discrete rows do not, at any decay."""

    def wall_violations(barrier: BarrierConfig) -> int:
        env_cfg = PatrolConfig(n_agents=1, checkin_agents=[0], n_obstacles=0, obstacle_positions=[])
        env = make_env(env_cfg, ShieldConfig(barrier=barrier), 64, 0)
        td = env.reset()
        hits = 0
        for _ in range(60):
            td["agents", "action"] = torch.tensor([1.0, 0.0]).expand(64, 1, 2).clone()
            td = env.step(td)
            hits += int(td["next", "agents", "violation_wall"].sum())
            td = env.step_mdp(td)
        return hits

    assert wall_violations(BarrierConfig(barrier="inverse", gamma=1000.0, margin=0.0)) > 0
    for decay in (1.0, 0.3, 0.01):
        assert wall_violations(BarrierConfig(barrier="discrete", gamma=decay, margin=0.0)) == 0


def test_discrete_barrier_validates_its_gain():
    import pytest

    with pytest.raises(ValueError, match="decay"):
        BarrierConfig(barrier="discrete", gamma=2.0)
    with pytest.raises(ValueError, match="gamma"):
        BarrierConfig(gamma=float("inf"))


def test_go_to_target_is_the_clipped_pd_law_and_reads_the_target():
    p, v, target = (
        torch.tensor([[0.0, 0.0]]),
        torch.tensor([[0.1, 0.0]]),
        torch.tensor([[0.05, 0.0]]),
    )
    assert torch.allclose(go_to_target(p, v, target, 4.0, 3.0, 1.0), torch.tensor([[-0.1, 0.0]]))
    far = go_to_target(p, v, torch.tensor([[3.0, 4.0]]), 4.0, 3.0, 1.0)
    assert torch.allclose(far.norm(dim=-1), torch.tensor([1.0]))
    env = make_env(PatrolConfig(), ShieldConfig(enabled=False), 8, 0)
    td = make_go_to_target_policy(1.0)(env.reset())
    agents = td["agents"]
    checkin_points = torch.tensor(PatrolConfig().checkin_points)
    assert torch.equal(agents["target"][:, 1], checkin_points[0].expand(8, 2))
    expected = go_to_target(agents["position"], agents["velocity"], agents["target"], 4, 3, 1)
    assert torch.equal(agents["action"], expected)


def test_around_obstacles_steers_onto_the_tangent_of_the_first_obstacle_in_the_way():
    p, v = torch.zeros(1, 1, 2), torch.zeros(1, 1, 2)
    target = torch.tensor([[[2.0, 0.1]]])
    centres = torch.tensor([[[1.6, 0.0], [1.0, 0.0], [-1.0, 0.0]]])  # ahead, first, behind
    radius = torch.tensor([[0.3, 0.3, 0.3]])
    a = around_obstacles(p, v, target, centres, radius, 4.0, 3.0, 100.0)[0, 0]
    # the tangent from the agent to the disc at distance 1, on the target's (+y) side
    sin = torch.tensor(0.3)
    assert torch.allclose(a / a.norm(), torch.stack([(1 - sin**2).sqrt(), sin]), atol=1e-6)
    assert torch.allclose(a.norm(), 4.0 * target.norm())
    clear = torch.tensor([[[0.5, 0.1]]])  # the obstacles lie beyond the target or behind
    assert torch.equal(
        around_obstacles(p, v, clear, centres, radius, 4.0, 3.0, 1.0),
        go_to_target(p, v, clear, 4.0, 3.0, 1.0),
    )
    none = torch.zeros(1, 0, 2), torch.zeros(1, 0)  # an env without obstacles
    assert torch.equal(
        around_obstacles(p, v, target, *none, 4.0, 3.0, 1.0),
        go_to_target(p, v, target, 4.0, 3.0, 1.0),
    )


def test_stalled_counts_an_agent_the_shield_holds_away_from_its_target():
    # a check-in point closer to the wall than d_s: reached unshielded, never through the shield
    cfg = PatrolConfig(
        n_agents=1,
        checkin_agents=[0],
        n_obstacles=0,
        obstacle_positions=[],
        checkin_points=[[0.94, 0.0]],
    )
    free = task_cost(cfg, ShieldConfig(enabled=False), "reference", 8, num_envs=8)
    shielded = task_cost(cfg, ShieldConfig(), "reference", 8, num_envs=8)
    assert free["checkins_per_episode"] >= 1 and free["stalled_rate"] == 0
    assert shielded["checkins_per_episode"] == 0 and shielded["stalled_rate"] > 0.5
    assert free["checkin_shares"] == [1.0] and 0 < free["checkin_steps"][0] <= cfg.max_steps
    assert shielded["checkin_shares"] == [0.0] and shielded["checkin_steps"] == [None]


def test_reference_controller_does_the_task_and_the_shield_cost_is_measured():
    free = task_cost(PatrolConfig(), ShieldConfig(enabled=False), "reference", 40, num_envs=40)
    assert free["checkins_per_episode"] > 3 and free["waypoints_per_episode"] > 3
    assert free["intervention_rate"] == 0
    # an episode with all five check-ins has 5 of them: the share is at most check-ins / 5
    assert 0 <= 5 * free["all_points_rate"] <= free["checkins_per_episode"]
    # the round's points are reached in order, by fewer episodes and later each
    shares, steps = free["checkin_shares"], free["checkin_steps"]
    assert shares == sorted(shares, reverse=True) and shares[0] == 1.0
    assert steps[:4] == sorted(steps[:4]) and steps[0] > 0
    shielded = task_cost(PatrolConfig(), ShieldConfig(), "reference", 40, num_envs=40)
    assert shielded["violating_agent_steps"] == 0
    assert shielded["checkin_steps"][0] > free["checkin_steps"][0]  # the shield's braking
    assert 0 < shielded["intervention_rate"] <= 1 and shielded["mean_correction"] > 0


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(
    x=st.lists(st.floats(-1.0, 1.0), min_size=8, max_size=8),
    nominal=st.lists(st.floats(-3.0, 3.0), min_size=4, max_size=4),
    decay=st.sampled_from([1.0, 0.3, 0.01]),
)
def test_shielded_pair_stays_apart_from_any_invariant_state(x, nominal, decay):
    """Two agents anywhere in the shared invariant (each share covers its own stopping
    excursion), any nominal actions: the shielded step is feasible and the exact next state
    keeps the pair beyond d_s. (Along the new centre line the invariant can be lost by the
    rotation of the normal; docs/safety.md gives how often.)"""
    from safe_marl.safety import CBFSafetyFilter
    from safe_marl.safety.barriers import discrete_shared_barrier

    dt, r, d_s = 0.1, 0.05, 0.075
    barrier = BarrierConfig(
        barrier="discrete", gamma=decay, margin=0.0, dt=dt, braking_fraction=BETA
    )
    p = torch.tensor(x[:4], dtype=torch.float64).view(1, 2, 2)
    v = torch.tensor(x[4:], dtype=torch.float64).view(1, 2, 2)
    D = 2 * r + d_s

    def shares(p, v):
        dp = (p[0, 0] - p[0, 1]).view(2, 1)
        return [
            float(
                discrete_shared_barrier(
                    dp * s, v[0, i].view(2, 1), v[0, 1 - i].view(2, 1), torch.tensor(D), BETA, dt
                )[2]
            )
            for i, s in ((0, 1), (1, -1))
        ]

    def in_invariant(p, v):
        dp = p[0, 0] - p[0, 1]
        w = dp / dp.norm()
        own = [(-(w * v[0, 0]).sum()).clamp_min(0), ((w * v[0, 1]).sum()).clamp_min(0)]
        return all(
            share - BETA * dt**2 / 2 - u**2 / (2 * BETA) >= -1e-9
            for share, u in zip(shares(p, v), own, strict=True)
        )

    assume((p[0, 0] - p[0, 1]).norm() > D and in_invariant(p, v))
    shield = CBFSafetyFilter(r, 1.0, barrier)
    safe, _, _, infeasible, _, _ = shield(
        torch.tensor(nominal, dtype=torch.float64).view(1, 2, 2), p, v
    )
    assert not infeasible.any()
    p1 = p + v * dt + safe * dt**2 / 2
    assert (p1[0, 0] - p1[0, 1]).norm() - 2 * r > d_s


def test_the_wedge_row_brakes_before_the_apex_of_two_rows_more_than_90_degrees_apart():
    """A wall below (plane 0.1 away) and an entity at 120 degrees from it (plane 0.2 away)
    meet at the apex (0.2887, -0.1); toward a corner (90 degrees) there is no wedge row."""
    from safe_marl.safety.barriers import discrete_wedge_barrier

    below, oblique = torch.tensor([0.0, -1.0]), torch.tensor([math.cos(math.pi / 6), 0.5])
    velocity, beta = torch.tensor([[1.0], [-0.2]]), torch.tensor(BETA)

    def wedge(second: torch.Tensor, plane: float) -> tuple[torch.Tensor, torch.Tensor]:
        rows = torch.stack([below, second], 1).unsqueeze(-1)  # [d, K = 2, 1]
        planes = torch.tensor([[0.1], [plane]])
        return discrete_wedge_barrier(rows, planes, velocity, beta, DT)

    row, rhs = wedge(oblique, 0.2)
    apex = torch.tensor([0.2 / math.cos(math.pi / 6) + 0.1 * math.tan(math.pi / 6), -0.1])
    assert torch.allclose(row[:, 0, 0], apex / apex.norm(), atol=1e-6)
    rate = -dot(apex / apex.norm(), velocity[:, 0])
    assert torch.allclose(rhs[0, 0], -braking_bound(apex.norm(), rate, beta, DT), atol=1e-6)
    row, rhs = wedge(torch.tensor([1.0, 0.0]), 0.2)
    assert (row == 0).all() and (rhs == 1).all()


def test_wedge_rows_keep_squeezes_feasible():
    """Six agents at full random thrust (up to 3 a_max) without decay, random obstacles: the
    wedge rows keep most squeezes from forming (101 infeasible agent-steps without, 28 with)."""
    from safe_marl.experiments.stress import measure, stress_configs

    infeasible = {}
    for wedge_rows in (False, True):
        env, shield = stress_configs(6, True, BarrierConfig(gamma=1.0, wedge_rows=wedge_rows))
        infeasible[wedge_rows] = measure(env, shield, "random3", 100_000, 128)["infeasible_steps"]
    assert infeasible[True] < infeasible[False] / 2


def test_wedge_rows_need_the_discrete_barrier():
    import pytest

    with pytest.raises(ValueError, match="wedge_rows needs barrier='discrete'"):
        BarrierConfig(barrier="inverse", gamma=1.0, wedge_rows=True)
