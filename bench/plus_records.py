"""Bench records of LIBERO-Plus cells, pooled over runs that each covered some of a suite's tasks.

    python bench/plus_records.py RUN_DIR [RUN_DIR ...] --out bench/results/plus_expert.jsonl \
        [--git-commit SHA]

A suite whose scenes do not fit one device call (libero_object: one scene per task) runs as several
`eval.py --tasks A-B --episodes-per-cell 7*(B-A+1)` calls; perturbations are keyed by (seed, task,
episode index), so the pooled cells are the cells a single run over all tasks gives. Each output line is
one (suite, axis, level) cell with the pooled episodes and success rate; a task present in two runs of
one cell is an error (it would count twice). Prints eval.py's two tables (mjx_tasks.eval.tables) of the pool.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mjx_tasks.eval import grid, tables  # noqa: E402


def load_cells(run_dirs: list[Path]) -> list[dict]:
    """The finished cells of each run directory (every process's record file of a multi-process run)."""
    cells = []
    for d in run_dirs:
        store = grid.ResultStore(d)
        if not store.record_files():
            raise FileNotFoundError(f"{d / 'cells.jsonl'} not found: is {d} a runs/<name> directory of eval.py?")
        config = json.loads((d / "config.json").read_text()) if (d / "config.json").exists() else {}
        for rec in store.finished().values():
            cells.append({**rec, "command": config.get("command")})
    return cells


def pool(cells: list[dict]) -> dict[str, dict]:
    """Cells with the same id merged: per-task counts joined (disjoint tasks only), totals summed."""
    out: dict[str, dict] = {}
    for c in cells:
        p = out.setdefault(c["cell"], {"cell": c["cell"], "suite": c["suite"], "axis": c["axis"], "level": c["level"],
                                       "policy": c["policy"], "per_task": {}, "commands": [], "wall_s": 0.0,
                                       "device": c["device"], "date": c["date"]})
        overlap = set(p["per_task"]) & set(c["per_task"])
        if overlap:
            raise ValueError(f"cell {c['cell']}: tasks {sorted(overlap, key=int)} appear in two runs")
        if c["policy"] != p["policy"] or c["device"] != p["device"]:
            raise ValueError(f"cell {c['cell']}: runs disagree on policy or device "
                             f"({p['policy']}/{p['device']} vs {c['policy']}/{c['device']})")
        p["per_task"].update(c["per_task"])
        p["wall_s"] += c["wall_s"]
        if c["command"] and c["command"] not in p["commands"]:
            p["commands"].append(c["command"])
    for p in out.values():
        p["episodes"] = sum(n for n, _ in p["per_task"].values())  # per_task: [episodes, successes]
        p["successes"] = sum(s for _, s in p["per_task"].values())
        p["success_rate"] = p["successes"] / p["episodes"] if p["episodes"] else 0.0
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--out", default=None)
    p.add_argument("--git-commit", default=None, help="the commit that ran (the device copy's .git may be stale)")
    a = p.parse_args(argv)
    pooled = pool(load_cells(a.runs))
    records = list(pooled.values())
    print(tables.markdown(tables.per_suite(records)))
    print(tables.markdown(tables.per_axis(records)))
    if a.out:
        with open(a.out, "a") as f:
            for p_ in sorted(pooled.values(), key=lambda r: r["cell"]):
                rec = {k: p_[k] for k in ("cell", "suite", "axis", "level", "episodes", "successes", "success_rate",
                                          "policy", "per_task", "device", "date", "wall_s", "commands")}
                if a.git_commit:
                    rec["git_commit"] = a.git_commit
                f.write(json.dumps(rec) + "\n")
        print(f"{len(pooled)} cells appended to {a.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
