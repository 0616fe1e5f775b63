"""Bad keys, settings, inputs and degenerate QPs get a clear error or a flagged, bounded answer."""

import math

import pytest
import torch
from torchrl.envs import TransformedEnv

from safe_marl.builders import make_safety_filter
from safe_marl.components import clip_to_norm
from safe_marl.config import ShieldConfig
from safe_marl.envs import PatrolConfig, PatrolEnv
from safe_marl.safety import BarrierConfig, CBFSafetyFilter, CBFShield
from safe_marl.safety.qp import solve_safety_qp
from safe_marl.training import load_checkpoint


def test_a_shield_key_that_names_no_entry_is_an_error_naming_it():
    env = PatrolEnv(num_envs=4)
    shield = CBFShield(
        make_safety_filter(PatrolConfig(), ShieldConfig()),
        obstacle_position_key=("obstacle", "position"),
    )
    with pytest.raises(KeyError, match="obstacle_position key"):
        TransformedEnv(env, shield).observation_spec  # noqa: B018
    shield = CBFShield(make_safety_filter(PatrolConfig(), ShieldConfig()))
    td = TransformedEnv(env, shield).reset()
    del td["agents", "velocity"]
    td["agents", "action"] = torch.zeros(4, 2, 2)
    with pytest.raises(KeyError, match="velocity"):
        shield.inv(td)


@pytest.mark.parametrize(
    "setting",
    [
        dict(gamma=math.inf),
        dict(margin=math.nan),
        dict(d_s=math.nan),
        dict(braking_fraction=math.nan),
    ],
)
def test_non_finite_shield_settings_are_refused(setting):
    with pytest.raises(ValueError, match=next(iter(setting))):
        BarrierConfig(**setting)


@pytest.mark.parametrize(
    "setting",
    [
        dict(dt=math.nan),
        dict(reward_progress=math.inf),
        dict(obstacle_positions=[[0.0, math.nan], [0.5, 0.5], [-0.5, 0.5]]),
    ],
)
def test_non_finite_env_settings_are_refused(setting):
    with pytest.raises(ValueError):
        PatrolConfig(**setting)


@pytest.mark.parametrize(
    "setting,match",
    [
        (dict(obstacle_positions=[[-0.6, -0.6], [0.45, 0.25], [0.0, -0.4]]), "checkin_points"),
        (dict(obstacle_positions=[[0.95, 0.0], [0.45, 0.25], [0.0, -0.4]]), "outside the arena"),
        (dict(obstacle_positions=[[0.4, 0.25], [0.45, 0.25], [0.0, -0.4]]), "overlap"),
        (dict(checkin_agents=[1, 1]), "duplicates"),
    ],
)
def test_impossible_layouts_are_refused(setting, match):
    with pytest.raises(ValueError, match=match):
        PatrolConfig(**setting)


@pytest.mark.parametrize("dtype", [torch.int64, torch.bool])
def test_non_float_actions_are_refused(dtype):
    shield = CBFSafetyFilter(0.05, 1.0, arena_half_size=1.0)
    p = torch.tensor([[[0.0, 0.0], [0.5, 0.0]]])
    with pytest.raises(TypeError, match=str(dtype)):
        shield(torch.ones(1, 2, 2, dtype=dtype), p, torch.zeros_like(p))


def _battery(dtype: torch.dtype):
    """(u_hat, A, b) cases that broke the bound or were dropped silently."""
    c, s = math.cos(1), math.sin(1)
    huge, tiny = (1e20, 1e-23) if dtype == torch.float32 else (1e160, 1e-200)
    rows = [
        ([2.0, -1.0], [[c, s]], [-1.0]),  # tangent to the ball
        ([2.0, -1.0], [[c, s]], [-1.0 - 1e-10]),  # just past it
        ([1.0, 1.0], [[1.0, 0.0]], [-1.0 - 0.1]),  # infeasible
        ([1.0, 1.0], [[math.nan, 0.0]], [0.0]),
        ([1.0, 1.0], [[math.inf, 0.0]], [0.0]),
        ([1.0, 1.0], [[1.0, 0.0]], [math.nan]),
        ([1.0, 1.0], [[huge, 0.0]], [-0.5 * huge]),
        ([1.0, 1.0], [[tiny, 0.0]], [-0.5 * tiny]),
        ([1.0, 1.0], [[0.0, 0.0]], [-1.0]),
        ([math.nan, 1.0], [[1.0, 0.0]], [0.0]),
        ([math.inf, 1.0], [[1.0, 0.0]], [0.0]),
    ]
    u, A, b = zip(*rows, strict=True)
    return (
        torch.tensor(u, dtype=dtype),
        torch.tensor(A, dtype=dtype),
        torch.tensor(b, dtype=dtype),
    )


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_degenerate_qps_get_a_bounded_finite_answer_and_a_flag(dtype):
    u, A, b = _battery(dtype)
    sol = solve_safety_qp(u, A, b, a_max=1.0)
    assert torch.isfinite(sol.action).all()
    assert (sol.action.norm(dim=-1) <= 1 + 1e-6).all()
    # the tangent row's only point, and the nearest answers to rows just past the ball
    assert torch.allclose(
        sol.action[:3], -A[:3, 0] * torch.tensor([1.0, 1.0, 1.0], dtype=dtype)[:, None], atol=1e-5
    )
    assert sol.infeasible[[2, 3, 4, 5, 8, 9, 10]].all()  # infeasible or meaningless: flagged
    assert not sol.infeasible[[6, 7]].any()  # huge and tiny rows are rows: u_x <= -0.5
    assert (sol.action[6:8, 0] <= -0.5 + 1e-6).all()


def test_coincident_agents_push_apart_flagged():
    shield = CBFSafetyFilter(0.05, 1.0)
    p = torch.tensor([[[0.2, 0.3], [0.2, 0.3]]])
    nominal = torch.tensor([[[0.3, 0.1], [-0.2, 0.4]]])
    safe, intervened, _, _, _, out_of_domain = shield(nominal, p, torch.zeros_like(p))
    assert intervened.all() and out_of_domain.all()
    assert torch.allclose(safe[0, 0], -safe[0, 1])  # opposite, at full acceleration
    assert torch.allclose(safe.norm(dim=-1), torch.ones(1, 2))


def test_huge_actions_keep_their_direction():
    for dtype, scale in ((torch.float32, 1e20), (torch.float64, 1e300)):
        a = torch.tensor([[3.0, 4.0]], dtype=dtype) * scale
        assert torch.allclose(clip_to_norm(a, 1.0), torch.tensor([[0.6, 0.8]], dtype=dtype))


@pytest.mark.parametrize("content", [b"", b"garbage", None])
def test_a_broken_checkpoint_names_its_file(tmp_path, content):
    path = tmp_path / "checkpoint.pt"
    if content is None:
        torch.save({"not": "ours"}, path)
    else:
        path.write_bytes(content)
    with pytest.raises(ValueError, match="checkpoint.pt is not a valid safe_marl checkpoint"):
        load_checkpoint(path)


@pytest.mark.parametrize(
    "override,key",
    [
        ("+train.foo=1", "train.foo"),
        ("+bar=1", "bar"),
        ("+shield.barrier.gama=2", "shield.barrier.gama"),
    ],
)
def test_keys_the_schema_does_not_know_are_refused(override, key):
    from hydra import compose, initialize

    from safe_marl.config import register_configs, to_config

    register_configs()
    with initialize(config_path="../conf", version_base=None):
        assert to_config(compose("config", overrides=["+experiment=patrol_cbf"])).train
        with pytest.raises(ValueError, match=key):
            to_config(compose("config", overrides=["+experiment=patrol_cbf", override]))


def test_a_nan_bound_is_flagged_not_the_nominal_action():
    u = torch.tensor([[0.5, 0.5]])
    sol = solve_safety_qp(
        u, torch.zeros(1, 0, 2), torch.zeros(1, 0), a_max=torch.tensor([math.nan])
    )
    assert sol.infeasible.all() and (sol.action == 0).all()


def test_huge_float64_actions_keep_their_direction_in_the_env():
    env = PatrolEnv(num_envs=2)
    td = env.reset()
    td["agents", "action"] = torch.full((2, 2, 2), 1e300, dtype=torch.float64)
    applied = env.step(td)["next", "agents", "applied_acceleration"]
    assert torch.allclose(applied, torch.full_like(applied, 0.5**0.5))


def test_resuming_with_fewer_episodes_than_the_run_has_is_refused(tmp_path):
    from test_configs import composed

    from safe_marl.training import train

    cfg = composed("+experiment=patrol_maddpg", "train.episodes=5", f"resume={tmp_path}")
    torch.save({"config": {}, "episodes": 10, "loss": {}}, tmp_path / "checkpoint.pt")
    with pytest.raises(ValueError, match="already has 10 episodes"):
        train(cfg, tmp_path)


def test_k_nearest_is_refused_where_it_would_break_the_pair_split():
    with pytest.raises(ValueError, match="k_nearest with barrier='discrete'"):
        CBFSafetyFilter(0.05, 1.0, BarrierConfig(k_nearest=4))
    assert CBFSafetyFilter(0.05, 1.0, BarrierConfig(k_nearest=4, barrier="inverse")).barrier
