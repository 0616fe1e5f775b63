"""task=evaluate on a tiny trained run, and PatrolEnv's frames through TorchRL's renderer."""

import json

import torch
from PIL import Image
from test_configs import composed
from torchrl.envs import TransformedEnv
from torchrl.record import PixelRenderTransform

from safe_marl.envs import PatrolEnv
from safe_marl.evaluation import ANIMATION, METRICS, TRAJECTORIES, evaluate_run
from safe_marl.training import train

TINY = [
    "train.episodes=2",
    "train.num_envs=2",
    "train.eval_every=0",
    "train.eval_episodes=2",
    "algorithm.batch_size=16",
    "algorithm.updates_per_batch=1",
    "algorithm.buffer_size=500",
    "env.max_steps=12",
    "algorithm.compile=false",  # compiling is tested on its own (tests/test_maddpg.py)
    "shield.compile=false",
]


def test_evaluate_writes_metrics_a_picture_and_an_animation(tmp_path):
    train(composed("+experiment=patrol_cbf", *TINY), tmp_path)
    cfg = composed("+experiment=patrol_cbf", *TINY, "task=evaluate", f"resume={tmp_path}")
    metrics = evaluate_run(cfg, tmp_path)
    assert json.loads((tmp_path / METRICS).read_text()) == metrics
    assert metrics["collision"] == 0 and "checkins" in metrics
    assert Image.open(tmp_path / TRAJECTORIES).size[0] > 100
    animation = Image.open(tmp_path / ANIMATION)
    assert animation.n_frames == 12  # one frame per step of the first episode


def test_render_gives_every_env_a_frame_for_torchrl_recorders():
    env = PatrolEnv(num_envs=3, seed=0)
    frames = env.render(pixels=64)
    assert frames.shape == (3, 64, 64, 3) and frames.dtype == torch.uint8
    assert frames[0].float().std() > 0  # not a blank image
    td = TransformedEnv(env, PixelRenderTransform(pixels=64)).rollout(2)
    assert td["pixels"].shape == (3, 2, 64, 64, 3)


def test_video_recorder_records_the_rendered_frames(tmp_path):
    from torchrl.envs import Compose
    from torchrl.record import VideoRecorder
    from torchrl.record.loggers.csv import CSVLogger

    logger = CSVLogger(exp_name="video", log_dir=str(tmp_path), video_format="pt")
    recorder = VideoRecorder(logger, tag="patrol", in_keys=["pixels"])
    env = TransformedEnv(PatrolEnv(num_envs=1), Compose(PixelRenderTransform(pixels=32), recorder))
    env.rollout(4)
    recorder.dump()
    video = torch.load(next(tmp_path.rglob("patrol_*.pt")))
    assert video.shape[-3:] in ((3, 32, 32), (32, 32, 3)) and video.numel() >= 4 * 32 * 32 * 3
