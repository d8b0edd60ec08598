"""Benchmark records of eval runs: one line per task of the unperturbed cells, one per run."""
from __future__ import annotations

import json

from mjx_tasks.eval import bench_records

SUMMARY = {"policy": "expert", "seed": 0, "device": "cpu", "git_commit": "abc", "date": "2026-12-24",
           "command": "python eval.py"}


def test_one_record_per_task_of_unperturbed_cells(tmp_path):
    cells = [{"axis": "none", "suite": "libero_spatial", "success_rate": 0.75, "wall_s": 3.0,
              "per_task": {"0": [2, 2], "1": [2, 1]},
              "episode_results": [{"task": 0, "instruction": "pick a"}, {"task": 1, "instruction": "pick b"}]},
             {"axis": "camera", "suite": "libero_spatial", "success_rate": 0.5, "wall_s": 1.0,
              "per_task": {"0": [2, 1]}, "episode_results": []}]
    path = tmp_path / "r" / "expert.jsonl"
    bench_records.append_records(path, cells, SUMMARY, None)
    bench_records.append_records(path, cells[1:], SUMMARY, None)          # perturbed only: nothing appended
    rows = [json.loads(line) for line in path.read_text().splitlines()]
    assert [(r["task"], r["episodes"], r["success_rate"], r["instruction"]) for r in rows] == \
        [(0, 2, 1.0, "pick a"), (1, 2, 0.5, "pick b")]
    assert all(r["suite_success_rate"] == 0.75 and r["git_commit"] == "abc" for r in rows)


def test_reference_protocol_record(tmp_path):
    summary = {**SUMMARY, "protocol": "libero-plus", "tasks": 6, "tasks_planned": 6, "success_rate": 0.5,
               "by_suite": {"libero_spatial": 0.5}, "by_axis": {"camera": 1.0}, "env_steps": 10,
               "env_steps_per_s": 2.0, "compile_s": 1.0, "rollout_s": 5.0, "total_wall_s": 7.0,
               "stopped_early": False, "run_dir": "ignored"}
    bench_records.append_reference(tmp_path / "g.jsonl", summary)
    (rec,) = [json.loads(line) for line in (tmp_path / "g.jsonl").read_text().splitlines()]
    assert rec["tasks"] == 6 and rec["by_axis"] == {"camera": 1.0} and "run_dir" not in rec
    assert "grid_rollout_s" not in rec                                   # optional keys only where given
    bench_records.append_reference(tmp_path / "g.jsonl", {**summary, "grid_rollout_s": 9.0, "by_axis_tasks":
                                                          {"camera": 6}, "max_tasks": 1})
    rec = json.loads((tmp_path / "g.jsonl").read_text().splitlines()[-1])
    assert (rec["grid_rollout_s"], rec["by_axis_tasks"], rec["max_tasks"]) == (9.0, {"camera": 6}, 1)
