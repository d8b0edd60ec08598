"""`train.py bench` and bench/train_trace.py train the same synthetic step (effvla_jax.train_bench:
synthetic_config / synthetic_step): the bench times it, the trace profiles it. On CPU the trace has host events only."""
from __future__ import annotations

import json
import os
import sys

import jax
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "bench"))

import train  # noqa: E402
import train_trace  # noqa: E402


def test_bench_and_trace_record_the_same_step(tmp_path):
    bench_out, trace_out = tmp_path / "train.jsonl", tmp_path / "trace.jsonl"
    [b] = train.main(["bench", "--substrate", "oft", "--scale", "tiny", "--batches", "2", "--steps", "1",
                      "--record", str(bench_out)])
    assert json.loads(bench_out.read_text()) == b
    assert b["fits"] and b["step_ms"] > 0 and b["flops_per_step"] > 0 and b["batch"] == 2
    t = train_trace.main(["--substrate", "oft", "--scale", "tiny", "--batch", "2", "--steps", "2",
                          "--out", str(trace_out)])
    assert json.loads(trace_out.read_text()) == t
    assert t["steps"] == 2 and t["wall_ms_mean"] > 0 and t["host_events"] > 0
    assert t["device_events"] == 0 and t["device_busy_ms_per_step"] == 0.0       # CPU: no CUPTI kernels
    assert t["flops_per_step"] == pytest.approx(b["flops_per_step"])             # one config, one step
    assert {"by_kind_ms_per_step", "top_hlo_ops_ms_per_step", "kernels_per_step"} <= set(t)


def test_bench_records_the_memory_of_params_and_optimiser_by_stage():
    """Issue 24 item 4 asks for params + optimiser memory: fp32 masters, and AdamW's two moments only where
    the stage trains (stage A: the head and projector)."""
    from effvla_jax import policy, train_bench

    common = ["bench", "--substrate", "effvla", "--scale", "tiny", "--batches", "2", "--steps", "1"]
    [b] = train.main(common)
    [a] = train.main(common + ["--stage", "A"])
    params = policy.create(jax.random.PRNGKey(0), train_bench.synthetic_config("effvla", "tiny", "float32"))
    n = policy.count_params(params)
    assert b["params_gb"] == a["params_gb"] == pytest.approx(4 * n / 2**30)
    assert b["opt_state_gb"] == pytest.approx(2 * b["params_gb"], rel=1e-3)          # m and v (+ a step count)
    head = sum(policy.count_params(params[k]) for k in params if k not in ("vision", "language"))
    assert a["opt_state_gb"] == pytest.approx(2 * 4 * head / 2**30, rel=1e-3) and head < n / 2


def test_trace_refuses_bad_sizes():
    with pytest.raises(SystemExit, match="--steps and --batch"):
        train_trace.main(["--scale", "tiny", "--steps", "0"])


def test_bench_barrier_times_two_processes_over_the_same_seconds(tmp_path):
    """bench:sim:pair's mechanism: two `train.py bench --barrier DIR:2` processes start timing together."""
    import subprocess
    out = tmp_path / "train.jsonl"
    cmd = [sys.executable, "train.py", "bench", "--substrate", "oft", "--scale", "tiny", "--batches", "2",
           "--steps", "1", "--tag", "pair", "--barrier", f"{tmp_path / 'bar'}:2", "--record", str(out)]
    procs = [subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE) for _ in range(2)]
    for p in procs:
        assert p.wait(timeout=600) == 0, p.stderr.read().decode()[-2000:]
    recs = [json.loads(x) for x in out.read_text().splitlines()]
    assert len(recs) == 2 and all(r["tag"] == "pair" and r["fits"] and r["barrier_wait_s"] >= 0 for r in recs)
    assert len(list((tmp_path / "bar" / "b2").iterdir())) == 2


def test_bench_barrier_is_checked():
    with pytest.raises(SystemExit, match="--barrier wants DIR:N"):
        train.main(["bench", "--scale", "tiny", "--barrier", "nowhere"])


def test_bench_feeds_host_and_table_train_on_the_same_batches(tmp_path):
    """bench --feed host / table: the same random frames through the two data paths of train.py give the
    same steps (so their times compare the feeding alone); device keeps its one batch."""
    recs = {}
    for feed in ("device", "host", "table"):
        [recs[feed]] = train.main(["bench", "--substrate", "effvla", "--scale", "tiny", "--batches", "2",
                                   "--steps", "3", "--feed", feed, "--frames", "10",
                                   "--record", str(tmp_path / "t.jsonl")])
    assert recs["host"]["loss"] == pytest.approx(recs["table"]["loss"], rel=1e-5)
    assert recs["host"]["feed"] == "host" and recs["table"]["feed"] == "table" and "feed" not in recs["device"]
    assert all(r["fits"] and r["step_ms"] > 0 for r in recs.values())
    assert len((tmp_path / "t.jsonl").read_text().splitlines()) == 3
