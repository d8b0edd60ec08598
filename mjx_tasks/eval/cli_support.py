"""What eval.py's two protocols share: the policy from --policy, the contact buffer, the summary line and
the small device / file helpers. eval.py imports this module inside its functions, so that `import eval`
and `eval.py latency` stay free of the simulator."""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
from pathlib import Path
from typing import Any, Callable

import jax

from effvla_jax import checkpoint
from effvla_jax.policy import SUBSTRATES
from mjx_tasks.eval import effvla_policy, external_policy
from mjx_tasks.expert import expert
from mjx_tasks.sim import obs_format as fmt_lib
from mjx_tasks.sim.policy import PolicySpec, random_policy, zero_policy

BASIC_POLICIES = ("expert", "zero", "random")
CPU_CONTACTS_PER_WORLD = 512   # the CPU backend's settle in the distractor scenes peaks at 256-320 (1 world)

PolicyFactory = Callable[[Any], PolicySpec]   # LiberoEnv -> PolicySpec


def on_gpu() -> bool:
    return any(d.platform == "gpu" for d in jax.devices())


def device_name() -> str:
    return jax.devices()[0].device_kind


def gpu_mem_gb() -> float | None:
    """Peak bytes the XLA allocator held on any local device (None where the backend does not say)."""
    peaks = [(d.memory_stats() or {}).get("peak_bytes_in_use") for d in jax.local_devices()]
    peaks = [p for p in peaks if p is not None]
    return max(peaks) / 1e9 if peaks else None


def write_json(path: Path, obj: dict) -> None:
    """Written to a temporary file and renamed, so a reader never sees half a summary."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


def label(text: str) -> str:
    """`text` as a directory name: runs of other characters become one underscore."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_")


def with_replan(spec: PolicySpec, replan: int) -> PolicySpec:
    return dataclasses.replace(spec, replan=replan)


def run_line(stats: dict, n_cells: int) -> str:
    """What this invocation did, for the summary line."""
    if stats.get("env_steps", 0) == 0 and stats.get("cells_skipped", 0) >= n_cells:
        return f"all {n_cells} cell(s) were already done by an earlier run of this command; nothing ran"
    rate = stats["env_steps"] / stats["rollout_s"] if stats.get("rollout_s") else 0.0
    return (f"{stats['env_steps']} env steps in {stats['rollout_s']:.1f} s of rollouts ({rate:.3g}/s) "
            f"+ {stats['compile_s']:.1f} s compile")


def contacts_per_world(a: argparse.Namespace, gpu: bool) -> int | None:
    """--contacts-per-world, else None (EnvConfig's 256) on GPU and CPU_CONTACTS_PER_WORLD on CPU. The buffer's
    size changes no result, only whether contacts are lost (which raises), so it is not in result_config."""
    if a.contacts_per_world is not None and a.contacts_per_world < 1:
        raise ValueError(f"--contacts-per-world must be >= 1, got {a.contacts_per_world}")
    return a.contacts_per_world or (None if gpu else CPU_CONTACTS_PER_WORLD)


def policy_factory(name: str, obs_format: str | None, replan: int | None,
                   seed: int) -> tuple[PolicyFactory, fmt_lib.ObsFormat | None]:
    """(factory LiberoEnv -> PolicySpec, the obs format used or None). Models are loaded once."""
    if name in BASIC_POLICIES:
        if obs_format is not None:
            raise ValueError(f"--obs-format applies to image policies, not {name!r}")
        chunk = 1 if name == "expert" else {"zero": zero_policy, "random": random_policy}[name]().chunk
        if replan is not None and not 1 <= replan <= chunk:
            raise ValueError(f"--replan {replan}: the {name} policy's chunk is {chunk} action(s)")

        def basic(env):
            if name == "expert":
                spec = expert.expert_policy(env)
            else:
                spec = {"zero": zero_policy, "random": random_policy}[name]()
            return spec if replan is None else with_replan(spec, replan)
        return basic, None
    kind, sep, rest = name.partition(":")
    if not sep or not rest:
        raise ValueError(f"unknown --policy {name!r}; use one of {', '.join(BASIC_POLICIES)}, ckpt:PATH, "
                         "SUBSTRATE:SCALE (e.g. effvla:sim) or package.module:callable")
    if kind == "ckpt" or kind in SUBSTRATES:
        if kind == "ckpt":
            params, cfg, _ = checkpoint.load(checkpoint.resolve(rest))
        else:
            params, cfg = effvla_policy.random_init(kind, rest, seed)
        fmt = fmt_lib.parse(obs_format or "effvla", size=None if obs_format else cfg.vision.image_size)
        spec = effvla_policy.sim_policy(params, cfg, fmt, name=name, replan=replan)
        return (lambda env: spec), fmt
    fmt = fmt_lib.parse(obs_format or "libero")
    obj = external_policy.load(name)
    spec = external_policy.external_policy(obj, fmt, name=name, replan=replan)
    return (lambda env: spec), fmt
