"""What a training run leaves in bench/results: its steady-state throughput line (train.jsonl), the join of a
trained checkpoint with an eval summary (`python train.py record-success`: policy_success.jsonl), and a
checkpoint cast to another dtype (`python train.py cast-ckpt`: half the bytes, to carry a trained backbone)."""
from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from pathlib import Path

import jax
import numpy as np

from effvla_jax import checkpoint
from effvla_jax.latency import git_commit


def throughput_record(a: argparse.Namespace, cfg, log_path: Path, start_step: int, meta: dict,
                      n_params: int) -> dict:
    """One train.jsonl line for this invocation: medians over its log lines after the first (which
    holds compilation), so the figure is the steady state the run trained at."""
    lines = [json.loads(x) for x in log_path.read_text().splitlines() if x.strip()]
    lines = [r for r in lines if r.get("step", 0) > start_step and "samples_per_s" in r]
    steady = lines[1:] or lines

    def median(key: str) -> float | None:
        v = [r[key] for r in steady if isinstance(r.get(key), (int, float))]
        return float(np.median(v)) if v else None
    step_all = [r["step_time_s"] for r in steady if isinstance(r.get("step_time_s"), (int, float))]
    step_s, host_s, disp_s = (float(np.median(step_all)) if step_all else None), median("host_batch_s"), \
        median("dispatch_s")
    return {"kind": "train_run", "substrate": a.substrate, "scale": cfg.scale, "stage": a.stage,
            "batch": a.batch, "accum": a.accum, "samples_per_s": median("samples_per_s"), "mfu": median("mfu"),
            "tflops": median("tflops"), "step_ms": step_s * 1e3 if step_s is not None else None,
            "host_batch_ms": host_s * 1e3 if host_s is not None else None,
            "dispatch_ms": disp_s * 1e3 if disp_s is not None else None,
            "data_on_device": meta.get("data_on_device"), "host_kernel": platform.release(),
            # the spread over the run: a steady device gives a narrow one
            "step_ms_p10_p90": [float(np.percentile(step_all, q)) * 1e3 for q in (10, 90)] if step_all else None,
            "steps": meta["step"], "train_minutes": meta["train_minutes"],
            "final_loss": lines[-1]["loss"] if lines else None, "params_m": n_params / 1e6,
            "compute_dtype": cfg.compute_dtype, "device": jax.devices()[0].device_kind,
            "devices": jax.device_count(), "processes": jax.process_count(), "date": time.strftime("%Y-%m-%d"),
            "git_commit": git_commit(), "command": a.command}


def record_success(argv: list[str]) -> dict:
    """Join a trained checkpoint's meta with an eval summary into one policy_success.jsonl record."""
    p = argparse.ArgumentParser(prog="train.py record-success")
    p.add_argument("--ckpt", required=True, help="the evaluated checkpoint (RUN/final)")
    p.add_argument("--summary", required=True,
                   help="eval.py --out JSON of one suite, a LIBERO-Plus grid, or a --protocol libero-plus run "
                        "(recorded once every planned reference task has run)")
    p.add_argument("--suite", required=True)
    p.add_argument("--out", default="bench/results/policy_success.jsonl")
    p.add_argument("--expect-episodes", type=int, default=None,
                   help="append nothing while the (resumable) eval holds fewer episodes than this")
    a = p.parse_args(argv)
    _, cfg, meta = checkpoint.load(a.ckpt)
    summ = json.loads(Path(a.summary).read_text())
    reference = summ.get("protocol") == "libero-plus"      # one episode per reference task, pooled by task count
    episodes = summ["tasks"] if reference else summ["episodes"]
    expect = summ["tasks_planned"] if reference else a.expect_episodes
    if expect and episodes < expect:
        print(f"[record-success] {a.summary}: {episodes} of {expect} {'tasks' if reference else 'episodes'} so far; "
              "run the eval again to finish it (nothing recorded)", file=sys.stderr)
        return {}
    p_hat = summ["success_rate"]
    rec = {"substrate": cfg.substrate, "scale": cfg.scale, "suite": a.suite, "episodes": episodes,
           "success_rate": p_hat,
           "se": summ.get("se", math.sqrt(p_hat * (1 - p_hat) / episodes) if reference and episodes else None),
           "train_minutes": meta.get("train_minutes"), "train_steps": meta.get("step"),
           "batch": meta.get("train", {}).get("batch"), "data": meta.get("train", {}).get("data"),
           "seed": meta.get("train", {}).get("seed"), "backbone": meta.get("backbone"),
           "device": jax.devices()[0].device_kind, "ckpt": str(a.ckpt), "eval_run": summ.get("run_dir"),
           "date": time.strftime("%Y-%m-%d"), "git_commit": git_commit(),
           "command": summ.get("command"), "train_command": meta.get("command")}
    if reference:
        rec.update(protocol="libero-plus", ref_suites=summ["suites"], by_axis=summ["by_axis"],
                   by_axis_tasks=summ["by_axis_tasks"])
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    with open(a.out, "a") as f:
        f.write(json.dumps(rec) + "\n")
    print(json.dumps(rec))
    return rec


def cast_ckpt(argv: list[str]) -> Path:
    """A checkpoint's params in another dtype (bfloat16: half the bytes, to carry a trained backbone)."""
    p = argparse.ArgumentParser(prog="train.py cast-ckpt")
    p.add_argument("--ckpt", required=True, help="checkpoint directory or run directory (its final/)")
    p.add_argument("--out", required=True, help="the new checkpoint directory")
    p.add_argument("--dtype", default="bfloat16", choices=["bfloat16", "float32"])
    a = p.parse_args(argv)
    try:
        src = checkpoint.resolve(a.ckpt)
        out = checkpoint.cast(src, a.out, a.dtype)
    except (OSError, ValueError) as e:
        raise SystemExit(f"train.py cast-ckpt: {e}") from None
    mb = sum(f.stat().st_size for f in out.iterdir()) / 2**20
    print(f"[cast-ckpt] {src} -> {out} ({a.dtype}, {mb:.1f} MiB)", file=sys.stderr)
    return out
