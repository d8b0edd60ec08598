"""Full float32 matrix products for the simulator's own JAX math.

JAX's default matmul precision lets XLA compute float32 dot products in TF32 on NVIDIA GPUs since Ampere
(10-bit mantissa, ~1e-3 relative error). That is harmless for networks but not for the OSC controller: it
inverts J M^-1 J^T, and near a singular arm pose TF32 errors grow into torques that move the EEF by
centimetres (libero_spatial task 6, init 2 on an H100: 48 mm off the CPU replay within 6 steps, with no
contact involved, while MJX-warp's CPU backend stayed within 0.4 mm). Everything the env and the scripted
expert trace (kinematics, mass matrix, controller, predicates, expert geometry) runs under `full_f32`;
policies keep whatever precision they choose.
"""
from __future__ import annotations

import functools
from typing import Callable, TypeVar

import jax

F = TypeVar("F", bound=Callable)


def full_f32(fn: F) -> F:
    """`fn` traced with float32 matmul precision (precision=HIGHEST on every dot it emits)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with jax.default_matmul_precision("float32"):
            return fn(*args, **kwargs)

    return wrapper  # type: ignore[return-value]
