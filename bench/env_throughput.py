"""Env throughput on a LIBERO scene: control steps/s for N worlds, physics / rendering / both, and one CPU
MuJoCo process stepping the same scene with the same controller, in the same run.

    python bench/env_throughput.py --worlds 256,1024,4096 --out bench/results/env_throughput.jsonl

Modes: `physics` (env.step, no images), `render` (refit + 2-camera render of the current state),
`both` (a render after every step), `both` with render_every=8 (one render per chunk of 8 actions, what a
chunking policy reads). env_steps_per_s counts world-steps: worlds x steps / wall time.
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import sys
import time
from pathlib import Path

# MuJoCo-Warp allocates its own device buffers beside XLA's pool; XLA's default 75% preallocation left it
# short at 4096 worlds on an 80 GB H100.
os.environ.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", "0.5")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mjx_tasks.assets import paths, scene  # noqa: E402
from mjx_tasks.sim import cpu_reference  # noqa: E402
from mjx_tasks.sim.batched import BatchedEnv, RenderConfig  # noqa: E402
from mjx_tasks.sim.env import EnvConfig, LiberoEnv  # noqa: E402


def _time(fn, *args, repeats: int = 3) -> float:
    out = fn(*args)
    jax.block_until_ready(out)  # compile + warm-up
    t0 = time.perf_counter()
    for _ in range(repeats):
        out = fn(*args)
    jax.block_until_ready(out)
    return (time.perf_counter() - t0) / repeats


def bench_worlds(n: int, steps: int, resolution: int, modes: list[str], suite: str, emit,
                 config: EnvConfig | None = None) -> None:
    """Measure every mode at `n` worlds; `emit(record)` is called as soon as each one is measured."""
    config = dataclasses.replace(config or EnvConfig(), suite=suite)
    env = LiberoEnv(config, num_worlds=n)
    benv = BatchedEnv(env, RenderConfig(cameras=("agentview", "wrist"), resolution=resolution))
    tasks = jnp.arange(n) % len(env.task_ids)
    inits = (jnp.arange(n) // len(env.task_ids)) % env.num_init_states
    t0 = time.perf_counter()
    state = jax.jit(lambda k: benv.reset(k, tasks, inits, render=False))(jax.random.PRNGKey(0))
    jax.block_until_ready(state)
    print(f"[bench] {n} worlds: reset + compile {time.perf_counter() - t0:.1f}s", file=sys.stderr)
    actions = 0.3 * jax.random.uniform(jax.random.PRNGKey(1), (steps, n, 7), minval=-1.0, maxval=1.0)

    def rollout(render_every: int | None):
        def body(s, xs):
            i, a = xs
            s = benv.step(s, a, render=False)
            if render_every is not None:
                s = jax.lax.cond(i % render_every == render_every - 1, benv.with_images, lambda x: x, s)
            return s, None

        @jax.jit
        def run(s):
            if render_every is not None:
                s = benv.with_images(s)  # give the state its image entries before the scan
            return jax.lax.scan(body, s, (jnp.arange(steps), actions))[0]
        return run

    contacts = None
    for mode in modes:
        if mode == "physics":
            run = rollout(None)
            dt, every = _time(run, state), None
            rate = n * steps / dt
            contacts = float(np.asarray(run(state).data._impl.nacon)[0]) / n
        elif mode == "render":
            dt, every = _time(jax.jit(benv.with_images), state), None
            rate = n / dt
        elif mode.startswith("both"):
            every = int(mode.split("/")[1]) if "/" in mode else 1
            dt = _time(rollout(every), state)
            rate = n * steps / dt
        else:
            raise ValueError(f"unknown mode {mode!r}")
        rec = {"worlds": n, "mode": mode.split("/")[0], "render_every": every, "cameras": 2,
               "resolution": resolution, "env_steps_per_s": round(rate, 1), "suite": suite,
               "contacts_per_world": None if contacts is None else round(contacts, 1)}
        print(f"[bench] {n:5d} worlds {mode:8s}: {rate:10.0f} env steps/s", file=sys.stderr)
        emit(rec)


def cpu_process_rate(suite: str, steps: int) -> float:
    """One CPU MuJoCo process, robosuite's execution model (numpy OSC), same bundle and task 0 init 0."""
    from mjx_tasks.assets import paths
    from mjx_tasks.assets.tasks import load_task

    spec = load_task(suite, 0)
    model = scene.load_model(spec["scene"])
    init = np.load(paths.task_dir(suite) / "00_init.npy")[0]
    return cpu_reference.steps_per_second(model, scene.robot_spec(spec["scene"]), init, steps=steps,
                                          fixture_poses=spec.get("fixture_poses"))


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--worlds", default="256,1024,4096")
    p.add_argument("--modes", default="physics,render,both,both/8")
    p.add_argument("--steps", type=int, default=32)
    p.add_argument("--resolution", type=int, default=128)
    p.add_argument("--suite", default="libero_spatial")
    p.add_argument("--cpu-steps", type=int, default=200)
    p.add_argument("--graph-mode", default=None, help="EnvConfig.graph_mode (e.g. WARP_STAGED_EX)")
    p.add_argument("--solver-iterations", type=int, default=None, help="EnvConfig.solver_iterations")
    p.add_argument("--broadphase", default=None, help="EnvConfig.broadphase (NXN, SAP_TILE, SAP_SEGMENTED)")
    p.add_argument("--out", default=None, help="append records to this JSONL file")
    a = p.parse_args(argv)
    config = EnvConfig(graph_mode=a.graph_mode, solver_iterations=a.solver_iterations, broadphase=a.broadphase)
    # The CPU baseline first, before the GPU holds memory, so every record carries the ratio.
    cpu = cpu_process_rate(a.suite, a.cpu_steps)
    print(f"[bench] one CPU MuJoCo process: {cpu:.1f} control steps/s", file=sys.stderr)
    commit = paths.git_commit()
    meta = {"device": jax.devices()[0].device_kind, "date": datetime.date.today().isoformat(),
            "git_commit": commit, "command": "python bench/env_throughput.py " + " ".join(sys.argv[1:] if argv is None else argv),
            "scene_edits": scene.DEFAULT_EDITS.tag(), "graph_mode": a.graph_mode,
            "solver_iterations": a.solver_iterations, "broadphase": a.broadphase}

    def emit(r: dict) -> None:  # written as soon as measured: a later crash loses nothing
        r.update(meta, cpu_process_steps_per_s=round(cpu, 1), ratio_to_cpu_process=round(r["env_steps_per_s"] / cpu, 1))
        print(json.dumps(r))
        if a.out:
            Path(a.out).parent.mkdir(parents=True, exist_ok=True)
            with open(a.out, "a") as f:
                f.write(json.dumps(r) + "\n")

    for n in [int(x) for x in a.worlds.split(",")]:
        bench_worlds(n, a.steps, a.resolution, a.modes.split(","), a.suite, emit, config)


if __name__ == "__main__":
    main()
