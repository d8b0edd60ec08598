"""File what a GPU window brought back into bench/results, the same way every time.

    python bench/ingest_window.py /work/.device/6 [--dry-run] [--results bench/results]

A window's `poll` returns the record files and chain.log loose and everything in `results.tar.gz`
(bench/train_window.sh); later polls repeat earlier files. This reads both (the archive wins where a file
is in both, being the later copy of the whole results directory) and
- appends to bench/results/NAME.jsonl the records of the window's NAME.jsonl that it does not hold yet
  (so ingesting a directory twice, or two polls of one window, adds each record once);
- names each eval summary (`eval_*.json`, `plus_*.json`, `refplus_*.json`) by the policy_success record
  that points at its run (`eval_run`): evals/SUBSTRATE_SCALE[_DATA]_SUITE_DATE.json, and its
  `_axis_DATE.csv` / `_tables_DATE.md` beside it; a summary no record points at (the expert's) keeps its stem;
- gzips each run's training log to train_logs/RUN_DATA_DATE.jsonl.gz and the chain log to
  train_logs/chain_SUBSTRATES_DATE.log.
A seed other than 0 adds `seedN` after DATA. DATA is the training data's suites without the `libero_` prefix (`so` for spatial + object in evals,
`spatial_object` in train_logs, as the files before this script were named). A target that exists with other
content stops the script in one line before anything is written (a log that only grew, as chain.log does from
poll to poll, is kept at its longer copy). Then `python bench/make_results.py`.
"""
from __future__ import annotations

import argparse
import gzip
import json
import sys
import tarfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SKIPPED = ("gpu_monitor.csv", "host.txt", "unpack.log")     # diagnostics of the machine, read there and then


def window_files(src: Path) -> dict[str, bytes]:
    """name -> bytes of everything the window returned: loose files, then results.tar.gz's over them."""
    files = {p.name: p.read_bytes() for p in sorted(src.iterdir()) if p.is_file() and p.name != "results.tar.gz"}
    archive = src / "results.tar.gz"
    if archive.exists():
        with tarfile.open(archive, "r:gz") as tar:
            for m in tar.getmembers():
                if m.isfile() and "/" not in m.name.removeprefix("./"):
                    files[m.name.removeprefix("./")] = tar.extractfile(m).read()
    return files


def jsonl(data: bytes) -> list[dict]:
    return [json.loads(line) for line in data.decode().splitlines() if line.strip()]


def suites_of(data: str | None) -> list[str]:
    """'expert:libero_spatial,expert:libero_object' -> ['spatial', 'object']."""
    names = [s.split(":")[1] if s.startswith("expert:") else Path(s).name for s in (data or "").split(",") if s]
    return [n.split(":")[0].removeprefix("libero_") for n in names]


def eval_name(rec: dict) -> str:
    suites = suites_of(rec.get("data"))
    tag = "".join(s[0] for s in suites) if len(suites) > 1 else ""
    seed = f"seed{rec['seed']}" if rec.get("seed") not in (None, 0) else ""    # seed 0 as the names before seeds
    parts = [rec["substrate"], str(rec["scale"]).replace("/", ""), tag, seed, str(rec["suite"]).replace(":", "_")]
    return "_".join(p for p in parts if p)


def plan(files: dict[str, bytes], results: Path, today: str
         ) -> tuple[dict[Path, bytes], dict[str, list[dict]], set[str]]:
    """(new files: target -> bytes, records to append: jsonl name -> new records, the names it filed)."""
    success = jsonl(files.get("policy_success.jsonl", b""))
    date = next((r["date"] for r in success if r.get("date")), today)
    by_run = {r.get("eval_run"): r for r in success if r.get("eval_run")}
    by_ckpt_run = {Path(str(r.get("ckpt", ""))).parent.name: r for r in success if r.get("ckpt")}
    writes: dict[Path, bytes] = {}
    appends: dict[str, list[dict]] = {}
    summaries = {}
    filed = {"chain.log"}
    for name, data in files.items():
        if name.endswith(".jsonl") and not name.startswith("train_log_"):
            filed.add(name)
            have = jsonl((results / name).read_bytes()) if (results / name).exists() else []
            new = [r for r in jsonl(data) if r not in have]
            if new:
                appends[name] = new
        elif name.endswith(".json") and name.split("_")[0] in ("eval", "plus", "refplus"):
            summary = json.loads(data)
            rec = by_run.get(summary.get("run_dir"))
            base = eval_name(rec) if rec else Path(name).stem
            summaries[Path(name).stem] = base
            writes[results / "evals" / f"{base}_{date}.json"] = data
            filed.add(name)
    for name, data in files.items():
        for kind, ext in (("axis", ".csv"), ("tables", ".md")):
            suffix = f"_{kind}{ext}"
            if name.endswith(suffix) and name[:-len(suffix)] in summaries:
                writes[results / "evals" / f"{summaries[name[:-len(suffix)]]}_{kind}_{date}{ext}"] = data
                filed.add(name)
        if name.startswith("train_log_") and name.endswith(".jsonl"):
            run = name[len("train_log_"):-len(".jsonl")]
            rec = by_ckpt_run.get(run)
            data_tag = "_".join(suites_of(rec.get("data"))) if rec else ""
            seed = f"seed{rec['seed']}" if rec and rec.get("seed") not in (None, 0) else ""
            stem = "_".join(p for p in (run, data_tag, seed, date) if p)
            writes[results / "train_logs" / f"{stem}.jsonl.gz"] = gzip.compress(data, compresslevel=9, mtime=0)
            filed.add(name)
    chain = files.get("chain.log")
    # an earlier poll's chain.log (before any record named the substrate) is the start of one already filed
    if chain is not None and not any(q.read_bytes().startswith(chain) for q in (results / "train_logs").glob("chain_*.log")):
        subs = "+".join(sorted({r["substrate"] for r in success}))
        writes[results / "train_logs" / f"chain_{subs + '_' if subs else ''}{date}.log"] = chain
    return writes, appends, filed


def same_gzip(a: bytes, b: bytes) -> bool:
    try:
        return gzip.decompress(a) == gzip.decompress(b)
    except OSError:
        return False


def main(argv: list[str] | None = None) -> tuple[dict[Path, bytes], dict[str, list[dict]]]:
    p = argparse.ArgumentParser(prog="bench/ingest_window.py", description=__doc__.split("\n\n")[0])
    p.add_argument("src", help="a directory a device call's files came back to (files_at)")
    p.add_argument("--results", default=str(ROOT / "bench" / "results"))
    p.add_argument("--dry-run", action="store_true", help="say what would be written, write nothing")
    a = p.parse_args(argv)
    src, results = Path(a.src), Path(a.results)
    if not src.is_dir():
        raise SystemExit(f"ingest_window: {src} is not a directory")
    files = window_files(src)
    writes, appends, filed = plan(files, results, time.strftime("%Y-%m-%d"))
    fresh = {}
    for target, data in writes.items():
        if target.exists():
            old = target.read_bytes()
            if old == data or (target.suffix == ".gz" and same_gzip(old, data)) or old.startswith(data):
                continue                      # held already, or a later poll's longer copy of the log is
            if not data.startswith(old):      # a log that grew since an earlier poll replaces its copy
                raise SystemExit(f"ingest_window: {target} exists with other content; nothing written")
        fresh[target] = data
    for target in fresh:
        print(f"{'would write' if a.dry_run else 'write'} {target.relative_to(results)}")
    for name, recs in appends.items():
        print(f"{'would append' if a.dry_run else 'append'} {len(recs)} record(s) to {name}")
    unused = sorted(set(files) - filed - set(SKIPPED))
    if unused:
        print(f"not filed: {', '.join(unused)}", file=sys.stderr)
    if not a.dry_run:
        for target, data in fresh.items():
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(data)
        for name, recs in appends.items():
            with open(results / name, "a") as f:
                f.write("".join(json.dumps(r) + "\n" for r in recs))
    if not fresh and not appends:
        print("nothing new")
    return fresh, appends


if __name__ == "__main__":
    main()
