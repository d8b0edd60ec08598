"""GPU: what compiler settings buy for EffVLA l/l/l latency (one subprocess per variant, since XLA
flags are read once at backend start). Each variant appends records tagged with its name to --out.

  python bench/latency_variants.py --only layouts,dsf --runs 30 --out bench/results/latency.jsonl
  python bench/latency_variants.py --only layouts,graphs --runs 5 --scale tiny  # CPU smoke
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# name -> (extra XLA flags, extra latency CLI args). Param layouts (effvla_jax.latency.LAYOUTS) share one
# process, and one set of random weights, per flag set. Why each is tried (H200, 2026-12-16: unfused 15.98 ms,
# fused 12.81 ms, of which ~3.9 ms is host dispatch before the first kernel, for ~620 argument arrays):
VARIANTS = {
    # The layouts: unfused (~930 arrays per call), fused q/k/v + gate/up (~620), packed = fused with
    # the vision and LM layers stacked per weight kind (~70, unrolled over static slices), fused_scan.
    # fused_vec = fused with each layer's norm scales and biases in one array (~340).
    "layouts": ("", ["--layouts", "unfused,fused,fused_vec,packed,fused_scan"]),
    "default": ("", []),
    # CUDA graphs for everything (XLA already launches the fusions as one graph by default).
    "graphs": ("--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL "
               "--xla_gpu_graph_min_graph_size=1", ["--layouts", "fused,packed"]),
    "no_graphs": ("--xla_gpu_enable_command_buffer=", ["--layouts", "fused"]),
    # cuBLAS for every GEMM instead of Triton-generated ones.
    "no_triton_gemm": ("--xla_gpu_enable_triton_gemm=false", ["--layouts", "fused"]),
    # Stacked weights are read through slices (static in packed, dynamic in a scan); unless fused into
    # the GEMM, each slice is a copy of that layer's weights. Dynamic-slice fusion lets cuBLAS read in place.
    "dsf": ("--xla_gpu_enable_dynamic_slice_fusion=true", ["--layouts", "packed,fused_scan"]),
    # The einsum attention instead of cuDNN's fused kernel.
    "xla_attn": ("", ["--attn-impl", "xla", "--layouts", "fused"]),
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", default=",".join(VARIANTS), help="comma-separated variant names")
    ap.add_argument("--substrate", default="effvla")
    ap.add_argument("--scale", default="l/l/l")
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--timeout", type=float, default=240, help="seconds per variant")
    ap.add_argument("--prefix", action="store_true", help="also time the V+L prefix alone in each variant")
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
               *(["--prefix"] if a.prefix else []), "--tag", name, "--out", a.out, *extra]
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
