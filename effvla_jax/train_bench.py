"""The synthetic train step that `train.py bench` times and bench/train_trace.py profiles: random init
params, fake observations (or random demo-sized frames fed as training feeds them: `bench_feed`), fp32
masters, and XLA's FLOP count for MFU. Also the file barrier that lets several bench processes sharing one
GPU time the same seconds (bench/train_session.sh bench:sim:pair). `main` is `python train.py bench`:
throughput and MFU of that step per batch size, one record each (an out-of-memory size is a record too)."""
from __future__ import annotations

import argparse
import gc
import json
import os
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from effvla_jax import optim, policy, scales
from effvla_jax import train_data as TD
from effvla_jax import train_step as TS
from effvla_jax.heads import fast as fh
from effvla_jax.latency import git_commit
from effvla_jax.train_data import ActionNorm, Batcher, fast_ids_host
from effvla_jax.train_feed import device_table, step_feed
from effvla_jax.train_run import on_gpu, peak_flops


def flops_per_step(cfg: policy.PolicyConfig, opt_cfg: optim.AdamWConfig, mask: Any, aug: TS.AugmentConfig,
                   params: Any, opt_state: Any, batch: dict, *, batch_size: int, accum: int, seed: int) -> float | None:
    """XLA's FLOPs of one update: the accum=1 step on one micro-batch, times accum (XLA counts a scan
    body once); falls back to the analytic estimate."""
    micro = batch_size // accum
    mb = jax.tree.map(lambda x: jax.ShapeDtypeStruct((micro,) + x.shape[1:], x.dtype), batch)
    fn = TS.make_train_step(cfg, opt_cfg, mask, 1, aug, seed, donate=False)
    sp = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), (params, opt_state))
    try:
        cost = fn.lower(sp[0], sp[1], mb, jnp.int32(0), jnp.int32(opt_cfg.total_steps)).cost_analysis()
        cost = cost[0] if isinstance(cost, (list, tuple)) else cost
        f = float(cost["flops"]) if cost and cost.get("flops") else None
    except Exception:  # noqa: BLE001 - best effort
        f = None
    if not f:
        f = TS.analytic_flops(cfg, params, mask, micro)
    return f * accum


def synthetic_config(substrate: str, scale: str, compute_dtype: str, scan_layers: bool = False,
                     attn_impl: str | None = None, full_vocab: bool = False) -> policy.PolicyConfig:
    """The config `bench` and bench/train_trace.py train: fp32 masters, FAST with a synthetic tokenizer."""
    cfg = scales.make_config(substrate, scale, compute_dtype=compute_dtype, param_dtype="float32",
                             scan_layers=True if scan_layers else None, attn_impl=attn_impl,
                             **({"token_map": None} if full_vocab else {}))
    if cfg.substrate == "fast":
        cfg = policy.with_fast_tokenizer(cfg, fh.synthetic_tokenizer(cfg.fast))
    return cfg


SYNTHETIC_TOTAL_STEPS = 1000   # the LR schedule's length for synthetic steps (bench, bench/train_trace.py)


def synthetic_step(cfg: policy.PolicyConfig, batch_size: int, accum: int, fsdp: bool, mask: Any,
                   batch: dict | None = None, from_table: bool = False, members: int = 1
                   ) -> tuple[Any, Any, Any, dict, float | None]:
    """(train step fn, params, optimiser state, device batch, FLOPs per step) on a synthetic batch of random
    init params and fake observations (or the host `batch` given): what `bench` times and
    bench/train_trace.py profiles. `from_table`: the step gathers its batch from a frame table. `members`:
    that many models (inits of seeds 0..K-1) stacked on a leading axis and stepped together on one device
    (train_step.make_train_step); the batch is placed as one model's run places it."""
    if members > 1 and jax.device_count() != 1:
        raise SystemExit(f"train.py bench: --members runs on one device; this process sees {jax.device_count()}")
    inits = [policy.create(jax.random.PRNGKey(k), cfg) for k in range(members)]
    states = [optim.init(p, mask) for p in inits]
    batch = synthetic_batch(cfg, batch_size) if batch is None else batch
    shard = TS.shardings(TS.make_mesh(), inits[0], states[0], batch, fsdp=fsdp)
    oc = optim.AdamWConfig(lr=1e-5, warmup_steps=0, total_steps=SYNTHETIC_TOTAL_STEPS)
    flops = flops_per_step(cfg, oc, mask, TS.AugmentConfig(), inits[0], states[0], batch,
                           batch_size=batch_size, accum=accum, seed=0)
    if members == 1:
        params, opt_state = jax.device_put(inits[0], shard[0]), jax.device_put(states[0], shard[1])
        fn = TS.make_train_step(cfg, oc, mask, accum, TS.AugmentConfig(), 0, shard, from_table=from_table)
    else:
        stack = lambda trees: jax.tree.map(lambda *xs: jnp.stack(xs), *trees)  # noqa: E731
        params, opt_state = jax.device_put(stack(inits)), jax.device_put(stack(states))
        fn = TS.make_train_step(cfg, oc, mask, accum, TS.AugmentConfig(), 0, None, from_table=from_table,
                                members=members)
    return fn, params, opt_state, jax.device_put(batch, shard[2]), flops * members if flops else None


def synthetic_batch(cfg: policy.PolicyConfig, batch_size: int) -> dict:
    batch = {k: np.asarray(v) for k, v in policy.fake_obs(cfg, batch_size).items()}
    batch["actions"] = np.random.default_rng(0).uniform(-1, 1, (batch_size, cfg.chunk, cfg.action_dim)
                                                        ).astype(np.float32)
    if cfg.substrate == "fast":
        batch["fast_tokens"], batch["fast_mask"] = fast_ids_host(cfg, batch["actions"])
    return batch


def bench_feed(kind: str, cfg: policy.PolicyConfig, batch_size: int, accum: int, fsdp: bool, mask: Any,
               frames: int, members: int = 1) -> tuple[Any, Any, Any, Any, float | None]:
    """(step fn, params, opt state, feed(step) -> the step's data arguments, FLOPs) for `bench --feed`:
    device = one batch already on the device (the step alone); host = a batch prepared and sent from the host
    each step, as training does with --data-on-device off; table = the frame table on the device and B
    indices sent each step (--data-on-device on). host and table read `frames` random demo-sized frames.
    `members`: that many models stepped together on each batch (synthetic_step)."""
    if kind == "device":
        fn, params, opt_state, dev_b, flops = synthetic_step(cfg, batch_size, accum, fsdp, mask, members=members)
        return fn, params, opt_state, lambda step: (dev_b,), flops
    batcher = Batcher(TD.RandomFrames(frames, cfg), cfg, ActionNorm(), batch_size, 0)
    fn, params, opt_state, dev_b, flops = synthetic_step(cfg, batch_size, accum, fsdp, mask,
                                                         batcher.make(0), from_table=kind == "table",
                                                         members=members)
    sh = jax.tree.map(lambda x: x.sharding, dev_b)
    table = device_table("on", batcher, sh) if kind == "table" else None
    return fn, params, opt_state, step_feed(batcher, table, sh), flops


def parse_members(text: str) -> list[int]:
    """--members '1,2' -> [1, 2]; one-line errors."""
    try:
        ks = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        ks = []
    if not ks or min(ks) < 1:
        raise SystemExit(f"train.py bench: --members wants a comma list of counts >= 1, got {text!r}")
    return ks


def tree_gib(tree: Any) -> float:
    """Bytes of a pytree's arrays, in GiB."""
    return sum(int(np.prod(x.shape)) * np.dtype(x.dtype).itemsize for x in jax.tree.leaves(tree)) / 2**30


def parse_barrier(spec: str | None) -> tuple[Path, int] | None:
    """--barrier DIR:N -> (DIR, N)."""
    if spec is None:
        return None
    d, sep, n = spec.rpartition(":")
    if not sep or not d or not n.isdigit() or int(n) < 1:
        raise SystemExit(f"train.py bench: --barrier wants DIR:N (N >= 1 processes), got {spec!r}")
    return Path(d), int(n)


def arrive_at_barrier(root: Path, name: str) -> Path:
    """Mark this process as arrived at barrier `name` under `root` (also on failure, so no one waits for it)."""
    d = root / name
    d.mkdir(parents=True, exist_ok=True)
    (d / f"{os.getpid()}").touch()
    return d


def wait_at_barrier(root: Path, n: int, name: str, timeout_s: float = 900.0) -> float:
    """Arrive at barrier `name` under `root` and wait until `n` processes have (seconds waited)."""
    d = arrive_at_barrier(root, name)
    t0 = time.perf_counter()
    while len(list(d.iterdir())) < n:
        if time.perf_counter() - t0 > timeout_s:
            raise SystemExit(f"train.py bench: only {len(list(d.iterdir()))} of {n} processes reached {d} "
                             f"in {timeout_s:.0f} s")
        time.sleep(0.05)
    return time.perf_counter() - t0


def time_feed(fn: Any, params: Any, opt_state: Any, feed: Any, steps: int,
              barrier: tuple[Path, int] | None = None, name: str = "b") -> dict:
    """Two warm-up steps (compilation), then `steps` timed ones: {compile_s, step_ms, loss[, barrier_wait_s]}.
    With `barrier`, every process waits there after its warm-up, so that benches sharing a GPU time the same
    seconds."""
    total = jnp.int32(SYNTHETIC_TOTAL_STEPS)
    rec: dict[str, Any] = {}
    t0 = time.perf_counter()
    for s in range(2):
        params, opt_state, m = fn(params, opt_state, *feed(s), jnp.int32(s), total)
    jax.block_until_ready(m)
    rec["compile_s"] = time.perf_counter() - t0
    if barrier:
        rec["barrier_wait_s"] = wait_at_barrier(*barrier, name)
    t0 = time.perf_counter()
    for s in range(steps):
        params, opt_state, m = fn(params, opt_state, *feed(s + 2), jnp.int32(s + 2), total)
    jax.block_until_ready(m)
    rec.update(step_ms=(time.perf_counter() - t0) / steps * 1e3, loss=float(jnp.mean(m["loss"])))   # members: mean
    return rec


def main(argv: list[str]) -> list[dict]:
    """Throughput on synthetic batches (no demos needed): one record per batch size."""
    p = argparse.ArgumentParser(prog="train.py bench")
    p.add_argument("--substrate", default="effvla", choices=policy.SUBSTRATES)
    p.add_argument("--scale", default="sim")
    p.add_argument("--stage", default="B", choices=["A", "B"])
    p.add_argument("--batches", default="64", help="comma list of global batch sizes to try (OOM recorded)")
    p.add_argument("--accum", type=int, default=1)
    p.add_argument("--steps", type=int, default=10, help="timed steps after 2 warm-up steps")
    p.add_argument("--fsdp", action="store_true")
    p.add_argument("--scan-layers", action="store_true")
    p.add_argument("--attn-impl", default=None)
    p.add_argument("--compute-dtype", default=None)
    p.add_argument("--peak-tflops", type=float, default=None)
    p.add_argument("--record", default=None, help="append one JSON line per batch size here")
    p.add_argument("--full-vocab", action="store_true",
                   help="the full Qwen2.5 vocabulary instead of the scale's reduced one (sim: effvla_jax/vocab.py)")
    p.add_argument("--tag", default=None, help="a label stored in each record (e.g. 'pair' for --barrier runs)")
    p.add_argument("--feed", default="device", choices=["device", "host", "table"],
                   help="device: one batch kept on the device (the step alone); host: batches prepared and sent "
                        "each step (--data-on-device off); table: gathered from a frame table on the device")
    p.add_argument("--frames", type=int, default=16384, help="--feed host|table: random frames to draw from")
    p.add_argument("--members", default="1",
                   help="comma list: models of this config stacked and updated together on each batch (one device); "
                        "against 1, whether stacking seeds or substrates of one architecture fills the device better")
    p.add_argument("--barrier", default=None, metavar="DIR:N",
                   help="after warm-up, wait until N processes have reached DIR before timing, so that benches "
                        "sharing one GPU time the same seconds (bench/train_session.sh bench:sim:pair)")
    a = p.parse_args(argv)
    barrier = parse_barrier(a.barrier)
    dt_name = a.compute_dtype or ("bfloat16" if on_gpu() else "float32")
    cfg = synthetic_config(a.substrate, a.scale, dt_name, a.scan_layers, a.attn_impl, a.full_vocab)
    mask = TS.stage_mask(a.stage)
    peak = peak_flops(a.peak_tflops)
    recs = []
    members = parse_members(a.members)
    for B, K in [(int(x), k) for x in a.batches.split(",") for k in members]:
        name = f"b{B}" if K == 1 else f"b{B}m{K}"          # the barrier each size's processes meet at
        rec: dict[str, Any] = {"substrate": a.substrate, "scale": cfg.scale, "stage": a.stage, "batch": B,
                               "accum": a.accum, "devices": jax.local_device_count(),
                               "scan_layers": a.scan_layers, "attn_impl": a.attn_impl or "xla",
                               "device": jax.devices()[0].device_kind, "compute_dtype": dt_name, "fsdp": a.fsdp,
                               "vocab_size": cfg.language.vocab_size, "date": time.strftime("%Y-%m-%d"),
                               "git_commit": git_commit(), "command": "python train.py bench " + " ".join(argv),
                               **({"tag": a.tag} if a.tag else {}), **({"feed": a.feed} if a.feed != "device" else {}),
                               **({"members": K} if members != [1] else {})}
        try:
            fn, params, opt_state, feed, flops = bench_feed(a.feed, cfg, B, a.accum, a.fsdp, mask, a.frames, K)
            rec["params_m"] = policy.count_params(params) / K / 1e6   # per model; before the steps donate buffers
            # what the step holds before activations: fp32 masters, AdamW's two moments (frozen parts: none)
            rec["params_gb"], rec["opt_state_gb"] = tree_gib(params), tree_gib(opt_state)
            rec.update(time_feed(fn, params, opt_state, feed, a.steps, barrier, name))
            dt = rec["step_ms"] / 1e3
            rec.update(fits=True, samples_per_s=K * B / dt, flops_per_step=flops,     # over all the models
                       tflops=flops / dt / 1e12 if flops else None,
                       mfu=flops / dt / peak if flops and peak else None)
            try:
                ms = jax.devices()[0].memory_stats() or {}
                rec["peak_mem_gb"] = ms.get("peak_bytes_in_use", 0) / 2**30 or None
            except Exception:  # noqa: BLE001
                pass
        except Exception as e:  # noqa: BLE001 - OOM is a result here, not a crash
            if barrier and "barrier_wait_s" not in rec:
                arrive_at_barrier(barrier[0], name)
            msg = str(e)
            if "RESOURCE_EXHAUSTED" not in msg and "out of memory" not in msg.lower():
                raise
            rec.update(fits=False, error=msg.splitlines()[0][:300], samples_per_s=None, mfu=None)
        finally:
            params = opt_state = feed = fn = None     # free the device buffers before the next size
            gc.collect()
        print(json.dumps(rec), flush=True)
        recs.append(rec)
        if a.record:
            Path(a.record).parent.mkdir(parents=True, exist_ok=True)
            with open(a.record, "a") as f:
                f.write(json.dumps(rec) + "\n")
        jax.clear_caches()
    return recs
