"""`train.py bench` and bench/train_trace.py train the same synthetic step (train.synthetic_config /
synthetic_step): the bench times it, the trace profiles it. On CPU the trace has host events only."""
from __future__ import annotations

import json
import os
import sys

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


def test_trace_refuses_bad_sizes():
    with pytest.raises(SystemExit, match="--steps and --batch"):
        train_trace.main(["--scale", "tiny", "--steps", "0"])
