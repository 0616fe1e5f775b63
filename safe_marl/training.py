"""MADDPG / MADDPG-CBF training (Algorithm 1), wired from TorchRL parts in data-flow order:
env, policy and exploration, critic and loss, collector, replay buffer, loop, evaluation."""

from __future__ import annotations

import csv
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict
from enum import Enum
from pathlib import Path

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.record.loggers import Logger, get_logger
from tqdm import tqdm

from safe_marl.algorithms import make_maddpg
from safe_marl.algorithms.maddpg import SAFE_SET_KEYS, ProjectionLoss, make_multi_step
from safe_marl.builders import (
    make_env,
    make_safe_set_rows,
    make_shield_module,
    shield_state_keys,
)
from safe_marl.config import Config, ShieldConfig
from safe_marl.metrics import episode_stats

CHECKPOINT = "checkpoint.pt"
EPISODES_CSV = "episodes.csv"
#: the late training episode (last 10%) with the most check-ins, for the report's Fig. 5
LATE_EPISODE = "late_episode.pt"


def save_atomically(obj: object, path: Path) -> None:
    """``torch.save`` to a temporary file, then rename: a crash never leaves a torn file."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def _replay_keys(cfg: Config) -> list[NestedKey]:
    """What a transition keeps: observations, action, reward, done flags, the safety state when
    the loss differentiates through the safety layer and the safe set for the projection loss."""
    state: list[NestedKey] = [("agents", "observation")]
    safe_set = list(SAFE_SET_KEYS) if _projection(cfg) is not None else []
    if cfg.shield.enabled and cfg.shield.differentiable:
        state += [
            ("agents", "position"),
            ("agents", "velocity"),
            ("obstacles", "position"),
            ("obstacles", "radius"),
            *shield_state_keys(cfg.env, cfg.shield).values(),
        ]
    return [
        *state,
        *safe_set,
        ("agents", "action"),
        *([("agents", "steps_to_next_obs")] if cfg.algorithm.n_steps > 1 else []),
        *(("next", *key) for key in state),
        *(("next", "agents", k) for k in ("reward", "done", "terminated")),
    ]


def _projection(cfg: Config) -> ProjectionLoss | None:
    """The projection loss the shield's settings ask for, if any."""
    if not (cfg.shield.enabled and cfg.shield.projection_loss):
        return None
    return ProjectionLoss(cfg.shield.projection_loss, cfg.env.a_max, cfg.shield.projection_samples)


def _fingerprint(cfg: Config) -> dict:
    """The settings a resumed run must share with its checkpoint (not its length or schedule)."""
    return {
        k: v for k, v in asdict(cfg).items() if k not in ("task", "train", "resume", "logger")
    } | {"num_envs": cfg.train.num_envs}


def _truncate_table(path: Path, episodes: int) -> None:
    """Keep the rows of the first ``episodes`` episodes: those written after the checkpoint
    are collected again."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["episode"])
        writer.writeheader()
        writer.writerows(r for r in rows if int(r["episode"]) < episodes)


def _keep_best_late_episode(
    batch: TensorDictBase, checkins: torch.Tensor, first: int, best: float, path: Path
) -> float:
    """Save the batch's episode with the most check-ins if it has at least ``best`` (a later
    episode wins a tie): its positions ``[T + 1, n, d]``, obstacles, index and check-ins."""
    i = int(checkins.argmax())
    if float(checkins[i]) < best:
        return best
    episode = batch[i]
    save_atomically(
        {
            "episode": first + i,
            "checkins": float(checkins[i]),
            "position": torch.cat(
                [episode["agents", "position"][:1], episode["next", "agents", "position"]]
            ).cpu(),
            "obstacle_position": episode["obstacles", "position"][0].cpu(),
            "obstacle_radius": episode["obstacles", "radius"][0].cpu(),
        },
        path,
    )
    return float(checkins[i])


def evaluate(
    cfg: Config, policy: TensorDictModuleBase, episodes: int, seed: int, shielded: bool = True
) -> tuple[dict[str, float], TensorDictBase]:
    """Deterministic-policy episodes on separate seeded envs, through the run's shield or
    (``shielded=False``) without it; returns stats and trajectories."""
    shield = cfg.shield if shielded else ShieldConfig(enabled=False)
    env = make_env(cfg.env, shield, episodes, seed, cfg.device)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.rollout(cfg.env.max_steps, policy, break_when_any_done=False)
    stats = episode_stats(td, cfg.env.checkin_agents)
    return {k: float(v.float().mean()) for k, v in stats.items()}, td


def penalised(
    reward: torch.Tensor, correction: torch.Tensor, penalty: float, power: float = 2.0
) -> torch.Tensor:
    """The training reward with the shield's corrections paid for (beyond the paper):
    ``r - penalty ||u_safe - u_nominal||^power`` per agent-step, so that the nominal policy
    learns to need the shield less. ``correction`` is the shield's ``shield_correction``."""
    return reward - penalty * correction**power


def evaluations(
    cfg: Config, policy: TensorDictModuleBase, seed: int
) -> tuple[dict[str, float], TensorDictBase]:
    """:func:`evaluate` through the shield and, for a shielded run, without it (its stats as
    ``shield_off_*``: would the policy be safe without its shield?); the shielded
    trajectories."""
    stats, trajectories = evaluate(cfg, policy, cfg.train.eval_episodes, seed)
    if cfg.shield.enabled:
        off, _ = evaluate(cfg, policy, cfg.train.eval_episodes, seed, shielded=False)
        stats |= {f"shield_off_{k}": v for k, v in off.items()}
    return stats, trajectories


def hparams(cfg: Config) -> dict[str, int | float | str | bool]:
    """The run's whole config as flat ``section.key`` scalars, as loggers take hyperparameters."""

    def flat(node: object, prefix: str) -> dict[str, int | float | str | bool]:
        if isinstance(node, dict):
            return {
                k: v for key, sub in node.items() for k, v in flat(sub, f"{prefix}{key}.").items()
            }
        value = node.value if isinstance(node, Enum) else node
        return {prefix[:-1]: value if isinstance(value, int | float | str | bool) else str(value)}

    return flat(asdict(cfg), "")


def make_logger(cfg: Config, run_dir: Path) -> Logger:
    """The run's TorchRL logger (``cfg.logger``), writing below ``run_dir / "logs"``, with the
    whole config logged as hyperparameters."""
    logs = run_dir / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    wandb = {"project": cfg.logger.project, "offline": cfg.logger.mode == "offline"}
    logger = get_logger(
        cfg.logger.backend,
        logger_name=str(logs),
        experiment_name=cfg.logger.run_name or run_dir.name,
        wandb_kwargs=wandb,
    )
    logger.log_hparams(hparams(cfg))
    return logger


def check_settings(state: dict, cfg: Config, ignore: tuple[str, ...] = ()) -> None:
    """A checkpoint continues (or is evaluated) only with the settings it was made with (but
    those in ``ignore``)."""
    fingerprint = _fingerprint(cfg)
    changed = sorted(
        k for k in fingerprint if k not in ignore and state["config"].get(k) != fingerprint[k]
    )
    if changed:
        raise ValueError(
            f"resume={cfg.resume}: the run was made with other settings for "
            f"{changed}; repeat its overrides (see .hydra/overrides.yaml)"
        )


def load_checkpoint(path: Path) -> dict:
    """The saved state at ``path``, or an error naming the file if it is not one."""
    try:
        state = torch.load(path, weights_only=False)
    except FileNotFoundError:
        raise
    except Exception as error:  # torch raises EOFError, UnpicklingError, RuntimeError, ...
        raise ValueError(f"{path} is not a valid safe_marl checkpoint ({error!r})") from error
    if not isinstance(state, dict) or not {"config", "episodes", "loss"} <= state.keys():
        raise ValueError(f"{path} is not a valid safe_marl checkpoint (missing its fields)")
    return state


@contextmanager
def _timed(seconds: dict[str, float], phase: str) -> Iterator[None]:
    """Add the time the block takes to ``seconds[phase]``."""
    start = time.perf_counter()
    try:
        yield
    finally:
        seconds[phase] += time.perf_counter() - start


def train(cfg: Config, run_dir: Path) -> dict[str, float]:
    """Train for ``cfg.train.episodes`` episodes; write per-episode metrics, checkpoints and the
    final evaluation's trajectories into ``run_dir``. Returns summary numbers."""
    torch.manual_seed(cfg.seed)
    env = make_env(cfg.env, cfg.shield, cfg.train.num_envs, cfg.seed, cfg.device)
    safety = None
    if cfg.shield.enabled and cfg.shield.differentiable:
        safety = make_shield_module(cfg.env, cfg.shield)
    projection = _projection(cfg)
    with_safe_set = None if projection is None else make_safe_set_rows(cfg.env, cfg.shield)
    algo = make_maddpg(env, cfg.algorithm, safety, projection)

    start_episode, collisions = 0, 0
    fingerprint = _fingerprint(cfg)
    if cfg.resume:
        state = load_checkpoint(Path(cfg.resume) / CHECKPOINT)
        if state["episodes"] > cfg.train.episodes:
            raise ValueError(
                f"resume={cfg.resume}: the run already has {state['episodes']} "
                f"episodes, more than train.episodes={cfg.train.episodes}"
            )
        check_settings(state, cfg)
        collisions = state["collision_episodes"]
        _truncate_table(run_dir / EPISODES_CSV, state["episodes"])
        algo.loss.load_state_dict(state["loss"])
        algo.explore.load_state_dict(state["explore"])
        algo.optimiser.load_state_dict(state["optimiser"])
        start_episode = state["episodes"]
        torch.set_rng_state(state["torch_rng"])
        env.set_seed(cfg.seed + start_episode)

    steps = cfg.env.max_steps
    remaining = cfg.train.episodes - start_episode
    batches = -(-max(remaining, 0) // cfg.train.num_envs)
    collector = Collector(
        env,
        algo.explore,
        frames_per_batch=cfg.train.num_envs * steps,
        total_frames=batches * cfg.train.num_envs * steps,
        device=cfg.device,
        auto_register_policy_transforms=False,
    )
    replay = TensorDictReplayBuffer(
        storage=LazyTensorStorage(cfg.algorithm.buffer_size, device=cfg.device),
    )
    logger = make_logger(cfg, run_dir)
    keys = _replay_keys(cfg)
    n_step = make_multi_step(cfg.algorithm.gamma, cfg.algorithm.n_steps)
    csv_path = run_dir / EPISODES_CSV
    # a resumed run appends to its table; a fresh run starts one
    csv_file = open(csv_path, "a" if cfg.resume else "w", newline="")  # noqa: SIM115
    writer = None
    episode, t0 = start_episode, time.perf_counter()
    # where the loop's time goes, in the summary: waiting for the collector (env, shield and
    # exploring policy), the gradient updates and the evaluations during training
    seconds = dict.fromkeys(("collection", "update", "evaluation"), 0.0)
    collecting_since = t0
    late_path = run_dir / LATE_EPISODE
    best_late = -1.0
    if cfg.resume and late_path.exists():
        best_late = torch.load(late_path, weights_only=False)["checkins"]
    bar = tqdm(total=cfg.train.episodes, initial=start_episode, desc="episodes", unit="ep")
    try:
        for batch in collector:
            seconds["collection"] += time.perf_counter() - collecting_since
            stats = episode_stats(batch, cfg.env.checkin_agents)
            take = min(cfg.train.num_envs, cfg.train.episodes - episode)
            rows = [
                {"episode": episode + i, **{k: float(v[i]) for k, v in stats.items()}}
                for i in range(take)
            ]
            if writer is None:
                writer = csv.DictWriter(csv_file, fieldnames=list(rows[0]))
                if csv_path.stat().st_size == 0:
                    writer.writeheader()
            writer.writerows(rows)
            csv_file.flush()
            if episode + take > 0.9 * cfg.train.episodes:
                best_late = _keep_best_late_episode(
                    batch, stats["checkins"][:take], episode, best_late, late_path
                )
            episode += take
            collisions += int(stats["collision"][:take].sum())

            if cfg.shield.enabled and cfg.shield.learn_from == "safe":
                batch.set(("agents", "action"), batch.get(("next", "agents", "shield_action")))
            if cfg.shield.enabled and cfg.shield.correction_penalty:
                correction = batch.get(("next", "agents", "shield_correction"))
                reward = batch.get(("next", "agents", "reward"))
                batch.set(
                    ("next", "agents", "reward"),
                    penalised(
                        reward,
                        correction.reshape(reward.shape),
                        cfg.shield.correction_penalty,
                        cfg.shield.correction_penalty_power,
                    ),
                )
            if with_safe_set is not None:
                batch = with_safe_set(batch)
            if cfg.algorithm.n_steps > 1:
                batch = n_step(batch)
            transitions = batch.reshape(-1).select(*keys)
            reward_key = ("next", "agents", "reward")
            transitions.set(reward_key, transitions.get(reward_key) * cfg.algorithm.reward_scale)
            replay.extend(transitions)
            with _timed(seconds, "update"):
                losses = algo.learn(
                    replay, cfg.algorithm.updates_per_batch, cfg.algorithm.batch_size
                )
            algo.explore[1].step(batch.numel())
            collector.update_policy_weights_()

            means = {k: float(v[:take].float().mean()) for k, v in stats.items()}
            for key, value in means.items():
                logger.log_scalar(f"train/{key}", value, step=episode)
            for key, value in losses.items():
                logger.log_scalar(f"train/{key}", value.item(), step=episode)
            bar.update(take)
            bar.set_postfix(
                mean_return=f"{means['total_reward']:.0f}",
                collision_episodes=collisions,
                checkins=f"{means['checkins']:.2f}",
            )

            if (
                cfg.train.eval_every
                and episode % cfg.train.eval_every < take
                and episode < cfg.train.episodes
            ):
                with _timed(seconds, "evaluation"):
                    evaluated = evaluations(cfg, algo.policy, cfg.seed + 10_000)[0]
                for name, value in evaluated.items():
                    logger.log_scalar(f"eval/{name}", value, step=episode)
            if episode >= cfg.train.episodes or (
                cfg.train.checkpoint_every and episode % cfg.train.checkpoint_every < take
            ):
                save_atomically(
                    {
                        "loss": algo.loss.state_dict(),
                        "explore": algo.explore.state_dict(),
                        "optimiser": algo.optimiser.state_dict(),
                        "episodes": episode,
                        "collision_episodes": collisions,
                        "config": fingerprint,
                        "torch_rng": torch.get_rng_state(),
                    },
                    run_dir / CHECKPOINT,
                )
            if episode >= cfg.train.episodes:
                break
            collecting_since = time.perf_counter()
    finally:
        bar.close()
        csv_file.close()
        collector.shutdown()

    final, trajectories = evaluations(cfg, algo.policy, cfg.seed + 20_000)
    save_atomically(
        trajectories.select("agents", "obstacles", ("next", "agents")).cpu(),
        run_dir / "final_eval.pt",
    )
    for key, value in final.items():
        logger.log_scalar(f"final_eval/{key}", value, step=episode)
    experiment = getattr(logger, "experiment", None)
    if hasattr(experiment, "finish"):  # a wandb run writes its files when it finishes
        experiment.finish()
    return {
        "episodes": episode,
        "collision_episodes": collisions,
        "train_seconds": time.perf_counter() - t0,
        **{f"{phase}_seconds": value for phase, value in seconds.items()},
        **{f"final_eval_{k}": v for k, v in final.items()},
    }
