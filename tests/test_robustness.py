"""Beyond the paper: non-cooperative agents, speed cap, open space, sensing radius and delay."""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from safe_marl.builders import make_env
from safe_marl.config import ShieldConfig
from safe_marl.envs import PatrolConfig, PatrolEnv, patrol_task
from safe_marl.experiments.robustness import (
    OPEN_SPACE,
    PAPER,
    markdown,
    minimal_radius,
    prediction_error,
)
from safe_marl.experiments.stress import measure
from safe_marl.safety import BarrierConfig, collision_rows, delayed_states
from safe_marl.safety.barriers import noncooperative_barrier

PURSUIT = dict(n_agents=3, checkin_agents=[0], noncooperative_agents=[2])


def step(env: PatrolEnv, action: torch.Tensor) -> TensorDict:
    return env.step(TensorDict({("agents", "action"): action}, batch_size=env.batch_size))["next"]


# ---------------------------------------------------------------- env
def test_pursuer_ignores_its_action_and_chases_the_nearest_cooperative_agent():
    env = PatrolEnv(
        num_envs=1,
        seed=0,
        n_obstacles=0,
        obstacle_positions=[],
        noncooperative_a_max=0.3,
        **PURSUIT,
    )
    env.reset()
    env.position[:] = torch.tensor([[-0.5, 0.0], [0.6, 0.0], [0.0, 0.0]])
    env.velocity[:] = 0.0
    out = step(env, torch.ones(1, 3, 2))
    applied = out["agents", "applied_acceleration"][0]
    torch.testing.assert_close(applied[2], torch.tensor([-0.3, 0.0]))  # at agent 0, |a| = 0.3
    torch.testing.assert_close(applied[:2], torch.ones(2, 2) / math.sqrt(2))  # clipped to ball
    assert out["agents", "noncooperative"][0, :, 0].tolist() == [False, False, True]


def test_pursuit_law_leads_the_target_and_random_law_stays_in_the_ball():
    p = torch.tensor([[0.0, 0.0], [0.0, 1.0]])
    v = torch.tensor([[1.0, 0.0], [0.0, 0.0]])
    a = patrol_task.pursuit_acceleration(p, v, torch.tensor([False, True]), 2.0, lead=1.0)
    # aim = dp + lead dv = (0, -1) + (1, 0): 45 degrees, norm 2
    torch.testing.assert_close(a[1], torch.tensor([1.0, -1.0]) * math.sqrt(2))
    assert a[0].abs().sum() == 0
    g = torch.Generator().manual_seed(0)
    r = patrol_task.random_acceleration(
        g, torch.Size([4000, 2]), 0.5, torch.float32, torch.device("cpu")
    )
    assert r.norm(dim=-1).max() <= 0.5 + 1e-6 and r.norm(dim=-1).mean() > 0.3


def test_speed_cap_spawn_area_and_specs():
    env = PatrolEnv(
        num_envs=64, seed=1, v_max=0.2, arena_half_size=5.0, spawn_half_size=1.0, **PURSUIT
    )
    td = env.reset()
    assert td["agents", "position"].abs().max() <= 1.0
    for _ in range(30):
        out = step(env, torch.ones(64, 3, 2))
    assert out["agents", "velocity"].norm(dim=-1).max() <= 0.2 + 1e-6
    check_env_specs(env)


@pytest.mark.parametrize(
    "bad, match",
    [
        (dict(noncooperative_agents=[3]), "noncooperative_agents"),
        (dict(noncooperative_agents=[0, 1]), "at least one cooperative"),
        (dict(noncooperative_policy="teleport"), "noncooperative_policy"),
        (dict(noncooperative_a_max=0.0), "noncooperative_a_max"),
        (dict(v_max=-1.0), "v_max"),
        (dict(spawn_half_size=2.0), "spawn_half_size"),
    ],
)
def test_bad_settings_fail_with_their_name(bad, match):
    with pytest.raises(ValueError, match=match):
        PatrolConfig(n_agents=2, **bad)


# ---------------------------------------------------------------- shield
def test_noncooperative_rows_use_the_robust_barrier_and_mask_the_pursuer():
    p = torch.tensor([[[0.0, 0.0], [0.8, 0.1], [-0.5, 0.4]]])
    v = torch.tensor([[[0.2, 0.0], [-0.3, 0.1], [0.4, -0.2]]])
    cfg = BarrierConfig(noncooperative_a_max=0.3, **PAPER)
    flag = torch.tensor([[False, False, True]])
    A, b, weight, _ = collision_rows(p, v, 0.05, 1.0, cfg, noncooperative=flag)
    A0, b0, _, _ = collision_rows(p, v, 0.05, 1.0, cfg)
    D = torch.tensor(2 * 0.05 + cfg.d_s + cfg.margin)
    _, expected, _, _ = noncooperative_barrier(
        p[0, 0] - p[0, 2],
        v[0, 0] - v[0, 2],
        D,  # [d]
        torch.tensor(0.5),
        0.3,
        cfg.gamma,
        cfg.barrier,
    )
    torch.testing.assert_close(b[0, 0, 1], expected)  # agent 0's row against agent 2
    torch.testing.assert_close(b[0, 0, 0], b0[0, 0, 0])  # against agent 1: cooperative split
    assert b[0, 0, 1] < b0[0, 0, 1]  # the robust row is stricter
    # the pursuer runs no shield: its rows are 0 a <= 1; the others' rows are real
    assert A[0, 2].eq(0).all() and b[0, 2].eq(1).all() and (A[0, :2, :2] != 0).any(-1).all()
    # only rows against cooperative neighbours share responsibility: the fallback relaxes the
    # others by fallback_weight
    expected_weight = torch.tensor([1.0, cfg.fallback_weight])
    assert torch.equal(weight[0, 0], expected_weight) and torch.equal(weight[0, 1], expected_weight)


def test_delayed_states_keep_frames_and_the_shield_reads_the_oldest():
    env = PatrolEnv(num_envs=2, seed=0)
    delayed = TransformedEnv(env, delayed_states(3))
    td = delayed.rollout(6, break_when_any_done=False)
    seen, true = td["agents", "perceived_position"], td["agents", "position"]
    assert seen.shape == (2, 6, 2, 4, 2)
    torch.testing.assert_close(seen[:, 5, :, 0], true[:, 2])  # 3 steps late
    torch.testing.assert_close(seen[:, 1, :, 0], true[:, 0])  # first frame repeated
    with pytest.raises(ValueError, match="delay"):
        delayed_states(-1)


def test_delay_is_measured_and_prediction_plus_margin_restores_safety():
    """CI-sized version of ``python -m safe_marl.experiments.robustness --parts delay``."""
    error = prediction_error(2, PatrolConfig())
    env = PatrolConfig(n_agents=4, checkin_agents=[0], start_clearance=0.05 + error, **OPEN_SPACE)
    # 32 envs: 20,480 agent-steps span whole episodes (speeds, and delay errors, grow late)
    runs = {
        name: measure(
            env,
            ShieldConfig(barrier=barrier, sensing_delay=2),
            "nearest",
            20_000,
            num_envs=32,
            seed=3,
        )
        for name, barrier in {
            "raw": BarrierConfig(**PAPER),
            "robust": BarrierConfig(neighbour_lag=0.2, neighbour_margin=error, **PAPER),
        }.items()
    }
    assert runs["raw"]["agent_agent_steps"] > 10, runs["raw"]
    assert runs["robust"]["violating_agent_steps"] == 0, runs["robust"]


def test_noncooperative_barrier_stops_a_pursuer_the_cooperative_split_does_not():
    """CI-sized ``python -m safe_marl.experiments.robustness --parts adversary`` (open space)."""
    env = PatrolConfig(noncooperative_a_max=0.45, **PURSUIT, **OPEN_SPACE)
    runs = {
        nc: measure(
            env,
            ShieldConfig(
                noncooperative_barrier=nc, barrier=BarrierConfig(noncooperative_a_max=0.45, **PAPER)
            ),
            "nearest",
            20_000,
            num_envs=128,
            seed=3,
        )
        for nc in (False, True)
    }
    assert runs[False]["agent_noncooperative_steps"] > 0, runs[False]
    assert runs[True]["violating_agent_steps"] == 0, runs[True]
    assert runs[True]["min_gap_noncooperative"] > 0.075


def test_builders_wire_delay_and_noncooperative_keys():
    env = make_env(PatrolConfig(**PURSUIT), ShieldConfig(sensing_delay=2), 4, 0)
    read = env.transform[-1].filter_in_keys
    assert read["noncooperative"] == ("agents", "noncooperative")
    assert read["neighbour_position"] == ("agents", "perceived_position")
    check_env_specs(env)


# ---------------------------------------------------------------- bounds and report
def test_minimal_radius_and_prediction_error_formulas():
    env, barrier = PatrolConfig(), BarrierConfig(**PAPER)
    r = minimal_radius(0.5, env, barrier)
    # agents: 0.075 + 0.02 + 1.0 * 0.1 + 1.0^2 / (2 * 1.0); obstacles: ... + 0.05 + 0.25 / 1.0
    assert r["agents"] == pytest.approx(0.695) and r["obstacles_walls"] == pytest.approx(0.395)
    assert prediction_error(4, env) == pytest.approx(0.08)


def test_markdown_tables_hold_the_counts():
    row = dict(
        part="delay",
        delay_steps=2,
        treatment="raw",
        neighbour_margin=0.0,
        agent_steps=1234,
        agent_agent_steps=56,
        min_gap_agent=0.01,
        infeasible_steps=7,
    )
    text = markdown([row])
    assert "| 2 | raw | 0.000 | 1,234 | **56** | 0.0100 | 7 |" in text
    assert "Non-cooperative" not in text
