"""The benchmark's quick mode runs every part and writes the JSON the performance tables come from
(its timings are not asserted: this machine is shared and noisy). It runs with dynamo disabled:
its compiles would take most of CI, and every compiled path it times has its own equivalence
test (tests/test_qp.py, test_shield.py, test_maddpg.py, test_patrol_env.py, test_training.py)."""

from __future__ import annotations

import json
import math

import pytest
import torch

from safe_marl.experiments import bench

pytestmark = pytest.mark.slow  # the bench runs every part once


@pytest.fixture(scope="module")
def quick(tmp_path_factory) -> tuple[dict, dict]:
    out = tmp_path_factory.mktemp("bench") / "bench.json"
    with torch._dynamo.config.patch(disable=True):
        result = bench.main(["--quick", "--out", str(out), "--threads", "1"])
    return result, json.loads(out.read_text())


def _positive(x: float) -> bool:
    return math.isfinite(x) and x > 0


def test_json_is_the_printed_result(quick) -> None:
    result, written = quick
    assert written["quick"] is True and "torch" in written["hardware"]
    assert set(written) >= {"shield", "env", "scaling", "update", "collection", "training"}
    assert written["part_hardware"] == dict.fromkeys(bench.TABLES, written["hardware"])
    assert written["shield"] == json.loads(json.dumps(result["shield"], default=str))


def test_shield_rows(quick) -> None:
    rows = quick[1]["shield"]
    ours = [r for r in rows if r["solver"] == "ours"]
    assert {(r["bound"], r["batch"], r["backward"]) for r in ours} == {
        (bound, batch, backward)
        for bound in ("norm", "box")
        for batch in (256, 4096)
        for backward in (False, True)
    }
    for r in ours:
        assert _positive(r["qps"]) and _positive(r["reference_qps"])
        assert r["speedup"] == pytest.approx(r["qps"] / r["reference_qps"])
        assert r["ms"] == pytest.approx(r["batch"] / r["qps"] * 1e3)
        assert r["max_error"] <= 1e-6  # against the per-instance reference, float64
    assert {r["reference"] for r in ours if r["bound"] == "norm"} == {"clarabel"}
    assert set(next(r for r in ours if r["bound"] == "box")["reference_all"]) == {
        "daqp",
        "quadprog",
        "clarabel",
    }


def test_env_rows(quick) -> None:
    rows = quick[1]["env"]
    assert [r["num_envs"] for r in rows] == [64, 1024]
    for r in rows:
        for key in (
            "patrol",
            "patrol_compiled",
            "patrol_shield",
            "patrol_shield_compiled",
            "vmas_navigation",
        ):
            assert _positive(r[key]), key
        assert r["patrol_vs_vmas"] == pytest.approx(r["patrol_compiled"] / r["vmas_navigation"])
        assert r["shield_cost_vs_env_step"] == pytest.approx(
            r["patrol_compiled"] / r["patrol_shield_compiled"] - 1
        )


def test_scaling_rows(quick) -> None:
    rows = quick[1]["scaling"]
    assert {(r["agents"], r["k_nearest"]) for r in rows} == {(2, "all"), (8, 4), (8, "all")}
    for r in rows:
        for key in ("shield_us_per_agent", "env_us_per_agent", "env_shield_us_per_agent"):
            assert _positive(r[key]), key


def test_training_rows(quick) -> None:
    rows = {r["experiment"]: r for r in quick[1]["training"]}
    assert set(rows) == {"patrol_cbf", "patrol_maddpg"}
    for r in rows.values():
        assert _positive(r["frames_per_s"]) and _positive(r["updates_per_s"])
        for share in bench.PROFILE_SHARES:
            assert 0 <= r[share] <= 1, share
        assert r["collection"] + r["optimisation"] + r["replay buffer"] <= 1.05
    assert rows["patrol_cbf"]["shield (in collection)"] > 0
    assert rows["patrol_maddpg"]["shield (in collection)"] == 0


def test_update_rows(quick) -> None:
    rows = {r["update"]: r for r in quick[1]["update"]}
    assert {"project, networks=batched", "project, compile=True"} <= set(rows)
    # each update is compared with the plain one doing the same work
    for samples in (1024, 256):
        work = f"projection loss on {samples} samples"
        assert rows[f"project, compile=True, {work}"]["yardstick"] == f"plain PyTorch, {work}"
    assert rows["project, compile=True"]["yardstick"] == "plain PyTorch"
    for r in rows.values():
        plain = rows[r["yardstick"]]
        assert math.isclose(r["vs_plain"], plain["ms"] / r["ms"]) and plain["vs_plain"] == 1
    for r in rows.values():
        assert _positive(r["updates_per_s"])
        assert math.isclose(r["ms"] * r["updates_per_s"], 1e3, rel_tol=1e-9)


def test_collection_rows(quick) -> None:
    rows = quick[1]["collection"]
    assert [r["envs"] for r in rows] == [50, 1024]
    for r in rows:
        assert _positive(r["unshielded_frames_per_s"]) and _positive(r["shielded_frames_per_s"])
        ratio = r["shielded_frames_per_s"] / r["unshielded_frames_per_s"]
        assert math.isclose(r["shielded_vs_unshielded"], ratio, rel_tol=1e-9)
        assert _positive(r["transform_only_vs_unshielded"])


def test_a_childs_peak_memory_is_its_own_not_its_parents() -> None:
    import subprocess
    import sys

    parent = bytearray(600 * 2**20)
    parent[:: 1 << 12] = b"1" * len(parent[:: 1 << 12])  # resident, as a bench after its runs
    child = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "x = bytearray(200 * 2**20); x[::4096] = b'1' * len(x[::4096])"
            "; import time; time.sleep(1)",
        ]
    )
    assert 200 * 1024 < bench._peak_resident_kb(child) < 500 * 1024 and child.returncode == 0


def test_a_childs_peak_memory_is_unknown_without_a_proc_file_system(tmp_path) -> None:
    import subprocess
    import sys

    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(0.5)"])
    assert bench._peak_resident_kb(child, proc=tmp_path) is None and child.returncode == 0
