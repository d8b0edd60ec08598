"""Write bench/RESULTS.md from the records in bench/results/*.jsonl, so that no prose number drifts from
the record it came from.

    python bench/make_results.py            # rewrite bench/RESULTS.md
    python bench/make_results.py --check    # exit 1 if bench/RESULTS.md is not what the records give

Every table row names its record as `file:line` (a link into bench/results/), and carries the device, date
and commit the record holds. Each record file gets one table; the columns shown per file are listed in
TABLES (the first columns that identify a row, then the measured ones). A file without an entry gets a
table of the fields every one of its records has.
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

RESULTS_DIR = Path(__file__).resolve().parent / "results"
OUT_PATH = Path(__file__).resolve().parent / "RESULTS.md"
PROVENANCE = ("device", "date", "git_commit")


@dataclass(frozen=True)
class Table:
    title: str
    what: str                    # one line: what the records measure and how to make more
    columns: tuple[str, ...]     # shown in this order; a record lacking one shows "-"


TABLES: dict[str, Table] = {
    "policy_success.jsonl": Table(
        "Learned policies: success", "`train.py record-success` after `eval.py --policy ckpt:...`",
        ("substrate", "scale", "suite", "episodes", "success_rate", "train_minutes")),
    "train.jsonl": Table(
        "Training throughput", "`train.py --record` (steady state of a run) and `train.py bench`",
        ("kind", "substrate", "scale", "stage", "batch", "samples_per_s", "mfu", "step_ms", "fits")),
    "expert.jsonl": Table(
        "Scripted expert, LIBERO (MJX-warp, GPU)", "`eval.py --grid libero --policy expert --record ...`",
        ("suite", "task", "episodes", "success_rate")),
    "plus_expert.jsonl": Table(
        "Scripted expert, LIBERO-Plus cells", "`eval.py --policy expert --axes all` (+ bench/plus_records.py)",
        ("suite", "axis", "level", "episodes", "success_rate")),
    "eval_grid.jsonl": Table(
        "Evaluation grids: wall time", "`eval.py --bench-record ...`",
        ("policy", "suites", "axes", "episodes", "success_rate", "compile_s", "rollout_s", "env_steps_per_s")),
    "env_throughput.jsonl": Table(
        "Batched env throughput", "`bench/env_throughput.py`",
        ("suite", "worlds", "mode", "cameras", "resolution", "render_every", "env_steps_per_s")),
    "env_profile.jsonl": Table(
        "Env step profile", "`bench/env_profile.py`",
        ("part", "worlds", "env_steps_per_s", "ms_per_control_step", "contacts_per_world")),
    "warp_trace.jsonl": Table(
        "One MuJoCo-Warp substep", "`bench/warp_trace.py`",
        ("variant", "worlds", "ms_per_substep", "env_steps_per_s", "contacts_per_world")),
    "latency.jsonl": Table(
        "Model latency per chunk", "`eval.py latency` / `bench/latency_variants.py`",
        ("substrate", "scale", "dtype", "impl", "batch", "mean_ms", "std_ms", "params")),
    "latency_trace.jsonl": Table(
        "Latency trace", "`bench/latency_trace.py`",
        ("substrate", "scale", "layout", "wall_ms_mean", "device_busy_ms_per_call", "host_to_first_kernel_ms")),
    "expert_cpu.jsonl": Table(
        "Scripted expert on CPU MuJoCo", "`python -m mjx_tasks.expert.cpu --record ...`",
        ("suite", "task", "first_init", "episodes", "success_rate")),
    "fidelity.jsonl": Table(
        "Fidelity: MJX recordings replayed in the reference env", "`eval.py fidelity record` / `replay`",
        ("suite", "task", "init_index", "source", "success_agree", "obj_err_end_median_m", "obj_err_end_m")),
    "fidelity_cg_replay.jsonl": Table(
        "Fidelity replays with the CG solver", "`eval.py fidelity replay` (CG)",
        ("suite", "task", "init_index", "success_agree", "obj_err_end_median_m")),
}


def read_records(path: Path) -> list[tuple[int, dict]]:
    """(line number, record) for every non-empty line; a line that is not a JSON object is an error."""
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as e:
            raise SystemExit(f"{path.name}:{number}: not JSON ({e.msg})") from None
        if not isinstance(record, dict):
            raise SystemExit(f"{path.name}:{number}: a record must be a JSON object")
        rows.append((number, record))
    return rows


def format_value(value) -> str:
    """Short, stable text for a table cell: 4 significant digits for floats, lists joined by commas."""
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, (list, tuple)):
        return ",".join(format_value(v) for v in value)
    if isinstance(value, dict):
        return json.dumps(value, sort_keys=True)
    return str(value).replace("|", "\\|").replace("\n", " ")


def default_columns(records: list[dict]) -> tuple[str, ...]:
    common = set(records[0]).intersection(*records[1:]) if records else set()
    keep = [k for k in records[0] if k in common and k not in PROVENANCE and k != "command"] if records else []
    return tuple(keep[:8])


def render_table(name: str, rows: list[tuple[int, dict]]) -> str:
    spec = TABLES.get(name) or Table(name, "", default_columns([r for _, r in rows]))
    header = [*spec.columns, "device", "date", "commit", "record"]
    lines = [f"## {spec.title}", ""]
    if spec.what:
        lines += [f"{len(rows)} records in [`{name}`](results/{name}), from {spec.what}.", ""]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for number, record in rows:
        cells = [format_value(record.get(c)) for c in spec.columns]
        cells += [format_value(record.get("device")), format_value(record.get("date")),
                  format_value(record.get("git_commit")), f"[{name}:{number}](results/{name}#L{number})"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def render(results_dir: Path = RESULTS_DIR) -> str:
    """The whole RESULTS.md: the known record files first (in TABLES order), then any others by name."""
    files = sorted(results_dir.glob("*.jsonl"), key=lambda p: p.name)
    known = [results_dir / n for n in TABLES if (results_dir / n).exists()]
    order = known + [p for p in files if p.name not in TABLES]
    parts = ["# Results", "",
             "Generated by `python bench/make_results.py` from `bench/results/*.jsonl`; do not edit by hand.",
             "Every row links to its record, which holds the full command.", ""]
    for path in order:
        rows = read_records(path)
        if rows:
            parts.append(render_table(path.name, rows))
    return "\n".join(parts)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--check", action="store_true", help="exit 1 if RESULTS.md differs from the records")
    p.add_argument("--results", type=Path, default=RESULTS_DIR, help="folder of *.jsonl records")
    p.add_argument("--out", type=Path, default=OUT_PATH)
    a = p.parse_args(argv)
    if not a.results.is_dir():
        print(f"make_results: no folder {a.results}", file=sys.stderr)
        return 2
    text = render(a.results)
    if a.check:
        if not a.out.exists() or a.out.read_text() != text:
            print(f"{a.out} is out of date: run python bench/make_results.py", file=sys.stderr)
            return 1
        return 0
    a.out.write_text(text)
    print(f"wrote {a.out} ({text.count(chr(10))} lines)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
