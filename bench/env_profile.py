"""Where a control step's time goes, on a LIBERO scene: the env's physics step taken apart.

    python bench/env_profile.py --worlds 4096 --out bench/results/env_profile.jsonl

Each part runs `steps` control steps (25 substeps each) over N worlds inside one jitted scan:
  mjx_shared   bare mjx.step with one shared model and constant ctrl (the naive pipeline; with several
               tasks the worlds of other tasks keep the shared model's fixture poses, which their objects
               may overlap: use --tasks 0 to compare with bench/warp_trace.py, whose state is task 0's)
  mjx_world    the same, through each world's own model (per-world fixture body_pos / body_quat)
  controller   the JAX OSC controller + RNE bias + gripper, 25 times per step, no physics
  env          BatchedEnv.step without rendering (all of the above + goals + bookkeeping)
A part may carry a variant of the bare physics, to see which setting the time hangs on:
  mjx_shared:graph=NONE|JAX|WARP|WARP_STAGED|WARP_STAGED_EX   CUDA-graph capture mode of the warp FFI calls
  mjx_shared:iterations=K   solver iteration cap (the scene's is 100; early exit needs graph conditionals)
  mjx_shared:nocontact      contacts disabled (the share of collision + contact constraints)
  mjx_shared:broadphase=SAP_TILE|SAP_SEGMENTED   sweep-and-prune instead of all 14k geom pairs per world
  mjx_shared:tolerance=T    solver tolerance (the scene's is 1e-8; mujoco_warp raises anything below 1e-6 to 1e-6)
  mjx_shared:solver=CG      conjugate gradient instead of Newton (EnvConfig.solver)
  collision    collision detection alone (broadphase + narrowphase), 25 times per step
Records: one per part, with env_steps_per_s, ms per control step, the mean solver iterations, contacts
and constraint rows per world at the end, and the warp CUDA-graph captures made during the timed calls
(graph mode WARP recaptures whenever XLA passes other buffer addresses; compare with ffi_calls_timed).
bench/warp_trace.py times the same substep straight through mujoco_warp, without JAX.
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import datetime
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", "0.5")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
from mujoco import mjx  # noqa: E402
from mujoco.mjx.warp import collision_driver as wp_collision  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mjx_tasks.assets import paths  # noqa: E402
from mjx_tasks.assets.suites import get_suite, parse_tasks  # noqa: E402
from mjx_tasks.sim import arm as arm_lib  # noqa: E402
from mjx_tasks.sim import controller as osc  # noqa: E402
from mjx_tasks.sim import env as env_lib  # noqa: E402
from mjx_tasks.sim.batched import BatchedEnv  # noqa: E402
from mjx_tasks.sim.env import EnvConfig, LiberoEnv  # noqa: E402

PARTS = ("mjx_shared", "mjx_world", "collision", "controller", "env")
# (A dense-Jacobian variant segfaults on warp's CPU backend, mujoco 3.17, so it is not offered.)
VARIANTS = ("graph", "iterations", "nocontact", "broadphase", "tolerance", "solver")


def variant_model(env: LiberoEnv, variant: str) -> mjx.Model:
    """The shared MJX model with one setting changed ("graph=WARP_STAGED", "iterations=10", "nocontact")."""
    key, _, value = variant.partition("=")
    if key not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; choose from {VARIANTS}")
    config, m = env.config, env.mj_model
    if key == "graph":
        config = dataclasses.replace(config, graph_mode=value)
    elif key == "iterations":
        config = dataclasses.replace(config, solver_iterations=int(value))
    elif key == "broadphase":
        config = dataclasses.replace(config, broadphase=value)
    elif key == "solver":
        config = dataclasses.replace(config, solver=value)
    else:
        m = copy.copy(m)
        if key == "tolerance":
            m.opt.tolerance = float(value)
        else:
            m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    return env_lib.put_warp_model(m, config)


class CaptureCounter:
    """Counts CUDA-graph captures by warp while active. In graph mode WARP a jax_callable replays its graph
    only for the buffer addresses it was captured with; when XLA hands it other buffers it captures again
    (re-running the whole Python step function), so captures during timed calls mean the time includes
    recapturing, not just the physics."""

    def __init__(self):
        self.count = 0

    def __enter__(self):
        import warp as wp

        counter, self._orig = self, wp.ScopedCapture

        class Counting(self._orig):
            def __enter__(inner):
                counter.count += 1
                return super().__enter__()

        wp.ScopedCapture = Counting
        return self

    def __exit__(self, *exc):
        import warp as wp

        wp.ScopedCapture = self._orig


def _time(fn, arg, repeats: int):
    """Mean seconds per call after one warm-up call, the last output, and the warp graph captures made
    during the timed calls."""
    jax.block_until_ready(fn(arg))
    with CaptureCounter() as captures:
        t0 = time.perf_counter()
        for _ in range(repeats):
            out = fn(arg)
        jax.block_until_ready(out)
        dt = (time.perf_counter() - t0) / repeats
    return dt, out, captures.count


def part_fn(part: str, benv: BatchedEnv, steps: int, actions: jax.Array):
    """A jitted function of the state running `steps` control steps of one part (its output: the data,
    or for the controller a checksum of its torques)."""
    env = benv.env
    sub = env.substeps
    name, _, variant = part.partition(":")
    if variant and name != "mjx_shared":
        raise ValueError(f"variants apply to mjx_shared only, got {part!r}")

    if name in ("mjx_shared", "mjx_world"):
        shared = variant_model(env, variant) if variant else env.mx

        def world(task, data):
            mx = shared if name == "mjx_shared" else env.world_model(task)
            return jax.lax.fori_loop(0, sub * steps, lambda i, d: mjx.step(mx, d), data)

        return jax.jit(lambda s: jax.vmap(world)(s.task, s.data))
    if name == "collision":
        def world_collide(data):
            return jax.lax.fori_loop(0, sub * steps, lambda i, d: wp_collision.collision(env.mx, d), data)

        return jax.jit(lambda s: jax.vmap(world_collide)(s.data))
    if name == "controller":
        def world_ctrl(state, a):
            q, qd = state.data.qpos[env.arm.qpos_adr], state.data.qvel[env.arm.dof_adr]
            cs = osc.set_goal(env.osc, state.osc, q, a)

            def body(i, carry):
                cs, acc = carry
                qq = q + 1e-4 * i  # varied so nothing is hoisted out of the loop
                bias = arm_lib.bias_force(env.arm, qq, qd)[:7]
                tau = osc.arm_torques(env.osc, cs, qq, qd, state.nullspace_target, bias)
                cs, grip = osc.gripper_ctrl(env.osc, cs, a[6])
                return cs, acc + tau.sum() + grip.sum()

            return jax.lax.fori_loop(0, sub * steps, body, (cs, 0.0))[1]

        return jax.jit(lambda s: jax.vmap(world_ctrl)(s, actions[0]))
    if name == "env":
        def run(s):
            return jax.lax.scan(lambda s, a: (benv.step(s, a, render=False), None), s, actions)[0].data
        return jax.jit(run)
    raise ValueError(f"unknown part {name!r}; choose from {PARTS}")


def physics_stats(data, solved: bool = True) -> dict[str, float]:
    """Contacts per world at the end and, where the part ran the solver, its iterations (last substep) and
    constraint rows per world."""
    impl = data._impl
    stats = {"contacts_per_world": float(jnp.ravel(impl.nacon)[0]) / impl.solver_niter.size}
    if solved:
        stats.update(solver_niter_mean=float(jnp.mean(impl.solver_niter)),
                     solver_niter_max=int(jnp.max(impl.solver_niter)),
                     constraints_per_world=float(jnp.mean(impl.nefc)))
    return stats


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--worlds", default="4096")
    p.add_argument("--parts", default=",".join(PARTS))
    p.add_argument("--steps", type=int, default=8)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--suite", default="libero_spatial")
    p.add_argument("--tasks", default=None, help="task indices (default: all; worlds cycle through them)")
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    commit = paths.git_commit()
    meta = {"device": jax.devices()[0].device_kind, "date": datetime.date.today().isoformat(), "git_commit": commit,
            "command": "python bench/env_profile.py " + " ".join(sys.argv[1:] if argv is None else argv)}
    for n in [int(x) for x in a.worlds.split(",")]:
        tasks_cfg = None if a.tasks is None else tuple(parse_tasks(a.tasks, get_suite(a.suite)))
        env = LiberoEnv(EnvConfig(suite=a.suite, tasks=tasks_cfg), num_worlds=n)
        benv = BatchedEnv(env, render=None)
        tasks = jnp.arange(n) % len(env.task_ids)
        state = jax.jit(lambda k: benv.reset(k, tasks, jnp.zeros(n, jnp.int32), render=False))(jax.random.PRNGKey(0))
        actions = 0.3 * jax.random.uniform(jax.random.PRNGKey(1), (a.steps, n, 7), minval=-1.0, maxval=1.0)
        for name in a.parts.split(","):
            t0 = time.perf_counter()
            dt, out, captures = _time(part_fn(name, benv, a.steps, actions), state, a.repeats)
            rec = {**meta, "worlds": n, "part": name, "steps": a.steps, "ms_per_control_step": 1e3 * dt / a.steps,
                   "env_steps_per_s": round(n * a.steps / dt, 1), "wall_s_incl_compile": time.perf_counter() - t0,
                   "warp_graph_captures_timed": captures,
                   "ffi_calls_timed": a.repeats * a.steps * env.substeps if name != "controller" else 0}
            if not name.startswith("controller"):
                rec.update(physics_stats(out, solved=not name.startswith("collision")))
            print(json.dumps(rec), flush=True)
            if a.out:
                paths.append_jsonl(a.out, rec)


if __name__ == "__main__":
    main()
