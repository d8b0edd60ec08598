"""Benchmark records of evaluation runs (bench/results/*.jsonl): JSON lines appended, one per task of the
unperturbed cells (expert.jsonl) or one per run (eval_grid.jsonl)."""
from __future__ import annotations

import json
from pathlib import Path


def _append(path: Path, records: list[dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as f:
        for rec in records:
            f.write(json.dumps(rec) + "\n")


def append_records(path: Path, records: list[dict], summary: dict, max_steps: int | None) -> None:
    """One record per task of each unperturbed cell (bench/results/expert.jsonl)."""
    out = []
    for r in records:
        if r["axis"] != "none":
            continue
        instr = {e["task"]: e["instruction"] for e in r["episode_results"]}
        for t, (n, s) in r["per_task"].items():
            out.append({"suite": r["suite"], "task": int(t), "episodes": n, "success_rate": s / max(1, n),
                        "instruction": instr.get(int(t), ""), "suite_success_rate": r["success_rate"],
                        "suite_wall_s": r["wall_s"], "policy": summary["policy"], "seed": summary["seed"],
                        "max_steps": max_steps, **{k: summary[k] for k in ("device", "git_commit", "date", "command")}})
    _append(path, out)


def append_bench(path: Path, summary: dict, g: dict) -> None:
    """One record per eval run (bench/results/eval_grid.jsonl)."""
    keys = ("policy", "episodes", "success_rate", "cells", "env_steps", "env_steps_per_s", "gpu_mem_gb",
            "compile_s", "rollout_s", "sim_steps", "cells_skipped", "stopped_early", "grid_cells", "grid_rollout_s",
            "grid_compile_s", "grid_env_steps", "device",
            "git_commit", "date", "command")
    rec = {**{k: summary[k] for k in keys}, "wall_s": summary["total_wall_s"], "suites": g["suites"],
           "axes": g["axes"], "levels": g["levels"], "episodes_per_cell": g["episodes_per_cell"],
           "max_worlds": g["max_worlds"]}
    _append(path, [rec])


def append_reference(path: Path, summary: dict) -> None:
    """One record per `--protocol libero-plus` run (bench/results/eval_grid.jsonl)."""
    keys = ("protocol", "policy", "tasks", "tasks_planned", "success_rate", "by_suite", "by_axis", "env_steps",
            "env_steps_per_s", "compile_s", "rollout_s", "total_wall_s", "stopped_early", "device", "git_commit",
            "date", "command")
    # the whole run so far (grid_*: every finished chunk, resumed ones too), where the summary has them
    optional = ("suites", "by_axis_tasks", "grid_rollout_s", "grid_compile_s", "grid_env_steps", "batches_run",
                "batches_total", "cells_skipped", "max_worlds", "gpu_mem_gb", "bases", "max_tasks")
    _append(path, [{**{k: summary[k] for k in keys}, **{k: summary[k] for k in optional if k in summary}}])
