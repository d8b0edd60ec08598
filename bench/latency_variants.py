"""GPU: what compiler settings buy for EffVLA l/l/l latency (one subprocess per variant, since XLA
flags are read once at backend start). Each variant appends records tagged with its name to --out.

  python bench/latency_variants.py --out bench/results/latency.jsonl          # ~1 min per variant
  python bench/latency_variants.py --only default,graphs --runs 5 --scale tiny  # CPU smoke
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# name -> (extra XLA flags, extra latency CLI args). Why each is tried:
VARIANTS = {
    "default": ("", []),
    # ~1000 kernels per act at batch 1: launch overhead is a few ms; CUDA graphs replay them in one go.
    "graphs": ("--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL "
               "--xla_gpu_graph_min_graph_size=1", []),
    "no_graphs": ("--xla_gpu_enable_command_buffer=", []),
    # cuBLAS for every GEMM instead of Triton-generated ones.
    "no_triton_gemm": ("--xla_gpu_enable_triton_gemm=false", []),
    # A scanned layer stack: one compiled layer body, less code, but a loop and no cross-layer fusion.
    "scan": ("", ["--scan-layers"]),
    # The einsum attention instead of cuDNN's fused kernel.
    "xla_attn": ("", ["--attn-impl", "xla"]),
    # q/k/v and gate/up as one GEMM each (policy.fuse_projections): fewer, wider GEMMs; with graphs.
    "fused": ("", ["--fuse-projections"]),
    "fused_graphs": ("--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL "
                     "--xla_gpu_graph_min_graph_size=1", ["--fuse-projections"]),
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", default=",".join(VARIANTS), help="comma-separated variant names")
    ap.add_argument("--substrate", default="effvla")
    ap.add_argument("--scale", default="l/l/l")
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--timeout", type=float, default=240, help="seconds per variant")
    ap.add_argument("--out", default=os.path.join(ROOT, "bench", "results", "latency.jsonl"))
    a = ap.parse_args(argv)
    names = [n for n in a.only.split(",") if n]
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise SystemExit(f"latency_variants: unknown variant(s) {unknown}; known: {list(VARIANTS)}")
    failed = 0
    for name in names:
        flags, extra = VARIANTS[name]
        env = dict(os.environ, XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " " + flags).strip())
        cmd = [sys.executable, os.path.join(ROOT, "eval.py"), "latency", "--substrate", a.substrate,
               "--scale", a.scale, "--dtype", "bf16", "--runs", str(a.runs), "--warmup", str(a.warmup),
               "--prefix", "--tag", name, "--out", a.out, *extra]
        t0 = time.time()
        print(f"=== variant {name}: XLA_FLAGS={env['XLA_FLAGS']!r} {' '.join(extra)}", flush=True)
        try:
            rc = subprocess.run(cmd, env=env, timeout=a.timeout, cwd=ROOT).returncode
        except subprocess.TimeoutExpired:
            rc = "timeout"
        print(f"=== variant {name}: rc={rc} in {time.time() - t0:.0f}s", flush=True)
        failed += rc != 0
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
