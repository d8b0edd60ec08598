"""Launch a script as N local processes of one jax.distributed run, for the multi-process tests: a free
localhost port, forced CPU devices per process, each process's output kept in a file (gloo is chatty);
when one process fails the others are stopped at once (they would wait for it in a collective)."""
from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _env(devices: int) -> dict[str, str]:
    env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu",
               XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
    env.pop("JAX_COORDINATOR_ADDRESS", None)
    return env


def launch(script: str, argv: list[str], n: int, devices: int = 1, timeout: float = 600) -> list[str]:
    """Run `python script argv` as `n` processes (n == 1: a plain single process, no distributed flags),
    each with `devices` CPU devices; returns their outputs (stdout + stderr) in process order, and fails
    with every process's tail if one exits non-zero."""
    results = run_processes(script, [argv] * n, devices, timeout)
    bad = [i for i, (rc, _) in enumerate(results) if rc != 0]
    assert not bad, "\n".join(f"--- process {i} (rc {results[i][0]}):\n{_tail(results[i][1])}" for i in bad)
    return [out for _, out in results]


GRACE_S = 30.0   # s: how long the others may take to exit once one process has failed


def run_processes(script: str, argvs: list[list[str]], devices: int = 1, timeout: float = 600) -> list[tuple[int, str]]:
    """(exit code, output) of each process; process i runs `python script argvs[i]` plus its distributed
    flags (none for a single process). Once one fails (after GRACE_S), or at the timeout, the rest are killed."""
    n, port = len(argvs), free_port()
    logs = [tempfile.TemporaryFile(mode="w+") for _ in range(n)]
    procs = []
    for i in range(n):
        flags = [] if n == 1 else ["--coordinator", f"localhost:{port}", "--num-processes", str(n),
                                   "--process-id", str(i)]
        procs.append(subprocess.Popen([sys.executable, str(ROOT / script), *argvs[i], *flags], cwd=ROOT,
                                      env=_env(devices), stdout=logs[i], stderr=subprocess.STDOUT))
    deadline = time.monotonic() + timeout
    try:
        while any(p.poll() is None for p in procs):
            if time.monotonic() > deadline:
                break
            if any(p.returncode not in (None, 0) for p in procs):
                # The others get a short grace to end on their own (a failure seen by every process exits
                # each with its own message); whatever still runs then would wait on the failed one.
                grace = time.monotonic() + GRACE_S
                while any(p.poll() is None for p in procs) and time.monotonic() < min(grace, deadline):
                    time.sleep(0.2)
                break
            time.sleep(0.5)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    outs = []
    for f in logs:
        f.seek(0)
        outs.append(f.read())
        f.close()
    return [(p.returncode, out) for p, out in zip(procs, outs)]


def _tail(text: str, lines: int = 40) -> str:
    kept = [x for x in text.splitlines() if not x.startswith("[Gloo]")]
    return "\n".join(kept[-lines:])
