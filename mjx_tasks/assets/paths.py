"""Where the exported LIBERO scene cache lives.

The cache is built once from the LIBERO asset packages (`python -m mjx_tasks.assets.export`) and is all the
simulator needs at run time, so it can be carried to a machine without those packages.
"""
from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]


def cache_root() -> Path:
    """`$EFFVLA_CACHE`, else `$XDG_CACHE_HOME/effvla` (default `~/.cache/effvla`): outside the checkout, so a
    fresh clone on the same machine finds the exported scenes and compiled programs (scene packs, not the
    cache folder, carry it to another machine: `python -m mjx_tasks.assets.carry`)."""
    env = os.environ.get("EFFVLA_CACHE")
    if env:
        return Path(env)
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "effvla"


def libero_root() -> Path:
    return cache_root() / "libero"


def task_dir(suite: str) -> Path:
    return libero_root() / "tasks" / suite


def scene_dir() -> Path:
    return libero_root() / "scenes"


def bundle_dir() -> Path:
    return libero_root() / "bundles"


def enable_jax_cache() -> Path | None:
    """Turn on JAX's persistent compilation cache under `cache_root()/jax` (or `$EFFVLA_JAX_CACHE`; "off"
    disables it) and return the directory. A scene's rollout program takes long to compile; cached, a
    second run of the same grid, or another process on the same machine, skips most of that. Programs
    under 1 s of compile time are not stored."""
    import jax

    where = os.environ.get("EFFVLA_JAX_CACHE", "")
    if where.lower() in ("off", "0", "none"):
        return None
    path = Path(where) if where else cache_root() / "jax"
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    return path


def write_atomic(path: Path, text: str) -> None:
    """Write `text` to `path` through a temporary file, so a reader never sees a half-written file."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)


def append_jsonl(path: str | Path, record: dict) -> None:
    """Append `record` as one JSON line to `path` (parent folders created): how bench records are kept."""
    import json

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as f:
        f.write(json.dumps(record) + "\n")


def git_commit() -> str:
    """Short commit of the checkout, for benchmark records: $EFFVLA_COMMIT where set (a copy of the tree
    without .git, e.g. the GPU machine's), else git's, else "unknown"."""
    import subprocess

    if os.environ.get("EFFVLA_COMMIT"):
        return os.environ["EFFVLA_COMMIT"]

    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=REPO_ROOT, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
