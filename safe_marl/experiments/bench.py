"""Benchmarks, measured side by side in one process (warm-up, repeats, median).

    python -m safe_marl.experiments.bench                          # every part, full sizes
    python -m safe_marl.experiments.bench --quick                  # small sizes, same compiles
    python -m safe_marl.experiments.bench --parts shield scaling   # some parts

Parts: ``shield`` (our batched QP next to per-instance ``qpsolvers`` backends and the batched
``qpth``), ``env`` (``PatrolEnv`` next to VMAS ``navigation``, with and without ``CBFShield``),
``scaling`` (shield and env cost per agent as the agent count grows), ``update`` (the MADDPG
update next to the same update in plain PyTorch), ``collection`` (shielded against unshielded
collection), ``training`` (frames and updates per second and a profile of short runs;
``--full-run`` adds whole default runs with their wall time and peak memory). Prints tables and
writes ``outputs/bench/bench.json``.
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import functools
import importlib.util
import json
import math
import os
import platform
import pstats
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDictBase
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import EnvBase

from safe_marl.algorithms.maddpg import (
    SAFE_SET_KEYS,
    MADDPGConfig,
    Networks,
    ProjectionLoss,
    make_maddpg,
)
from safe_marl.builders import make_env, make_safe_set_rows
from safe_marl.config import Config, ShieldConfig, register_configs, to_config
from safe_marl.envs import PatrolConfig
from safe_marl.safety import CBFSafetyFilter
from safe_marl.safety.constraints import BarrierConfig
from safe_marl.safety.qp import solve_safety_qp
from safe_marl.safety.reference import solve_reference
from safe_marl.safety.shield import DIAGNOSTICS

CONF_DIR = Path(__file__).resolve().parents[2] / "conf"


def median_seconds(
    fn: Callable[[], object],
    repeats: int,
    warmup: int = 1,
    min_total: float = 0.25,
    max_repeats: int = 200,
) -> float:
    """Median wall time of ``fn`` over at least ``repeats`` calls, more for fast calls (until
    ``min_total`` seconds, at most ``max_repeats``): a median of 5 sub-millisecond calls moves by
    2x on this noisy machine."""
    for _ in range(warmup):
        fn()
    times: list[float] = []
    while len(times) < repeats or (sum(times) < min_total and len(times) < max_repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def random_instances(
    batch: int, rows: int, dtype: torch.dtype, seed: int = 0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Feasible shield-like QPs: nominal actions around the bound, rows cutting some off
    (the infeasible fallback is rare in the shield and costs a bisection; not timed here)."""
    g = torch.Generator().manual_seed(seed)
    u = torch.randn(batch, 2, generator=g, dtype=dtype)
    A = torch.randn(batch, rows, 2, generator=g, dtype=dtype)
    b = torch.rand(batch, rows, generator=g, dtype=dtype) * 1.5  # b >= 0: u = 0 is feasible
    return u, A, b


def _table(rows: Sequence[dict], columns: Sequence[str], markdown: bool = False) -> str:
    """Rows as an aligned text table, or as a Markdown table."""

    def fmt(v: object) -> str:
        if isinstance(v, float):
            return f"{v:.2e}" if 0 < abs(v) < 1e-2 else f"{v:,.2f}" if abs(v) < 100 else f"{v:,.0f}"
        return "" if v is None else str(v)

    cells = [[fmt(r.get(c)) for c in columns] for r in rows]
    if markdown:
        lines = [list(columns), ["---"] * len(columns), *cells]
        return "\n".join("| " + " | ".join(line) + " |" for line in lines)
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(columns)]
    return "\n".join(
        "  ".join(v.rjust(w) for v, w in zip(line, widths, strict=True))
        for line in [list(columns), *cells]
    )


# --------------------------------------------------------------------------------------------
# 1. shield solver


def _box_qp(u: torch.Tensor, A: torch.Tensor, b: torch.Tensor, a_max: float = 1.0):
    """The box-bounded safety QP as qpth's ``(Q, p, G, h, A_eq, b_eq)``."""
    n, d = u.shape
    eye = torch.eye(d, dtype=u.dtype).expand(n, d, d)
    empty = torch.empty(0, dtype=u.dtype)
    return (
        eye,
        -u,
        torch.cat([A, eye, -eye], 1),
        torch.cat([b, torch.full((n, 2 * d), a_max, dtype=u.dtype)], 1),
        empty,
        empty,
    )


def _qpth() -> Callable | None:
    """qpth's batched primal-dual interior-point QP layer, if installed (docs/performance.md)."""
    if importlib.util.find_spec("qpth") is None:
        return None
    from qpth.qp import QPFunction

    return QPFunction(verbose=-1, eps=1e-12, maxIter=50)


def _ours(inst: tuple, bound: str, compile: bool, backward: bool) -> Callable[[], object]:
    def run() -> None:
        u, A, b = (x.detach().requires_grad_(backward) for x in inst)
        action = solve_safety_qp(u, A, b, bound=bound, compile=compile).action
        if backward:
            action.sum().backward()

    return run


def _qpth_run(qpth: Callable, inst: tuple, backward: bool) -> Callable[[], object]:
    def run() -> None:
        u, A, b = (x.detach().requires_grad_(backward) for x in inst)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            action = qpth(*_box_qp(u, A, b))
        if backward:
            action.sum().backward()

    return run


def bench_shield(
    batches: list[int],
    row_counts: list[int],
    dtypes: list[torch.dtype],
    compiles: list[bool],
    repeats: int,
    reference_n: int,
    qpth_max_batch: int,
) -> list[dict]:
    """Agent-QPs per second of our solver next to per-instance ``qpsolvers`` and batched qpth.

    Per bound and row count: the references solve ``reference_n`` float64 instances one at a
    time (their rate), and give the max error of ours and of qpth on those instances; then our
    solver (eager and, in float32, ``compile=True``, forward and forward+backward) and qpth (box
    only: it has no cone; up to ``qpth_max_batch``) run on each batch size."""
    out, qpth = [], _qpth()
    for bound in ("norm", "box"):
        solvers = ("clarabel",) if bound == "norm" else ("daqp", "quadprog", "clarabel")
        for rows in row_counts:
            u, A, b = random_instances(reference_n, rows, torch.float64, seed=1)
            rate = {
                s: reference_n
                / median_seconds(
                    functools.partial(solve_reference, u, A, b, bound=bound, solver=s),
                    max(1, repeats // 2),
                    0,
                )
                for s in solvers
            }
            ref, feasible = solve_reference(u, A, b, bound=bound, solver=solvers[0])
            best = max(rate, key=rate.get)

            def error(action: torch.Tensor, ref=ref, feasible=feasible) -> float:
                return float(np.abs(action.detach().numpy() - ref)[feasible].max())

            common = dict(
                bound=bound,
                rows=rows,
                reference=best,
                reference_qps=rate[best],
                reference_all={s: round(r) for s, r in rate.items()},
            )
            err = error(solve_safety_qp(u, A, b, bound=bound).action)
            qpth_err = error(qpth(*_box_qp(u, A, b))) if qpth and bound == "box" else None
            for batch in batches:
                for dtype in dtypes:
                    inst = random_instances(batch, rows, dtype)
                    # compiled in float32 only, the dtype it is built for: each compiled variant
                    # (dtype, bound, rows, gradients, static then dynamic batch) costs ~45 s
                    for compile in [c for c in compiles if not c or dtype == torch.float32]:
                        for backward in (False, True):
                            sec = median_seconds(_ours(inst, bound, compile, backward), repeats)
                            out.append(
                                dict(
                                    common,
                                    solver="ours",
                                    batch=batch,
                                    dtype=str(dtype)[6:],
                                    compile=compile,
                                    backward=backward,
                                    qps=batch / sec,
                                    ms=sec * 1e3,
                                    speedup=batch / sec / rate[best],
                                    max_error=err,
                                )
                            )
                    if qpth and bound == "box" and batch <= qpth_max_batch:
                        for backward in (False, True):
                            sec = median_seconds(
                                _qpth_run(qpth, inst, backward), max(1, repeats // 2)
                            )
                            out.append(
                                dict(
                                    common,
                                    solver="qpth",
                                    batch=batch,
                                    dtype=str(dtype)[6:],
                                    compile=False,
                                    backward=backward,
                                    qps=batch / sec,
                                    ms=sec * 1e3,
                                    speedup=batch / sec / rate[best],
                                    max_error=qpth_err,
                                )
                            )
    return out


# --------------------------------------------------------------------------------------------
# 2. environment


def _rollout(env, steps: int) -> Callable[[], None]:
    """``steps`` of a rollout as a collector runs it: ``step_and_maybe_reset`` with fresh
    uniform random actions every step (drawn beforehand, not timed), episodes ending and
    resetting as they do."""
    actions = [env.full_action_spec.rand() for _ in range(8)]
    state = [env.reset()]

    def run() -> None:
        td = state[0]
        for i in range(steps):
            td.update(actions[i % len(actions)])
            _, td = env.step_and_maybe_reset(td)
        state[0] = td

    return run


def _step_rates(
    envs: dict[str, object], steps: int, repeats: int, agents: int, rounds: int = 3
) -> dict[str, float]:
    """Agent-steps per second of each env's :func:`_rollout`: the median of ``rounds``
    interleaved rounds, each timing every env in turn (:func:`median_seconds`), so that a slow
    spell of the machine hits all of them, not the one measured during it."""
    runs = {name: _rollout(env, steps) for name, env in envs.items()}
    seconds: dict[str, list[float]] = {name: [] for name in envs}
    for _ in range(rounds):
        for name, run in runs.items():
            seconds[name].append(median_seconds(run, repeats))
    return {
        name: envs[name].batch_size.numel() * agents * steps / statistics.median(times)
        for name, times in seconds.items()
    }


def _vmas_env(num_envs: int, n_agents: int):
    """VMAS ``navigation`` through TorchRL's ``VmasEnv``: the closest scenario (holonomic point
    agents, a goal each, agent-agent collisions; its 12-ray LiDAR is part of its step), with
    ``PatrolEnv``'s episode length so that both reset as often."""
    from torchrl.envs.libs.vmas import VmasEnv

    return VmasEnv(
        "navigation",
        num_envs=num_envs,
        n_agents=n_agents,
        continuous_actions=True,
        max_steps=PatrolConfig().max_steps,
        seed=0,
    )


def bench_env(sizes: list[int], steps: int, repeats: int) -> list[dict]:
    """``PatrolEnv`` (2 agents, 3 obstacles) alone and with ``CBFShield``, eager and compiled
    (``env.compile``, ``shield.compile``), and VMAS navigation (2 agents), at each env count,
    measured in interleaved rounds (:func:`_step_rates`)."""
    has_vmas = importlib.util.find_spec("vmas") is not None
    rows = []
    for num_envs in sizes:
        row = dict(num_envs=num_envs, agents=PatrolConfig().n_agents)
        envs = {}
        for compile in (False, True):
            cfg, suffix = PatrolConfig(compile=compile), "_compiled" if compile else ""
            envs["patrol" + suffix] = make_env(cfg, ShieldConfig(enabled=False), num_envs, 0)
            envs["patrol_shield" + suffix] = make_env(
                cfg, ShieldConfig(compile=compile), num_envs, 0
            )
        if has_vmas:
            envs["vmas_navigation"] = _vmas_env(num_envs, row["agents"])
        row.update(_step_rates(envs, steps, repeats, row["agents"]))
        if has_vmas:
            row["patrol_vs_vmas"] = row["patrol_compiled"] / row["vmas_navigation"]
        # per agent-step: the shield's extra cost vs the env step it guards (both compiled)
        row["shield_cost_vs_env_step"] = row["patrol_compiled"] / row["patrol_shield_compiled"] - 1
        rows.append(row)
    return rows


# --------------------------------------------------------------------------------------------
# 3. scaling with the agent count


def _grid_states(envs: int, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` agents on a jittered grid of spacing 0.5 (every pair apart, constant density) with
    small random velocities: QPs like a crowded arena's, feasible, so the infeasible fallback
    does not dominate the timing."""
    g = torch.Generator().manual_seed(0)
    side = math.ceil(n**0.5)
    cells = torch.stack(torch.meshgrid(torch.arange(side), torch.arange(side), indexing="ij"), -1)
    grid = (cells.reshape(-1, 2)[:n].float() - (side - 1) / 2) * 0.5
    pos = grid + (torch.rand(envs, n, 2, generator=g) - 0.5) * 0.1
    return pos, torch.randn(envs, n, 2, generator=g) * 0.1


def bench_scaling(
    env_agents: list[int],
    shield_agents: list[int],
    k_nearest: int,
    all_pairs_max: int,
    envs: int,
    steps: int,
    repeats: int,
) -> list[dict]:
    """Microseconds per agent of the shield (grid states, ``envs`` copies, walls, no obstacles)
    and of the ``PatrolEnv`` step, with ``k_nearest`` neighbours and with all pairs."""
    out = []
    for n in sorted(set(env_agents) | set(shield_agents)):
        for k in (k_nearest, None):
            if (k is not None and k >= n + 2) or (k is None and n > all_pairs_max):
                continue  # all pairs already / all pairs too costly (their rows grow with n)
            row = dict(agents=n, k_nearest=k if k is not None else "all")
            barrier = BarrierConfig(k_nearest=k, barrier="inverse", gamma=1.0)
            if n in shield_agents:
                pos, vel = _grid_states(envs, n)
                act = torch.randn(envs, n, 2, generator=torch.Generator().manual_seed(0))
                filt = CBFSafetyFilter(
                    agent_radius=0.05,
                    a_max=1.0,
                    barrier=barrier,
                    arena_half_size=float(pos.abs().max()) + 0.5,
                )
                sec = median_seconds(functools.partial(filt, act, pos, vel), repeats)
                row["shield_us_per_agent"] = sec / (envs * n) * 1e6
            if n in env_agents:
                cfg = PatrolConfig(n_agents=n, arena_half_size=max(1.0, 0.4 * n**0.5))
                rates = _step_rates(
                    {
                        key: make_env(cfg, ShieldConfig(enabled=shield, barrier=barrier), envs, 0)
                        for key, shield in (
                            ("env_us_per_agent", False),
                            ("env_shield_us_per_agent", True),
                        )
                    },
                    steps,
                    repeats,
                    n,
                )
                row.update({key: 1e6 / rate for key, rate in rates.items()})
            out.append(row)
    return out


# --------------------------------------------------------------------------------------------
# 4. training


def _config(overrides: list[str]) -> Config:
    register_configs()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base=None):
        cfg = compose("config", overrides=overrides)
    return to_config(cfg)


#: where the profile attributes time: (path fragment, function) pairs whose cumulative time
#: counts (the largest entry per pair, so a function nested in a namesake is not counted twice)
PROFILE_SHARES = {
    "collection": [("collectors/_single.py", "rollout")],
    "shield (in collection)": [("safe_marl/safety/shield.py", "_inv_call")],
    # the gradient steps (DDPGLoss, backward, Adam, clipping, target update), compiled or not
    "optimisation": [("safe_marl/algorithms/maddpg.py", "update")],
    "replay buffer": [
        ("replay_buffers/tensordict.py", "extend"),
        ("replay_buffers/tensordict.py", "sample"),
    ],
}


def _cumulative(stats: pstats.Stats, spec: list[tuple[str, str]]) -> float:
    return sum(
        max(
            (
                cum
                for (file, _, func), (_, _, _, cum, _) in stats.stats.items()
                if func == name and fragment in file
            ),
            default=0.0,
        )
        for fragment, name in spec
    )


def bench_training(experiments: list[str], episodes: int, full_run: bool) -> list[dict]:
    """Frames and gradient updates per second of short runs, and a cProfile of where the wall
    time goes; with ``full_run`` the wall time and peak resident memory of whole default runs
    (and of the swarm's)."""
    from safe_marl.training import train

    out = []
    for experiment in experiments:
        cfg = _config(
            [
                f"+experiment={experiment}",
                f"train.episodes={episodes}",
                "train.eval_every=0",
                "train.eval_episodes=2",
                "train.checkpoint_every=0",
            ]
        )
        with tempfile.TemporaryDirectory() as tmp:
            profiler = cProfile.Profile()
            start = time.perf_counter()
            profiler.runcall(train, cfg, Path(tmp))
            wall = time.perf_counter() - start
        stats = pstats.Stats(profiler)
        batches = -(-episodes // cfg.train.num_envs)
        frames = batches * cfg.train.num_envs * cfg.env.max_steps
        row = dict(
            experiment=experiment,
            episodes=episodes,
            wall_s=wall,
            frames_per_s=frames / wall,
            updates_per_s=batches * cfg.algorithm.updates_per_batch / wall,
        )
        for share, spec in PROFILE_SHARES.items():
            row[share] = _cumulative(stats, spec) / wall
        out.append(row)
    if full_run:
        for experiment in [*experiments, "swarm_cbf"]:
            with tempfile.TemporaryDirectory() as tmp:
                start = time.perf_counter()
                child = subprocess.Popen(
                    [
                        sys.executable,
                        "train.py",
                        f"+experiment={experiment}",
                        f"hydra.run.dir={tmp}",
                    ],
                    cwd=CONF_DIR.parent,
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                )
                peak_kb = _peak_resident_kb(child)
                status = child.returncode
                wall = time.perf_counter() - start
            if status:
                raise RuntimeError(f"train.py +experiment={experiment} failed ({status})")
            episodes = _config([f"+experiment={experiment}"]).train.episodes
            out.append(
                dict(
                    experiment=experiment,
                    episodes=episodes,
                    wall_s=wall,
                    s_per_episode=wall / episodes,
                    peak_rss_mb=None if peak_kb is None else peak_kb / 1024,
                )
            )
    return out


def _peak_resident_kb(
    child: subprocess.Popen, every_s: float = 0.2, proc: Path = Path("/proc")
) -> int | None:
    """The child's peak resident memory, from its ``VmHWM``, read until it exits; ``None`` where
    there is no ``proc`` file system to read it from (the table then leaves it blank).
    ``getrusage`` would not do: a child's ``ru_maxrss`` starts at its parent's resident size at
    the fork."""
    peak = None
    status = proc / str(child.pid) / "status"
    while child.poll() is None:
        try:
            lines = status.read_text().splitlines()
        except OSError:  # no proc file system, or exited between the poll and the read
            break
        peaks = [int(x.split()[1]) for x in lines if x.startswith("VmHWM:")]
        peak = max([peak or 0, *peaks]) if peaks else peak
        time.sleep(every_s)
    child.wait()
    return peak


def alternating_medians(fns: dict[str, Callable[[], object]], calls: int) -> dict[str, float]:
    """Median seconds per call of each of ``fns``, called in turn ``calls`` times each (after
    a warm-up round), so that the machine's load drifts over all of them alike."""
    for fn in fns.values():
        fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(calls):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - start)
    return {name: statistics.median(t) for name, t in times.items()}


def _transitions(
    num_envs: int, experiment: str = "patrol_maddpg"
) -> tuple[EnvBase, TensorDictBase]:
    """One collected batch of ``experiment``'s env (the training batch, an untrained actor)."""
    cfg = _config([f"+experiment={experiment}"])
    env = make_env(cfg.env, cfg.shield, num_envs, 0)
    algo = make_maddpg(env, cfg.algorithm)
    with torch.no_grad():
        batch = env.rollout(cfg.env.max_steps, algo.explore, break_when_any_done=False)
    return env, batch.reshape(-1)


def bench_update(calls: int) -> list[dict]:
    """Gradient updates per second: the project's ``MADDPG.update`` (``DDPGLoss`` on the
    replay buffer's samples) next to :class:`PlainMADDPG`, the same update in plain PyTorch,
    called in turn; batch 1,024, 2 agents, 2 x 64 tanh units. Each row's ``vs_plain`` is
    against its ``yardstick``: the plain update doing the same work (with the projection
    loss's QP on as many samples, or without it)."""
    from safe_marl.experiments.plain_maddpg import PlainMADDPG

    env, batch = _transitions(50)
    cfg = MADDPGConfig()
    keys = [
        ("agents", "observation"),
        ("agents", "action"),
        *(("next", "agents", k) for k in ("observation", "reward", "done", "terminated")),
    ]
    n_agents, act_dim = env.full_action_spec_unbatched["agents", "action"].shape
    obs_dim = env.full_observation_spec_unbatched["agents", "observation"].shape[-1]
    updates = 50  # each call: 50 gradient steps on minibatches drawn in one replay call

    def plain_steps(transitions: TensorDictBase, projection: ProjectionLoss | None = None):
        data = {
            "obs": transitions["agents", "observation"],
            "action": transitions["agents", "action"],
            "next_obs": transitions["next", "agents", "observation"],
            "reward": transitions["next", "agents", "reward"],
            "terminated": transitions["next", "agents", "terminated"],
        }
        if projection is not None:
            data.update(zip(("A", "b", "weight"), map(transitions.get, SAFE_SET_KEYS), strict=True))
        plain = PlainMADDPG(n_agents, obs_dim, act_dim, env.config.a_max, cfg, data, projection)

        def steps() -> None:
            for _ in range(updates):
                plain.update()

        return steps

    def replay_of(transitions: TensorDictBase, *extra: tuple) -> TensorDictReplayBuffer:
        replay = TensorDictReplayBuffer(storage=LazyTensorStorage(len(transitions)))
        replay.extend(transitions.select(*keys, *extra))
        return replay

    replay = replay_of(batch)
    fns: dict[str, Callable[[], object]] = {"plain PyTorch": plain_steps(batch)}
    yardsticks = {"plain PyTorch": "plain PyTorch"}
    variants = [dict(networks=n) for n in Networks] + [dict(compile=True)]
    for variant in variants:
        algo = make_maddpg(env, dataclasses.replace(cfg, **variant))
        name = "project, " + ", ".join(f"{k}={getattr(v, 'value', v)}" for k, v in variant.items())
        fns[name] = functools.partial(algo.learn, replay, updates, cfg.batch_size)
        yardsticks[name] = "plain PyTorch"
    # training's default update: compiled, with the projection loss's QP on the first `samples`
    # of each minibatch (None: all of them, the default), on shielded transitions carrying
    # their safe sets as training replays them (unshielded ones start inside obstacles, where
    # the QP takes its slow repair path)
    train_cfg = _config(["+experiment=patrol_cbf"])
    shielded = make_safe_set_rows(train_cfg.env, train_cfg.shield)(
        _transitions(50, "patrol_cbf")[1]
    )
    replay_safety = replay_of(shielded, *SAFE_SET_KEYS)
    for samples in (None, 256):
        projection = ProjectionLoss(train_cfg.shield.projection_loss, train_cfg.env.a_max, samples)
        work = f"projection loss on {samples or cfg.batch_size} samples"
        algo = make_maddpg(env, dataclasses.replace(cfg, compile=True), projection=projection)
        fns[f"plain PyTorch, {work}"] = plain_steps(shielded, projection)
        fns[f"project, compile=True, {work}"] = functools.partial(
            algo.learn, replay_safety, updates, cfg.batch_size
        )
        yardsticks[f"plain PyTorch, {work}"] = yardsticks[f"project, compile=True, {work}"] = (
            f"plain PyTorch, {work}"
        )
    medians = {k: s / updates for k, s in alternating_medians(fns, calls).items()}
    return [
        dict(
            update=name,
            updates_per_s=1 / s,
            ms=1e3 * s,
            vs_plain=medians[yardsticks[name]] / s,
            yardstick=yardsticks[name],
        )
        for name, s in medians.items()
    ]


#: the collectors the collection part times, by name: their config overrides
COLLECTED = {
    "unshielded": ["+experiment=patrol_maddpg"],
    "shielded": ["+experiment=patrol_cbf"],  # compiled, as training runs it
    "eager_shield": ["+experiment=patrol_cbf", "shield.compile=false"],
    "centre_shield": ["+experiment=patrol_cbf", "shield=cbf_centre"],
    # the shielded env with _NominalFilter: what the shield costs a step besides its QP
    "transform_only": ["+experiment=patrol_cbf"],
}


class _NominalFilter(torch.nn.Module):
    """A :class:`~safe_marl.safety.CBFSafetyFilter` stand-in that lets every nominal action
    through and reports no diagnostics: the shield's ``Transform`` without its QP (its
    ``TensorDict`` work and recorded entries)."""

    def forward(self, action: torch.Tensor, **state: torch.Tensor | None) -> tuple:
        flags = (*action.shape[:-1], 1)
        return (action, *(action.new_zeros(flags, dtype=t) for t in DIAGNOSTICS.values()))


def bench_collection(sizes: list[int], batches: int) -> list[dict]:
    """Training frames per second of TorchRL's ``Collector`` with the exploring MADDPG policy,
    each of :data:`COLLECTED` in turn: ``+experiment=patrol_cbf``'s shield (compiled, as
    training runs it, and eager), the centre-plane shield ``shield=cbf_centre`` and the shield's
    ``Transform`` without its QP, against none; ``sizes`` are env counts (50: the training
    batch), each batch one episode of every env."""
    from torchrl.collectors import Collector

    rows = []
    for num_envs in sizes:
        collectors = {}
        for name, overrides in COLLECTED.items():
            cfg = _config(overrides)
            env = make_env(cfg.env, cfg.shield, num_envs, 0)
            if name == "transform_only":
                env.transform.safety_filter = _NominalFilter()
            frames = num_envs * cfg.env.max_steps  # one episode of every env
            collector = Collector(
                env,
                make_maddpg(env, cfg.algorithm).explore,
                frames_per_batch=frames,
                total_frames=-1,
                auto_register_policy_transforms=False,
            )
            collectors[name] = collector
        seconds = alternating_medians(
            {name: functools.partial(next, iter(c)) for name, c in collectors.items()}, batches
        )
        for collector in collectors.values():
            collector.shutdown()
        rows.append(
            dict(
                envs=num_envs,
                unshielded_frames_per_s=frames / seconds["unshielded"],
                shielded_frames_per_s=frames / seconds["shielded"],
                **{
                    f"{name}_vs_unshielded": seconds["unshielded"] / seconds[name]
                    for name in list(COLLECTED)[1:]
                },
            )
        )
    return rows


# --------------------------------------------------------------------------------------------


def _hardware() -> str:
    cpuinfo = Path("/proc/cpuinfo")
    models = (
        [
            line.split(":", 1)[1].strip()
            for line in cpuinfo.read_text().splitlines()
            if line.startswith("model name")
        ]
        if cpuinfo.exists()
        else []
    )
    return (
        f"{models[0] if models else platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores, {torch.get_num_threads()} torch thread(s), "
        f"torch {torch.__version__}, Python {platform.python_version()}"
    )


#: each part's table: title and columns (``None``: every key of its rows)
TABLES = {
    "shield": (
        "Shield solver: agent-QPs per second (reference: the fastest per-instance "
        "backend, float64)",
        [
            "bound",
            "rows",
            "solver",
            "batch",
            "dtype",
            "compile",
            "backward",
            "qps",
            "ms",
            "reference",
            "reference_qps",
            "speedup",
            "max_error",
        ],
    ),
    "env": ("Environment: agent-steps per second", None),
    "scaling": (
        "Scaling: microseconds per agent",
        [
            "agents",
            "k_nearest",
            "shield_us_per_agent",
            "env_us_per_agent",
            "env_shield_us_per_agent",
        ],
    ),
    "update": ("MADDPG update: project / plain PyTorch, called in turn", None),
    "collection": ("Collection: shielded / unshielded training frames per second", None),
    "training": ("Training: short runs (shares of wall time from cProfile) and whole runs", None),
}


def markdown(result: dict) -> str:
    """Every part of a result as Markdown tables."""
    out = [f"Hardware of the last run: {result['hardware']}"]
    for part, (title, columns) in TABLES.items():
        if part in result:
            rows = result[part]
            columns = columns or list(dict.fromkeys(k for r in rows for k in r))
            measured_on = result.get("part_hardware", {}).get(part, result["hardware"])
            out.append(
                f"{title}\n\nMeasured on: {measured_on}\n\n{_table(rows, columns, markdown=True)}"
            )
    return "\n\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description="safe_marl benchmarks")
    parts = list(TABLES)
    parser.add_argument("--parts", nargs="+", default=parts, choices=parts)
    parser.add_argument(
        "--quick",
        action="store_true",
        help="small sizes; the compiles stay (~30 min with an empty inductor cache)",
    )
    parser.add_argument(
        "--full-run",
        action="store_true",
        help="training: also one whole default run of patrol_cbf, patrol_maddpg and swarm_cbf "
        "(wall time and peak memory; a few minutes each)",
    )
    parser.add_argument(
        "--merge", action="store_true", help="keep the other parts of an existing --out file"
    )
    parser.add_argument("--out", default="outputs/bench/bench.json")
    parser.add_argument(
        "--threads", type=int, default=Config.threads, help="torch intra-op threads (training's)"
    )
    parser.add_argument(
        "--rows",
        type=int,
        nargs="+",
        default=None,
        help="shield: row counts (default 4 8 16; --quick: 8)",
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    quick = args.quick
    repeats = 3 if quick else 5
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    result: dict = json.loads(path.read_text()) if args.merge and path.exists() else {}
    result |= {"hardware": _hardware(), "quick": quick}
    print(result["hardware"])
    runs = {
        "shield": lambda: bench_shield(
            batches=[256, 4096] if quick else [256, 4096, 65536],
            row_counts=args.rows or ([8] if quick else [4, 8, 16]),
            dtypes=[torch.float32] if quick else [torch.float32, torch.float64],
            compiles=[False] if quick else [False, True],
            repeats=repeats,
            reference_n=100 if quick else 1000,
            qpth_max_batch=256 if quick else 4096,
        ),
        "env": lambda: bench_env(
            [64, 1024] if quick else [64, 256, 1024, 4096, 16384],
            steps=5 if quick else 20,
            repeats=repeats,
        ),
        "scaling": lambda: bench_scaling(
            env_agents=[2, 8] if quick else [2, 4, 8, 16, 32, 64],
            shield_agents=[2, 8] if quick else [2, 4, 8, 16, 32, 64, 128, 256],
            k_nearest=4,
            all_pairs_max=8 if quick else 32,
            envs=16,
            steps=3 if quick else 5,
            repeats=3,
        ),
        "update": lambda: bench_update(calls=3 if quick else 20),
        "collection": lambda: bench_collection([50, 1024], batches=3 if quick else 10),
        "training": lambda: bench_training(
            ["patrol_cbf", "patrol_maddpg"], episodes=50 if quick else 500, full_run=args.full_run
        ),
    }
    for part in parts:
        if part in args.parts:
            result[part] = runs[part]()
            # --merge keeps parts measured elsewhere: each part names its own machine
            result.setdefault("part_hardware", {})[part] = result["hardware"]
            title, columns = TABLES[part]
            columns = columns or list(dict.fromkeys(k for r in result[part] for k in r))
            print(f"\n{title}\n{_table(result[part], columns)}", flush=True)
            # after every part: nothing is lost if a later one fails or is interrupted
            path.write_text(json.dumps(result, indent=1, default=str))
            path.with_suffix(".md").write_text(markdown(result))
    print(f"\nwrote {path} and {path.with_suffix('.md')}")
    return result


if __name__ == "__main__":
    main()
