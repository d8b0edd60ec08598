"""Any policy with a numpy interface (a PyTorch model, a LIBERO policy server client) inside the jitted
rollout, through a host callback: `--policy package.module:attr`.

`attr` is a callable, or a class (instantiated with no arguments), with
    __call__(obs: dict) -> actions, numpy [N, chunk, 7] (or [N, 7] for chunk 1), in [-1, 1]
    chunk: int = 1            (optional attribute: actions per call)
    reset(instructions)       (optional: called before every batch of episodes, with the N instructions)
It is called once on a blank one-world observation (instruction "probe", no reset) when the spec is built,
so that a wrong output shape is reported in one line before the rollout compiles.
obs = {"images": uint8 [N, n_cam, S, S, 3], "proprio": float32 [N, P] (see mjx_tasks.sim.obs_format),
       "instruction": list of N str} in the `--obs-format` conventions. The callback costs a device-host
round trip per query (slower than a JAX policy, but it runs any existing LIBERO policy); it runs on one
device (no data parallelism) and is ordered (a stateful policy sees its queries in sequence).
"""
from __future__ import annotations

import importlib
import inspect
import sys
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
from jax.experimental import io_callback
import numpy as np

from mjx_tasks.sim import obs_format
from mjx_tasks.sim.env import ACTION_DIM
from mjx_tasks.sim.policy import PolicySpec


def load(spec: str) -> Any:
    """'package.module:attr' -> the object (a class is instantiated). The current directory is importable."""
    mod_name, sep, attr = spec.partition(":")
    if not sep or not mod_name or not attr:
        raise ValueError(f"bad external policy {spec!r}: use 'package.module:callable'")
    if str(Path.cwd()) not in sys.path:
        sys.path.insert(0, str(Path.cwd()))
    try:
        module = importlib.import_module(mod_name)
    except ImportError as e:
        raise ValueError(f"cannot import policy module {mod_name!r}: {e}") from None
    obj = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ValueError(f"module {mod_name!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    if inspect.isclass(obj):
        obj = obj()
    if not callable(obj):
        raise ValueError(f"{spec} is not callable")
    return obj


class _Host:
    """The host side: numpy in, numpy out, with the batch's instructions."""

    def __init__(self, obj: Any, chunk: int, name: str):
        self.obj, self.chunk, self.name = obj, chunk, name
        self.instructions: list[str] = []

    def encode(self, instructions: list[str]) -> dict[str, np.ndarray]:
        self.instructions = list(instructions)
        if hasattr(self.obj, "reset"):
            self.obj.reset(list(instructions))
        return {"instruction_id": np.arange(len(instructions), dtype=np.int32)}

    def __call__(self, obs: dict, ids: np.ndarray) -> np.ndarray:
        o = {k: np.asarray(v) for k, v in obs.items()}
        o["instruction"] = [self.instructions[int(i)] if self.instructions else "" for i in np.asarray(ids)]
        n = len(o["instruction"])
        a = np.asarray(self.obj(o), dtype=np.float32)
        if a.ndim == 2 and self.chunk == 1:
            a = a[:, None]
        if a.shape != (n, self.chunk, ACTION_DIM):
            raise ValueError(f"external policy {self.name!r} returned actions of shape {a.shape}, expected "
                             f"{(n, self.chunk, ACTION_DIM)} (set its `chunk` attribute to match)")
        return a


def _probe(host: _Host, fmt: obs_format.ObsFormat) -> None:
    """One host call on a blank observation of one world (raises the shape error of `_Host.__call__`)."""
    obs = {"images": np.zeros((1, len(fmt.cameras), fmt.size, fmt.size, 3), np.uint8)}
    if fmt.proprio_dim:
        obs["proprio"] = np.zeros((1, fmt.proprio_dim), np.float32)
    host.instructions = ["probe"]           # set directly: the policy's reset() is for real batches only
    try:
        host(obs, np.zeros(1, np.int32))
    finally:
        host.instructions = []          # the probe's instruction is no batch's


def external_policy(obj: Any, fmt: obs_format.ObsFormat, name: str = "external",
                    replan: int | None = None) -> PolicySpec:
    chunk = int(getattr(obj, "chunk", 1))
    host = _Host(obj, chunk, name)
    _probe(host, fmt)

    def fn(params, obs, key):
        x = obs_format.apply(fmt, obs)
        n = x["images"].shape[0]
        out = jax.ShapeDtypeStruct((n, chunk, ACTION_DIM), jnp.float32)
        return io_callback(host, out, x, obs["instruction_id"], ordered=True)

    return PolicySpec(fn, params=None, chunk=chunk, needs_images=True, name=name, replan=replan,
                      encode=host.encode, host_callback=True)
