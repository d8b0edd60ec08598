"""bench/train_window.sh: what `poll` brings back (at most 8 files per device call there), and where `start` finds\nthe payload's third part."""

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


def _fetch(tmp_path: Path, src: Path, n: int) -> tuple[str, list[str]]:
    out = tmp_path / f"out{n}"
    out.mkdir()
    p = subprocess.run(["bash", str(ROOT / "bench/train_window.sh"), "fetch", str(src)],
                       env={**os.environ, "OUT": str(out)}, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    return p.stdout, sorted(f.name for f in out.iterdir())


def test_fetch_brings_back_a_calls_worth_at_a_time(tmp_path):
    src = tmp_path / "parts"
    src.mkdir()
    for i in range(4):                                    # 4 x 25 MiB: two per call under the 60 MiB cap
        with open(src / f"bb.tar.part{i:02d}", "wb") as f:
            f.truncate(25 * 2**20)
    for i in range(7):
        (src / f"small{i}").write_text("x")
    said, got = _fetch(tmp_path, src, 1)
    assert got == ["bb.tar.part00", "bb.tar.part01"] + [f"small{i}" for i in range(6)]   # 8 files, 50 MiB
    assert "left: fetch again" in said
    seen = set(got)
    for n in range(2, 6):
        said, got = _fetch(tmp_path, src, n)
        assert len(got) <= 8 and sum((src / g).stat().st_size for g in got) <= 60 * 2**20
        assert not seen & set(got)
        seen |= set(got)
        if "all fetched" in said:
            break
    assert seen == {p.name for p in src.iterdir() if p.name != ".fetched"}


def test_train_session_hands_gpu_parts_to_gpu_session(tmp_path):
    env = {**os.environ, "RESULTS": str(tmp_path / "r"), "WORK": str(tmp_path / "w")}
    p = subprocess.run(["bash", str(ROOT / "bench/train_session.sh"), "gpu:no-such-part"], env=env,
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 1
    assert "=== " in p.stdout and " no-such-part" in p.stdout          # gpu_session.sh's own part header
    assert "unknown part no-such-part" in p.stderr


def test_start_installs_a_payload_staged_by_an_earlier_call(tmp_path):
    """Without .device/3 in the call, `start` runs the install.sh staged in PAYLOAD, and says in one line
    when there is none."""
    payload = tmp_path / "payload"
    payload.mkdir()
    env = {**os.environ, "PAYLOAD": str(payload), "WINDOW_RESULTS": str(tmp_path / "results"),
           "WINDOW_PID": str(tmp_path / "chain.pid")}
    env.pop("NO_PAYLOAD", None)
    run = lambda: subprocess.run(["bash", str(ROOT / "bench/train_window.sh"), "start", "eval:x:libero_spatial"],  # noqa: E731
                                 cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60)
    p = run()
    assert p.returncode == 1 and p.stderr.strip().count("\n") == 0
    assert "neither in this call (.device/3) nor staged in" in p.stderr
    (payload / "install.sh").write_text("echo staged install ran; exit 3\n")
    p = run()
    assert p.returncode == 1 and "staged install ran" in p.stdout
