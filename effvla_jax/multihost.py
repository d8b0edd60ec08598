"""JAX's multi-process runtime for eval.py and train.py: one process per host, each driving its local devices.

    python eval.py  ... --coordinator HOST0:PORT --num-processes N --process-id I      # on every host, I = 0..N-1
    python train.py ... --coordinator HOST0:PORT --num-processes N --process-id I
    JAX_LOCAL_DEVICE_IDS=0,1,2,3,4,5,6,7 srun --ntasks-per-node=1 python eval.py ... --coordinator auto

The flags are `jax.distributed.initialize(coordinator_address, num_processes, process_id)`; one left out is
left to JAX: the coordinator from $JAX_COORDINATOR_ADDRESS, the rest from its cluster detection (SLURM,
Open MPI, Kubernetes, Cloud TPU). With none of them and no $JAX_COORDINATOR_ADDRESS the run is the usual
single process. `--coordinator auto` asks JAX for everything (under SLURM / Open MPI JAX then limits each
process to the GPU of its local rank unless $JAX_LOCAL_DEVICE_IDS lists them; docs/multihost.md).

Pure JAX (no simulator): helpers both scripts use after `setup`: `is_primary`, `barrier`, `agree`,
`allgather`, `check_same`, `to_host`, `local_rows`.
"""
from __future__ import annotations

import argparse
import os
import zlib
from dataclasses import dataclass
from typing import Any, Mapping

import jax
import numpy as np

COORDINATOR_ENV = "JAX_COORDINATOR_ADDRESS"   # read by jax.distributed.initialize itself


@dataclass(frozen=True)
class Spec:
    """What to pass to jax.distributed.initialize (None: JAX finds it)."""
    coordinator: str | None
    num_processes: int | None
    process_id: int | None


def add_flags(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("processes (jax.distributed; effvla_jax/multihost.py)")
    g.add_argument("--coordinator", default=None, metavar="HOST:PORT|auto",
                   help="process 0's host and a free port, the same on every process (or $JAX_COORDINATOR_ADDRESS); "
                        "'auto': JAX's cluster detection (SLURM, Open MPI, ...)")
    g.add_argument("--num-processes", type=int, default=None, metavar="N", help="processes in the run (one per host)")
    g.add_argument("--process-id", type=int, default=None, metavar="I", help="this process, 0..N-1")


def resolve(coordinator: str | None, num_processes: int | None, process_id: int | None,
            environ: Mapping[str, str] = os.environ) -> Spec | None:
    """The initialize arguments of the flags, or None for a single process. ValueError (one line) on bad flags."""
    if process_id is not None and num_processes is None:
        raise ValueError("--process-id needs --num-processes")
    if num_processes is not None:
        if num_processes < 1:
            raise ValueError(f"--num-processes must be >= 1, got {num_processes}")
        if process_id is None:
            raise ValueError(f"--num-processes {num_processes} needs --process-id (0..{num_processes - 1})")
        if not 0 <= process_id < num_processes:
            raise ValueError(f"--process-id {process_id} is out of range for --num-processes {num_processes} "
                             f"(0..{num_processes - 1})")
    if coordinator == "auto":
        if num_processes is not None:
            raise ValueError("--coordinator auto takes the process count and id from the cluster; "
                             "drop --num-processes / --process-id")
        return Spec(None, None, None)
    if coordinator is not None:
        _check_address(coordinator)
    env_coordinator = environ.get(COORDINATOR_ENV) or None
    if num_processes == 1:
        return None                              # one process: nothing to coordinate
    if num_processes is not None and coordinator is None and env_coordinator is None:
        raise ValueError(f"--num-processes {num_processes} needs --coordinator HOST:PORT (process 0's host) "
                         f"or ${COORDINATOR_ENV}")
    if coordinator is None and num_processes is None and env_coordinator is None:
        return None
    return Spec(coordinator, num_processes, process_id)


def _check_address(text: str) -> None:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"--coordinator {text!r}: use HOST:PORT (e.g. 10.0.0.1:12345) or 'auto'")


def initialize(spec: Spec | None) -> None:
    """Start (or join) the run's coordination service; a no-op for one process. Must run before anything
    touches a JAX backend (jax.devices() included)."""
    if spec is None:
        return
    # CPU processes exchange collectives through gloo (JAX's default for CPU today; set so it stays so).
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        jax.distributed.initialize(spec.coordinator, spec.num_processes, spec.process_id)
    except (ValueError, RuntimeError, TypeError) as e:
        msg = (str(e).splitlines() or [repr(e)])[0].strip("'\" .")
        hint = "; no cluster JAX knows gave them: pass --num-processes N --process-id I" \
            if spec.num_processes is None and "must be defined" in msg else ""
        raise ValueError(f"jax.distributed.initialize failed: {msg}{hint}") from None


def setup(args: argparse.Namespace, prog: str) -> None:
    """resolve + initialize from parsed flags; bad flags exit with one line."""
    try:
        initialize(resolve(args.coordinator, args.num_processes, args.process_id))
    except ValueError as e:
        raise SystemExit(f"{prog}: {e}") from None


def is_primary() -> bool:
    """Process 0 writes the run's shared files (configs, tables, checkpoints, logs)."""
    return jax.process_index() == 0


def barrier(name: str) -> None:
    """Every process waits here until all have arrived (a device collective; no-op for one process)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def agree(value: Any) -> Any:
    """Process 0's value (a number, bool or array of the same shape everywhere), on every process: for
    decisions taken from a clock, which would otherwise differ between processes."""
    if jax.process_count() == 1:
        return value
    from jax.experimental import multihost_utils

    out = multihost_utils.broadcast_one_to_all(np.asarray(value))
    return out.item() if np.ndim(out) == 0 else out


def allgather(x: np.ndarray) -> np.ndarray:
    """[process_count, *x.shape]: every process's `x` (same shape on all), on every process."""
    x = np.asarray(x)
    if jax.process_count() == 1:
        return x[None]
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(x, tiled=False))


def check_same(what: str, value: str) -> None:
    """ValueError (one line, on every process) unless all processes passed the same `value`: processes
    started with different commands would split different work, or run mismatched collectives."""
    if jax.process_count() == 1:
        return
    mine = np.asarray([zlib.crc32(value.encode()) & 0x7FFFFFFF], np.int32)
    seen = allgather(mine)[:, 0]
    odd = [i for i, h in enumerate(seen) if h != seen[0]]
    if odd:
        raise ValueError(f"process(es) {odd} were given other {what} than process 0; start every process with "
                         "the same command (only --process-id differs)")


def to_host(tree: Any) -> Any:
    """Numpy copies of a tree of (possibly multi-process sharded) arrays. Collective where a leaf is split
    over processes (FSDP): every process must call it at the same point."""
    def one(x: Any) -> np.ndarray:
        if isinstance(x, jax.Array) and not x.is_fully_addressable and not x.is_fully_replicated:
            from jax.experimental import multihost_utils

            return np.asarray(multihost_utils.process_allgather(x, tiled=True))
        return np.asarray(x)
    return jax.tree.map(one, tree)


def local_rows(sharding: jax.sharding.Sharding, n: int) -> slice:
    """The rows [start, stop) of a leading axis of size `n` that this process's devices hold under
    `sharding` (the slice of the global batch this process feeds)."""
    idx = sharding.addressable_devices_indices_map((n,))
    spans = sorted({(s[0].start or 0, n if s[0].stop is None else s[0].stop) for s in idx.values()})
    start, stop = spans[0][0], spans[-1][1]
    covered = sum(b - a for a, b in spans)
    if covered != stop - start:
        raise ValueError(f"this process's rows of the batch are not one contiguous range: {spans}")
    return slice(start, stop)
