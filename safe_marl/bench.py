"""Benchmarks, measured side by side in one process (warm-up, repeats, median).

    python -m safe_marl.bench                 # env and shield, full sizes
    python -m safe_marl.bench --quick         # about a minute
    python -m safe_marl.bench --parts shield

Prints tables and writes ``outputs/bench/bench.json``.
"""

from __future__ import annotations

import argparse
import functools
import json
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from safe_marl.builders import make_env
from safe_marl.config import ShieldConfig
from safe_marl.envs import PatrolConfig
from safe_marl.safety.qp import solve_safety_qp
from safe_marl.safety.reference import solve_reference


def median_seconds(fn: Callable[[], object], repeats: int, warmup: int = 1) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def random_instances(batch: int, rows: int, dtype: torch.dtype, seed: int = 0
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Feasible shield-like QPs: nominal actions around the bound, rows cutting some off
    (the infeasible fallback is rare in the shield and costs a bisection; not timed here)."""
    g = torch.Generator().manual_seed(seed)
    u = torch.randn(batch, 2, generator=g, dtype=dtype)
    A = torch.randn(batch, rows, 2, generator=g, dtype=dtype)
    b = torch.rand(batch, rows, generator=g, dtype=dtype) * 1.5  # b >= 0: u = 0 is feasible
    return u, A, b


def bench_env(sizes: list[int], steps: int, repeats: int) -> list[dict]:
    """Agent-steps per second of ``PatrolEnv`` with random actions, with and without shield."""
    rows = []
    cfg = PatrolConfig()
    for num_envs in sizes:
        for shield in (False, True):
            env = make_env(cfg, ShieldConfig(enabled=shield), num_envs, seed=0)
            td = env.reset()
            action = env.full_action_spec.rand()

            def run(env=env, td=td, action=action):
                for _ in range(steps):
                    td.update(action)
                    env.step(td)

            sec = median_seconds(run, repeats)
            rows.append(dict(num_envs=num_envs, shield=shield,
                             agent_steps_per_s=num_envs * cfg.n_agents * steps / sec))
    return rows


def bench_shield(batches: list[int], rows: int, repeats: int, reference_n: int) -> list[dict]:
    """Agent-QPs per second of the batched solver next to per-instance ``qpsolvers``."""
    out = []
    for bound in ("box", "norm"):
        u, A, b = random_instances(reference_n, rows, torch.float64, seed=1)
        solvers = ("daqp", "quadprog", "clarabel") if bound == "box" else ("clarabel",)
        ref_rate = {}
        for solver in solvers:
            sec = median_seconds(functools.partial(solve_reference, u, A, b, bound=bound,
                                                   solver=solver), max(1, repeats // 2))
            ref_rate[solver] = reference_n / sec
        mine = solve_safety_qp(u, A, b, bound=bound).action.numpy()
        ref, feasible = solve_reference(u, A, b, bound=bound, solver=solvers[0])
        err = float(np.abs(mine - ref)[feasible].max()) if feasible.any() else float("nan")
        best = max(ref_rate, key=ref_rate.get)
        for batch in batches:
            for dtype in (torch.float32, torch.float64):
                inst = random_instances(batch, rows, dtype)
                sec = median_seconds(functools.partial(solve_safety_qp, *inst, bound=bound),
                                     repeats)
                out.append(dict(bound=bound, batch=batch, rows=rows, dtype=str(dtype)[6:],
                                qps_per_s=batch / sec, ms_per_call=sec * 1e3,
                                fastest_reference=best, reference_qps_per_s=ref_rate[best],
                                speedup=batch / sec / ref_rate[best],
                                max_error_vs_reference=err))
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description="safe_marl benchmarks")
    parser.add_argument("--parts", nargs="+", default=["env", "shield"],
                        choices=["env", "shield"])
    parser.add_argument("--quick", action="store_true", help="small sizes, about a minute")
    parser.add_argument("--out", default="outputs/bench/bench.json")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    repeats = 3 if args.quick else 5
    result = {"hardware": f"{platform.processor() or platform.machine()}, "
                          f"{torch.get_num_threads()} torch threads, torch {torch.__version__}"}
    print(result["hardware"])
    if "env" in args.parts:
        sizes = [256, 1024] if args.quick else [1024, 4096]
        result["env"] = bench_env(sizes, steps=10 if args.quick else 50, repeats=repeats)
        print(f"\n{'envs':>6} {'shield':>6} {'agent-steps/s':>14}")
        for r in result["env"]:
            print(f"{r['num_envs']:>6} {str(r['shield']):>6} {r['agent_steps_per_s']:>14,.0f}")
    if "shield" in args.parts:
        batches = [256, 4096] if args.quick else [256, 65536]
        result["shield"] = bench_shield(batches, rows=8, repeats=repeats,
                                        reference_n=200 if args.quick else 1000)
        print(f"\n{'bound':>5} {'batch':>6} {'dtype':>7} {'QPs/s':>12} {'ms/call':>8} "
              f"{'fastest qpsolvers':>17} {'its QPs/s':>10} {'ratio':>7} {'max err':>8}")
        for r in result["shield"]:
            print(f"{r['bound']:>5} {r['batch']:>6} {r['dtype']:>7} {r['qps_per_s']:>12,.0f} "
                  f"{r['ms_per_call']:>8.2f} {r['fastest_reference']:>17} "
                  f"{r['reference_qps_per_s']:>10,.0f} {r['speedup']:>6.1f}x "
                  f"{r['max_error_vs_reference']:>8.1e}")
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()
