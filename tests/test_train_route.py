"""The learned-policy route of bench/train_session.sh at tiny scale on CPU, as the GPU runs it:
train.py with on-the-fly expert demos (generated in the training process, never on disk), then
eval.py on the final checkpoint (LIBERO, one LIBERO-Plus cell, and one task per axis of the reference protocol's
constructed table), then the train.jsonl / policy_success.jsonl records."""
from __future__ import annotations

import json
import math
import os
import subprocess
from pathlib import Path

from tests.reference_helpers import constructed_table

REPO = Path(__file__).resolve().parents[1]


def _lines(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


def test_tiny_route_trains_on_the_fly_and_evaluates(tmp_path):
    results, work = tmp_path / "results", tmp_path / "work"
    table = constructed_table(tmp_path / "LIBERO-plus", tmp_path / "table")   # camera, robot, noise, language
    env = {**os.environ, "RESULTS": str(results), "WORK": str(work), "SCALE": "tiny", "BATCH": "2",
           "TRAIN_MINUTES": "10", "SESSION_MINUTES": "", "DATA": "expert:libero_spatial:0",
           "TRAIN_FLAGS": "--steps 4 --log-every 1 --demo-episodes 2 --demo-resolution 32 --demo-max-steps 6 "
                          "--demo-keep-failed",
           "EVAL_EPISODES": "1", "EVAL_FLAGS": "--tasks 0 --max-steps 8", "EXPECT_EPISODES": "1",
           "PLUS_AXES": "camera", "PLUS_LEVELS": "2", "PLUS_EPISODES": "1", "PLUS_EXPECT": "1",
           "REFPLUS_FLAGS": f"--table {table} --max-tasks 1 --max-steps 8 --max-worlds 4",
           "EFFVLA_COMMIT": "route-test"}
    r = subprocess.run(["bash", "bench/train_session.sh", "train:effvla", "eval:effvla:libero_spatial",
                        "plus:effvla:libero_spatial", "refplus:effvla:libero_spatial"], cwd=REPO,
                       env=env, capture_output=True, text=True, timeout=1500)
    assert r.returncode == 0, (r.stdout + r.stderr)[-4000:]
    assert "load on device" not in r.stdout + r.stderr             # Warp's module messages: --verbose only
    assert not (work / "demos").exists() or not any((work / "demos").iterdir())      # nothing written

    (tr,) = _lines(results / "train.jsonl")
    assert (tr["substrate"], tr["scale"], tr["batch"], tr["steps"]) == ("effvla", "tiny", 2, 4)
    assert tr["samples_per_s"] > 0 and math.isfinite(tr["final_loss"]) and tr["git_commit"] == "route-test"
    assert "--data expert:libero_spatial:0" in tr["command"] and tr["device"] and tr["date"]
    assert 0 <= tr["host_batch_ms"] <= tr["step_ms"] and tr["step_ms_p10_p90"][0] <= tr["step_ms_p10_p90"][1]
    log = _lines(results / "train_log_effvla_tiny.jsonl")
    steps = [x["step"] for x in log]          # (the --minutes calibration steps are not logged)
    assert steps == sorted(set(steps)) and steps[-1] == 4 and all(math.isfinite(x["loss"]) for x in log)

    ps, plus, ref = _lines(results / "policy_success.jsonl")
    assert (ps["substrate"], ps["scale"], ps["suite"], ps["episodes"]) == ("effvla", "tiny", "libero_spatial", 1)
    assert 0.0 <= ps["success_rate"] <= 1.0 and ps["train_steps"] == 4 and ps["data"] == "expert:libero_spatial:0"
    assert ps["git_commit"] == "route-test" and ps["command"].startswith("python eval.py --policy ckpt:")
    assert ps["train_minutes"] > 0
    assert (plus["suite"], plus["episodes"], plus["train_steps"]) == ("plus:libero_spatial", 1, 4)
    assert "--axes camera --levels 2" in plus["command"]
    axis_table = (results / "plus_effvla_tiny_libero_spatial_axis.csv").read_text()
    assert "camera" in axis_table
    # the reference protocol: one task per axis of the constructed table, pooled by task count
    assert (ref["suite"], ref["protocol"], ref["episodes"], ref["ref_suites"]) == ("libero-plus", "libero-plus", 4,
                                                                                   ["libero_spatial"])
    assert ref["by_axis_tasks"] == {"camera": 1, "robot": 1, "language": 1, "noise": 1} and ref["train_steps"] == 4
    assert math.isclose(ref["se"], math.sqrt(ref["success_rate"] * (1 - ref["success_rate"]) / 4))
    assert "--protocol libero-plus --policy ckpt:" in ref["command"]
    assert "| total |" in (results / "refplus_effvla_tiny_libero_spatial_tables.md").read_text()
    (grid_rec,) = [g for g in _lines(results / "eval_grid.jsonl") if g.get("protocol") == "libero-plus"]
    assert grid_rec["tasks"] == grid_rec["tasks_planned"] == 4

    meta = json.loads((work / "runs" / "effvla_tiny" / "final" / "config.json").read_text())["meta"]
    assert meta["demo_counts"] == {"libero_spatial/0": {"attempted": 2, "kept": 2}}
    assert meta["obs"]["demo_image_size"] == 32
