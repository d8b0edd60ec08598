"""GPU: where the time of one `policy.act` goes. Traces a few calls with the JAX profiler (CUPTI kernel
events) and sums the device time per kernel, per HLO op and per kind (GEMM, attention, XLA fusion,
copies), next to the host wall time: a device that is busy for much less than the wall time is waiting
on launches (CUDA graphs help); a GEMM-dominated one is compute-bound (fusion and kernel choice help).

  python bench/latency_trace.py --substrate effvla --scale l/l/l --out bench/results/latency_trace.jsonl
  python bench/latency_trace.py --scale tiny --calls 2                     # CPU smoke (host events only)

The perfetto trace (perfetto_trace.json.gz) is kept under --trace-dir for a closer look (ui.perfetto.dev).
"""
from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import shutil
import sys
import tempfile
import time
from typing import Any, Iterable

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

# Kernel-name fragments -> kind. cuBLAS / CUTLASS / Triton GEMMs, cuDNN attention, XLA's own fusions.
KINDS = (("attention", ("fmha", "flash", "cudnn", "sdpa")),
         ("gemm", ("gemm", "cutlass", "xmma", "nvjet", "cublas", "triton_gemm", "matmul", "dot")),
         ("copy", ("memcpy", "memset", "copy")),
         ("fusion", ("fusion", "loop_", "input_", "reduce", "convert", "transpose", "concatenate", "triton")))


def kind_of(name: str) -> str:
    n = name.lower()
    for kind, keys in KINDS:
        if any(k in n for k in keys):
            return kind
    return "other"


def union_us(intervals: Iterable[tuple[float, float]]) -> float:
    """Total length of the union of [start, end) intervals (overlapping streams count once)."""
    total, end = 0.0, float("-inf")
    for s, e in sorted(intervals):
        if e <= end:
            continue
        total += e - max(s, end)
        end = e
    return total


def device_events(trace: dict | list) -> tuple[list[dict], list[dict]]:
    """(device kernel events, host events) of a perfetto trace: complete ('X') events, split by whether
    their process is a GPU device ('/device:GPU:k') or the host."""
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    names = {e["pid"]: e["args"]["name"] for e in events if e.get("ph") == "M" and e.get("name") == "process_name"}
    dev, host = [], []
    for e in events:
        if e.get("ph") != "X" or "dur" not in e:
            continue
        (dev if "/device:GPU" in names.get(e.get("pid"), "") else host).append(e)
    return dev, host


def summarize(trace: dict | list, calls: int, wall_ms: list[float], top: int = 25) -> dict[str, Any]:
    """Per-call device busy time, kernel count and the breakdown by kind / kernel / HLO op."""
    dev, host = device_events(trace)
    # Device "threads" include XLA op / module annotations that overlap the kernels: keep the kernels,
    # i.e. events of the stream lines that carry a kernel's launch details, else every device event.
    kernels = [e for e in dev if "args" in e and any(k in e["args"] for k in ("correlation_id", "kernel_details",
                                                                            "grid", "block"))] or dev
    by_kind, by_name, by_op = collections.Counter(), collections.Counter(), collections.Counter()
    for e in kernels:
        d = float(e["dur"])
        by_kind[kind_of(e["name"])] += d
        by_name[e["name"][:120]] += d
        by_op[str(e.get("args", {}).get("hlo_op", e["name"]))[:120]] += d
    busy = union_us((float(e["ts"]), float(e["ts"]) + float(e["dur"])) for e in kernels)
    span = (max(float(e["ts"]) + float(e["dur"]) for e in kernels) - min(float(e["ts"]) for e in kernels)
            if kernels else 0.0)
    per = lambda us: us / 1e3 / max(calls, 1)  # noqa: E731  (us over all calls -> ms per call)
    # Host dispatch: from each jitted call's start on the host to the first kernel it launches (argument
    # handling, buffer set-up, launch); the device is idle for that long in a batch-1 loop.
    starts, end = [], float("-inf")
    for e in sorted((e for e in host if e["name"].startswith("PjitFunction")), key=lambda e: float(e["ts"])):
        if float(e["ts"]) >= end:  # an event nested in the previous one is the same call
            starts.append(float(e["ts"]))
            end = float(e["ts"]) + float(e["dur"])
    kstarts = sorted(float(e["ts"]) for e in kernels)
    delays = [next((k for k in kstarts if k >= t), t) - t for t in starts] if kstarts else []
    parse_us = sum(float(e["dur"]) for e in host if e["name"] == "ParseArguments")
    return {
        "calls": calls, "wall_ms_mean": sum(wall_ms) / len(wall_ms) if wall_ms else None,
        "device_events": len(kernels), "host_events": len(host),
        "kernels_per_call": len(kernels) / max(calls, 1),
        "device_busy_ms_per_call": per(busy), "device_span_ms_per_call": per(span),
        "kernel_sum_ms_per_call": per(sum(by_kind.values())),
        "host_to_first_kernel_ms": sum(delays) / len(delays) / 1e3 if delays else None,
        "parse_arguments_ms_per_call": per(parse_us),
        "by_kind_ms_per_call": {k: round(per(v), 4) for k, v in by_kind.most_common()},
        "top_kernels_ms_per_call": [[n, round(per(v), 4)] for n, v in by_name.most_common(top)],
        "top_hlo_ops_ms_per_call": [[n, round(per(v), 4)] for n, v in by_op.most_common(top)],
    }


def load_perfetto(log_dir: str) -> tuple[dict | list, str]:
    paths = sorted(glob.glob(os.path.join(log_dir, "**", "perfetto_trace.json.gz"), recursive=True))
    if not paths:
        raise RuntimeError(f"latency_trace: the profiler wrote no perfetto trace under {log_dir}")
    with gzip.open(paths[-1]) as f:
        return json.load(f), paths[-1]


def trace_act(substrate: str, scale: str, dtype: str, calls: int, warmup: int, log_dir: str,
              attn_impl: str = "auto", layout: str = "unfused") -> tuple[dict | list, list[float], str]:
    import jax

    from effvla_jax import latency, policy, scales

    cfg = latency.prepare(scales.make_config(substrate, scale), dtype, attn_impl, latency.layout_of(layout).scan)
    params = latency.inference_params(latency.random_params(cfg), layout)
    print("latency_trace: weights ready, compiling", file=sys.stderr, flush=True)
    obs = latency.latency_obs(cfg)
    key = jax.random.PRNGKey(0)
    act = jax.jit(policy.act, static_argnums=1)
    for _ in range(max(warmup, 1)):  # compile + warm up outside the trace
        jax.block_until_ready(act(params, cfg, obs, key))
    wall = []
    print("latency_trace: compiled, tracing", file=sys.stderr, flush=True)
    with jax.profiler.trace(log_dir, create_perfetto_trace=True):
        for _ in range(calls):
            t0 = time.perf_counter()
            jax.block_until_ready(act(params, cfg, obs, key))
            wall.append((time.perf_counter() - t0) * 1e3)
    trace, path = load_perfetto(log_dir)
    return trace, wall, path


def main(argv: list[str] | None = None) -> dict:
    import jax

    from effvla_jax import latency

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--substrate", default="effvla")
    ap.add_argument("--scale", default="l/l/l")
    ap.add_argument("--dtype", default="bf16")
    ap.add_argument("--calls", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--attn-impl", default="auto")
    ap.add_argument("--layout", default="unfused", choices=list(latency.LAYOUTS),
                    help="param layout (effvla_jax.latency.LAYOUTS)")
    ap.add_argument("--tag", default=None, help="label stored in the record (e.g. the XLA flags tried)")
    ap.add_argument("--trace-dir", default=None, help="where to keep the perfetto trace (default: not kept)")
    ap.add_argument("--out", default=None, help="append the summary as one JSON line to this file")
    a = ap.parse_args(argv)
    if a.calls < 1:
        raise SystemExit("latency_trace: --calls must be >= 1")
    log_dir = tempfile.mkdtemp(prefix="latency_trace_")
    try:
        trace, wall, path = trace_act(a.substrate, a.scale, a.dtype, a.calls, a.warmup, log_dir, a.attn_impl,
                                      a.layout)
        summary = summarize(trace, a.calls, wall)
        if a.trace_dir:
            os.makedirs(a.trace_dir, exist_ok=True)
            name = f"{a.substrate}_{a.scale.replace('/', '')}_{a.layout}_{a.tag or 'default'}.json.gz"
            shutil.copy(path, os.path.join(a.trace_dir, name))
    finally:
        shutil.rmtree(log_dir, ignore_errors=True)
    rec = latency.record({"substrate": a.substrate, "scale": a.scale, "dtype": a.dtype,
                          "attn_impl": a.attn_impl, "layout": a.layout, **summary},
                         "python bench/latency_trace.py " + " ".join(sys.argv[1:] if argv is None else argv), a.tag)
    first = summary["host_to_first_kernel_ms"]
    return emit(rec, f"{a.substrate} {a.scale} on {jax.devices()[0].device_kind}: wall {summary['wall_ms_mean']:.2f} "
                f"ms/call, device busy {summary['device_busy_ms_per_call']:.2f} ms/call over "
                f"{summary['kernels_per_call']:.0f} kernels; by kind {summary['by_kind_ms_per_call']}; host call -> "
                f"first kernel {first if first is not None else float('nan'):.2f} ms",
                summary["top_kernels_ms_per_call"][:12], a.out)


def emit(rec: dict, headline: str, top: list, out: str | None) -> dict:
    """Print a trace's headline and its top rows ([name, ms]), append the record to `out` if given."""
    from effvla_jax import latency

    print(headline)
    for n, ms in top:
        print(f"  {ms:8.3f} ms  {n}")
    if out:
        latency.append_jsonl(out, [rec])
    return rec


if __name__ == "__main__":
    main()
