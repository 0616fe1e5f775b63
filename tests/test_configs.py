"""Every Hydra config composes in-process, builds its objects and fails fast on bad values."""

import dataclasses
from pathlib import Path

import pytest
from hydra import compose, initialize

from safe_marl.algorithms import make_maddpg
from safe_marl.builders import make_env, make_shield_module
from safe_marl.config import Config, register_configs, thread_share, to_config

CONF = Path(__file__).resolve().parents[1] / "conf"
register_configs()


def composed(*overrides: str) -> Config:
    with initialize(config_path="../conf", version_base=None):
        return to_config(compose("config", overrides=list(overrides)))


@pytest.mark.parametrize("experiment", sorted(p.stem for p in (CONF / "experiment").glob("*.yaml")))
def test_every_experiment_composes_and_builds(experiment):
    cfg = composed(
        f"+experiment={experiment}",
        "shield.differentiable=false",
        "shield.compile=false",  # building is what this tests; compiling takes a minute
        "algorithm.compile=false",
    )
    env = make_env(cfg.env, cfg.shield, 2, cfg.seed)
    safety = make_shield_module(cfg.env, cfg.shield) if cfg.shield.enabled else None
    algo = make_maddpg(env, cfg.algorithm, safety)
    td = algo.explore(env.reset())
    assert env.step(td)["next", "agents", "reward"].shape == (2, cfg.env.n_agents, 1)


def test_the_centre_plane_shield_is_the_comparison_it_names():
    default, centre = (
        composed("+experiment=patrol_cbf", f"shield={s}") for s in ("cbf", "cbf_centre")
    )
    assert (default.shield.barrier.obstacle_plane, default.shield.barrier.with_wedge_rows) == (
        "best",
        True,
    )
    barrier = centre.shield.barrier
    assert (barrier.obstacle_plane, barrier.wedge_rows, barrier.braking_fraction) == (
        "centre",
        False,
        0.5,
    )
    # the studies measured with it trained without the projection loss
    assert (default.shield.projection_loss, centre.shield.projection_loss) == (10, 0)
    assert dataclasses.replace(centre, shield=default.shield) == default


def test_the_yaml_groups_hold_no_second_copy_of_the_defaults():
    """The dataclasses are the one source of every default; the shield's links to the env's
    settings and training's switches (compile, the projection loss) are the only values the
    YAML sets."""
    cfg, default = composed(), Config()
    linked = {"sensing_radius": cfg.env.sensing_radius}
    assert cfg.shield.barrier == dataclasses.replace(default.shield.barrier, **linked)
    assert cfg.shield == dataclasses.replace(
        default.shield, barrier=cfg.shield.barrier, compile=True, projection_loss=10.0
    )
    assert cfg.algorithm == dataclasses.replace(default.algorithm, compile=True)
    assert dataclasses.replace(cfg, shield=default.shield, algorithm=default.algorithm) == default


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("algorithm.lrr=0.1", "lrr"),
        ("algorithm.lr=-0.1", "algorithm.lr"),
        ("env.d_s=-0.1", "d_s"),
        ("shield.learn_from=foo", "learn_from"),
        ("shield.barrier.gamma=inf", "gamma"),
        ("shield.barrier.blind_to=[agent]", "blind_to"),
        ("shield.projection_loss=-1", "projection_loss"),
        ("shield.projection_margin=nan", "projection_margin"),
        ("shield.projection_samples=0", "projection_samples"),
        ("shield.projection_samples=2048", "projection_samples=2048 exceeds"),
        ("shield.correction_penalty_power=0", "correction_penalty_power"),
        ("threads=0", "threads"),
    ],
)
def test_invalid_config_fails_fast(override, message):
    with pytest.raises(Exception, match=message):
        composed("+experiment=patrol_cbf", override)


def test_projection_samples_without_the_projection_loss_is_refused():
    with pytest.raises(ValueError, match="projection_samples.*projection_loss=0"):
        composed("+experiment=patrol_cbf", "shield=cbf_centre", "shield.projection_samples=256")


@pytest.mark.parametrize("option", ["shield.projection_loss=10", "shield.correction_penalty=10"])
def test_an_option_that_trains_against_the_shield_is_refused_without_it(option):
    with pytest.raises(Exception, match=option.split("=")[0]):
        composed("+experiment=patrol_maddpg", option)


def test_a_box_bound_is_refused_for_the_patrol_env():
    cfg = composed("+experiment=patrol_cbf", "shield.bound=box")
    with pytest.raises(ValueError, match="shield.bound"):
        make_env(cfg.env, cfg.shield, 2, 0)


@pytest.mark.parametrize(
    "threads, jobs, cores, share",
    [
        (2, 1, 2, 2),
        (2, 2, 2, 1),
        (4, 1, 2, 2),
        (2, 3, 2, 1),
        (8, -1, 8, 1),
        (8, -2, 8, 1),
        (4, 2, 8, 4),
    ],
)
def test_parallel_jobs_share_the_cores_instead_of_contending(threads, jobs, cores, share):
    assert thread_share(threads, jobs, cores) == share
