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
    port = free_port()
    logs = [tempfile.TemporaryFile(mode="w+") for _ in range(n)]
    procs = []
    for i in range(n):
        flags = [] if n == 1 else ["--coordinator", f"localhost:{port}", "--num-processes", str(n),
                                   "--process-id", str(i)]
        procs.append(subprocess.Popen([sys.executable, str(ROOT / script), *argv, *flags], cwd=ROOT,
                                      env=_env(devices), stdout=logs[i], stderr=subprocess.STDOUT))
    deadline = time.monotonic() + timeout
    try:
        while any(p.poll() is None for p in procs):
            if any(p.returncode not in (None, 0) for p in procs) or time.monotonic() > deadline:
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
    bad = [i for i, p in enumerate(procs) if p.returncode != 0]
    assert not bad, "\n".join(f"--- process {i} (rc {procs[i].returncode}):\n{_tail(outs[i])}" for i in bad)
    return outs


def _tail(text: str, lines: int = 40) -> str:
    kept = [x for x in text.splitlines() if not x.startswith("[Gloo]")]
    return "\n".join(kept[-lines:])
