"""The bookkeeping of a training run: its directory (step checkpoints, LATEST, final/), its messages and
log lines, its clocks (`--minutes` calibration, budget and session stops agreed across processes) and the
device's peak for MFU. train.py drives these; bench/ reads the same peak."""
from __future__ import annotations

import json
import shutil
import sys
import time
from pathlib import Path

import jax
import numpy as np

from effvla_jax import checkpoint, multihost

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
