"""The TorchRL loggers of a run, with the whole config as hyperparameters (each needs its extra)."""

import pytest
from test_configs import composed

from safe_marl.training import hparams, train

TINY = [
    "train.episodes=2",
    "train.num_envs=2",
    "train.eval_every=0",
    "train.eval_episodes=1",
    "algorithm.batch_size=16",
    "algorithm.updates_per_batch=1",
    "algorithm.buffer_size=500",
    "algorithm.compile=false",  # compiling is tested on its own (tests/test_maddpg.py)
    "shield.compile=false",
]


def test_hparams_are_the_whole_config_as_flat_scalars():
    flat = hparams(composed("+experiment=patrol_cbf", "shield.barrier.gamma=0.5"))
    assert flat["shield.barrier.gamma"] == 0.5 and flat["shield.barrier.barrier"] == "discrete"
    assert flat["env.checkin_points"].startswith("[[") and flat["logger.run_name"] == "None"
    assert all(isinstance(v, int | float | str | bool) for v in flat.values())


def test_tensorboard_logs_the_run_and_its_config(tmp_path):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    train(composed("+experiment=patrol_cbf", "logger=tensorboard", *TINY), tmp_path)
    scalars, hparams_logged = set(), False
    for event in (tmp_path / "logs").rglob("events.out.tfevents*"):
        acc = EventAccumulator(str(event))
        acc.Reload()
        scalars |= set(acc.Tags()["scalars"])
        try:
            hparams_logged |= "shield.barrier.gamma" in str(acc.PluginTagToContent("hparams"))
        except KeyError:  # this file holds no hparams
            pass
    assert "final_eval/total_reward" in scalars and hparams_logged


def test_wandb_offline_logs_the_run_and_its_config(tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_SILENT", "true")
    train(
        composed("+experiment=patrol_cbf", "logger=wandb", "logger.run_name=tiny", *TINY), tmp_path
    )
    runs = list((tmp_path / "logs").rglob("offline-run-*/run-*.wandb"))
    assert len(runs) == 1  # the offline run, to `wandb sync` later
    record = runs[0].read_bytes()
    assert b"shield.barrier.gamma" in record and b"env.checkin_points" in record
