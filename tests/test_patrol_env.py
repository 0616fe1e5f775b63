"""Behaviour of ``safe_marl.envs.PatrolEnv`` pinned by hand-computed values (README).

Conventions used throughout: agent radius r = 0.05, obstacle radius R = 0.15, d_s = 0.075,
d_c = 0.05, dt = 0.1, a_max = 1 (the defaults). A "gap" is the surface-to-surface distance, so
two agents whose centres are 0.16 apart have gap 0.06 and an agent centred 0.27 from an obstacle
centre has gap 0.07. States are set by writing ``env.position`` / ``env.velocity`` /
``env.obstacle_position`` / ``env.target`` after a reset; with zero velocity and zero action a
step leaves every position unchanged, so the step's reward and flags are those of the set state.
"""

from __future__ import annotations

import re

import pytest
import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs, step_mdp

from safe_marl.components import clip_to_norm, off_diagonal
from safe_marl.envs import PatrolConfig, PatrolEnv, patrol_task, physics

ATOL = 1e-5
NO_OBSTACLES = dict(n_obstacles=0, obstacle_positions=[])
CHECKIN = torch.tensor(PatrolConfig().checkin_points)  # the 5 default check-in points


def make_env(num_envs: int = 1, seed: int = 0, **overrides) -> PatrolEnv:
    env = PatrolEnv(num_envs=num_envs, seed=seed, **overrides)
    env.reset()
    return env


def place(env, position, velocity=None, obstacles=None, target=None) -> None:
    """Write a hand-built state; ``[n, d]`` values are broadcast over the env batch."""
    env.position[:] = torch.as_tensor(position, dtype=torch.float32)
    env.velocity[:] = 0.0 if velocity is None else torch.as_tensor(velocity, dtype=torch.float32)
    if obstacles is not None:
        env.obstacle_position[:] = torch.as_tensor(obstacles, dtype=torch.float32)
    if target is not None:
        env.target[:] = torch.as_tensor(target, dtype=torch.float32)


def step(env, action=0.0) -> TensorDict:
    """One ``env.step`` with ``action`` broadcast to ``[B, n, d]``; returns ``td["next"]``."""
    shape = (*env.batch_size, env.config.n_agents, env.config.dim)
    a = torch.as_tensor(action, dtype=torch.float32).expand(shape).clone()
    td = TensorDict({("agents", "action"): a}, batch_size=env.batch_size)
    return env.step(td)["next"]


def rewards(out) -> list[float]:
    return out["agents", "reward"][0, :, 0].tolist()


# ---------------------------------------------------------------------------------- 1. specs
@pytest.mark.parametrize(
    "overrides",
    [{}, dict(n_agents=5, n_obstacles=6, random_obstacles=True)],
    ids=["default", "5agents-6random-obstacles"],
)
def test_check_env_specs(overrides):
    env = PatrolEnv(num_envs=8, seed=0, **overrides)
    check_env_specs(env, seed=0)
    n, m = env.config.n_agents, env.config.n_obstacles
    assert env.observation_spec["agents", "observation"].shape == (8, n, 7 + 5 * (n - 1) + 4 * m)
    assert env.action_spec["agents", "action"].shape == (8, n, 2)
    assert env.reward_spec["agents", "reward"].shape == (8, n, 1)
    assert env.done_spec["done"].shape == (8, 1)
    assert env.done_spec["agents", "done"].shape == (8, n, 1)


# ---------------------------------------------------------------------------------- 2. physics
def test_double_integrator_matches_closed_form():
    env = make_env(**NO_OBSTACLES)
    dt = env.config.dt
    p0 = torch.tensor([[-0.5, 0.0], [0.3, -0.2]], dtype=torch.float64)
    v0 = torch.tensor([[0.2, -0.1], [0.0, 0.15]], dtype=torch.float64)
    a1 = torch.tensor([[0.3, 0.4], [-0.5, 0.2]], dtype=torch.float64)  # norms 0.5, 0.539
    a2 = torch.tensor([[-0.6, 0.0], [0.1, -0.7]], dtype=torch.float64)  # norms 0.6, 0.707
    k1, k2 = 5, 7
    place(env, p0, v0)
    t1 = k1 * dt
    p1, v1 = p0 + v0 * t1 + a1 * t1**2 / 2, v0 + a1 * t1
    for k in range(1, k1 + k2 + 1):
        a = a1 if k <= k1 else a2
        out = step(env, a)
        if k <= k1:
            t = k * dt
            p, v = p0 + v0 * t + a1 * t**2 / 2, v0 + a1 * t
        else:
            t = (k - k1) * dt
            p, v = p1 + v1 * t + a2 * t**2 / 2, v1 + a2 * t
        assert p.abs().max() < 0.9  # the hand-picked trajectory never touches the wall
        torch.testing.assert_close(out["agents", "position"][0].double(), p, atol=ATOL, rtol=0)
        torch.testing.assert_close(out["agents", "velocity"][0].double(), v, atol=ATOL, rtol=0)
        # every action lies inside the ball, so it is applied bit for bit
        assert torch.equal(out["agents", "applied_acceleration"][0], a.float())
    # spot values by hand: agent 0 after the first phase (t = 0.5)
    torch.testing.assert_close(p1[0], torch.tensor([-0.3625, -0.0], dtype=torch.float64))
    torch.testing.assert_close(v1[0], torch.tensor([0.35, 0.1], dtype=torch.float64))


@pytest.mark.parametrize(
    "a_max, action, applied",
    [
        (1.0, [[3.0, 4.0], [0.6, -0.8]], [[0.6, 0.8], [0.6, -0.8]]),  # norm 5 -> 1; norm 1 kept
        (1.0, [[0.9, 0.9], [0.0, -0.3]], [[0.5**0.5, 0.5**0.5], [0.0, -0.3]]),  # in box, off ball
        (0.5, [[3.0, 4.0], [0.3, 0.3]], [[0.3, 0.4], [0.3, 0.3]]),
    ],
)
def test_action_outside_ball_is_scaled_radially(a_max, action, applied):
    env = make_env(a_max=a_max, **NO_OBSTACLES)
    place(env, [[-0.5, 0.0], [0.5, 0.0]])
    out = step(env, action)
    applied = torch.tensor(applied)
    torch.testing.assert_close(out["agents", "applied_acceleration"][0], applied, atol=ATOL, rtol=0)
    # and it is the scaled acceleration that drives the dynamics
    torch.testing.assert_close(out["agents", "velocity"][0], applied * 0.1, atol=ATOL, rtol=0)
    torch.testing.assert_close(
        out["agents", "position"][0],
        torch.tensor([[-0.5, 0.0], [0.5, 0.0]]) + applied * 0.005,
        atol=ATOL,
        rtol=0,
    )


@settings(max_examples=60, deadline=None)
@example([0.0, 1.0], 3.78515625)  # a_max / norm was rounded: in-ball actions changed by 1 ulp
@given(
    st.lists(st.floats(-1e3, 1e3), min_size=2, max_size=2),
    st.floats(0.1, 5.0),
)
def test_clip_to_norm_property(vector, a_max):
    a = torch.tensor(vector, dtype=torch.float64)
    clipped = clip_to_norm(a, a_max)
    norm = a.norm().item()
    if norm <= a_max:
        assert torch.equal(clipped, a)
    else:
        torch.testing.assert_close(clipped, a * (a_max / norm))
        assert abs(clipped.norm().item() - a_max) < 1e-9


def test_wall_is_rigid_and_inelastic():
    env = make_env(**NO_OBSTACLES)
    # agent 0 flies into the +x wall, agent 1 into the -y wall
    place(env, [[0.9, 0.2], [-0.3, -0.93]], velocity=[[1.0, 0.3], [0.0, -0.5]])
    out = step(env, [[1.0, 0.0], [0.0, -1.0]])
    # free flight would give x = 0.9 + 0.1 + 0.005 = 1.005 and y = -0.93 - 0.05 - 0.005 = -0.985
    torch.testing.assert_close(
        out["agents", "position"][0], torch.tensor([[0.95, 0.23], [-0.3, -0.95]]), atol=ATOL, rtol=0
    )
    torch.testing.assert_close(
        out["agents", "velocity"][0], torch.tensor([[0.0, 0.3], [0.0, 0.0]]), atol=ATOL, rtol=0
    )
    assert out["agents", "violation_wall"][0, :, 0].tolist() == [True, True]
    torch.testing.assert_close(out["agents", "min_gap"][0, :, 0], torch.zeros(2), atol=ATOL, rtol=0)
    # pushing on keeps it on the wall with zero outward speed; pulling away leaves the wall
    out = step(env, [[1.0, 0.0], [0.0, 1.0]])
    torch.testing.assert_close(
        out["agents", "position"][0],
        torch.tensor([[0.95, 0.26], [-0.3, -0.945]]),
        atol=ATOL,
        rtol=0,
    )
    torch.testing.assert_close(
        out["agents", "velocity"][0], torch.tensor([[0.0, 0.3], [0.0, 0.1]]), atol=ATOL, rtol=0
    )
    # braking too late: x = 0.949 + 0.008 - 0.005 = 0.952 is put back on the wall, but the
    # velocity 0.08 - 0.1 = -0.02 already points inward and is kept
    place(env, [[0.949, 0.0], [-0.5, 0.0]], velocity=[[0.08, 0.0], [0.0, 0.0]])
    out = step(env, [[-1.0, 0.0], [0.0, 0.0]])
    torch.testing.assert_close(
        out["agents", "position"][0, 0], torch.tensor([0.95, 0.0]), atol=ATOL, rtol=0
    )
    torch.testing.assert_close(
        out["agents", "velocity"][0, 0], torch.tensor([-0.02, 0.0]), atol=ATOL, rtol=0
    )
    # full thrust into a corner for 40 steps: never outside [-1 + r, 1 - r]
    place(env, [[0.5, 0.5], [-0.5, -0.5]])
    for _ in range(40):
        out = step(env, [[0.7, 0.7], [-0.7, -0.7]])
        assert out["agents", "position"].abs().max() <= 0.95 + 1e-6
    torch.testing.assert_close(
        out["agents", "position"][0],
        torch.tensor([[0.95, 0.95], [-0.95, -0.95]]),
        atol=ATOL,
        rtol=0,
    )
    assert out["agents", "velocity"].abs().max() == 0.0


# ---------------------------------------------------------------------------------- 3. rewards
OBSTACLES_FAR = [[0.6, 0.6], [-0.6, 0.6], [0.6, -0.6]]


@pytest.mark.parametrize(
    "position, obstacles, expected",
    [
        # everything far apart: 4 safe entities x 50 each (the paper's ~40,000 per episode)
        ([[-0.2, 0.0], [0.2, 0.2]], OBSTACLES_FAR, [200.0, 200.0]),
        # agents 0.16 apart (gap 0.06 <= d_s): -50 for both, 3 x 50 for the obstacles
        ([[0.0, 0.0], [0.16, 0.0]], OBSTACLES_FAR, [100.0, 100.0]),
        # ... and obstacle 0 at gap 0.07 from agent 1 only
        ([[0.0, 0.0], [0.16, 0.0]], [[0.43, 0.0], [-0.6, 0.6], [0.6, -0.6]], [100.0, 0.0]),
        # agent 0 at gap 0.074 (< d_s) from obstacle 1, agent 1 at gap 0.076 (> d_s) from it
        ([[-0.274, 0.0], [0.276, 0.0]], [[0.6, 0.6], [0.0, 0.0], [0.6, -0.6]], [100.0, 200.0]),
        # agent 0 touching the wall (gap 0.02): walls are not reward entities
        ([[0.93, 0.0], [0.0, 0.0]], OBSTACLES_FAR, [200.0, 200.0]),
    ],
    ids=["all-safe", "agent-pair", "agent-pair+obstacle", "d_s-boundary", "wall"],
)
def test_reward_patrolman_one_and_two(position, obstacles, expected):
    env = make_env()
    place(env, position, obstacles=obstacles)
    out = step(env)
    assert rewards(out) == pytest.approx(expected, abs=1e-4)


def test_reward_patrolman_two_checked_in():
    env = make_env()
    cp0 = CHECKIN[0].tolist()  # Patrolman II's first target, (-0.75, -0.75)
    # within d_c (0.04 < 0.05) of check-in point 0, all safe: 4 x 100
    place(env, [[0.2, 0.2], [cp0[0] + 0.04, cp0[1]]], obstacles=OBSTACLES_FAR)
    assert env.target[0, 1].tolist() == cp0
    assert rewards(step(env)) == pytest.approx([200.0, 400.0])
    # checked in (now at point 1) but at gap 0.05 from obstacle 2: -50 + 3 x 100
    cp1 = CHECKIN[1].tolist()
    place(env, [[0.2, 0.2], cp1], obstacles=[[0.6, 0.6], [-0.6, 0.6], [cp1[0], cp1[1] + 0.25]])
    assert rewards(step(env)) == pytest.approx([200.0, 250.0])
    # 0.06 > d_c from check-in point 2: only +50 per safe entity
    cp2 = CHECKIN[2].tolist()
    place(env, [[0.2, 0.2], [cp2[0] - 0.06, cp2[1]]], obstacles=[[-0.6, 0.6]] * 3)
    assert rewards(step(env)) == pytest.approx([200.0, 200.0])


def test_reward_patrolman_one_at_waypoint_gets_no_checkin_bonus():
    env = make_env()
    place(
        env,
        [[0.2, 0.2], [-0.2, -0.2]],
        obstacles=OBSTACLES_FAR,
        target=[[0.2, 0.2], CHECKIN[0].tolist()],
    )
    out = step(env)
    assert rewards(out) == pytest.approx([200.0, 200.0])
    assert out["agents", "targets_reached"][0, :, 0].tolist() == [1, 0]  # waypoint counted
    assert not torch.equal(env.target[0, 0], torch.tensor([0.2, 0.2]))  # fresh waypoint


def test_reward_ignores_entities_beyond_sensing_radius():
    env = make_env(sensing_radius=0.3)
    # agent 0 (0,0): agent 1 at gap 0.35 -> 0; obstacle 0 gap 0.2 -> +50; obstacle 1 gap 0.315
    # -> 0 (agent 1 sees it at gap 0.05 -> -50); obstacle 2 far -> 0
    place(env, [[0.0, 0.0], [0.45, 0.0]], obstacles=[[0.0, 0.4], [0.45, -0.25], [-0.7, -0.7]])
    out = step(env)
    assert rewards(out) == pytest.approx([50.0, -50.0])
    # an agent alone near a wall (gap 0.02) with nothing in range: exactly 0
    place(env, [[0.93, 0.93], [-0.8, 0.0]], obstacles=[[0.0, 0.0], [0.0, 0.5], [0.0, -0.5]])
    out = step(env)
    assert rewards(out) == [0.0, 0.0]
    assert out["agents", "violation_wall"][0, :, 0].tolist() == [True, False]


def test_patrol_reward_pure_function():
    gaps = torch.tensor([[[0.1, 0.5, 2.0], [0.25, 0.3, 0.0]]])
    nearby = torch.tensor([[[True, True, False], [True, True, True]]])
    checked_in = torch.tensor([[False, True]])
    r = patrol_task.patrol_reward(
        gaps,
        nearby,
        checked_in,
        d_s=0.25,
        reward_collision=-7.0,
        reward_safe=3.0,
        reward_checkin=11.0,
    )
    # agent 0: -7 (0.1 <= 0.25) + 3 + 0 (not nearby); agent 1: -7 (boundary) + 11 - 7
    assert r.tolist() == [[-4.0, -3.0]]
    r = patrol_task.patrol_reward(
        gaps, torch.ones_like(nearby), torch.zeros_like(checked_in), 0.075, -50.0, 50.0, 100.0
    )
    assert r.tolist() == [[150.0, 50.0]]


def test_progress_shaping_pays_distance_closed_and_keeps_the_task_reward():
    env = make_env(reward_progress=10.0)
    # both agents at rest, far from everything; agent 0 heads straight at its target with
    # a = 1 along +x: it moves a dt^2 / 2 = 0.005 closer; agent 1 accelerates away (-y)
    place(
        env, [[0.2, 0.2], [-0.2, -0.2]], obstacles=OBSTACLES_FAR, target=[[0.6, 0.2], [-0.2, 0.3]]
    )
    out = step(env, [[1.0, 0.0], [0.0, -1.0]])
    assert out["agents", "task_reward"][0, :, 0].tolist() == pytest.approx([200.0, 200.0])
    assert rewards(out) == pytest.approx([200.0 + 10 * 0.005, 200.0 - 10 * 0.005], abs=1e-4)
    # after a reset the entry exists and is zero (the observation spec holds it)
    assert env.reset()["agents", "task_reward"].abs().sum().item() == 0.0


def test_progress_reward_pure_function():
    before, after = torch.tensor([1.0, 0.5]), torch.tensor([0.8, 0.7])
    assert patrol_task.progress_reward(before, after, 5.0).tolist() == pytest.approx([1.0, -1.0])


def test_reward_progress_must_be_finite():
    with pytest.raises(ValueError, match="reward_progress"):
        PatrolConfig(reward_progress=float("nan"))


# ---------------------------------------------------------------------------------- 4. check-ins
def test_checkin_points_are_visited_in_order_and_cycle():
    env = make_env()
    home = [0.6, -0.1]  # Patrolman I stays clear of everything (default obstacles)
    assert env.target[0, 1].tolist() == CHECKIN[0].tolist()
    place(env, [home, CHECKIN[0].tolist()])
    out = step(env)
    assert out["agents", "targets_reached"][0, 1, 0].item() == 1
    assert env.target[0, 1].tolist() == CHECKIN[1].tolist()
    assert rewards(out)[1] == pytest.approx(400.0)
    # the observation already points at the new target (target - own position)
    torch.testing.assert_close(out["agents", "observation"][0, 1, 4:6], CHECKIN[1] - CHECKIN[0])
    # point 2 while the target is point 1: no check-in
    place(env, [home, CHECKIN[2].tolist()])
    out = step(env)
    assert out["agents", "targets_reached"][0, 1, 0].item() == 1
    assert env.target[0, 1].tolist() == CHECKIN[1].tolist()
    assert rewards(out)[1] == pytest.approx(200.0)
    # visiting 1, 2, 3, 4 in order brings the count to 5 and the target back to point 0
    for k in range(1, 5):
        place(env, [home, CHECKIN[k].tolist()])
        out = step(env)
        assert out["agents", "targets_reached"][0, 1, 0].item() == k + 1
    assert env.target[0, 1].tolist() == CHECKIN[0].tolist()


# ---------------------------------------------------------------------------------- 5. collisions
def test_violations_pure_function():
    inf = float("inf")
    gap_agents = torch.tensor([[inf, 0.05, 0.02], [0.05, inf, 0.075], [0.02, 0.075, inf]])
    gap_obstacles = torch.tensor([[0.07, 0.5], [0.5, 0.5], [0.5, 0.5]])
    gap_walls = torch.tensor([[0.5] * 4, [0.5, 0.0, 0.5, 0.5], [0.5] * 4])
    hit_a, hit_o, hit_w, pairs = physics.violations(gap_agents, gap_obstacles, gap_walls, 0.075)
    assert pairs.item() == 3 + 1 + 1
    assert hit_a.tolist() == [True, True, True]
    assert hit_o.tolist() == [True, False, False]
    assert hit_w.tolist() == [False, True, False]
    # only agents 0 and 1 close, agent 2 in a corner (two walls): 1 + 2
    gap_agents = torch.tensor([[inf, 0.05, 0.5], [0.05, inf, 0.5], [0.5, 0.5, inf]])
    gap_walls = torch.tensor([[0.5] * 4, [0.5] * 4, [0.01, 0.5, 0.5, 0.02]])
    hit_a, hit_o, hit_w, pairs = physics.violations(gap_agents, gap_obstacles + 1, gap_walls, 0.075)
    assert pairs.item() == 3
    assert hit_a.tolist() == [True, True, False]
    assert hit_o.tolist() == [False, False, False]
    assert hit_w.tolist() == [False, False, True]


def test_env_counts_violating_pairs_and_flags():
    env = make_env(
        num_envs=3,
        n_agents=4,
        n_obstacles=1,
        obstacle_positions=[[0.65, 0.5]],
        checkin_points=[[-0.75, -0.75], [0.0, 0.05]],
    )  # clear of the obstacle
    place(
        env,
        [
            # env 0: a triangle of agents 0.15 apart (gaps ~0.05) and agent 3 at gap 0.05 from both
            # the obstacle (centre 0.25 away) and the +x wall
            [[-0.4, 0.0], [-0.25, 0.0], [-0.325, 0.13], [0.9, 0.5]],
            # env 1: all safe
            [[-0.5, -0.5], [0.5, -0.5], [-0.5, 0.5], [0.2, 0.1]],
            # env 2: agent 0 in the corner (gap 0.02 to two walls), the rest safe
            [[-0.93, 0.93], [0.5, -0.5], [-0.5, -0.5], [0.2, 0.1]],
        ],
    )
    out = step(env)
    assert out["violating_pairs"][:, 0].tolist() == [3 + 1 + 1, 0, 2]
    assert out["collision"][:, 0].tolist() == [True, False, True]
    flags = {
        k: out["agents", f"violation_{k}"][..., 0].tolist() for k in ("agent", "obstacle", "wall")
    }
    assert flags["agent"] == [[True] * 3 + [False], [False] * 4, [False] * 4]
    assert flags["obstacle"] == [[False] * 3 + [True], [False] * 4, [False] * 4]
    assert flags["wall"] == [[False] * 3 + [True], [False] * 4, [True] + [False] * 3]
    torch.testing.assert_close(
        out["agents", "min_gap"][0, 3, 0], torch.tensor(0.05), atol=ATOL, rtol=0
    )
    torch.testing.assert_close(
        out["agents", "min_gap"][2, 0, 0], torch.tensor(0.02), atol=ATOL, rtol=0
    )


# ---------------------------------------------------------------------------------- 6. resets
def test_partial_reset_only_touches_selected_envs():
    env = make_env(num_envs=4, seed=3)
    g = torch.Generator().manual_seed(0)
    td = env.reset()
    for _ in range(5):
        td["agents", "action"] = torch.rand(4, 2, 2, generator=g) * 2 - 1
        td = step_mdp(env.step(td))
    before = {
        k: getattr(env, k).clone()
        for k in ("position", "velocity", "target", "checkin_index", "targets_reached")
    }
    assert (before["velocity"].abs().sum((-1, -2)) > 0).all()  # the check below means something
    mask = torch.tensor([True, False, True, False])
    td["_reset"] = mask.unsqueeze(-1)
    out = env.reset(td)
    assert env.step_count.tolist() == [0, 5, 0, 5]
    assert (env.velocity[mask] == 0).all()
    assert (env.position[mask] != before["position"][mask]).any(-1).all()
    torch.testing.assert_close(env.target[mask][:, 1], CHECKIN[0].expand(2, 2))
    for k, v in before.items():
        assert torch.equal(getattr(env, k)[~mask], v[~mask]), k
    # the returned tensordict holds the fresh state of the reset envs, the old one elsewhere
    assert torch.equal(out["agents", "position"], env.position)
    assert torch.equal(out["agents", "velocity"], env.velocity)
    # a group-level ("agents", "_reset") resets env 3 only
    td = out.exclude("_reset")
    td["agents", "_reset"] = torch.tensor([False, False, False, True]).view(4, 1, 1).expand(4, 2, 1)
    env.reset(td)
    assert env.step_count.tolist() == [0, 5, 0, 0]
    assert torch.equal(env.position[1], before["position"][1])


def test_rollout_auto_resets_every_max_steps():
    env = PatrolEnv(num_envs=2, seed=0)
    torch.manual_seed(0)  # the random policy samples from the action spec
    r = env.rollout(250, break_when_any_done=False)
    assert r.batch_size == (2, 250)
    done = r["next", "done"][..., 0]
    for b in range(2):
        assert done[b].nonzero().squeeze(-1).tolist() == [99, 199]
    assert torch.equal(r["next", "truncated"], r["next", "done"])
    assert not r["next", "terminated"].any()
    assert torch.equal(r["next", "agents", "done"][..., 0, 0], done)
    # right after each auto-reset the agents stand still again (step 100 and 200 start episodes)
    speed = r["agents", "velocity"].abs().sum((-1, -2))
    assert (speed[:, [0, 100, 200]] == 0).all()
    assert (speed[:, [50, 150, 249]] > 0).all()
    assert env.step_count.tolist() == [50, 50]


# ---------------------------------------------------------------------------------- 7. seeding
def _rollout(env, actions):
    td = env.reset()
    first = td["agents", "position"].clone()
    positions, rews = [], []
    for a in actions:
        td["agents", "action"] = a
        td = env.step(td)
        positions.append(td["next", "agents", "position"])
        rews.append(td["next", "agents", "reward"])
        td = step_mdp(td)
    return first, torch.stack(positions), torch.stack(rews)


def test_same_seed_same_rollout_different_seed_different_start():
    g = torch.Generator().manual_seed(1)
    actions = torch.rand(40, 4, 2, 2, generator=g) * 3 - 1.5  # includes actions off the ball
    first_a, pos_a, rew_a = _rollout(
        PatrolEnv(num_envs=4, seed=123, random_obstacles=True), actions
    )
    first_b, pos_b, rew_b = _rollout(
        PatrolEnv(num_envs=4, seed=123, random_obstacles=True), actions
    )
    assert torch.equal(first_a, first_b)
    assert torch.equal(pos_a, pos_b)
    assert torch.equal(rew_a, rew_b)
    other = PatrolEnv(num_envs=4, seed=124, random_obstacles=True)
    assert not torch.equal(other.reset()["agents", "position"], first_a)
    # set_seed re-seeds the env's own generator
    other.set_seed(123)
    assert torch.equal(other.reset()["agents", "position"], first_a)


@pytest.mark.slow
def test_compiled_step_matches_eager():
    """``compile=True`` runs the same transition and observation through ``torch.compile``:
    every entry of a 40-step rollout (with collisions and reached targets) matches the eager
    env to float32 round-off, and the bool and integer entries exactly."""
    g = torch.Generator().manual_seed(2)
    actions = torch.rand(40, 8, 2, 2, generator=g) * 3 - 1.5
    rollouts = []
    for compile in (False, True):
        env = PatrolEnv(num_envs=8, seed=6, random_obstacles=True, compile=compile)
        td, steps = env.reset(), []
        for action in actions:
            td.set(("agents", "action"), action)
            td = env.step(td)
            steps.append(td["next"].clone())
            td = step_mdp(td)
        rollouts.append(torch.stack(steps))
    eager, compiled = rollouts
    assert eager["collision"].any() and (eager["agents", "targets_reached"] > 0).any()
    for key in eager.keys(True, True):
        if eager[key].is_floating_point():
            torch.testing.assert_close(compiled[key], eager[key], rtol=1e-5, atol=1e-4)
        else:
            assert torch.equal(compiled[key], eager[key]), key


def test_off_diagonal_lists_the_other_agents_in_order():
    x = torch.arange(2 * 4 * 4 * 3.0).view(2, 4, 4, 3)
    slot = torch.arange(3)  # row i lists the agents other than i: s if s < i else s + 1
    others = slot + (slot >= torch.arange(4).unsqueeze(-1))
    assert torch.equal(off_diagonal(x, features=1), x[:, torch.arange(4)[:, None], others])
    gaps = x[..., 0]
    assert torch.equal(off_diagonal(gaps), gaps.gather(-1, others.expand(2, 4, 3)))
    assert off_diagonal(torch.zeros(5, 1, 1)).shape == (5, 1, 0)


# ---------------------------------------------------------------------------------- 8. bad input
@pytest.mark.parametrize(
    "bad, message",
    [
        (float("nan"), "NaN"),
        (float("inf"), "inf"),
        (-float("inf"), "inf"),
    ],
)
def test_non_finite_action_raises(bad, message):
    env = make_env(num_envs=2)
    action = torch.zeros(2, 2, 2)
    action[1, 0, 1] = bad
    td = TensorDict({("agents", "action"): action}, batch_size=[2])
    with pytest.raises(ValueError, match=re.escape("('agents', 'action')") + ".*" + message):
        env.step(td)


@pytest.mark.parametrize("shape", [(2, 2, 3), (2, 3, 2), (2, 2, 1)])
def test_wrongly_shaped_action_raises(shape):
    env = make_env(num_envs=2)
    td = TensorDict({("agents", "action"): torch.zeros(shape)}, batch_size=[2])
    with pytest.raises(ValueError, match=re.escape("('agents', 'action')") + ".*shape"):
        env.step(td)


@pytest.mark.parametrize(
    "overrides, message",
    [
        (dict(a_max=0.0), "a_max"),
        (dict(a_max=-1.0), "a_max"),
        (dict(d_s=-0.1), "d_s"),
        (dict(dt=0.0), "dt"),
        (dict(n_obstacles=2), "obstacle_positions"),
        (dict(obstacle_positions=[[0.0, 0.0]] * 4), "obstacle_positions"),
        (dict(checkin_agents=[2]), "checkin_agents"),
        (dict(checkin_agents=[-1]), "checkin_agents"),
        (dict(n_agents=40, agent_radius=0.2), "no room for a collision-free start"),
    ],
)
def test_bad_config_raises(overrides, message):
    with pytest.raises(ValueError, match=message):
        PatrolConfig(**overrides)
    with pytest.raises(ValueError, match=message):
        PatrolEnv(num_envs=1, **overrides)


def test_bad_num_envs_raises():
    with pytest.raises(ValueError, match="num_envs"):
        PatrolEnv(num_envs=0)


# ---------------------------------------------------------------------------------- 9. starts
@pytest.mark.parametrize(
    "num_envs, overrides",
    [
        (2048, dict(random_obstacles=True)),
        (512, dict(n_agents=5, n_obstacles=6, random_obstacles=True)),
    ],
    ids=["default-random-obstacles", "5agents-6random-obstacles"],
)
def test_initial_states_are_collision_free(num_envs, overrides):
    env = PatrolEnv(num_envs=num_envs, seed=0, **overrides)
    cfg = env.config
    r, d_s = cfg.agent_radius, cfg.d_s
    for _ in range(2):
        td = env.reset()
        p = td["agents", "position"].double()  # [B, n, 2]
        o = td["obstacles", "position"].double()  # [B, m, 2]
        R = td["obstacles", "radius"].double()
        n = p.shape[1]
        i, j = torch.triu_indices(n, n, offset=1)
        agent_gaps = (p[:, i] - p[:, j]).norm(dim=-1) - 2 * r
        obstacle_gaps = (p[:, :, None] - o[:, None]).norm(dim=-1) - r - R[:, None]
        wall_gaps = 1.0 - p.abs() - r
        assert agent_gaps.min() > d_s
        assert obstacle_gaps.min() > d_s
        assert wall_gaps.min() > d_s
        assert not td["collision"].any() and (td["violating_pairs"] == 0).all()
        # obstacles lie inside the arena and every check-in point is reachable safely: an agent
        # centred anywhere within d_c of it clears every obstacle by more than d_s
        assert (1.0 - o.abs() - R[..., None]).min() > 0
        to_checkin = (CHECKIN.double()[None, :, None] - o[:, None]).norm(dim=-1)
        assert (to_checkin - R[:, None] - cfg.d_c - r).min() > d_s
        # Patrolman II starts towards check-in point 0; Patrolman I's waypoint is a safe spot
        assert (env.target[:, 1] == CHECKIN[0]).all()
        w = env.target[:, 0].double()
        assert ((w[:, None] - o).norm(dim=-1) - R - r).min() > d_s
        assert (1.0 - w.abs() - r).min() > d_s


# ---------------------------------------------------------------------------------- 10. obs
@pytest.mark.parametrize(
    "n, m, extra",
    [
        (2, 3, {}),
        (3, 2, dict(obstacle_positions=[[0.5, 0.5], [-0.5, -0.5]])),
        (5, 6, dict(random_obstacles=True)),
        (1, 0, dict(checkin_agents=[0], obstacle_positions=[])),
    ],
)
def test_observation_shape(n, m, extra):
    env = PatrolEnv(num_envs=3, seed=0, n_agents=n, n_obstacles=m, **extra)
    td = env.reset()
    assert td["agents", "observation"].shape == (3, n, 7 + 5 * (n - 1) + 4 * m)
    assert step(env)["agents", "observation"].shape == (3, n, 7 + 5 * (n - 1) + 4 * m)


def test_observation_is_local_and_masked():
    env = make_env(
        n_agents=3,
        n_obstacles=2,
        obstacle_positions=[[0.0, 0.42], [0.8, -0.6]],
        sensing_radius=0.3,
        checkin_points=CHECKIN[[0, 2, 3, 4]].tolist(),
    )
    p = torch.tensor([[0.0, 0.0], [0.2, 0.0], [-0.6, 0.0]])
    v = torch.tensor([[0.1, 0.2], [-0.3, 0.0], [0.0, 0.4]])
    cp0 = CHECKIN[0].tolist()
    # set p - v dt so that after the zero-action step the agents stand at p with velocity v
    place(env, p - v * 0.1, v, target=[[0.5, 0.5], cp0, [-0.6, 0.5]])
    obs = step(env)["agents", "observation"][0]
    z5, z4 = [0.0] * 5, [0.0] * 4
    expected = torch.tensor(
        [
            # own p, own v, target - p, role | agent 1 (gap 0.1) seen, agent 2 (gap 0.5) hidden |
            # obstacle 0 (gap 0.22) seen, obstacle 1 (gap 0.8) hidden
            [
                0.0,
                0.0,
                0.1,
                0.2,
                0.5,
                0.5,
                0.0,
                0.2,
                0.0,
                -0.4,
                -0.2,
                1.0,
                *z5,
                0.0,
                0.42,
                0.15,
                1.0,
                *z4,
            ],
            # agent 1: agent 0 seen, agent 2 (gap 0.7) hidden; obstacle 0 (gap 0.265) seen
            [
                0.2,
                0.0,
                -0.3,
                0.0,
                cp0[0] - 0.2,
                cp0[1],
                1.0,
                -0.2,
                0.0,
                0.4,
                0.2,
                1.0,
                *z5,
                -0.2,
                0.42,
                0.15,
                1.0,
                *z4,
            ],
            # agent 2 sees nothing: agents at gaps 0.5 / 0.7, obstacles at 0.53 / 1.32
            [-0.6, 0.0, 0.0, 0.4, 0.0, 0.5, 0.0, *z5, *z5, *z4, *z4],
        ]
    )
    torch.testing.assert_close(obs, expected, atol=ATOL, rtol=0)


def test_group_map_follows_torchrl_multi_agent_conventions():
    env = PatrolEnv(num_envs=2, config=PatrolConfig(n_agents=3, checkin_agents=[0]))
    assert env.group_map == {"agents": ["agent_0", "agent_1", "agent_2"]}
    assert env.full_action_spec["agents", "action"].shape[-2] == len(env.group_map["agents"])


def test_moving_the_env_to_another_device_is_refused_not_half_done():
    env = PatrolEnv(num_envs=2)
    assert env.to("cpu") is env
    with pytest.raises(ValueError, match="create it with device='meta'"):
        env.to("meta")
    assert env.rollout(2)["next", "agents", "position"].device.type == "cpu"
