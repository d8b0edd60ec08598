"""bench/ingest_window.py files a GPU window's returned files into bench/results as the records before it were
filed: eval summaries named by the record that points at them, logs gzipped, each record appended once."""
from __future__ import annotations

import gzip
import importlib.util
import io
import json
import tarfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
spec = importlib.util.spec_from_file_location("ingest_window", ROOT / "bench" / "ingest_window.py")
ingest = importlib.util.module_from_spec(spec)
spec.loader.exec_module(ingest)

DATA = "expert:libero_spatial,expert:libero_object"
RUN = "/tmp/effvla_train/runs/oft_tf_r4_sim"


def success(suite: str, run: str, rate: float) -> dict:
    return {"substrate": "oft_tf_r4", "scale": "sim", "suite": suite, "episodes": 500, "success_rate": rate,
            "data": DATA, "ckpt": f"{RUN}/final", "eval_run": run, "date": "2026-12-25"}


def lines(*recs: dict) -> bytes:
    return "".join(json.dumps(r) + "\n" for r in recs).encode()


def window(tmp_path: Path) -> tuple[Path, Path, list[dict]]:
    """A poll's directory: loose record files and chain.log, the rest in results.tar.gz (whose chain.log
    is the later, longer copy), and a results directory that already holds the first record."""
    recs = [success("libero_spatial", "/tmp/effvla_train/evals/train_oft_tf_r4_sim_libero_spatial", 0.784),
            success("plus:libero_spatial", "/tmp/effvla_train/evals/plus_oft_tf_r4_sim_libero_spatial", 0.529)]
    src = tmp_path / "poll"
    src.mkdir()
    (src / "policy_success.jsonl").write_bytes(lines(*recs))
    (src / "chain.log").write_bytes(b"=== train\n")
    inner = {"chain.log": b"=== train\n=== eval\n=== done\n",
             "eval_oft_tf_r4_libero_spatial.json": json.dumps({"run_dir": recs[0]["eval_run"]}).encode(),
             "plus_oft_tf_r4_sim_libero_spatial.json": json.dumps({"run_dir": recs[1]["eval_run"]}).encode(),
             "plus_oft_tf_r4_sim_libero_spatial_axis.csv": b"axis,column\ncamera,1\n",
             "plus_expert_libero_goal.json": json.dumps({"run_dir": "/tmp/expert_grid"}).encode(),
             "train_log_oft_tf_r4_sim.jsonl": lines({"step": 10, "loss": 0.5}),
             "policy_success.jsonl": lines(*recs), "gpu_monitor.csv": b"# time\n", "stray.bin": b"\0", "notes.json": b"{}"}
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        for name, data in inner.items():
            info = tarfile.TarInfo(f"./{name}")
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    (src / "results.tar.gz").write_bytes(buf.getvalue())
    results = tmp_path / "results"
    results.mkdir()
    (results / "policy_success.jsonl").write_bytes(lines({"substrate": "effvla", "suite": "libero_spatial"}, recs[0]))
    return src, results, recs


def test_a_window_is_filed_under_the_records_names_and_each_record_once(tmp_path: Path, capsys):
    src, results, recs = window(tmp_path)
    ingest.main([str(src), "--results", str(results), "--dry-run"])
    assert sorted(p.name for p in results.iterdir()) == ["policy_success.jsonl"]          # --dry-run writes nothing
    fresh, appends = ingest.main([str(src), "--results", str(results)])
    assert "not filed: notes.json, stray.bin" in capsys.readouterr().err      # said, not dropped in silence
    evals = sorted(p.name for p in (results / "evals").iterdir())
    assert evals == ["oft_tf_r4_sim_so_libero_spatial_2026-12-25.json",
                     "oft_tf_r4_sim_so_plus_libero_spatial_2026-12-25.json",
                     "oft_tf_r4_sim_so_plus_libero_spatial_axis_2026-12-25.csv",
                     "plus_expert_libero_goal_2026-12-25.json"]                # no record points at it: its stem
    logs = results / "train_logs"
    assert (logs / "chain_oft_tf_r4_2026-12-25.log").read_bytes() == b"=== train\n=== eval\n=== done\n"
    assert gzip.decompress((logs / "oft_tf_r4_sim_spatial_object_2026-12-25.jsonl.gz").read_bytes()) == \
        lines({"step": 10, "loss": 0.5})
    held = ingest.jsonl((results / "policy_success.jsonl").read_bytes())
    assert held == [{"substrate": "effvla", "suite": "libero_spatial"}, recs[0], recs[1]]   # the new one, once
    assert appends == {"policy_success.jsonl": [recs[1]]}
    # again, and an earlier poll whose chain.log is the start of the filed one: nothing new
    assert ingest.main([str(src), "--results", str(results)]) == ({}, {})
    early = tmp_path / "early"
    early.mkdir()
    (early / "chain.log").write_bytes(b"=== train\n")
    assert ingest.main([str(early), "--results", str(results)]) == ({}, {})


def test_a_second_seed_is_filed_beside_the_first(tmp_path: Path):
    src, results, _ = window(tmp_path)
    ingest.main([str(src), "--results", str(results)])
    for name in ("policy_success.jsonl",):
        recs = [{**r, "seed": 1} for r in ingest.jsonl((src / name).read_bytes())]
        (src / name).write_bytes(lines(*recs))
    (src / "results.tar.gz").unlink()
    (src / "eval_oft_tf_r4_libero_spatial.json").write_text(json.dumps({"run_dir": recs[0]["eval_run"], "seed": 1}))
    (src / "train_log_oft_tf_r4_sim.jsonl").write_bytes(lines({"step": 10, "loss": 0.4}))
    fresh, appends = ingest.main([str(src), "--results", str(results)])
    assert sorted(p.name for p in fresh) == ["oft_tf_r4_sim_so_seed1_libero_spatial_2026-12-25.json",
                                             "oft_tf_r4_sim_spatial_object_seed1_2026-12-25.jsonl.gz"]
    assert len(appends["policy_success.jsonl"]) == 2


def test_a_target_with_other_content_stops_before_anything_is_written(tmp_path: Path):
    src, results, _ = window(tmp_path)
    (results / "evals").mkdir()
    clash = results / "evals" / "oft_tf_r4_sim_so_plus_libero_spatial_2026-12-25.json"
    clash.write_text("{}")
    with pytest.raises(SystemExit, match="exists with other content"):
        ingest.main([str(src), "--results", str(results)])
    assert sorted(p.name for p in (results / "evals").iterdir()) == [clash.name]
    assert len(ingest.jsonl((results / "policy_success.jsonl").read_bytes())) == 2
    with pytest.raises(SystemExit, match="not a directory"):
        ingest.main([str(tmp_path / "nowhere")])
