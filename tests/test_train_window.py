"""bench/train_window.sh poll: what a device call brings back (at most 8 files per call there)."""

from __future__ import annotations

import os
import subprocess
import tarfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _poll(tmp_path: Path, pid: int) -> tuple[str, Path]:
    res, out = tmp_path / "results", tmp_path / "out"
    out.mkdir()
    (tmp_path / "chain.pid").write_text(f"{pid}\n")
    env = {**os.environ, "WINDOW_RESULTS": str(res), "WINDOW_PID": str(tmp_path / "chain.pid"),
           "POLL_S": "0", "OUT": str(out)}
    p = subprocess.run(["bash", str(ROOT / "bench/train_window.sh"), "poll"], env=env, capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    return p.stdout, out


def _results(tmp_path: Path) -> list[str]:
    res = tmp_path / "results"
    res.mkdir()
    names = ["chain.log", "policy_success.jsonl", "train.jsonl", "eval_grid.jsonl", "host.txt",
             "gpu_monitor.csv", "train_log_oft_sim.jsonl", "eval_oft_libero_spatial.json",
             "plus_oft_sim_libero_spatial.json", "plus_oft_sim_libero_spatial_axis.csv", "unpack.log"]
    for n in names:
        (res / n).write_text(f"{n}\n")
    return names


def test_poll_brings_back_records_and_one_archive_of_everything(tmp_path):
    names = _results(tmp_path)
    done = subprocess.Popen(["true"])
    done.wait()
    stdout, out = _poll(tmp_path, done.pid)
    assert "=== chain done" in stdout
    back = sorted(p.name for p in out.iterdir())
    assert len(back) <= 8, back
    assert back == sorted(["chain.log", "policy_success.jsonl", "train.jsonl", "eval_grid.jsonl",
                           "results.tar.gz"])
    with tarfile.open(out / "results.tar.gz") as t:
        members = {Path(m.name).name: m for m in t.getmembers() if m.isfile()}
        assert sorted(members) == sorted(names)
        assert t.extractfile(members["train_log_oft_sim.jsonl"]).read() == b"train_log_oft_sim.jsonl\n"


def test_poll_says_running_while_the_chain_lives(tmp_path):
    _results(tmp_path)
    chain = subprocess.Popen(["sleep", "30"])
    try:
        stdout, out = _poll(tmp_path, chain.pid)
    finally:
        chain.kill()
        chain.wait()
    assert "=== chain running" in stdout
    assert (out / "results.tar.gz").is_file() and (out / "policy_success.jsonl").is_file()
