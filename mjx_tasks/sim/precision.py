"""Full float32 matrix products for the simulator's own JAX math.

JAX's default matmul precision lets XLA compute float32 dot products in TF32 on NVIDIA GPUs since Ampere
(10-bit mantissa, ~1e-3 relative error). That is harmless for networks but not for the OSC controller,
which inverts J M^-1 J^T every substep. Seen on an H100: the GPU-recorded expert episode libero_spatial
task 6, init 2 left both CPU replays by 48 mm within 6 steps with no contact involved, while the same
actions through MJX-warp's CPU backend stayed within 0.4 mm of CPU MuJoCo; so the difference is in what
runs differently on the GPU, and TF32 in our JAX math is the suspect this rules out (a GPU re-recording of
that episode tells whether it was the cause). Everything the env, its batched wrapper (perturbations and
cameras included) and the scripted expert trace (kinematics, mass matrix, controller, predicates, expert
geometry) runs under `full_f32`; learned policies keep whatever precision they choose.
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
