"""GPU: where the time of one training step goes. Profiles a few steps of `train.py bench`'s synthetic step
(same config, batch and optimiser) with the JAX profiler and sums the device time per kernel kind, kernel
and HLO op (bench/latency_trace.py's summary), next to the host wall time per step. Two substrates with the
same FLOPs per step but different step times (OFT and EffVLA at `sim`) differ somewhere in these tables.

  python bench/train_trace.py --substrate oft --scale sim --batch 64 --out bench/results/train_trace.jsonl
  python bench/train_trace.py --substrate oft --scale tiny --batch 2 --steps 2     # CPU smoke (host events only)
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "bench"))


def trace_steps(substrate: str, scale: str, batch: int, steps: int, stage: str, log_dir: str,
                compute_dtype: str | None = None, attn_impl: str | None = None) -> tuple[dict, list[float], float | None]:
    """(perfetto trace, wall ms of each traced step, FLOPs per step) after two untraced warm-up steps."""
    import jax
    import jax.numpy as jnp

    from effvla_jax import train_bench as TB
    from effvla_jax import train_step as TS
    from effvla_jax.train_run import on_gpu

    dt_name = compute_dtype or ("bfloat16" if on_gpu() else "float32")
    cfg = TB.synthetic_config(substrate, scale, dt_name, attn_impl=attn_impl)
    fn, params, opt_state, dev_b, flops = TB.synthetic_step(cfg, batch, 1, False, TS.stage_mask(stage))
    total = jnp.int32(TB.SYNTHETIC_TOTAL_STEPS)
    for s in range(2):   # compile + warm up outside the trace
        params, opt_state, m = fn(params, opt_state, dev_b, jnp.int32(s), total)
    jax.block_until_ready(m)
    print("train_trace: compiled, tracing", file=sys.stderr, flush=True)
    wall = []
    with jax.profiler.trace(log_dir, create_perfetto_trace=True):
        for s in range(steps):
            t0 = time.perf_counter()
            params, opt_state, m = fn(params, opt_state, dev_b, jnp.int32(s + 2), total)
            jax.block_until_ready(m)
            wall.append((time.perf_counter() - t0) * 1e3)
    import latency_trace

    trace, _ = latency_trace.load_perfetto(log_dir)
    return trace, wall, flops


def main(argv: list[str] | None = None) -> dict:
    import jax

    import latency_trace
    from effvla_jax import latency, policy

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--substrate", default="effvla", choices=policy.SUBSTRATES)
    ap.add_argument("--scale", default="sim")
    ap.add_argument("--stage", default="B", choices=["A", "B"])
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--steps", type=int, default=3, help="traced steps (after 2 warm-up steps)")
    ap.add_argument("--compute-dtype", default=None)
    ap.add_argument("--attn-impl", default=None)
    ap.add_argument("--tag", default=None, help="label stored in the record")
    ap.add_argument("--out", default=None, help="append the summary as one JSON line to this file")
    a = ap.parse_args(argv)
    if a.steps < 1 or a.batch < 1:
        raise SystemExit("train_trace: --steps and --batch must be >= 1")
    log_dir = tempfile.mkdtemp(prefix="train_trace_")
    try:
        trace, wall, flops = trace_steps(a.substrate, a.scale, a.batch, a.steps, a.stage, log_dir,
                                         a.compute_dtype, a.attn_impl)
        summary = latency_trace.summarize(trace, a.steps, wall)
    finally:
        shutil.rmtree(log_dir, ignore_errors=True)
    summary = {("steps" if k == "calls" else k.replace("_per_call", "_per_step")): v for k, v in summary.items()}
    rec = latency.record({"substrate": a.substrate, "scale": a.scale, "stage": a.stage, "batch": a.batch,
                          "compute_dtype": a.compute_dtype, "attn_impl": a.attn_impl, "flops_per_step": flops,
                          **summary},
                         "python bench/train_trace.py " + " ".join(sys.argv[1:] if argv is None else argv), a.tag)
    return latency_trace.emit(rec, f"{a.substrate} {a.scale} batch {a.batch} on {jax.devices()[0].device_kind}: wall "
                              f"{summary['wall_ms_mean']:.2f} ms/step, device busy "
                              f"{summary['device_busy_ms_per_step']:.2f} ms/step over {summary['kernels_per_step']:.0f} "
                              f"kernels; by kind {summary['by_kind_ms_per_step']}",
                              summary["top_hlo_ops_ms_per_step"][:15], a.out)


if __name__ == "__main__":
    main()
