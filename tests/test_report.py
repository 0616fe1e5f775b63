"""safe_marl.experiments.report on small synthetic multirun folders with hand-checked numbers."""

import csv
from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from safe_marl.envs import PatrolConfig, PatrolEnv
from safe_marl.experiments.report import (
    load_runs,
    moving_average,
    reward_curves,
    stabilisation_episode,
    table_one,
    write_report,
)

FIELDS = [
    "episode",
    "total_reward",
    "collision",
    "violations_agent",
    "violations_obstacle",
    "violations_wall",
    "checkins",
    "shield_interventions",
    "shield_infeasible",
    "shield_correction",
]


def make_run(
    folder: Path, seed: int, shield: bool, rewards, collisions, checkins, walls=(0, 0, 0, 0)
) -> None:
    """``collisions``: episodes with agent/obstacle violations; ``walls``: wall violation steps
    (an episode with either is a collision episode)."""
    (folder / ".hydra").mkdir(parents=True)
    env = PatrolConfig()
    OmegaConf.save(
        {
            "seed": seed,
            "shield": {"enabled": shield, "differentiable": False},
            "env": {
                "arena_half_size": env.arena_half_size,
                "d_s": env.d_s,
                "agent_radius": env.agent_radius,
                "checkin_points": env.checkin_points,
                "max_steps": 10,
                "n_agents": 2,
            },
        },
        folder / ".hydra" / "config.yaml",
    )
    with open(folder / "episodes.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=FIELDS)
        writer.writeheader()
        for i, (r, c, k, w) in enumerate(zip(rewards, collisions, checkins, walls, strict=True)):
            writer.writerow(
                {
                    "episode": i,
                    "total_reward": r,
                    "collision": int(c or w > 0),
                    "violations_agent": 2 * c,
                    "violations_obstacle": c,
                    "violations_wall": w,
                    "checkins": k,
                    "shield_interventions": 5 if shield else 0,
                    "shield_infeasible": 1 if shield else 0,
                    "shield_correction": 0.1 * (i + 1) if shield else 0,
                }
            )
    td = PatrolEnv(num_envs=2, seed=seed).rollout(10, break_when_any_done=False)
    torch.save(td, folder / "final_eval.pt")


@pytest.fixture
def multirun(tmp_path: Path) -> Path:
    make_run(tmp_path / "0", 0, False, [10, 20, 30, 40], [1, 1, 0, 1], [0, 0, 1, 1])
    make_run(
        tmp_path / "1", 1, False, [30, 40, 50, 60], [1, 0, 0, 0], [0, 1, 1, 2], walls=[0, 0, 3, 0]
    )
    make_run(tmp_path / "2", 0, True, [40, 40, 40, 40], [0, 0, 0, 0], [0, 0, 0, 0])
    return tmp_path


def test_table_one_counts_and_ratios(multirun):
    table = table_one(load_runs(multirun))
    assert set(table) == {"MADDPG", "MADDPG-CBF"}
    base, cbf = table["MADDPG"], table["MADDPG-CBF"]
    assert (base["collision"], base["episodes"], base["seeds"]) == (5, 8, 2)
    assert base["collision_ratio"] == 0.625
    # the wall-only episode is not an agent/obstacle collision
    assert (base["entity_collision"], base["entity_collision_ratio"]) == (4, 0.5)
    assert (base["violations_agent"], base["violations_obstacle"]) == (8, 4)
    assert base["violations_wall"] == 3
    assert (cbf["collision"], cbf["collision_ratio"]) == (0, 0.0)
    assert (cbf["shield_interventions"], cbf["shield_infeasible"]) == (20, 4)


def test_curves_and_stabilisation():
    np.testing.assert_allclose(moving_average(np.array([1.0, 2, 3, 4]), 2), [1, 1.5, 2.5, 3.5])
    assert stabilisation_episode(np.array([0.0, 5, 10, 10, 10, 10, 10, 10, 10, 10])) == 2
    assert stabilisation_episode(np.full(20, 7.0)) == 0


def test_reward_curves_average_over_seeds(tmp_path, multirun):
    curves = reward_curves(load_runs(multirun), window=1)
    np.testing.assert_allclose(curves["MADDPG"]["raw"], [20, 30, 40, 50])
    np.testing.assert_allclose(curves["MADDPG"]["std"], [10, 10, 10, 10])
    np.testing.assert_allclose(curves["MADDPG-CBF"]["smooth"], [40, 40, 40, 40])


def test_report_writes_markdown_and_figures(multirun):
    text = write_report(multirun, window=2).read_text()
    assert "| Number of collision episodes (walls included) | 5 | 0 |" in text
    assert "| Collision ratio (walls included) | 62.500% | 0.000% |" in text
    assert "| Collision episodes, agents and obstacles only (the paper's `d_s`) | 4 | 0 |" in text
    assert "| Collision ratio, agents and obstacles only | 50.000% | 0.000% |" in text
    # check-ins: first 10% = first episode (0, 0), last 10% = last episode (1, 2), all 6 / 8
    assert "| MADDPG | 0.000 → 1.500 (0.750) |" in text
    for name in (
        "fig4_reward",
        "fig5_trajectories",
        "fig6_segment_agents",
        "fig7_segment_obstacle",
    ):
        assert (multirun / f"{name}.png").stat().st_size > 1000


def test_no_runs_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="no finished run"):
        load_runs(tmp_path)


def test_a_sweep_over_a_setting_gives_a_row_per_value_and_a_crashed_run_is_skipped(tmp_path):
    for i, gamma in enumerate((1, 4)):
        make_run(tmp_path / str(i), 0, True, [40, 40, 40, 40], [0, 0, 0, 0], [0, 0, 0, 0])
        OmegaConf.save(
            ["+experiment=patrol_cbf", "seed=0", f"shield.barrier.gamma={gamma}"],
            tmp_path / str(i) / ".hydra" / "overrides.yaml",
        )
    make_run(tmp_path / "crashed", 1, True, [40, 40, 40, 40], [0, 0, 0, 0], [0, 0, 0, 0])
    (tmp_path / "crashed" / "final_eval.pt").unlink()
    with pytest.warns(UserWarning, match="crashed"):
        table = table_one(load_runs(tmp_path))
    assert set(table) == {
        "MADDPG-CBF (shield.barrier.gamma=1)",
        "MADDPG-CBF (shield.barrier.gamma=4)",
    }


def test_the_shield_off_table_reads_each_runs_final_evaluation_without_the_shield(tmp_path):
    import json

    from safe_marl.experiments.report import shield_off_table

    make_run(tmp_path / "0", 0, True, [40, 40, 40, 40], [0, 0, 0, 0], [0, 0, 1, 3])
    summary = {
        "final_eval_shield_off_collision": 1.0,
        "final_eval_shield_off_entity_collision": 0.25,
        "final_eval_shield_off_violations_agent": 2.0,
        "final_eval_shield_off_violations_obstacle": 1.5,
        "final_eval_shield_off_violations_wall": 12.0,
        "final_eval_shield_off_checkins": 0.5,
    }
    (tmp_path / "0" / "summary.json").write_text(json.dumps(summary))
    config = OmegaConf.load(tmp_path / "0" / ".hydra" / "config.yaml")
    config.env.max_steps, config.env.n_agents = 10, 2
    OmegaConf.save(config, tmp_path / "0" / ".hydra" / "config.yaml")
    lines = shield_off_table(load_runs(tmp_path))
    # last 10% of 4 episodes = the last one: 3 check-ins, 5 interventions of 20 agent-steps
    assert lines[-1] == "| MADDPG-CBF | 0 | 3.00 | 25.0% | 25% | 3.5 | 12.0 | 0.50 |"
    assert shield_off_table(load_runs(tmp_path / "0")) == lines  # one folder, same table


def test_fig5_is_the_saved_late_episode_and_the_report_counts_all_five_check_ins(tmp_path):
    """The report counts, per label, the last 500 episodes with five check-ins, and Fig. 5
    names the late training episode a run saved (``late_episode.pt``)."""
    from safe_marl.training import LATE_EPISODE, _keep_best_late_episode

    make_run(tmp_path / "0", 0, True, [40] * 4, [0] * 4, [5, 2, 6, 4])
    make_run(tmp_path / "1", 1, True, [40] * 4, [0] * 4, [0, 5, 1, 1])
    batch = PatrolEnv(num_envs=3, seed=0).rollout(10, break_when_any_done=False)
    path = tmp_path / "0" / LATE_EPISODE
    best = _keep_best_late_episode(batch, torch.tensor([1.0, 3.0, 2.0]), 40, -1.0, path)
    assert best == 3.0 and torch.load(path)["episode"] == 41
    # a later batch without more check-ins leaves it; one with as many replaces it
    assert _keep_best_late_episode(batch, torch.tensor([2.0, 1.0, 0.0]), 43, best, path) == 3.0
    assert torch.load(path)["episode"] == 41
    _keep_best_late_episode(batch, torch.tensor([0.0, 0.0, 3.0]), 46, best, path)
    saved = torch.load(path)
    assert saved["episode"] == 48 and saved["position"].shape == (11, 2, 2)
    text = write_report(tmp_path, window=2).read_text()
    assert "checked in at all five points: MADDPG-CBF: 3 of 8." in text
    # last 10% of 4 episodes: the last one of each seed
    assert "last 10%, per seed: MADDPG-CBF: 4.00 (seed 0), 1.00 (seed 1)." in text
    assert "Fig. 5: MADDPG-CBF, seed 0: training episode 48, 3 check-ins" in text


def test_the_shield_use_figure_draws_only_shielded_runs(tmp_path):
    from safe_marl.experiments.report import shield_use_figure

    make_run(tmp_path / "0", 0, False, [40] * 4, [0] * 4, [0] * 4)
    path = tmp_path / "fig8.png"
    assert not shield_use_figure(load_runs(tmp_path), 2, path) and not path.exists()
    make_run(tmp_path / "1", 0, True, [40] * 4, [0] * 4, [0] * 4)
    assert shield_use_figure(load_runs(tmp_path), 2, path) and path.stat().st_size > 0
