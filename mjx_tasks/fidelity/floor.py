"""The jitter floor of a fidelity replay: how far the float64 CPU replay itself spreads when the free
objects' init positions move by a few micrometres.

Why: the float32 floor (`cpu_f32`, the init state rounded to float32) moves the state by ~1e-8 m, which
is too little to find a bifurcation. Some LIBERO init states hold one: in libero_spatial task 5 init 1
the bowl is stored 11 cm above the ramekin, concentric with it, and drops onto it during the settling
steps; the side it bounces off to is decided by round-off, and a 10 um shift already sends it 60 mm
elsewhere in CPU MuJoCo. An MJX run that ends differently from the reference is only evidence against
MJX-warp's physics when the CPU replays of nearby states all agree with the reference; when some of
them reach MJX's outcome, the episode is chaotic at that point and MJX has merely drawn the other side.

Each jittered replay shifts every free joint's x and y by N(0, sigma) (sigma default 10 um, well below
any placement tolerance, and leaves z alone so nothing starts inside a support).
"""
from __future__ import annotations

from typing import Any, Callable, Protocol

import mujoco
import numpy as np

JITTER_SIGMA_M = 1e-5


class _Trace(Protocol):
    objects: np.ndarray   # [S+1, O, 3]
    success: np.ndarray   # [S+1] bool


def free_xy_columns(m: mujoco.MjModel) -> np.ndarray:
    """Columns of a flattened [time, qpos, qvel] state holding the x, y of every free joint."""
    adr = [int(m.jnt_qposadr[j]) for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
    return np.array([1 + a + k for a in adr for k in (0, 1)], np.int64)


def jitter_state(m: mujoco.MjModel, flat: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """`flat` with each free body's x and y moved by N(0, sigma); nothing else changes."""
    flat = np.asarray(flat, np.float64)
    if flat.shape != (1 + m.nq + m.nv,):
        raise ValueError(f"state has shape {flat.shape}, the model needs ({1 + m.nq + m.nv},)")
    if sigma < 0:
        raise ValueError(f"jitter sigma must be >= 0, got {sigma}")
    out = flat.copy()
    cols = free_xy_columns(m)
    out[cols] += rng.normal(0.0, sigma, len(cols))
    return out


def _first(mask: np.ndarray) -> int | None:
    i = np.flatnonzero(mask)
    return int(i[0]) if len(i) else None


def _obj_err(a: np.ndarray, b: np.ndarray) -> float:
    """Largest per-object distance between two [O, 3] position sets."""
    return float(np.linalg.norm(a - b, axis=-1).max(initial=0.0))


def jitter_floor(replay: Callable[[np.ndarray], _Trace], m: mujoco.MjModel, flat: np.ndarray, cpu: _Trace,
                 mjx: _Trace, n: int, sigma: float = JITTER_SIGMA_M, seed: int = 0) -> dict[str, Any]:
    """Replay `n` jittered copies of `flat` with `replay` (the CPU replay of the same actions) and set
    them against the unjittered CPU trace and the MJX trace. `mjx_outcome_reached`: some jittered CPU
    replay has MJX's success outcome; `chaotic`: the CPU replays (unjittered included) disagree on it."""
    if n < 1:
        raise ValueError(f"jitter replays must be >= 1, got {n}")
    rng = np.random.default_rng(seed)
    runs = [replay(jitter_state(m, flat, sigma, rng)) for _ in range(n)]
    ok = [_first(t.success) is not None for t in runs]
    cpu_ok, mjx_ok = _first(cpu.success) is not None, _first(mjx.success) is not None
    end0 = [_obj_err(t.objects[-1], cpu.objects[-1]) for t in runs]
    return {
        "n": n, "sigma_m": float(sigma), "seed": seed,
        "first_success_step": [_first(t.success) for t in runs],
        "success_rate": float(np.mean(ok)),
        "obj_err_step0_vs_cpu_m": [_obj_err(t.objects[0], cpu.objects[0]) for t in runs],
        "obj_err_end_vs_cpu_m": end0,
        "obj_err_end_vs_mjx_m": [_obj_err(t.objects[-1], mjx.objects[-1]) for t in runs],
        "obj_err_end_vs_cpu_max_m": max(end0),
        "mjx_outcome_reached": any(o == mjx_ok for o in ok),
        "chaotic": len(set(ok) | {cpu_ok}) > 1,
    }


def format_floor(f: dict[str, Any]) -> str:
    mm = lambda xs: "/".join(f"{1000 * x:.3g}" for x in (min(xs), float(np.median(xs)), max(xs)))  # noqa: E731
    return (f"jitter floor ({f['n']} CPU replays, free objects' x, y + N(0, {1e6 * f['sigma_m']:.3g} um)): success "
            f"{sum(s is not None for s in f['first_success_step'])}/{f['n']}; obj error vs cpu (min/median/max mm) "
            f"step 0 {mm(f['obj_err_step0_vs_cpu_m'])}, end {mm(f['obj_err_end_vs_cpu_m'])}; end vs mjx "
            f"{mm(f['obj_err_end_vs_mjx_m'])}; MJX's outcome {'reached' if f['mjx_outcome_reached'] else 'not reached'}"
            f"{' (chaotic episode)' if f['chaotic'] else ''}")


def summarize_floor(records: list[dict]) -> dict[str, Any] | None:
    """Over records with a jitter floor: how many MJX-vs-reference success disagreements the CPU's own
    spread covers (MJX's outcome reached by a jittered CPU replay). None where no record has one."""
    rs = [r for r in records if r.get("jitter")]
    if not rs:
        return None
    dis = [r for r in rs if not r["success_agree"]]
    return {"episodes": len(rs), "chaotic": sum(bool(r["jitter"]["chaotic"]) for r in rs),
            "success_disagree": len(dis), "success_disagree_within_floor": sum(
                bool(r["jitter"]["mjx_outcome_reached"]) for r in dis)}
