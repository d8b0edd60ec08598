"""Latency profiling with the paper's protocol.

From a pre-tokenized observation (2 uint8 images + 48 instruction tokens, all valid) to the action
chunk, every pass included (vision, LM prefill, head incl. r4 / 4 Euler steps, FAST decoding and
de-tokenization), batch 1, chunk 8, one `jax.jit` of `policy.act`, `warmup` untimed calls, then
`runs` timed calls with `block_until_ready` each: mean and std in ms.
Random weights at real sizes, created on the device in the target dtype (no host copy).

CLI (wired as `python eval.py latency ...`):
  --substrate S --scale V/L/A [--dtype bf16] [--all] [--runs N] [--warmup N] [--out FILE]
  [--attn-impl auto|xla|cudnn] [--head-attn-impl xla|cudnn] [--scan-layers] [--prefix] [--fuse-projections]
`--all` = the 8 substrates at l/l/l + the deviation-table sweeps (scales.paper_cells()).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import functools
import json
import os
import statistics
import subprocess
import sys
import time
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from effvla_jax import language, policy, scales
from effvla_jax.heads import fast as fast_head

DTYPE_NAMES = {"bf16": "bfloat16", "bfloat16": "bfloat16", "fp32": "float32", "float32": "float32",
               "fp16": "float16", "float16": "float16"}


def _dtype_name(dtype: str) -> str:
    if dtype not in DTYPE_NAMES:
        raise ValueError(f"latency: unknown dtype {dtype!r}; expected one of {sorted(DTYPE_NAMES)}")
    return DTYPE_NAMES[dtype]


def resolve_attn_impl(attn_impl: str, dtype: str) -> str:
    """'auto' -> cuDNN fused attention on a GPU in half precision, else the XLA einsum path."""
    if attn_impl != "auto":
        return attn_impl
    return "cudnn" if jax.default_backend() == "gpu" and dtype in ("bfloat16", "float16") else "xla"


def prepare(cfg: policy.PolicyConfig, dtype: str = "bfloat16", attn_impl: str = "auto",
            scan_layers: bool | None = None, head_attn_impl: str | None = None) -> policy.PolicyConfig:
    """The config as profiled: params and compute in `dtype`, attention kernels (vision + LM, and
    optionally another one for the head's short query blocks), a FAST tokenizer."""
    dtype = _dtype_name(dtype)
    impl = resolve_attn_impl(attn_impl, dtype)
    lm = dataclasses.replace(cfg.language, attn_impl=impl,
                             scan_layers=cfg.language.scan_layers if scan_layers is None else scan_layers)
    cfg = dataclasses.replace(cfg, param_dtype=dtype, compute_dtype=dtype, language=lm,
                              vision=dataclasses.replace(cfg.vision, attn_impl=impl),
                              head=dataclasses.replace(cfg.head, attn_impl=head_attn_impl))
    if cfg.substrate == "fast" and cfg.fast_tokenizer is None:
        cfg = policy.with_fast_tokenizer(cfg, fast_head.synthetic_tokenizer(cfg.fast))
    return cfg


def random_params(cfg: policy.PolicyConfig, seed: int = 0) -> policy.Params:
    """Params of `policy.create`'s structure, shapes and dtypes, created on the default device: matrices
    N(0, 0.02), vectors (norm scales, biases) ones. Latency needs real sizes, not a trained init: one
    small jitted fill per distinct shape (~20 at l/l/l, a few seconds to compile) instead of one program
    for all of `create` (~30 s). An RBG key: XLA compiles RngBitGenerator far faster than threefry."""
    shapes = jax.eval_shape(lambda k: policy.create(k, cfg), jax.random.key(0, impl="unsafe_rbg"))
    leaves, treedef = jax.tree.flatten(shapes)
    keys = jax.random.split(jax.random.key(seed, impl="unsafe_rbg"), len(leaves))
    return jax.tree.unflatten(treedef, [_fill(k, x.shape, x.dtype) for k, x in zip(keys, leaves)])


@functools.partial(jax.jit, static_argnums=(1, 2))
def _fill(key: jax.Array, shape: tuple[int, ...], dtype) -> jax.Array:
    if not jnp.issubdtype(dtype, jnp.floating):
        return jnp.zeros(shape, dtype)
    if len(shape) < 2:
        return jnp.ones(shape, dtype)
    return (0.02 * jax.random.normal(key, shape, jnp.float32)).astype(dtype)


class Layout(NamedTuple):
    """How the timed params are laid out. fuse: fused projections (policy.fuse_projections); scan: LM
    layers scanned, stacked once outside the call so the scan does not re-stack (copy) every weight in
    each call; stack: vision and LM layers stacked per weight kind (policy.stack_layers: ~70 arrays per
    call instead of ~900); vec: each layer's 1-D weights in one array (policy.pack_vectors: ~340 arrays,
    nothing sliced but vectors)."""
    fuse: bool = False
    scan: bool = False
    stack: bool = False
    vec: bool = False


LAYOUTS = {"unfused": Layout(), "fused": Layout(fuse=True), "scan": Layout(scan=True),
           "fused_scan": Layout(fuse=True, scan=True), "packed": Layout(fuse=True, stack=True),
           "fused_vec": Layout(fuse=True, vec=True)}


def layout_of(name: str) -> Layout:
    if name not in LAYOUTS:
        raise ValueError(f"latency: unknown layout {name!r}; known: {', '.join(LAYOUTS)}")
    return LAYOUTS[name]


def inference_params(params: policy.Params, layout: str) -> policy.Params:
    """The params (as random_params makes them) in a named layout (LAYOUTS)."""
    lay = layout_of(layout)
    if lay.fuse:
        params = policy.fuse_projections(params)
    if lay.vec:
        params = policy.pack_vectors(params)
    if lay.stack:
        params = policy.stack_layers(params)
    if lay.scan:
        params = {**params, "language": language.stack_layers(params["language"])}
    return params


def latency_obs(cfg: policy.PolicyConfig, batch: int = 1, seed: int = 0) -> dict[str, jax.Array]:
    """A pre-tokenized observation with every instruction token valid (the full 512 + 48 prefix)."""
    obs = policy.fake_obs(cfg, batch, jax.random.PRNGKey(seed))
    obs["token_mask"] = jnp.ones_like(obs["token_mask"])
    return jax.device_put(obs)


def time_fn(fn: Callable[[], Any], runs: int, warmup: int) -> tuple[list[float], Any]:
    """Call fn `warmup` times, then time `runs` calls, each waited on with block_until_ready (ms)."""
    if runs < 1 or warmup < 0:
        raise ValueError(f"latency: need runs >= 1 and warmup >= 0, got {runs}, {warmup}")
    out = None
    for _ in range(warmup):
        out = jax.block_until_ready(fn())
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        times.append((time.perf_counter() - t0) * 1e3)
    return times, out


def _summary(times: list[float]) -> dict[str, float]:
    return {"mean_ms": statistics.fmean(times), "std_ms": statistics.pstdev(times) if len(times) > 1 else 0.0,
            "min_ms": min(times), "median_ms": statistics.median(times)}


def profile(cfg: policy.PolicyConfig, dtype: str = "bfloat16", runs: int = 100, warmup: int = 10,
            *, attn_impl: str = "auto", layout: str = "unfused", head_attn_impl: str | None = None,
            seed: int = 0, base_params: policy.Params | None = None, batch: int = 1) -> dict:
    """Latency of `policy.act` at `batch` (the paper's protocol: 1; larger batches are what an evaluation
    with the policy in the loop runs, see `chunks_per_s`) with the params in `layout` (LAYOUTS);
    `base_params`: reuse these random params (random_params' layout and dtype) instead of drawing new
    ones, to time several layouts or batches in one process."""
    lay = layout_of(layout)
    cfg = prepare(cfg, dtype, attn_impl, lay.scan, head_attn_impl)
    raw = random_params(cfg, seed) if base_params is None else base_params
    params = inference_params(raw, layout)
    jax.block_until_ready(params)
    obs = latency_obs(cfg, batch, seed)
    key = jax.random.PRNGKey(seed)
    act = jax.jit(policy.act, static_argnums=1)
    t0 = time.perf_counter()
    out = jax.block_until_ready(act(params, cfg, obs, key))
    compile_s = time.perf_counter() - t0
    # Counted on the unrolled program: XLA's analysis counts a loop body once, not once per layer.
    flat = dataclasses.replace(cfg, language=dataclasses.replace(cfg.language, scan_layers=False))
    unrolled = {"scan": "unfused", "fused_scan": "fused"}.get(layout, layout)
    flops = program_flops(jax.jit(policy.act, static_argnums=1),
                          jax.eval_shape(lambda p: inference_params(p, unrolled), raw), flat, obs, key)
    del raw
    times, out = time_fn(lambda: act(params, cfg, obs, key), runs, warmup)
    chunk, aux = out
    if chunk.shape != (batch, cfg.chunk, cfg.action_dim) or not bool(jnp.all(jnp.isfinite(chunk))):
        raise RuntimeError(f"latency: act returned a bad chunk {chunk.shape} for {cfg.substrate}")
    res = {"substrate": cfg.substrate, "scale": cfg.scale, "dtype": cfg.compute_dtype, "impl": "jax",
           **_summary(times), "params": policy.count_params(params), "runs": runs, "warmup": warmup,
           "compile_s": compile_s, "attn_impl": cfg.language.attn_impl,
           "head_attn_impl": cfg.head.attn_impl or cfg.language.attn_impl,
           "scan_layers": cfg.language.scan_layers, "fused": lay.fuse, "stacked": lay.stack,
           "vectors_packed": lay.vec, "layout": layout, "batch": batch, "chunk": cfg.chunk, "flops": flops}
    res["chunks_per_s"] = batch / (res["mean_ms"] * 1e-3)
    if flops:
        res["tflop_per_s"] = flops / (res["mean_ms"] * 1e-3) / 1e12
    if "decode_steps" in aux:
        res["decode_steps"] = int(aux["decode_steps"])
    return res


def program_flops(fn, *args) -> float | None:
    """FLOPs of one call as XLA's cost analysis counts them on the lowered (pre-optimization) HLO, where
    every dot is still a dot (None where the backend gives none). The compiled module's analysis is not
    used: on GPU it misses the GEMMs that became cuBLAS custom calls (it counted 0.26 of 3.57 TFLOP for
    EffVLA l/l/l). A loop body counts once (FAST's decode loop: one step). With the mean time this gives
    the achieved TFLOP/s."""
    try:
        cost = fn.lower(*args).cost_analysis()
        cost = cost[0] if isinstance(cost, (list, tuple)) else cost
        return float(cost.get("flops")) if cost and cost.get("flops") else None
    except Exception:  # cost analysis is best-effort diagnostics, never a reason to fail a timing
        return None


def prefix_forward(params: policy.Params, cfg: policy.PolicyConfig, obs: dict):
    """The V+L prefix alone: vision on every image, projector, LM prefill -> (hidden, per-layer KV)."""
    dtype = policy.as_dtype(cfg.compute_dtype)
    p = policy.cast(params, dtype)
    embeds, positions, valid = policy.build_prefix(p, cfg, obs, dtype)
    mask = language.attention_mask(valid, valid, causal=True)
    return language.forward(p["language"], cfg.language, embeds, positions, mask)


def profile_prefix(cfg: policy.PolicyConfig, dtype: str = "bfloat16", runs: int = 100, warmup: int = 10,
                   *, attn_impl: str = "auto", layout: str = "unfused", seed: int = 0,
                   outputs: str = "kv") -> dict:
    """Latency of the V+L prefix (no head), for the comparison against HF transformers.
    outputs "kv": returns the hidden states and every layer's KV cache (what HF returns with
    use_cache=True); "scalar": the same computation reduced to one number."""
    lay = layout_of(layout)
    cfg = prepare(dataclasses.replace(cfg, proprio_dim=0), dtype, attn_impl, lay.scan)
    params = random_params(cfg, seed)
    params = inference_params({k: v for k, v in params.items() if k != "head"}, layout)
    obs = latency_obs(cfg, 1, seed)
    def reduced(params, cfg, obs):
        # The same work with one scalar out: if this is much faster, the cost is in the outputs.
        hidden, kvs = prefix_forward(params, cfg, obs)
        return hidden.astype(jnp.float32).sum() + sum(k.astype(jnp.float32).sum() + v.astype(jnp.float32).sum()
                                                      for k, v in kvs)

    fn = jax.jit(reduced if outputs == "scalar" else prefix_forward, static_argnums=1)
    t0 = time.perf_counter()
    jax.block_until_ready(fn(params, cfg, obs))
    compile_s = time.perf_counter() - t0
    flops = program_flops(fn, params, cfg, obs)
    times, _ = time_fn(lambda: fn(params, cfg, obs), runs, warmup)
    res = {"substrate": "prefix", "scale": cfg.scale, "dtype": cfg.compute_dtype, "impl": "jax",
           **_summary(times), "params": policy.count_params(params), "runs": runs, "warmup": warmup,
           "compile_s": compile_s, "attn_impl": cfg.language.attn_impl,
           "scan_layers": cfg.language.scan_layers, "fused": lay.fuse, "layout": layout, "batch": 1,
           "prefix_outputs": outputs,
           "prefix_tokens": cfg.num_vision_tokens + cfg.max_text_tokens, "flops": flops}
    if flops:
        res["tflop_per_s"] = flops / (res["mean_ms"] * 1e-3) / 1e12
    return res


# ----------------------------------------------------------------------------- records / CLI

def parse_batches(text: str) -> list[int]:
    """'1,8,64' -> [1, 8, 64] (ascending, so an out-of-memory size ends the sweep); one-line errors."""
    try:
        sizes = sorted({int(x) for x in text.split(",") if x.strip()})
    except ValueError:
        raise SystemExit(f"eval.py latency: --batches wants a comma list of integers, got {text!r}") from None
    if not sizes or sizes[0] < 1:
        raise SystemExit(f"eval.py latency: --batches sizes must be >= 1, got {text!r}")
    return sizes


def _out_of_memory(e: Exception) -> bool:
    return "RESOURCE_EXHAUSTED" in str(e) or "out of memory" in str(e).lower()


def parse_layouts(args: argparse.Namespace) -> list[str]:
    """--layouts, else the one layout --fuse-projections / --scan-layers name."""
    if not args.layouts:
        if args.scan_layers:
            return ["fused_scan" if args.fuse_projections else "scan"]
        return ["fused" if args.fuse_projections else "unfused"]
    names = [n for n in args.layouts.split(",") if n]
    bad = [n for n in names if n not in LAYOUTS]
    if bad or not names:
        raise SystemExit(f"latency: unknown layout(s) {bad or args.layouts!r}; known: {', '.join(LAYOUTS)}")
    return names


def git_commit() -> str:
    """The checkout's commit: $EFFVLA_COMMIT where set (a copy of the tree without .git, e.g. the GPU
    machine's; as mjx_tasks.assets.paths.git_commit), else git's, else "unknown"."""
    if os.environ.get("EFFVLA_COMMIT"):
        return os.environ["EFFVLA_COMMIT"]
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True,
                              cwd=os.path.dirname(os.path.abspath(__file__))).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def record(result: dict, command: str, tag: str | None = None) -> dict:
    """A benchmark record: the result plus device, date, git_commit, command (DESIGN.md)."""
    dev = jax.devices()[0]
    extra = {"tag": tag, "xla_flags": os.environ.get("XLA_FLAGS", "")} if tag else {}
    return {**extra, "device": getattr(dev, "device_kind", str(dev)), "date": datetime.datetime.now(
        datetime.timezone.utc).isoformat(timespec="seconds"), "git_commit": git_commit(),
        "command": command, "jax": jax.__version__, **result}


def append_jsonl(path: str, records: list[dict]) -> None:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "a") as f:
        for r in records:
            f.write(json.dumps(r) + "\n")


def format_table(results: list[dict]) -> str:
    head = f"{'substrate':<12} {'scale':<8} {'dtype':<9} {'impl':<14} {'batch':>6} {'mean ms':>9} {'std ms':>8} " \
           f"{'chunks/s':>10} {'params':>9} {'compile s':>9}"
    lines = [head, "-" * len(head)]
    for r in results:
        impl = r["impl"] + (f"/{r['layout']}" if r.get("layout", "unfused") != "unfused" else "")
        if r.get("prefix_outputs"):                  # the two prefix rows: KV cache out vs a scalar out
            impl += f" ->{r['prefix_outputs']}"
        lead = f"{r['substrate']:<12} {r['scale']:<8} {r['dtype']:<9} {impl:<14} {r.get('batch', 1):>6} "
        if r.get("fits") is False:
            lines.append(lead + "does not fit in device memory")
            continue
        lines.append(lead + f"{r['mean_ms']:>9.2f} {r['std_ms']:>8.2f} {r.get('chunks_per_s', float('nan')):>10.1f} "
                     f"{r['params'] / 1e6:>8.1f}M {r.get('compile_s', float('nan')):>9.1f}")
    return "\n".join(lines)


def cells(args: argparse.Namespace) -> list[tuple[str, str]]:
    if args.all:
        if args.scale in scales.OURS:                    # CPU smoke run of the same table
            return [(s, args.scale) for s in policy.SUBSTRATES]
        return scales.paper_cells()
    if not args.substrate:
        raise SystemExit("latency: give --substrate S (and --scale V/L/A) or --all")
    return [(args.substrate, args.scale)]


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="eval.py latency", description=__doc__.split("\n\n")[0])
    ap.add_argument("--substrate", choices=policy.SUBSTRATES)
    ap.add_argument("--scale", default="l/l/l", help="V/L/A (s|m|l|g each), or tiny / sim")
    ap.add_argument("--dtype", default="bf16", choices=sorted(DTYPE_NAMES))
    ap.add_argument("--all", action="store_true", help="8 substrates at l/l/l + the V/L/A sweeps")
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--attn-impl", default="auto", choices=("auto",) + language.ATTN_IMPLS)
    ap.add_argument("--head-attn-impl", choices=language.ATTN_IMPLS,
                    help="attention kernel of the head / FAST decode steps (default: as the LM)")
    ap.add_argument("--scan-layers", action="store_true", help="lax.scan over LM layers")
    ap.add_argument("--prefix", action="store_true", help="also time the V+L prefix alone")
    ap.add_argument("--fuse-projections", action="store_true",
                    help="fused q/k/v and gate/up GEMMs (policy.fuse_projections), the inference layout")
    ap.add_argument("--layouts", default=None,
                    help=f"comma-separated param layouts timed on the same random weights in one process, of "
                         f"{', '.join(LAYOUTS)} (overrides --fuse-projections / --scan-layers)")
    ap.add_argument("--batches", default="1",
                    help="comma list of batch sizes (the paper's latency is batch 1); sizes past the first that "
                         "runs out of device memory are recorded as fits=false and skipped")
    ap.add_argument("--out", help="append one JSON line per measurement to this file")
    ap.add_argument("--tag", default=None, help="label stored in every record (e.g. the XLA flags tried)")
    return ap


def main(argv: list[str] | None = None, command: str | None = None) -> list[dict]:
    """Profile the requested cells, print the table, append records to --out. Returns the records."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    command = command or "python eval.py latency " + " ".join(argv)
    todo = cells(args)
    layouts = parse_layouts(args)
    results = []

    def keep(r: dict) -> None:
        results.append(record(r, command, args.tag))
        if args.out:  # per measurement, so a run stopped at a time limit keeps what it measured
            append_jsonl(args.out, results[-1:])

    batches = parse_batches(args.batches)
    for sub, scale in todo:
        cfg = scales.make_config(sub, scale)
        many = len(layouts) > 1 or len(batches) > 1
        base = random_params(prepare(cfg, args.dtype), 0) if many else None
        for layout in layouts:
            for i, b in enumerate(batches):
                try:
                    r = profile(cfg, args.dtype, args.runs, args.warmup, attn_impl=args.attn_impl, layout=layout,
                                head_attn_impl=args.head_attn_impl, base_params=base, batch=b)
                except Exception as e:  # noqa: BLE001 - only device-memory exhaustion is a result
                    if not _out_of_memory(e):
                        raise
                    for big in batches[i:]:
                        keep({"substrate": sub, "scale": scale, "dtype": args.dtype, "impl": "jax", "layout": layout,
                              "batch": big, "fits": False, "error": str(e).splitlines()[0][:200]})
                    print(f"[latency] {sub} {scale} {layout}: batch {b} does not fit; larger batches skipped",
                          file=sys.stderr)
                    break
                keep({**r, "fits": True})
                print(format_table(results[-1:]).splitlines()[-1], flush=True)
        del base
    if args.prefix:
        scale = todo[0][1] if args.scale in scales.OURS else "l/l/l"
        for outputs in ("kv", "scalar"):
            keep(profile_prefix(scales.make_config("effvla", scale), args.dtype, args.runs, args.warmup,
                                attn_impl=args.attn_impl, layout=layouts[0], outputs=outputs))
    print()
    print(format_table(results))
    return results


if __name__ == "__main__":
    main()
