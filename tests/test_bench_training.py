"""The benchmark's training part in quick mode (its own file: it runs beside the other parts,
on the other test worker): cProfile shares of two short runs, written to the JSON."""

from __future__ import annotations

import json

import pytest

from safe_marl.experiments import bench

pytestmark = pytest.mark.slow  # two short compiled training runs


def test_training_rows(tmp_path) -> None:
    out = tmp_path / "bench.json"
    result = bench.main(["--quick", "--parts", "training", "--out", str(out)])
    written = json.loads(out.read_text())
    assert written["training"] == json.loads(json.dumps(result["training"], default=str))
    assert written["part_hardware"] == {"training": written["hardware"]}
    rows = {r["experiment"]: r for r in written["training"]}
    assert set(rows) == {"patrol_cbf", "patrol_maddpg"}
    for r in rows.values():
        assert r["frames_per_s"] > 0 and r["updates_per_s"] > 0
        for share in bench.PROFILE_SHARES:
            assert 0 <= r[share] <= 1, share
        assert r["collection"] + r["optimisation"] + r["replay buffer"] <= 1.05
    assert rows["patrol_cbf"]["shield (in collection)"] > 0
    assert rows["patrol_maddpg"]["shield (in collection)"] == 0
