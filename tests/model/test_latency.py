"""Latency profiling at tiny scale on CPU: finite numbers, one trace, records, the torch script."""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from effvla_jax import latency, policy, scales

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
FIELDS = {"device", "date", "git_commit", "command", "substrate", "scale", "dtype", "impl", "mean_ms",
          "std_ms", "params"}


def test_profile_tiny_effvla():
    cfg = scales.make_config("effvla", "tiny")
    before = policy.TRACE_COUNTS["act"]
    r = latency.profile(cfg, "float32", runs=5, warmup=2)
    assert policy.TRACE_COUNTS["act"] == before + 1           # 1 compile for 1 + 2 + 5 calls
    assert r["substrate"] == "effvla" and r["scale"] == "tiny" and r["impl"] == "jax"
    assert r["dtype"] == "float32" and r["attn_impl"] == "xla" and r["runs"] == 5
    assert 0 < r["min_ms"] <= r["mean_ms"] and np.isfinite(r["std_ms"]) and r["std_ms"] >= 0
    shapes = jax.eval_shape(lambda k: policy.create(k, cfg), jax.random.PRNGKey(0))
    assert r["params"] == policy.count_params(shapes)
    # Every LM layer weight meets every prefix token (2 FLOPs per multiply-add): a floor the count
    # must clear, and would not if the analysis skipped the dots (as the compiled GPU module's does).
    prefix = cfg.num_vision_tokens + cfg.max_text_tokens
    assert r["flops"] >= 2 * policy.count_params(shapes["language"]["layers"]) * prefix


def test_cli_fast_bf16_writes_records(tmp_path, capsys):
    out = tmp_path / "lat.jsonl"
    recs = latency.main(["--substrate", "fast", "--scale", "tiny", "--runs", "2", "--warmup", "1",
                         "--out", str(out)])
    lines = [json.loads(s) for s in out.read_text().splitlines()]
    assert len(lines) == len(recs) == 1
    rec = lines[0]
    assert FIELDS <= set(rec) and rec["dtype"] == "bfloat16" and rec["substrate"] == "fast"
    assert 1 <= rec["decode_steps"] <= scales.make_config("fast", "tiny").fast.max_tokens
    assert np.isfinite(rec["mean_ms"]) and rec["mean_ms"] > 0
    assert "fast" in capsys.readouterr().out                   # the table was printed
    with pytest.raises(SystemExit):
        latency.main(["--scale", "tiny"])                      # neither --substrate nor --all


def test_cells_and_errors():
    args = latency.build_parser().parse_args(["--all", "--scale", "tiny"])
    assert latency.cells(args) == [(s, "tiny") for s in policy.SUBSTRATES]
    args = latency.build_parser().parse_args(["--all"])
    assert latency.cells(args) == scales.paper_cells()
    with pytest.raises(ValueError, match="dtype"):
        latency.profile(scales.make_config("oft", "tiny"), "int8")
    with pytest.raises(ValueError, match="runs"):
        latency.time_fn(lambda: 0, 0, 0)
    assert latency.resolve_attn_impl("auto", "bfloat16") == ("cudnn" if jax.default_backend() == "gpu" else "xla")


def test_torch_prefix_script_tiny(tmp_path):
    pytest.importorskip("torch")
    pytest.importorskip("transformers")
    out = tmp_path / "t.jsonl"
    cmd = [sys.executable, os.path.join(ROOT, "bench", "latency_torch.py"), "--scale", "tiny", "--dtype",
           "fp32", "--runs", "2", "--warmup", "1", "--no-compile", "--out", str(out)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300,
                         env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert res.returncode == 0, res.stderr[-3000:]
    recs = {r["impl"]: r for r in map(json.loads, out.read_text().splitlines())}
    assert set(recs) == {"torch", "jax"}
    for r in recs.values():
        assert FIELDS <= set(r) and r["substrate"] == "prefix" and np.isfinite(r["mean_ms"])
    assert recs["torch"]["params"] == recs["jax"]["params"]    # the same architecture on both sides
    assert "JAX / torch" in res.stdout


def _latency_trace():
    sys.path.insert(0, os.path.join(ROOT, "bench"))
    import latency_trace
    return latency_trace


def test_trace_summary_on_a_constructed_gpu_trace():
    lt = _latency_trace()
    gpu, cpu = 7, 1
    meta = [{"ph": "M", "pid": gpu, "name": "process_name", "args": {"name": "/device:GPU:0"}},
            {"ph": "M", "pid": cpu, "name": "process_name", "args": {"name": "/host:CPU"}}]
    k = lambda name, ts, dur, op: {"ph": "X", "pid": gpu, "tid": 1, "ts": ts, "dur": dur, "name": name,  # noqa: E731
                                   "args": {"correlation_id": 1, "hlo_op": op}}
    events = meta + [k("sm90_xmma_gemm_bf16", 0, 10, "dot.1"), k("fusion_3", 5, 10, "fusion.3"),   # overlap 5
                     k("cudnn_fmha_fwd", 30, 4, "custom-call.2"), k("sm90_xmma_gemm_bf16", 40, 6, "dot.7"),
                     {"ph": "X", "pid": cpu, "tid": 2, "ts": -3, "dur": 25, "name": "PjitFunction(act)"},
                     {"ph": "X", "pid": cpu, "tid": 2, "ts": -2, "dur": 24, "name": "PjitFunction(act)"},  # nested
                     {"ph": "X", "pid": cpu, "tid": 2, "ts": -2, "dur": 1.5, "name": "ParseArguments"},
                     {"ph": "X", "pid": cpu, "tid": 2, "ts": 26, "dur": 30, "name": "PjitFunction(act)"}]
    s = lt.summarize({"traceEvents": events}, calls=2, wall_ms=[0.1, 0.3])
    assert s["device_events"] == 4 and s["host_events"] == 4 and s["kernels_per_call"] == 2
    assert s["host_to_first_kernel_ms"] == pytest.approx((3 + 4) / 2 / 1e3)   # call starts -3 and 26
    assert s["parse_arguments_ms_per_call"] == pytest.approx(1.5 / 1e3 / 2)
    assert s["device_busy_ms_per_call"] == pytest.approx((15 + 4 + 6) / 1e3 / 2)   # union, not the sum
    assert s["kernel_sum_ms_per_call"] == pytest.approx(30 / 1e3 / 2)
    assert s["device_span_ms_per_call"] == pytest.approx(46 / 1e3 / 2)
    assert s["by_kind_ms_per_call"] == {"gemm": 0.008, "fusion": 0.005, "attention": 0.002}
    assert s["top_kernels_ms_per_call"][0] == ["sm90_xmma_gemm_bf16", 0.008]
    assert s["wall_ms_mean"] == pytest.approx(0.2)


def test_trace_cli_on_cpu_writes_a_record(tmp_path):
    lt = _latency_trace()
    out = tmp_path / "trace.jsonl"
    rec = lt.main(["--scale", "tiny", "--calls", "2", "--warmup", "1", "--out", str(out),
                   "--trace-dir", str(tmp_path / "traces")])
    assert json.loads(out.read_text()) == rec and rec["calls"] == 2 and rec["wall_ms_mean"] > 0
    assert rec["host_events"] > 0 and rec["device_events"] == 0          # CPU: no CUPTI kernels
    assert (tmp_path / "traces" / "effvla_tiny_unfused_default.json.gz").exists()


def test_cli_layouts_time_one_set_of_weights(tmp_path):
    out = tmp_path / "lat.jsonl"
    recs = latency.main(["--substrate", "effvla", "--scale", "tiny", "--runs", "2", "--warmup", "1",
                         "--layouts", "unfused,fused_scan", "--out", str(out)])
    assert [r["layout"] for r in recs] == ["unfused", "fused_scan"]
    assert recs[1]["fused"] and recs[1]["scan_layers"] and not recs[0]["fused"]
    assert recs[0]["params"] == recs[1]["params"] and recs[0]["flops"] == pytest.approx(recs[1]["flops"], rel=0.05)
    with pytest.raises(SystemExit, match="unknown layout"):
        latency.main(["--substrate", "effvla", "--scale", "tiny", "--layouts", "fused,bogus"])


def test_prefix_rows_are_labelled_by_their_output():
    rows = [{"substrate": "prefix", "scale": "l/l/l", "dtype": "bfloat16", "impl": "jax", "mean_ms": 1.0,
             "std_ms": 0.1, "params": 1e6, "prefix_outputs": o} for o in ("kv", "scalar")]
    lines = latency.format_table(rows).splitlines()[2:]
    assert "->kv" in lines[0] and "->scalar" in lines[1] and lines[0] != lines[1]


def test_batch_sweep_records_chunks_per_s_and_stops_at_out_of_memory(tmp_path, monkeypatch):
    out = tmp_path / "lat.jsonl"
    recs = latency.main(["--substrate", "effvla", "--scale", "tiny", "--runs", "2", "--warmup", "1",
                         "--batches", "4,1", "--out", str(out)])
    assert [r["batch"] for r in recs] == [1, 4] and all(r["fits"] for r in recs)
    assert all(r["chunks_per_s"] == pytest.approx(r["batch"] / (r["mean_ms"] * 1e-3)) for r in recs)
    assert [json.loads(line)["batch"] for line in out.read_text().splitlines()] == [1, 4]
    real = latency.profile

    def exhausted_above_2(*args, batch=1, **kw):   # a device that holds batch 2 at most
        if batch > 2:
            raise RuntimeError("RESOURCE_EXHAUSTED: Out of memory while trying to allocate")
        return real(*args, batch=batch, **kw)

    monkeypatch.setattr(latency, "profile", exhausted_above_2)
    recs = latency.main(["--substrate", "effvla", "--scale", "tiny", "--runs", "1", "--warmup", "1",
                         "--batches", "2,8,64"])
    assert [(r["batch"], r["fits"]) for r in recs] == [(2, True), (8, False), (64, False)]
    assert "does not fit" in latency.format_table(recs)
    with pytest.raises(SystemExit, match="--batches"):
        latency.main(["--substrate", "effvla", "--scale", "tiny", "--batches", "0,4"])
