"""Behaviour cloning of any substrate at any scale on expert demonstrations.

    python train.py demos --suites libero_spatial,libero_object --out data/demos/so      # generate demos
    python train.py --substrate effvla --scale sim --stage B --data data/demos/so --out runs/effvla_sim \
        --batch 64 --steps 20000 [--minutes 10] [--init CKPT] [--resume]
    python train.py bench --substrate effvla --scale sim --batches 64,128 --record bench/results/train.jsonl
    python train.py record-success --ckpt RUN/final --summary EVAL.json --suite S   # policy_success.jsonl
    python train.py cast-ckpt --ckpt RUN/final --out BACKBONE [--dtype bfloat16]   # half-size copy (--backbone)

Stage A trains the action head (+ projector) with V and L frozen (optimiser masks); stage B trains
everything. Losses come from effvla_jax.policy.loss (L1, flow matching, FAST next-token). Masters are
fp32, compute bf16 (fp32 on CPU by default); the batch is split over all devices (jax.sharding,
`--fsdp` also splits the large parameters); `--accum` micro-batches are summed per update. Across hosts
(`--coordinator HOST:PORT --num-processes N --process-id I`, one process per host; effvla_jax/multihost.py)
the mesh holds every process's devices, each process feeds its rows of the global batch, and process 0
writes the run directory: the same program, so the same updates as one process over as many devices.

Run directory (--out): args.json, log.jsonl (one line per --log-every steps: loss, grad_norm, lr,
step_time_s, samples_per_s, mfu, ...), ckpt/step_XXXXXXX/ (effvla_jax.checkpoint directories with the
optimiser state; the last --keep are kept), ckpt/LATEST (name of the newest), final/ (the end
checkpoint, what `eval.py --policy ckpt:RUN/final` loads). `--resume` continues from ckpt/LATEST bit for
bit: batches and RNG streams are functions of (seed, step) and the LR schedule is stored.
`--eval-every N` evaluates the current params every N steps through eval.py in-process (unperturbed,
--eval-suite, --eval-episodes per task) and logs eval_success_rate (each eval recompiles its rollout).
With `--minutes M` the run measures its step time during warm-up, fixes the step count that fits the
budget (the cosine schedule then ends at the budget) and stops at the budget in any case.
"""
from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import math
import os
import platform
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from effvla_jax import checkpoint, multihost, optim, policy, scales
from effvla_jax import train_step as TS
from effvla_jax import train_data as TD
from effvla_jax.train_data import ActionNorm, Batcher, obs_meta
from mjx_tasks.assets import paths

PEAK_BF16_TFLOPS = {"H100": 989.4, "H200": 989.4, "H800": 989.4, "A100": 312.0, "L40S": 362.0, "RTX 5090": 209.5}


def peak_flops(override: float | None) -> float | None:
    """Dense bf16 peak of all the run's devices (every process's), or None where unknown (CPU)."""
    if override:
        return override * 1e12 * jax.device_count()
    kind = jax.devices()[0].device_kind
    for k, v in PEAK_BF16_TFLOPS.items():
        if k in kind:
            return v * 1e12 * jax.device_count()
    return None


def on_gpu() -> bool:
    return jax.devices()[0].platform == "gpu"


# The frame table may take this share of one device's memory (the rest is the model's).
TABLE_MEMORY_SHARE = 0.35


def device_table(mode: str, batcher: Batcher, batch_shardings: Any) -> dict | None:
    """The demo frames as a table on every device (`--data-on-device`), or None for batches sent from the
    host each step. auto: on for a single process whose table fits TABLE_MEMORY_SHARE of a device's memory
    (a device that reports none, like the CPU, counts as fitting) and of the host's; on: the same without
    the memory tests."""
    if mode == "off":
        return None
    if jax.process_count() > 1:
        if mode == "on":
            raise SystemExit("train.py: --data-on-device on needs a single process (each process feeds its own rows)")
        return None
    need = batcher.row_bytes() * len(batcher.data)
    stats = jax.local_devices()[0].memory_stats() or {}
    limit = stats.get("bytes_limit")
    ram = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")   # the table is built on the host first
    for where, size in (("the device's", limit), ("the host's", ram)):
        if mode == "auto" and size and need > TABLE_MEMORY_SHARE * size:
            say(f"[train] data from the host: the frame table ({need / 1e9:.1f} GB) exceeds "
                f"{TABLE_MEMORY_SHARE:.0%} of {where} {size / 1e9:.0f} GB")
            return None
    t0 = time.perf_counter()
    host = TD.frame_table(batcher)
    table = jax.device_put(host, TS.table_shardings(batch_shardings))   # the same keys as a batch
    jax.block_until_ready(table)
    say(f"[train] data on the device: {len(batcher.data)} frames, {need / 1e9:.2f} GB, "
        f"in {time.perf_counter() - t0:.1f} s")
    return table


def step_feed(batcher: Batcher, table: dict | None, batch_shardings: Any) -> Any:
    """feed(step) -> the train step's data arguments: the batch prepared on the host and sent (no table), or
    the device table and the step's frame indices (make_train_step(from_table=True))."""
    if table is None:
        return lambda step: (TS.put_batch(batcher.get(step), batch_shardings, batcher.batch),)
    idx_sharding = jax.tree.leaves(batch_shardings)[0]
    n = len(batcher.data)
    return lambda step: (table, jax.device_put(
        TD.batch_frames(n, batcher.batch, step, batcher.seed).astype(np.int32), idx_sharding))


# ----------------------------------------------------------------------------- args

def parse_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--substrate", default="effvla", choices=policy.SUBSTRATES)
    p.add_argument("--scale", default="sim", help="V/L/A (e.g. l/l/l) or tiny / sim")
    p.add_argument("--stage", default="B", choices=["A", "B"])
    p.add_argument("--data", default=None,
                   help="comma list of demo directories (python train.py demos) and/or expert:SUITE[:TASKS] "
                        "sources, generated by the expert in this process and kept in memory (no disk)")
    p.add_argument("--demo-episodes", type=int, default=50, help="expert: sources: init states per task")
    p.add_argument("--demo-image-every", type=int, default=2, help="expert: sources: an image every K steps")
    p.add_argument("--demo-resolution", type=int, default=128, help="expert: sources: image size in px")
    p.add_argument("--demo-max-steps", type=int, default=None, help=argparse.SUPPRESS)   # tests: short episodes
    p.add_argument("--demo-keep-failed", action="store_true", help=argparse.SUPPRESS)    # tests
    p.add_argument("--union-scenes", action="store_true",
                   help="expert: sources and --eval-suite runs put libero_object's tasks in its union scene "
                        "(one batch and one compilation for the suite instead of one per task)")
    p.add_argument("--out", default=None, help="run directory (default runs/<substrate>-<scale>-<stage>)")
    p.add_argument("--init", default=None, help="start from this checkpoint's params (e.g. the stage-A result)")
    p.add_argument("--backbone", default=None, metavar="CKPT_OR_RUN_DIR",
                   help="vision, projector and LM from this checkpoint (a run directory: its final/) of any "
                        "substrate; VLM-init heads start from its LM's last layers, other heads random; fresh optimiser")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from ckpt/LATEST")
    p.add_argument("--batch", type=int, default=64, help="global batch per optimiser update")
    p.add_argument("--accum", type=int, default=1, help="micro-batches per update (batch / accum each)")
    p.add_argument("--steps", type=int, default=None,
                   help="optimiser updates, the cosine ends here (default 20000; with --minutes: what fits)")
    p.add_argument("--minutes", type=float, default=None,
                   help="training wall-clock budget (compilation included, summed over --resume); fixes the step count")
    p.add_argument("--session-minutes", type=float, default=None,
                   help="checkpoint and exit after this long (fit a job limit); continue with --resume")
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--warmup", type=int, default=None, help="warm-up steps (default min(500, steps / 20), >= 10 with --minutes)")
    p.add_argument("--min-lr-ratio", type=float, default=0.1)
    p.add_argument("--weight-decay", type=float, default=0.0)
    p.add_argument("--clip", type=float, default=1.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--compute-dtype", default=None, help="bfloat16 (GPU default) or float32 (CPU default)")
    p.add_argument("--no-augment", action="store_true")
    p.add_argument("--action-norm", default="none", choices=["none", "q99"],
                   help="none: train on the env actions (eval sends the output as is); q99: normalise "
                        "dims 0-5 by the corpus' 1st/99th percentiles (eval must unnormalise: meta obs.action_norm)")
    p.add_argument("--data-on-device", default="auto", choices=["auto", "on", "off"],
                   help="keep every demo frame on the device and gather batches there (auto: when a single "
                        "process's table fits; off: prepare and send each batch from the host)")
    p.add_argument("--fsdp", action="store_true", help="shard params / moments over devices (large scales)")
    p.add_argument("--fsdp-min-size", type=int, default=1 << 18, help=argparse.SUPPRESS)  # tests: shard small leaves
    p.add_argument("--scan-layers", action="store_true", help="LM layers as one lax.scan (faster compile at l/l/l)")
    p.add_argument("--attn-impl", default=None, help="xla (default) or cudnn (fused GPU attention)")
    p.add_argument("--ckpt-every", type=int, default=1000)
    p.add_argument("--keep", type=int, default=3, help="step checkpoints kept")
    p.add_argument("--log-every", type=int, default=10)
    p.add_argument("--peak-tflops", type=float, default=None, help="per-device peak for MFU (default: by device)")
    p.add_argument("--eval-every", type=int, default=None,
                   help="every N steps, evaluate the newest checkpoint in-process (eval.py, unperturbed) and log "
                        "its success rate to log.jsonl as eval_success_rate")
    p.add_argument("--eval-suite", default="libero_spatial")
    p.add_argument("--eval-episodes", type=int, default=5, help="episodes per task of the periodic eval")
    p.add_argument("--eval-max-steps", type=int, default=None, help=argparse.SUPPRESS)  # tests: short episodes
    p.add_argument("--rerun", default=None, help="also log scalars to this .rrd file (rerun-sdk)")
    p.add_argument("--record", default=None,
                   help="at the end, append this run's throughput (median samples/s, MFU) as one JSON line here")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--verbose", action="store_true", help="also Warp's kernel-module load messages (expert: data)")
    p.add_argument("--stop-at", type=int, default=None, help=argparse.SUPPRESS)   # tests: die after this step
    multihost.add_flags(p)
    a = p.parse_args(argv)

    def bad(msg: str):
        raise SystemExit(f"train.py: {msg}")
    if a.batch < 1 or a.accum < 1 or a.batch % a.accum:
        bad(f"--batch {a.batch} must be a positive multiple of --accum {a.accum}")
    multihost.setup(a, "train.py")      # before the device count below touches the backend
    n = jax.device_count()
    if (a.batch // a.accum) % n:
        where = "local devices" if jax.process_count() == 1 else f"devices of the {jax.process_count()} processes"
        bad(f"micro-batch {a.batch // a.accum} must be divisible by the {n} {where}")
    if a.eval_every and jax.process_count() > 1:
        bad("--eval-every runs in one process; evaluate the run's checkpoints with eval.py (across processes too)")
    try:
        own = ("coordinator", "num_processes", "process_id")
        multihost.check_same("training flags", json.dumps({k: v for k, v in vars(a).items() if k not in own},
                                                          sort_keys=True, default=str))
    except ValueError as e:
        bad(str(e))
    for flag, v, lo in (("--steps", a.steps, 1), ("--ckpt-every", a.ckpt_every, 1), ("--log-every", a.log_every, 1),
                        ("--keep", a.keep, 1), ("--demo-episodes", a.demo_episodes, 1),
                        ("--demo-image-every", a.demo_image_every, 1), ("--demo-resolution", a.demo_resolution, 8),
                        ("--warmup", a.warmup, 0), ("--eval-every", a.eval_every, 1),
                        ("--eval-episodes", a.eval_episodes, 1)):
        if v is not None and v < lo:
            bad(f"{flag} must be >= {lo}, got {v}")
    for flag, v in (("--minutes", a.minutes), ("--session-minutes", a.session_minutes), ("--lr", a.lr)):
        if v is not None and not v > 0:
            bad(f"{flag} must be > 0, got {v}")
    if a.demo_episodes > 50:
        bad(f"--demo-episodes {a.demo_episodes}: LIBERO has 50 fixed init states per task")
    if not a.resume:
        try:
            scales.parse_scale(a.scale)
        except ValueError as e:
            bad(f"--scale {a.scale!r}: {e}")
    a.command = "python train.py " + " ".join(argv)
    if a.verbose:
        import mjx_tasks

        mjx_tasks.set_warp_logging(True)
    return a


def build_config(a: argparse.Namespace) -> policy.PolicyConfig:
    dt = a.compute_dtype or ("bfloat16" if on_gpu() else "float32")
    return scales.make_config(a.substrate, a.scale, compute_dtype=dt, param_dtype="float32",
                              scan_layers=True if a.scan_layers else None, attn_impl=a.attn_impl)


def load_demos(spec: str | None, a: argparse.Namespace):
    """The training corpus of --data: demo directories as they are, `expert:SUITE[:TASKS]` items
    generated now (MJX-warp expert, rendered at --demo-resolution) into memory."""
    from mjx_tasks.assets import demo_format
    from mjx_tasks.expert import demos

    if not spec:
        raise SystemExit("train.py: --data DIR[,DIR...] or expert:SUITE[:TASKS] is required "
                         "(make demos with `python train.py demos`)")
    items = [d.strip() for d in spec.split(",") if d.strip()]
    if not items:
        raise SystemExit(f"train.py: --data {spec!r} names no demo directory or expert: source")
    expert = [d.split(":", 1)[1] for d in items if d.startswith("expert:")]
    sources: list = [d for d in items if not d.startswith("expert:")]
    try:                        # names checked before any simulator is built
        jobs = demos.parse_specs(expert)
    except ValueError as err:
        raise SystemExit(f"train.py: --data expert:{err}") from None
    for d in sources:
        if not Path(d).is_dir():
            raise SystemExit(f"train.py: --data {d}: no such demo directory (make one with `python train.py demos`, "
                             "or use expert:SUITE to generate the demos in memory)")
    if expert:
        t0 = time.perf_counter()
        sources.append(demos.generate_in_memory(
            jobs, episodes=a.demo_episodes, image_every=a.demo_image_every, resolution=a.demo_resolution,
            max_steps=a.demo_max_steps, seed=a.seed, keep_failed=a.demo_keep_failed, union_scenes=a.union_scenes,
            show_progress=not a.quiet and multihost.is_primary()))
        say(f"[train] expert demos of {expert} generated in memory in {time.perf_counter() - t0:.0f} s")
    try:
        return demo_format.DemoSet(sources)
    except demo_format.DemoError as e:
        raise SystemExit(f"train.py: {e}") from None


def backbone_path(spec: str, cfg: policy.PolicyConfig) -> Path:
    """--backbone: the checkpoint (a run directory: its final/, as eval.py resolves it), its vision and
    language configs checked against the new policy's from config.json alone (before any demos are made)."""
    from effvla_jax import backbone_init

    try:                        # BackboneError, CheckpointError and a bad path are ValueErrors: one line
        path = checkpoint.resolve(spec)
        backbone_init.check_checkpoint(path, cfg)
    except ValueError as e:
        raise SystemExit(f"train.py: --backbone {spec}: {e}") from None
    return Path(path)


def load_backbone(path: Path, spec: str, cfg: policy.PolicyConfig, seed: int) -> tuple[dict, dict]:
    """policy.create(seed) with the vision tower, projector and LM of checkpoint `path` and a VLM-init
    head from that LM (effvla_jax.backbone_init); returns (params, where the backbone came from)."""
    from effvla_jax import backbone_init

    try:
        params, info = backbone_init.init_policy(jax.random.PRNGKey(seed), cfg, path)
    except ValueError as e:
        raise SystemExit(f"train.py: --backbone {spec}: {e}") from None
    if multihost.is_primary():
        print(f"[train] --backbone: {', '.join(info['loaded'])} from {info['path']} ({info['substrate']} "
              f"{info['scale']}, step {info['step']}); head: {info['head']}", file=sys.stderr)
    return params, {"given": spec, **info}


def fit_fast(cfg: policy.PolicyConfig, data, norm: ActionNorm, seed: int, n: int = 8192) -> policy.PolicyConfig:
    """Fit the FAST BPE on normalised action chunks of the corpus (a random subset of frames)."""
    from effvla_jax import fast_tokenizer

    idx = np.random.default_rng(seed).choice(len(data), min(n, len(data)), replace=False)
    chunks = norm.normalize(data.get(np.sort(idx), cfg.chunk)["actions"])
    return policy.with_fast_tokenizer(cfg, fast_tokenizer.fit(chunks, cfg.fast))


# ----------------------------------------------------------------------------- run directory

class Run:
    def __init__(self, out: Path):
        self.out = out
        self.ckpt = out / "ckpt"

    def latest(self) -> Path | None:
        f = self.ckpt / "LATEST"
        if not f.is_file():
            return None
        p = self.ckpt / f.read_text().strip()
        if not checkpoint.is_checkpoint(p):
            raise SystemExit(f"train.py: {f} names {p.name}, which is not a complete checkpoint")
        return p

    def save(self, step: int, params, cfg, meta: dict, opt_state, keep: int) -> Path:
        """Every process calls it at the same step (the gather of sharded leaves is collective); process 0
        writes, and all leave together."""
        name = f"step_{step:07d}"
        params, opt_state = multihost.to_host(params), multihost.to_host(opt_state)
        if multihost.is_primary():
            checkpoint.save(self.ckpt / name, params, cfg, meta, extra={"opt_state": opt_state})
            tmp = self.ckpt / "LATEST.tmp"
            tmp.write_text(name)
            tmp.replace(self.ckpt / "LATEST")
            olds = sorted(p for p in self.ckpt.glob("step_*") if p.is_dir() and p.name != name)
            for p in olds[:max(0, len(olds) - (keep - 1))]:
                shutil.rmtree(p, ignore_errors=True)
        multihost.barrier(f"train: checkpoint {name} written")
        return (self.ckpt / name).absolute()

    def save_final(self, params, cfg, meta: dict) -> Path:
        params = multihost.to_host(params)
        if multihost.is_primary():
            checkpoint.save(self.out / "final", params, cfg, meta)
        multihost.barrier("train: final checkpoint written")
        return (self.out / "final").absolute()


def say(msg: str) -> None:
    """A message on stderr, from process 0 only (the others would repeat it)."""
    if multihost.is_primary():
        print(msg, file=sys.stderr)


def log_line(f, rec: dict) -> None:
    f.write(json.dumps(rec) + "\n")
    f.flush()


# ----------------------------------------------------------------------------- training

def _to_float(m: dict) -> dict:
    return {k: float(np.asarray(v)) for k, v in m.items()}


def train(a: argparse.Namespace) -> dict:
    out = Path(a.out or f"runs/{a.substrate}-{a.scale.replace('/', '')}-{a.stage}")
    run = Run(out)
    start_step, meta0, last = 0, {}, None
    backbone = None             # --backbone: where the vision tower, projector and LM came from
    if a.resume:
        last = run.latest()
        if last is None:
            raise SystemExit(f"train.py: --resume but {run.ckpt}/LATEST does not exist")
        params, cfg, meta0 = checkpoint.load(last)
        for k, v in meta0["train"].items():       # the run's own settings win over the command line
            if getattr(a, k) != v:
                say(f"[train] --resume: using the run's {k}={v!r}")
                setattr(a, k, v)
        data = load_demos(a.data, a)
        norm = ActionNorm.from_meta(meta0["obs"]["action_norm"])
        start_step, total = int(meta0["step"]), int(meta0["total_steps"])
        warmup = int(meta0["warmup_steps"])
        backbone = meta0.get("backbone")
    else:
        if (out / "ckpt" / "LATEST").exists():
            raise SystemExit(f"train.py: {out} already holds a run; pass --resume or another --out")
        if a.init and a.backbone:
            raise SystemExit("train.py: --init and --backbone exclude each other (--init already holds a backbone)")
        bb_path = backbone_path(a.backbone, build_config(a)) if a.backbone else None
        data = load_demos(a.data, a)
        norm = ActionNorm.fit(data.all_actions(), a.action_norm)
        if a.init:
            params, cfg, meta_init = checkpoint.load(a.init)
            backbone = meta_init.get("backbone")      # an --init run from a --backbone run keeps its provenance
            if cfg.substrate != a.substrate:
                raise SystemExit(f"train.py: --init {a.init} is a {cfg.substrate!r} checkpoint, not {a.substrate!r}")
            cfg = dataclasses.replace(cfg, compute_dtype=a.compute_dtype or cfg.compute_dtype)
        else:
            cfg = build_config(a)
            if cfg.substrate == "fast":
                cfg = fit_fast(cfg, data, norm, a.seed)
            if a.backbone:
                params, backbone = load_backbone(bb_path, a.backbone, cfg, a.seed)
            else:
                params = policy.create(jax.random.PRNGKey(a.seed), cfg)
        # With --minutes and no --steps the count is fixed after calibration; until then "unbounded".
        total = a.steps if a.steps is not None else (10**9 if a.minutes else 20000)
        warmup = a.warmup if a.warmup is not None else min(500, max(min(total, 20000) // 20, 0))
        if a.minutes:
            warmup = max(warmup, 10)
    mask = TS.stage_mask(a.stage)
    opt_cfg = optim.AdamWConfig(lr=a.lr, weight_decay=a.weight_decay, clip_norm=a.clip,
                                warmup_steps=min(warmup, total), total_steps=max(total, 1),
                                min_lr_ratio=a.min_lr_ratio)
    aug = TS.AugmentConfig(enabled=not a.no_augment)
    mesh = TS.make_mesh()                        # every process's devices
    rows = multihost.local_rows(TS.batch_sharding(mesh), a.batch)
    batcher = Batcher(data, cfg, norm, a.batch, a.seed, rows=rows)   # this process's rows of each global batch
    b0 = batcher.make(start_step)
    opt_state = optim.init(params, mask)
    if a.resume:
        opt_state = checkpoint.load_extra(last, "opt_state", opt_state)
    shard = TS.shardings(mesh, params, opt_state, b0, fsdp=a.fsdp, fsdp_min_size=a.fsdp_min_size)
    params = jax.device_put(params, shard[0])
    opt_state = jax.device_put(opt_state, shard[1])

    table = device_table(a.data_on_device, batcher, shard[2])
    feed = step_feed(batcher, table, shard[2])

    # One compiled step for the whole run: the schedule's length is an argument (fixed after calibration).
    opt_cfg = TS.replace_total_steps(opt_cfg, total)
    step_fn = TS.make_train_step(cfg, opt_cfg, mask, a.accum, aug, a.seed, shard, from_table=table is not None)
    n_params = policy.count_params(params)
    n_train = sum(policy.count_params(params[k]) for k in params if mask[k])
    flops = flops_per_step(cfg, opt_cfg, mask, aug, a, params, opt_state, b0)
    peak = peak_flops(a.peak_tflops)
    args_rec = {**vars(a), "total_steps": total, "warmup_steps": opt_cfg.warmup_steps,
                "processes": jax.process_count()}
    if backbone:
        args_rec["backbone_source"] = backbone
    primary = multihost.is_primary()            # process 0 writes the run directory and talks
    if primary:
        out.mkdir(parents=True, exist_ok=True)
        (out / "args.json").write_text(json.dumps(args_rec, indent=1))
    meta_base = {"train": {k: getattr(a, k) for k in ("substrate", "scale", "stage", "batch", "accum", "seed",
                                                      "lr", "data", "init", "minutes", "min_lr_ratio",
                                                      "weight_decay", "clip", "no_augment", "action_norm",
                                                      "demo_episodes", "demo_image_every", "demo_resolution",
                                                      "demo_max_steps", "demo_keep_failed", "union_scenes")},
                 "obs": obs_meta(cfg, norm, data.cameras[:cfg.num_images], data.image_size),
                 "demo_counts": data.counts, "warmup_steps": opt_cfg.warmup_steps, "command": a.command,
                 "data_on_device": table is not None}
    if backbone:
        meta_base["backbone"] = backbone
    procs = f" in {jax.process_count()} processes" if jax.process_count() > 1 else ""
    if primary:
        print(f"[train] {a.substrate} {cfg.scale} stage {a.stage}: {n_params / 1e6:.1f}M params "
              f"({n_train / 1e6:.1f}M trainable), {len(data)} frames, batch {a.batch} x accum {a.accum} "
              f"on {jax.device_count()} {jax.devices()[0].device_kind}{procs}, steps {start_step}->{total}",
              file=sys.stderr)

    rr = None
    if a.rerun and primary:
        import rerun as rr
        rr.init("effvla_train", spawn=False)
        rr.save(a.rerun)
    from mjx_tasks.assets.progress import Progress

    bar = None if a.quiet or not primary else Progress(total - start_step, desc="train", unit="step")
    t_start = time.perf_counter()
    spent = float(meta0.get("train_seconds", 0.0))          # training time of earlier invocations
    deadline = t_start + a.minutes * 60 - spent if a.minutes else None
    pause_at = t_start + a.session_minutes * 60 if a.session_minutes else None
    # Another invocation (after --session-minutes) compiles once more: budget for it.
    recompiles = 1 if (a.session_minutes and a.minutes and a.session_minutes < a.minutes) else 0

    def seconds() -> float:
        return spent + time.perf_counter() - t_start
    # --minutes: the step time is measured between two completed-step counts inside warm-up (>= 10 steps then).
    calib = calibration_window(opt_cfg.warmup_steps) if (a.minutes and not a.resume) else None
    if calib is not None and calib[1] > total:
        calib = None                    # a run shorter than the window: --steps fixes it, the clock still stops it
    t_calib = 0.0
    first_step_s = 0.0
    logf = open(out / "log.jsonl", "a") if primary else open(os.devnull, "w")
    step, t_last, n_last, last_m = start_step, time.perf_counter(), 0, {}
    # Host time per step since the last log line, in preparing + sending the batch (host_s) and in the
    # jitted call's dispatch (dispatch_s): near step_time_s, the host sets the pace, not the device.
    host_s = dispatch_s = 0.0

    def update(params, opt_state, step: int):
        nonlocal host_s, dispatch_s
        t0 = time.perf_counter()
        args = feed(step)
        t1 = time.perf_counter()
        out = step_fn(params, opt_state, *args, jnp.int32(step), jnp.int32(opt_cfg.total_steps))
        host_s += t1 - t0
        dispatch_s += time.perf_counter() - t1
        return out
    try:
        while step < total:
            over_budget, pause_now = clock_stops(deadline, pause_at)
            if over_budget:
                say(f"\n[train] --minutes budget reached at step {step}")
                break
            if pause_now:
                run.save(step, params, cfg, {**meta_base, "step": step, "total_steps": total,
                                             "train_seconds": seconds()}, opt_state, a.keep)
                say(f"\n[train] --session-minutes {a.session_minutes}: checkpoint at step {step}; "
                    f"continue with --resume")
                return {"paused_at": step, "total_steps": total}
            params, opt_state, m = update(params, opt_state, step)   # async: the host goes on at once
            step += 1
            n_last += 1
            if step == start_step + 1:
                jax.block_until_ready(params)
                first_step_s = time.perf_counter() - t_start          # mostly compilation
            if calib is not None and step == calib[0]:
                jax.block_until_ready(params)
                t_calib = time.perf_counter()
            elif calib is not None and step == calib[1]:
                # Steps so far ran inside warm-up, whose LR does not depend on total_steps, so fixing
                # the total now equals having run with it from the start.
                jax.block_until_ready(params)
                dt = (time.perf_counter() - t_calib) / (calib[1] - calib[0])
                left = deadline - time.perf_counter() - recompiles * first_step_s   # a resumed process compiles again
                total = max(step + 1, step + int(left / dt * 0.97))
                if a.steps is not None:
                    total = min(total, a.steps)
                total = int(multihost.agree(total))   # process 0's clock decides for all
                opt_cfg = TS.replace_total_steps(opt_cfg, total)
                calib = None
                say(f"\n[train] {dt * 1e3:.0f} ms/step: {total} steps fit --minutes {a.minutes}")
                if bar:
                    bar.total = total - start_step
            if a.stop_at is not None and step >= a.stop_at:
                say(f"[train] --stop-at {a.stop_at}: exiting without a final checkpoint")
                return {"stopped_at": step}
            if step % a.log_every == 0 or step == total:
                mv = _to_float(m)
                now = time.perf_counter()
                dt = (now - t_last) / max(n_last, 1)
                rec = {"step": step, **mv, "step_time_s": dt, "host_batch_s": host_s / max(n_last, 1),
                       "dispatch_s": dispatch_s / max(n_last, 1),
                       "samples_per_s": a.batch / dt,
                       "elapsed_s": now - t_start, "tflops": flops / dt / 1e12 if flops else None,
                       "mfu": flops / dt / peak if flops and peak else None}
                log_line(logf, rec)
                if rr is not None:
                    rr.set_time("step", sequence=step)
                    for k, v in rec.items():
                        if isinstance(v, float) and math.isfinite(v):
                            rr.log(f"train/{k}", rr.Scalars(v))
                last_m = rec
                t_last, n_last, host_s, dispatch_s = now, 0, 0.0, 0.0
                if not np.isfinite(mv["loss"]):
                    raise FloatingPointError(f"loss is {mv['loss']} at step {step}")
            if bar:                                   # no loss shown until the first logged step
                bar.update(1, postfix=(f"loss {last_m['loss']:.4f} gn {last_m['grad_norm']:.3f} lr {last_m['lr']:.2e}"
                                       + (f" mfu {last_m['mfu']:.3f}" if last_m.get("mfu") else ""))
                           if "loss" in last_m else None)
            if step % a.ckpt_every == 0 and step < total:
                run.save(step, params, cfg, {**meta_base, "step": step, "total_steps": total,
                                             "train_seconds": seconds()}, opt_state, a.keep)
            if a.eval_every and step % a.eval_every == 0:
                log_line(logf, quick_eval(a, run, step, params, cfg, {**meta_base, "step": step}))
    finally:
        logf.close()
        if bar:
            bar.close()
    meta = {**meta_base, "step": step, "total_steps": total, "train_seconds": seconds(),
            "train_minutes": seconds() / 60.0}
    run.save(step, params, cfg, meta, opt_state, a.keep)
    final = run.save_final(params, cfg, meta)
    if a.record and primary:
        paths.append_jsonl(a.record, throughput_record(a, cfg, out / "log.jsonl", start_step, meta, n_params))
    if primary:
        print(f"[train] done: step {step}, loss {last_m.get('loss')}; checkpoint {final}\n"
              f"        evaluate: python eval.py --policy ckpt:{final} --suite <suite>", file=sys.stderr)
    return {"step": step, "final": str(final), "last": last_m}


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
            "git_commit": paths.git_commit(), "command": a.command}


def calibration_window(warmup_steps: int) -> tuple[int, int]:
    """(first, last) completed-step counts between which `--minutes` measures the step time: after the first
    few steps (compilation, caches), up to 100 steps, and all inside warm-up, whose learning rate does not
    depend on the total that the measurement then fixes."""
    first = max(1, min(warmup_steps // 4, 20))
    return first, max(first + 1, min(warmup_steps, first + 100))


def clock_stops(deadline: float | None, pause_at: float | None) -> tuple[bool, bool]:
    """(--minutes budget spent, --session-minutes reached) now; across processes, process 0's clock
    decides for all (so every process stops at the same step)."""
    if deadline is None and pause_at is None:
        return False, False
    now = time.perf_counter()
    flags = (deadline is not None and now > deadline, pause_at is not None and now > pause_at)
    if jax.process_count() > 1:
        flags = tuple(bool(x) for x in multihost.agree(np.asarray(flags)))
    return flags


def quick_eval(a: argparse.Namespace, run: Run, step: int, params, cfg, meta: dict) -> dict:
    """Success rate of the current params through the eval engine (in-process, so it shares the
    device with training); a failing eval is logged, never fatal to the run."""
    path = checkpoint.save(run.out / "eval_ckpt", params, cfg, meta)
    argv = ["--policy", f"ckpt:{path}", "--grid", "libero", "--suite", a.eval_suite, "--episodes",
            str(a.eval_episodes), "--quiet", "--runs-dir", str(run.out / "evals"), "--name", f"step_{step:07d}"]
    if a.eval_max_steps:
        argv += ["--max-steps", str(a.eval_max_steps)]
    if a.union_scenes:
        argv += ["--union-scenes"]
    t0 = time.perf_counter()
    try:
        import eval as eval_cli

        summ = eval_cli.main(argv)
        rec = {"step": step, "eval_suite": a.eval_suite, "eval_episodes": summ["episodes"],
               "eval_success_rate": summ["success_rate"], "eval_s": time.perf_counter() - t0}
    except Exception as e:  # noqa: BLE001 - the training run outlives a broken eval
        rec = {"step": step, "eval_suite": a.eval_suite, "eval_error": f"{type(e).__name__}: {e}"[:500]}
    print(f"\n[train] eval at step {step}: {rec}", file=sys.stderr)
    return rec


def flops_per_step(cfg, opt_cfg, mask, aug, a, params, opt_state, batch) -> float | None:
    """XLA's FLOPs of one update: the accum=1 step on one micro-batch, times accum (XLA counts a scan
    body once); falls back to the analytic estimate."""
    micro = a.batch // a.accum
    mb = jax.tree.map(lambda x: jax.ShapeDtypeStruct((micro,) + x.shape[1:], x.dtype), batch)
    fn = TS.make_train_step(cfg, opt_cfg, mask, 1, aug, a.seed, donate=False)
    sp = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), (params, opt_state))
    try:
        cost = fn.lower(sp[0], sp[1], mb, jnp.int32(0), jnp.int32(opt_cfg.total_steps)).cost_analysis()
        cost = cost[0] if isinstance(cost, (list, tuple)) else cost
        f = float(cost["flops"]) if cost and cost.get("flops") else None
    except Exception:  # noqa: BLE001 - best effort
        f = None
    if not f:
        f = TS.analytic_flops(cfg, params, mask, micro)
    return f * a.accum


# ----------------------------------------------------------------------------- bench

def synthetic_config(substrate: str, scale: str, compute_dtype: str, scan_layers: bool = False,
                     attn_impl: str | None = None, full_vocab: bool = False) -> policy.PolicyConfig:
    """The config `bench` and bench/train_trace.py train: fp32 masters, FAST with a synthetic tokenizer."""
    cfg = scales.make_config(substrate, scale, compute_dtype=compute_dtype, param_dtype="float32",
                             scan_layers=True if scan_layers else None, attn_impl=attn_impl,
                             **({"token_map": None} if full_vocab else {}))
    if cfg.substrate == "fast":
        from effvla_jax.heads import fast as fh
        cfg = policy.with_fast_tokenizer(cfg, fh.synthetic_tokenizer(cfg.fast))
    return cfg


SYNTHETIC_TOTAL_STEPS = 1000   # the LR schedule's length for synthetic steps (bench, bench/train_trace.py)


def synthetic_step(cfg: policy.PolicyConfig, batch_size: int, accum: int, fsdp: bool, mask: Any,
                   batch: dict | None = None, from_table: bool = False) -> tuple[Any, Any, Any, dict, float | None]:
    """(train step fn, params, optimiser state, device batch, FLOPs per step) on a synthetic batch of random
    init params and fake observations (or the host `batch` given): what `bench` times and
    bench/train_trace.py profiles. `from_table`: the step gathers its batch from a frame table."""
    params = policy.create(jax.random.PRNGKey(0), cfg)
    opt_state = optim.init(params, mask)
    if batch is None:
        batch = {k: np.asarray(v) for k, v in policy.fake_obs(cfg, batch_size).items()}
        batch["actions"] = np.random.default_rng(0).uniform(-1, 1, (batch_size, cfg.chunk, cfg.action_dim)
                                                            ).astype(np.float32)
        if cfg.substrate == "fast":
            from effvla_jax.train_data import fast_ids_host
            batch["fast_tokens"], batch["fast_mask"] = fast_ids_host(cfg, batch["actions"])
    mesh = TS.make_mesh()
    shard = TS.shardings(mesh, params, opt_state, batch, fsdp=fsdp)
    params, opt_state = jax.device_put(params, shard[0]), jax.device_put(opt_state, shard[1])
    oc = optim.AdamWConfig(lr=1e-5, warmup_steps=0, total_steps=SYNTHETIC_TOTAL_STEPS)
    fn = TS.make_train_step(cfg, oc, mask, accum, TS.AugmentConfig(), 0, shard, from_table=from_table)
    ns = argparse.Namespace(batch=batch_size, accum=accum, seed=0)
    flops = flops_per_step(cfg, oc, mask, TS.AugmentConfig(), ns, params, opt_state, batch)
    return fn, params, opt_state, jax.device_put(batch, shard[2]), flops


def bench_feed(kind: str, cfg: policy.PolicyConfig, batch_size: int, accum: int, fsdp: bool, mask: Any,
               frames: int) -> tuple[Any, Any, Any, Any, float | None]:
    """(step fn, params, opt state, feed(step) -> the step's data arguments, FLOPs) for `bench --feed`:
    device = one batch already on the device (the step alone); host = a batch prepared and sent from the host
    each step, as training does with --data-on-device off; table = the frame table on the device and B
    indices sent each step (--data-on-device on). host and table read `frames` random demo-sized frames."""
    if kind == "device":
        fn, params, opt_state, dev_b, flops = synthetic_step(cfg, batch_size, accum, fsdp, mask)
        return fn, params, opt_state, lambda step: (dev_b,), flops
    batcher = Batcher(TD.RandomFrames(frames, cfg), cfg, ActionNorm(), batch_size, 0)
    fn, params, opt_state, dev_b, flops = synthetic_step(cfg, batch_size, accum, fsdp, mask,
                                                         batcher.make(0), from_table=kind == "table")
    sh = jax.tree.map(lambda x: x.sharding, dev_b)
    table = device_table("on", batcher, sh) if kind == "table" else None
    return fn, params, opt_state, step_feed(batcher, table, sh), flops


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


def bench(argv: list[str]) -> list[dict]:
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
    for B in [int(x) for x in a.batches.split(",")]:
        rec: dict[str, Any] = {"substrate": a.substrate, "scale": cfg.scale, "stage": a.stage, "batch": B,
                               "accum": a.accum, "devices": jax.local_device_count(),
                               "scan_layers": a.scan_layers, "attn_impl": a.attn_impl or "xla",
                               "device": jax.devices()[0].device_kind, "compute_dtype": dt_name, "fsdp": a.fsdp,
                               "vocab_size": cfg.language.vocab_size, "date": time.strftime("%Y-%m-%d"),
                               "git_commit": paths.git_commit(), "command": "python train.py bench " + " ".join(argv),
                               **({"tag": a.tag} if a.tag else {}), **({"feed": a.feed} if a.feed != "device" else {})}
        try:
            fn, params, opt_state, feed, flops = bench_feed(a.feed, cfg, B, a.accum, a.fsdp, mask, a.frames)
            oc_total = jnp.int32(SYNTHETIC_TOTAL_STEPS)
            t0 = time.perf_counter()
            for s in range(2):
                params, opt_state, m = fn(params, opt_state, *feed(s), jnp.int32(s), oc_total)
            jax.block_until_ready(m)
            rec["compile_s"] = time.perf_counter() - t0
            if barrier:
                rec["barrier_wait_s"] = wait_at_barrier(*barrier, f"b{B}")
            t0 = time.perf_counter()
            for s in range(a.steps):
                params, opt_state, m = fn(params, opt_state, *feed(s + 2), jnp.int32(s + 2), oc_total)
            jax.block_until_ready(m)
            dt = (time.perf_counter() - t0) / a.steps
            rec.update(fits=True, step_ms=dt * 1e3, samples_per_s=B / dt, flops_per_step=flops,
                       tflops=flops / dt / 1e12 if flops else None,
                       mfu=flops / dt / peak if flops and peak else None, loss=float(m["loss"]),
                       params_m=policy.count_params(params) / 1e6)
            try:
                ms = jax.devices()[0].memory_stats() or {}
                rec["peak_mem_gb"] = ms.get("peak_bytes_in_use", 0) / 2**30 or None
            except Exception:  # noqa: BLE001
                pass
        except Exception as e:  # noqa: BLE001 - OOM is a result here, not a crash
            if barrier and "barrier_wait_s" not in rec:
                arrive_at_barrier(barrier[0], f"b{B}")
            msg = str(e)
            if "RESOURCE_EXHAUSTED" not in msg and "out of memory" not in msg.lower():
                raise
            rec.update(fits=False, error=msg.splitlines()[0][:300], samples_per_s=None, mfu=None)
        finally:
            params = opt_state = feed = fn = batch = m = None     # free the device buffers before the next size
            gc.collect()
        print(json.dumps(rec), flush=True)
        recs.append(rec)
        if a.record:
            Path(a.record).parent.mkdir(parents=True, exist_ok=True)
            with open(a.record, "a") as f:
                f.write(json.dumps(rec) + "\n")
        jax.clear_caches()
    return recs


def record_success(argv: list[str]) -> dict:
    """Join a trained checkpoint's meta with an eval summary into one policy_success.jsonl record."""
    p = argparse.ArgumentParser(prog="train.py record-success")
    p.add_argument("--ckpt", required=True, help="the evaluated checkpoint (RUN/final)")
    p.add_argument("--summary", required=True, help="eval.py --out JSON of one suite")
    p.add_argument("--suite", required=True)
    p.add_argument("--out", default="bench/results/policy_success.jsonl")
    p.add_argument("--expect-episodes", type=int, default=None,
                   help="append nothing while the (resumable) eval holds fewer episodes than this")
    a = p.parse_args(argv)
    _, cfg, meta = checkpoint.load(a.ckpt)
    summ = json.loads(Path(a.summary).read_text())
    if a.expect_episodes and summ["episodes"] < a.expect_episodes:
        print(f"[record-success] {a.summary}: {summ['episodes']} of {a.expect_episodes} episodes so far; "
              "run the eval again to finish it (nothing recorded)", file=sys.stderr)
        return {}
    rec = {"substrate": cfg.substrate, "scale": cfg.scale, "suite": a.suite, "episodes": summ["episodes"],
           "success_rate": summ["success_rate"], "se": summ.get("se"),
           "train_minutes": meta.get("train_minutes"), "train_steps": meta.get("step"),
           "batch": meta.get("train", {}).get("batch"), "data": meta.get("train", {}).get("data"),
           "seed": meta.get("train", {}).get("seed"), "backbone": meta.get("backbone"),
           "device": jax.devices()[0].device_kind, "ckpt": str(a.ckpt), "eval_run": summ.get("run_dir"),
           "date": time.strftime("%Y-%m-%d"), "git_commit": paths.git_commit(),
           "command": summ.get("command"), "train_command": meta.get("command")}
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


def main(argv: list[str] | None = None) -> Any:
    argv = sys.argv[1:] if argv is None else argv
    from mjx_tasks.assets.paths import enable_jax_cache

    enable_jax_cache()
    if argv and argv[0] == "demos":
        from mjx_tasks.expert import demos
        return demos.main(argv[1:])
    if argv and argv[0] == "bench":
        return bench(argv[1:])
    if argv and argv[0] == "record-success":
        return record_success(argv[1:])
    if argv and argv[0] == "cast-ckpt":
        return cast_ckpt(argv[1:])
    return train(parse_args(argv))


if __name__ == "__main__":
    main()
