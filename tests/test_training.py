"""train.py end to end through Hydra: metrics, checkpoints, resume, determinism, bad configs."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "train.episodes=6",
    "train.num_envs=3",
    "train.eval_every=3",
    "train.eval_episodes=2",
    "train.checkpoint_every=3",
    "algorithm.batch_size=64",
    "algorithm.updates_per_batch=2",
    "algorithm.buffer_size=5000",
]
#: compiling is tested on its own (test_same_seed_same_metrics, tests/test_maddpg.py)
EAGER = ["algorithm.compile=false", "shield.compile=false"]


def run(run_dir: Path, *overrides: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        # one thread, as tests/conftest.py: two test workers share the two cores
        [sys.executable, "train.py", "threads=1", *overrides, f"hydra.run.dir={run_dir}"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=1800,  # a cold compile of the update and the shield beside another test's
    )


def episodes(run_dir: Path) -> list[dict]:
    with open(run_dir / "episodes.csv") as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
@pytest.mark.parametrize("experiment", ["patrol_cbf", "patrol_maddpg"])
def test_train_end_to_end_then_resume(tmp_path, experiment):
    out = run(tmp_path, f"+experiment={experiment}", *TINY, *EAGER)
    assert out.returncode == 0, out.stderr[-3000:]
    rows = episodes(tmp_path)
    assert [int(r["episode"]) for r in rows] == list(range(6))
    assert all(float(r["total_reward"]) != 0 for r in rows)
    if experiment == "patrol_cbf":
        assert all(float(r["collision"]) == 0 for r in rows)
        assert all(float(r["shield_interventions"]) > 0 for r in rows)
    state = torch.load(tmp_path / "checkpoint.pt", weights_only=False)
    assert state["episodes"] == 6
    assert (tmp_path / "final_eval.pt").exists() and (tmp_path / "summary.json").exists()
    summary = json.loads((tmp_path / "summary.json").read_text())
    phases = [summary[f"{phase}_seconds"] for phase in ("collection", "update", "evaluation")]
    assert all(t > 0 for t in phases) and sum(phases) < summary["train_seconds"]
    assert (tmp_path / ".hydra" / "config.yaml").exists()

    # a crash after the checkpoint left rows the resumed run collects again: they are replaced
    with open(tmp_path / "episodes.csv", "a", newline="") as f:
        csv.DictWriter(f, fieldnames=list(rows[0])).writerow({**rows[-1], "episode": 6})
    other = "patrol_maddpg" if experiment == "patrol_cbf" else "patrol_cbf"
    refused = run(tmp_path / "refused", f"+experiment={other}", *TINY, *EAGER, f"resume={tmp_path}")
    assert refused.returncode != 0 and "resume=" in refused.stderr
    resumed = run(
        tmp_path / "resume_hydra",
        f"+experiment={experiment}",
        *TINY,
        *EAGER,
        "train.episodes=9",
        f"resume={tmp_path}",
    )
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert [int(r["episode"]) for r in episodes(tmp_path)] == list(range(9))
    assert torch.load(tmp_path / "checkpoint.pt", weights_only=False)["episodes"] == 9


@pytest.mark.slow
def test_differentiable_shield_with_observed_cooperation(tmp_path):
    out = run(
        tmp_path,
        "+experiment=patrol_cbf_diff",
        *TINY,
        "shield.barrier.cooperation=observed",
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert all(float(r["collision"]) == 0 for r in episodes(tmp_path))


@pytest.mark.slow
def test_the_projection_loss_is_part_of_the_update(tmp_path):
    out = run(tmp_path, "+experiment=patrol_cbf", *TINY, *EAGER, "shield.projection_loss=1")
    assert out.returncode == 0, out.stderr[-3000:]
    logged = tmp_path / "logs" / tmp_path.name / "scalars" / "train" / "loss_projection.csv"
    with open(logged) as f:
        distances = [float(row[-1]) for row in csv.reader(f)]
    # the untrained actor pushes through some barrier rows: its distance to the safe set is > 0
    assert len(distances) == 2 and max(distances) > 0


@pytest.mark.slow
def test_a_short_training_run_learns_to_check_in(tmp_path):
    # 400 episodes of the default learner (with the projection loss): Patrolman II's
    # deterministic check-ins per evaluation episode against a random policy's on the same task
    from safe_marl.envs import PatrolEnv
    from safe_marl.metrics import episode_stats

    out = run(
        tmp_path,
        "+experiment=patrol_cbf",
        "train.episodes=400",
        "train.eval_every=0",
        *EAGER,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    summary = json.loads((tmp_path / "summary.json").read_text())
    torch.manual_seed(0)
    random_policy = PatrolEnv(num_envs=200, seed=0).rollout(100, break_when_any_done=False)
    random_checkins = float(episode_stats(random_policy, [1])["checkins"].float().mean())
    assert random_checkins < 0.25  # ~0.1: it reaches the first point by chance
    # the trained policy: 0.92 here
    assert summary["final_eval_checkins"] >= 0.5 + random_checkins
    assert summary["collision_episodes"] == 0


@pytest.mark.slow
def test_swarm_of_16_agents_is_shielded(tmp_path):
    out = run(tmp_path, "+experiment=swarm_cbf", "env.n_agents=16", *TINY, *EAGER)
    assert out.returncode == 0, out.stderr[-3000:]
    rows = episodes(tmp_path)
    assert sorted(k for k in rows[0] if k.startswith("reward_agent")) == sorted(
        f"reward_agent{i}" for i in range(16)
    )
    assert all(float(r["collision"]) == 0 for r in rows)
    assert all(float(r["shield_interventions"]) > 0 for r in rows)


@pytest.mark.slow
@pytest.mark.parametrize("compile", ["true", "false"])
def test_same_seed_same_metrics(tmp_path, compile):
    a, b = tmp_path / "a", tmp_path / "b"
    switches = [f"algorithm.compile={compile}", f"shield.compile={compile}"]
    for d in (a, b):
        out = run(d, "+experiment=patrol_cbf", *TINY, "seed=3", *switches)
        assert out.returncode == 0, out.stderr[-3000:]
    assert episodes(a) == episodes(b)


def test_episode_stats_report_the_paper_reward_and_the_shaped_one_apart():
    from safe_marl.envs import PatrolEnv
    from safe_marl.metrics import episode_stats

    env = PatrolEnv(num_envs=4, seed=0, reward_progress=300.0, max_steps=20)
    td = env.rollout(20, break_when_any_done=False)
    stats = episode_stats(td, [1])
    agents = td["next", "agents"]
    torch.testing.assert_close(stats["total_reward"], agents["task_reward"].sum((1, 2, 3)))
    torch.testing.assert_close(stats["training_reward"], agents["reward"].sum((1, 2, 3)))
    torch.testing.assert_close(stats["reward_agent1"], agents["task_reward"][:, :, 1, 0].sum(1))
    assert (stats["total_reward"] != stats["training_reward"]).all()


def test_episode_stats_count_check_ins_and_waypoints_per_role():
    from safe_marl.envs import PatrolConfig, PatrolEnv
    from safe_marl.metrics import episode_stats

    # three agents, agent 1 checks in: the rollout's last targets_reached is what counts
    env = PatrolEnv(num_envs=2, config=PatrolConfig(n_agents=3, checkin_agents=[1]), max_steps=5)
    td = env.rollout(5, break_when_any_done=False)
    reached = torch.zeros(2, 5, 3, 1, dtype=torch.long)
    reached[0, -1, :, 0] = torch.tensor([2, 3, 4])  # env 0: waypoints 2 and 4, check-ins 3
    reached[1, 2, :, 0] = torch.tensor([9, 9, 9])  # env 1: only the last step counts
    td["next", "agents", "targets_reached"] = reached
    stats = episode_stats(td, [1])
    assert stats["checkins"].tolist() == [3, 0]
    assert stats["waypoints"].tolist() == [3.0, 0.0]  # per waypoint agent: (2 + 4) / 2
