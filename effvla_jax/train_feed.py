"""Where the train step's data comes from (`train.py --data-on-device`): batches prepared on the host and
sent each step, or every demo frame once on the device as a table (train_data.frame_table) and only the step's
frame indices sent, gathered inside the compiled step (train_step.make_train_step(from_table=True)). Both give
the step the same batches (train_data.batch_frames)."""
from __future__ import annotations

import os
import time
from typing import Any

import jax
import numpy as np

from effvla_jax import train_data as TD
from effvla_jax import train_step as TS
from effvla_jax.train_data import Batcher
from effvla_jax.train_run import say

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
