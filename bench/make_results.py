"""Write bench/RESULTS.md from the records in bench/results/*.jsonl, so that no prose number drifts from
the record it came from.

    python bench/make_results.py            # rewrite bench/RESULTS.md and the README's substrate table
    python bench/make_results.py --check    # exit 1 if either is not what the records give

Every table row names its record as `file:line` (a link into bench/results/), and carries the device, date
and commit the record holds. Each record file gets one table; the columns shown per file are listed in
TABLES (the first columns that identify a row, then the measured ones). A file without an entry gets a
table of the fields every one of its records has.

Two comparison sections come first, joined from the records and the paper's numbers (bench/paper.py):
- Latency vs the paper: one row per (substrate, scale) of the paper's table or of latency.jsonl; the
  paper's ms, then per device our fastest record of the paper's protocol (full model, i.e. not the
  `prefix` records; bf16; batch 1), with the impl/layout (and tag) that gave it. "-": not measured.
- Substrates at `sim` scale: one row per (substrate, scale, data) of policy_success.jsonl. A suite cell pools
  the row's records of that suite (e.g. seeds), episode-weighted, with the binomial SE sqrt(p(1-p)/n).
  LIBERO-Plus convention: a record whose `suite` is "plus:<suite>" is the LIBERO-Plus grid of <suite>
  (`train.py record-success --suite plus:libero_spatial ...`); a record with an `axis` field is one cell
  of that grid (counted as "plus:<suite>"; a row may not hold both kinds for one suite). "LIBERO-Plus
  pooled" is episode-weighted over all of a row's plus:* records, as the paper pools. suite "libero-plus"
  (the reference protocol's task list, already pooled) is a column of its own. Latency: the fastest
  paper-protocol record at the same (substrate, scale), on the success records' device where there is one.
"""
from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

_ROOT = str(Path(__file__).resolve().parents[1])
if _ROOT not in sys.path:                  # bench.paper, whether run as a script or loaded by path (tests)
    sys.path.insert(0, _ROOT)

from bench import contrasts, paper  # noqa: E402
from bench.contrasts import binomial_se, pool  # noqa: E402

RESULTS_DIR = Path(__file__).resolve().parent / "results"
OUT_PATH = Path(__file__).resolve().parent / "RESULTS.md"
README_PATH = Path(__file__).resolve().parents[1] / "README.md"
# The README's substrate table sits between these lines and is rewritten from the records with RESULTS.md.
README_BEGIN = "<!-- substrates: written by bench/make_results.py from the records; do not edit -->"
README_END = "<!-- /substrates -->"
COMPARISON_DATA = "expert:libero_spatial,expert:libero_object"   # issue 24's training data (docs/training.md)
PROVENANCE = ("device", "date", "git_commit")


@dataclass(frozen=True)
class Table:
    title: str
    what: str                    # one line: what the records measure and how to make more
    columns: tuple[str, ...]     # shown in this order; a record lacking one shows "-"


TABLES: dict[str, Table] = {
    "solver_iterations.jsonl": Table(
        "Solver iterations per substep (CPU MuJoCo, the expert's episodes)",
        "`python -m mjx_tasks.fidelity.solver_iterations` (one line per episode, then a `summary`; over_cap: share of "
        "substeps needing more than the cap; per_cap: replays under the cap whose success agreed, median end error)",
        ("kind", "suite", "task", "substeps", "niter_mean", "niter_p99", "niter_max", "expected_batch_max", "over_cap",
         "per_cap")),
    "policy_success.jsonl": Table(
        "Learned policies: success", "`train.py record-success` after `eval.py --policy ckpt:...`",
        ("substrate", "scale", "suite", "episodes", "success_rate", "train_minutes")),
    "train.jsonl": Table(
        "Training throughput", "`train.py --record` (steady state of a run) and `train.py bench`",
        ("kind", "substrate", "scale", "stage", "batch", "vocab_size", "samples_per_s", "mfu", "step_ms", "fits")),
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
    "train_trace.jsonl": Table(
        "Training step trace", "`bench/train_trace.py`",
        ("substrate", "scale", "batch", "wall_ms_mean", "device_busy_ms_per_step", "kernels_per_step")),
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


Rows = list[tuple[int, dict]]
Key = tuple[str, str]                      # (substrate, scale)
SUITE_ORDER = ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90")


def link(name: str, first: int, last: int | None = None) -> str:
    """A link to a record line (or a run of lines) in bench/results/."""
    if last is None or last == first:
        return f"[{name}:{first}](results/{name}#L{first})"
    return f"[{name}:{first}-{last}](results/{name}#L{first}-L{last})"


def line_runs(numbers: list[int]) -> list[tuple[int, int]]:
    """[1, 2, 3, 7] -> [(1, 3), (7, 7)]: a row built from many records links each run of lines once."""
    runs: list[tuple[int, int]] = []
    for n in sorted(set(numbers)):
        if runs and n == runs[-1][1] + 1:
            runs[-1] = (runs[-1][0], n)
        else:
            runs.append((n, n))
    return runs


def row_order(key: tuple[str, ...]) -> tuple:
    substrate = key[0]
    rank = paper.SUBSTRATES.index(substrate) if substrate in paper.SUBSTRATES else len(paper.SUBSTRATES)
    return rank, *key


def markdown_table(header: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header),
            *("| " + " | ".join(r) + " |" for r in rows)]


# ----------------------------------------------------------------------------- latency vs the paper

def is_paper_protocol(record: dict) -> bool:
    """The paper's latency protocol: the full model (not the V+L `prefix` records), bf16, batch 1."""
    full = record.get("substrate") not in (None, "prefix") and "prefix_tokens" not in record
    return (full and record.get("dtype") in ("bf16", "bfloat16") and record.get("batch", 1) == 1
            and isinstance(record.get("mean_ms"), (int, float)))


def layout_label(record: dict) -> str:
    """impl/layout, e.g. 'jax/fused'; older records name the layout only by `fused`. A tag that says more
    than the layout (e.g. XLA flags tried) is appended."""
    layout = record.get("layout") or ("fused" if record.get("fused") else "unfused")
    label = f"{record.get('impl', '?')}/{layout}"
    tag = record.get("tag")
    return f"{label}, tag {tag}" if tag and tag != layout else label


def best_latency(rows: Rows) -> dict[Key, dict[str, tuple[int, dict]]]:
    """(substrate, scale) -> device -> the fastest paper-protocol record (line, record)."""
    best: dict[Key, dict[str, tuple[int, dict]]] = {}
    for number, r in rows:
        if not is_paper_protocol(r):
            continue
        per_device = best.setdefault((str(r["substrate"]), str(r.get("scale", "-"))), {})
        device = str(r.get("device", "-"))
        if device not in per_device or r["mean_ms"] < per_device[device][1]["mean_ms"]:
            per_device[device] = (number, r)
    return best


def latency_cell(name: str, entry: tuple[int, dict] | None, with_layout: bool = True) -> str:
    if entry is None:
        return "-"
    number, r = entry
    what = f" {layout_label(r)}" if with_layout else ""
    return f"{r['mean_ms']:.2f}{what} ({link(name, number)})"


def render_latency_vs_paper(rows: Rows, name: str = "latency.jsonl") -> str:
    best = best_latency(rows)
    devices = sorted({d for per_device in best.values() for d in per_device})
    keys = list(paper.CELLS) + sorted((k for k in best if k not in paper.CELLS), key=row_order)
    header = ["paper cell", "substrate", "scale", "paper LIBERO-Plus %", f"paper ms ({paper.HARDWARE})",
              *(f"ours ms, {d}" for d in devices or ["-"])]
    table = []
    for key in keys:
        cell = paper.CELLS.get(key)
        ours = [latency_cell(name, best.get(key, {}).get(d)) for d in devices] or ["-"]
        table.append([cell.label if cell else "-", key[0], key[1],
                      f"{cell.plus_pct:.1f}" if cell else "-", paper.latency_text(cell) if cell else "-", *ours])
    lines = ["## Latency vs the paper", "",
             f"Per 8-step action chunk. Paper: {paper.HARDWARE} (`bench/paper.py`, from the project's PAPER.md). "
             f"Ours: per device, the fastest record in [`{name}`](results/{name}) of the full model (not the "
             "`prefix` records) at bf16, batch 1, with the impl/layout that gave it; `-`: not measured. "
             "The GPUs differ: compare orderings and ratios, not milliseconds.", ""]
    return "\n".join(lines + markdown_table(header, table)) + "\n"


# ----------------------------------------------------------------------------- substrates at sim scale

def success_cell(records: list[dict]) -> str:
    if not records:
        return "-"
    p, n = pool(records)
    return f"{100 * p:.1f} ± {100 * binomial_se(p, n):.2f} ({n})"


def suite_of(record: dict) -> str:
    """The column a success record belongs to: a LIBERO-Plus cell record (with `axis`) joins its grid."""
    suite = str(record.get("suite", "-"))
    return f"plus:{suite}" if "axis" in record and not suite.startswith("plus:") else suite


def suite_order(suite: str) -> tuple:
    plus = suite.startswith("plus:")
    base = suite[len("plus:"):] if plus else suite
    return (plus or suite == "libero-plus", suite == "libero-plus",
            SUITE_ORDER.index(base) if base in SUITE_ORDER else len(SUITE_ORDER), base)


SuccessKey = tuple[str, str, str]           # (substrate, scale, training data [+ backbone])


def record_seed(record: dict) -> int | None:
    """The training seed of a success record: its `seed`, else the `--seed` of its train command (records
    before 2026-12-25 lack the field), else train.py's default 0; None without a train command."""
    if isinstance(record.get("seed"), int):
        return record["seed"]
    words = str(record.get("train_command") or "").split()
    if not words:
        return None
    return int(words[words.index("--seed") + 1]) if "--seed" in words[:-1] else 0


def seeds_cell(records: list[dict]) -> str:
    seeds = sorted({s for s in map(record_seed, records) if s is not None})
    return ", ".join(map(str, seeds)) if seeds else "-"


def training_setting(record: dict) -> str:
    """A record's training data, and the backbone it started from if any (`train.py --backbone`): policies
    of different settings are different rows, never pooled."""
    data, bb = str(record.get("data", "-")), record.get("backbone")
    if not bb:
        return data
    if not isinstance(bb, dict):
        return f"{data}; backbone {bb}"
    return f"{data}; backbone {bb.get('substrate', '?')} on {bb.get('data', '?')}, step {bb.get('step', '?')}"


def group_success(rows: Rows, name: str) -> dict[SuccessKey, list[tuple[int, dict]]]:
    """(substrate, scale, data) -> its usable records (a success rate over some episodes). Policies trained on
    different data are different rows: pooling them would mix two experiments."""
    groups: dict[SuccessKey, list[tuple[int, dict]]] = {}
    for number, r in rows:
        if isinstance(r.get("success_rate"), (int, float)) and isinstance(r.get("episodes"), int) and r["episodes"]:
            key = (str(r.get("substrate")), str(r.get("scale")), training_setting(r))
            groups.setdefault(key, []).append((number, r))
    for key, recs in groups.items():       # a grid given both as one summary and as cells would count twice
        summaries = {r["suite"] for _, r in recs if "axis" not in r and str(r.get("suite", "")).startswith("plus:")}
        cells = {suite_of(r) for _, r in recs if "axis" in r}
        if summaries & cells:
            raise SystemExit(f"{name}: {' '.join(key)}: {sorted(summaries & cells)} given both as a grid record "
                             "and as axis records (it would count twice)")
    return groups


def joined_latency(best: dict[Key, dict[str, tuple[int, dict]]], key: Key, devices: list[str]
                   ) -> tuple[str, tuple[int, dict]] | None:
    """The latency record beside a success row: on the success records' device if measured there,
    else the fastest on any device (the cell then names that device)."""
    per_device = best.get(key, {})
    for d in devices:
        if d in per_device:
            return d, per_device[d]
    if not per_device:
        return None
    d = min(per_device, key=lambda x: per_device[x][1]["mean_ms"])
    return d, per_device[d]


def render_substrates(rows: Rows | None, latency_rows: Rows, name: str = "policy_success.jsonl",
                      latency_name: str = "latency.jsonl") -> str:
    title = "## Substrates at `sim` scale"
    if rows is None:
        return (f"{title}\n\nNo `{name}` yet: `train.py record-success` writes it after `eval.py --policy ckpt:...` "
                "([docs/training.md](../docs/training.md) has the route).\n")
    groups = group_success(rows, name)
    suites = sorted({suite_of(r) for recs in groups.values() for _, r in recs}, key=suite_order)
    has_plus = any(s.startswith("plus:") for s in suites)
    best = best_latency(latency_rows)
    header = ["substrate", "scale", "data", *(f"{s} %" for s in suites), *(["LIBERO-Plus pooled %"] if has_plus else []),
              "latency ms", "train min", "train steps", "seeds", "paper LIBERO-Plus % (l/l/l)", "records"]
    table = []
    for key in sorted(groups, key=row_order):
        recs = [r for _, r in groups[key]]
        cells = [success_cell([r for r in recs if suite_of(r) == s]) for s in suites]
        if has_plus:
            cells.append(success_cell([r for r in recs if suite_of(r).startswith("plus:")]))
        devices = [d for d, _ in Counter(str(r.get("device")) for r in recs).most_common()]
        lat = joined_latency(best, key[:2], devices)
        lat_text = "-" if lat is None else latency_cell(latency_name, lat[1], with_layout=False) + (
            "" if lat[0] in devices else f" on {lat[0]}")
        minutes = sorted({format_value(r.get("train_minutes")) for r in recs})
        # the budget the comparison matches is the step count (docs/training.md), so it is shown beside the time
        steps = sorted({format_value(r.get("train_steps")) for r in recs})
        anchor = paper.plus_at_anchor(key[0])
        links = ", ".join(link(name, a, b) for a, b in line_runs([n for n, _ in groups[key]]))
        table.append([*key, *cells, lat_text, ", ".join(minutes), ", ".join(steps), seeds_cell(recs),
                      "-" if anchor is None else f"{anchor:.1f}", links])
    lines = [title, "",
             f"Ours from [`{name}`](results/{name}) at the row's scale (`sim`: effvla_jax/scales.py); the paper's "
             f"column is its V = L = A = l model ({paper.HARDWARE}, bench/paper.py): compare orderings, not levels. "
             "One row per (substrate, scale, training data); cells: success % ± binomial SE sqrt(p(1-p)/n) in points "
             "(episodes), episode-weighted over the row's records of that suite (of every seed listed: the SE is then the pooled "
             "episodes', not the spread between seeds). `plus:<suite>`: the LIBERO-Plus grid of that suite; pooled: over all of them. "
             f"Latency: fastest bf16 batch-1 full-model record in [`{latency_name}`](results/{latency_name}) at the "
             "same (substrate, scale), on the success records' device unless named.", ""]
    if not table:
        lines.append(f"No usable records in `{name}` (none with a success rate over some episodes).")
        return "\n".join(lines) + "\n"
    return "\n".join(lines + markdown_table(header, table)) + "\n"



# ----------------------------------------------------------------------------- the README's substrate table

def short_cell(records: list[dict]) -> str:
    """'86.0 ± 1.6': a pooled success cell without the episode count (the README's compact form)."""
    if not records:
        return "-"
    p, n = pool(records)
    return f"{100 * p:.1f} ± {100 * binomial_se(p, n):.1f}"


def render_readme_substrates(rows: Rows | None, latency_rows: Rows, name: str = "policy_success.jsonl") -> str:
    """The substrate comparison as the README shows it: one row per substrate trained at `sim` on
    COMPARISON_DATA, in the paper's order, beside the paper's l/l/l numbers (RESULTS.md has every row)."""
    groups = {k: v for k, v in group_success(rows or [], name).items() if k[1] == "sim" and k[2] == COMPARISON_DATA}
    best = best_latency(latency_rows)
    # the reference protocol's column (eval.py --protocol libero-plus, pooled by task count) once a row has one
    has_ref = any(suite_of(r) == "libero-plus" for recs in groups.values() for _, r in recs)
    # and a seeds column once a row pools more than one seed
    has_seeds = any("," in seeds_cell([r for _, r in recs]) for recs in groups.values())
    # one LIBERO-Plus column per suite's grid: a pool over whichever grids a row has would set a row with
    # libero_object's grid (easier) beside one without it
    plus_suites = sorted({suite_of(r) for recs in groups.values() for _, r in recs
                          if suite_of(r).startswith("plus:")}, key=suite_order) or ["plus:libero_spatial"]
    header = ["substrate (`sim`)", "libero_spatial %", "libero_object %",
              *(f"LIBERO-Plus {s[len('plus:'):].removeprefix('libero_')} %" for s in plus_suites),
              *(["LIBERO-Plus ref. protocol %"] if has_ref else []), "steps", *(["seeds"] if has_seeds else []),
              "ms / chunk",
              "paper: LIBERO-Plus % / ms (l/l/l)"]
    table = []
    for key in sorted(groups, key=row_order):
        recs = [r for _, r in groups[key]]
        ref = [r for r in recs if suite_of(r) == "libero-plus"]
        ref_suites = sorted({s.removeprefix("libero_") for r in ref for s in r.get("ref_suites") or ()})
        lat = min((r["mean_ms"] for _, r in best.get(key[:2], {}).values()), default=None)
        cell = paper.CELLS.get((key[0], "l/l/l"))
        table.append([key[0], short_cell([r for r in recs if suite_of(r) == "libero_spatial"]),
                      short_cell([r for r in recs if suite_of(r) == "libero_object"]),
                      *(short_cell([r for r in recs if suite_of(r) == s]) for s in plus_suites),
                      *([short_cell(ref) + (f" ({', '.join(ref_suites)})" if ref_suites else "")] if has_ref else []),
                      ", ".join(sorted({format_value(r.get("train_steps")) for r in recs})),
                      *([seeds_cell(recs)] if has_seeds else []),
                      "-" if lat is None else f"{lat:.2f}",
                      "-" if cell is None else f"{cell.plus_pct:.1f} / {paper.latency_text(cell)}"])
    if not table:
        return f"No substrate trained on `{COMPARISON_DATA}` at `sim` in `{name}` yet."
    return "\n".join(markdown_table(header, table))


def render_contrasts(rows: Rows | None, name: str = "policy_success.jsonl") -> str:
    """The paper's substrate contrasts (bench/contrasts.py) on the substrates trained at `sim` on
    COMPARISON_DATA: one table per setting (from scratch, and each trained backbone they started from)."""
    groups = group_success(rows or [], name)
    settings = sorted({k[2] for k in groups if k[1] == "sim" and k[2].split(";")[0] == COMPARISON_DATA}) \
        or [COMPARISON_DATA]
    return "\n".join(contrast_section(groups, setting) for setting in settings)


def contrast_section(groups: dict, setting: str) -> str:
    split: dict[str, contrasts.Split] = {}
    for key, recs in groups.items():
        if key[1] != "sim" or key[2] != setting:
            continue
        row = split.setdefault(key[0], {"plus": {}, "libero": {}, "steps": set(),
                                        "backbone": all(r.get("backbone") for _, r in recs)})
        for _, r in recs:
            suite = suite_of(r)
            if suite != "libero-plus":
                row["plus" if suite.startswith("plus:") else "libero"].setdefault(suite, []).append(r)
            if isinstance(r.get("train_steps"), int):
                row["steps"].add(r["train_steps"])
    title = "## The paper's contrasts at `sim`" + ("" if setting == COMPARISON_DATA else
                                                    f" ({setting.split('; ', 1)[1]})")
    return "\n".join([
        title, "",
        f"Each pair the paper compares, on the substrates of the table above trained on `{setting}`: "
        "our difference a - b in points ± its SE (the two binomial SEs in quadrature) on the LIBERO-Plus grids "
        "both have, else on the unperturbed suites both have; the paper's difference at l/l/l (bench/paper.py). "
        "Reading: `holds` / `reversed` where both differences exceed 2 SE (the paper's SE taken as "
        f"{contrasts.PAPER_SE} points per cell, PAPER.md), `not seen` where only the paper's does, `both within "
        "noise` where neither does (seeds decide those); `unequal steps` where the two were not trained for the "
        "same number of steps, so the row does not yet compare at the same budget; `VLM-init from an untrained "
        "LM` where a VLM-init head copied layers of a backbone that had learned nothing (no `train.py "
        "--backbone`), so the pair tests initialisation scale, not the VLM's knowledge (bench/contrasts.py).", "",
        *contrasts.render(split)]) + "\n"


def update_readme(readme: str, table: str) -> str:
    """The README text with its generated substrate block replaced by `table`."""
    if readme.count(README_BEGIN) != 1 or readme.count(README_END) != 1:
        raise SystemExit(f"make_results: README.md needs exactly one {README_BEGIN!r} and one {README_END!r} line")
    head, rest = readme.split(README_BEGIN + "\n", 1)
    _, tail = rest.split(README_END, 1)
    return f"{head}{README_BEGIN}\n{table}\n{README_END}{tail}"


def render_readme(results_dir: Path = RESULTS_DIR, readme_path: Path = README_PATH) -> str:
    """README.md as the records give it (only the generated block changes)."""
    rows = {n: read_records(results_dir / n) for n in ("policy_success.jsonl", "latency.jsonl")
            if (results_dir / n).exists()}
    table = render_readme_substrates(rows.get("policy_success.jsonl"), rows.get("latency.jsonl", []))
    return update_readme(readme_path.read_text(), table)


# ----------------------------------------------------------------------------- the whole file

def render(results_dir: Path = RESULTS_DIR) -> str:
    """The whole RESULTS.md: the two comparison sections, then the known record files (in TABLES
    order), then any others by name."""
    files = sorted(results_dir.glob("*.jsonl"), key=lambda p: p.name)
    known = [results_dir / n for n in TABLES if (results_dir / n).exists()]
    order = known + [p for p in files if p.name not in TABLES]
    records = {path.name: read_records(path) for path in order}
    parts = ["# Results", "",
             "Generated by `python bench/make_results.py` from `bench/results/*.jsonl`; do not edit by hand.",
             "Every row links to its record, which holds the full command.", "",
             render_latency_vs_paper(records.get("latency.jsonl", [])),
             render_substrates(records.get("policy_success.jsonl"), records.get("latency.jsonl", [])),
             render_contrasts(records.get("policy_success.jsonl"))]
    for name, rows in records.items():
        if rows:
            parts.append(render_table(name, rows))
    return "\n".join(parts)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--check", action="store_true", help="exit 1 if RESULTS.md differs from the records")
    p.add_argument("--results", type=Path, default=RESULTS_DIR, help="folder of *.jsonl records")
    p.add_argument("--out", type=Path, default=OUT_PATH)
    p.add_argument("--readme", type=Path, default=README_PATH, help="the README whose substrate table is rewritten")
    a = p.parse_args(argv)
    if not a.results.is_dir():
        print(f"make_results: no folder {a.results}", file=sys.stderr)
        return 2
    text = render(a.results)
    readme = render_readme(a.results, a.readme)
    if a.check:
        stale = [p for p, t in ((a.out, text), (a.readme, readme)) if not p.exists() or p.read_text() != t]
        for path in stale:
            print(f"{path} is out of date: run python bench/make_results.py", file=sys.stderr)
        return 1 if stale else 0
    a.out.write_text(text)
    a.readme.write_text(readme)
    print(f"wrote {a.out} ({text.count(chr(10))} lines) and the substrate table of {a.readme}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
