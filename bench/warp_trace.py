"""Per-function GPU time of one MuJoCo-Warp physics substep on a LIBERO scene, straight through mujoco_warp
(no JAX): where the 400 ms of a 4096-world control step go, function by function.

    python bench/warp_trace.py --worlds 4096 --variants base,opt.broadphase=SAP_TILE --out bench/results/warp_trace.jsonl

The state is task 0's init state 0 with its fixture placement, settled for 0.6 s on CPU MuJoCo with the
arm held by gravity compensation (ctrl = bias torques), the same in every world; or, with `--expert-inits`,
the CPU expert's state after each control step of its episodes from those init states (qpos, qvel, ctrl and
the solver's warm start), tiled over the worlds: what a batch in the middle of an evaluation solves, where
a substep's Newton loop waits for the world that needs the most iterations (the settled state needs one;
mjx_tasks/fidelity/solver_iterations.py counts them along the expert's episodes). One `mjw.step` is captured as a CUDA graph with
mujoco_warp's EventTracer inside (as its testspeed tool does); the record holds the mean ms per substep of
every traced function (nested names joined by '/'), the wall ms per substep, env_steps_per_s for the
env's 25 substeps, and contacts / constraint rows per world.
A variant is `base` or `;`-joined mujoco_warp overrides (`opt.solver=CG;opt.cone=PYRAMIDAL`), or
`nconmax=K` / `njmax=K` for the per-world buffer sizes (the env's are 256 / 768).
"""
from __future__ import annotations

import argparse
import datetime
import json
import sys
import time
from pathlib import Path

import mujoco
import numpy as np
import warp as wp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mujoco.mjx.third_party import mujoco_warp as mjw  # noqa: E402
from mujoco.mjx.third_party.mujoco_warp._src import io as mjw_io  # noqa: E402
from mujoco.mjx.third_party.mujoco_warp._src import warp_util  # noqa: E402

from mjx_tasks.assets import paths, scene  # noqa: E402
from mjx_tasks.assets.tasks import load_task  # noqa: E402
from mjx_tasks.sim.env import EnvConfig  # noqa: E402


def held_state(suite: str, task: int, settle_substeps: int = 300) -> tuple[mujoco.MjModel, mujoco.MjData]:
    """The scene with `task`'s fixtures, its init state 0 settled on CPU MuJoCo, ctrl holding the arm."""
    spec = load_task(suite, task)
    m = scene.with_fixture_poses(scene.load_model(spec["scene"], EnvConfig().edits), spec.get("fixture_poses", {}))
    flat = np.load(paths.task_dir(suite) / f"{task:02d}_init.npy")[0]
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = flat[1:1 + m.nq], flat[1 + m.nq:1 + m.nq + m.nv]
    mujoco.mj_forward(m, d)
    hold_q = d.qpos.copy()
    for _ in range(settle_substeps):  # the stored states hold objects above the table; let them land
        for a in range(m.nu):  # torque motors on the arm: gravity compensation; position actuators: hold
            j = m.actuator_trnid[a, 0]
            if m.actuator_gainprm[a, 0] == 1.0 and m.actuator_biastype[a] == 0:
                d.ctrl[a] = d.qfrc_bias[m.jnt_dofadr[j]]
            else:
                d.ctrl[a] = hold_q[m.jnt_qposadr[j]]
        mujoco.mj_step(m, d)
    return m, d


STATE_FIELDS = ("qpos", "qvel", "ctrl", "qacc_warmstart")


def expert_states(suite: str, task: int, inits: list[int], nq: int, max_steps: int | None = None
                  ) -> dict[str, np.ndarray]:
    """STATE_FIELDS after every control step of the CPU expert's episodes of `task` from `inits`."""
    from mjx_tasks.expert.cpu import CpuExpert

    ex = CpuExpert(suite, task)
    if ex.env.model.nq != nq:
        raise SystemExit(f"warp_trace: the expert's scene has nq {ex.env.model.nq}, the traced one {nq}")
    rows: dict[str, list] = {k: [] for k in STATE_FIELDS}
    for i in inits:
        for _ in ex.episode(i, max_steps):
            for k in STATE_FIELDS:
                rows[k].append(getattr(ex.env.data, k).copy())
    return {k: np.stack(v) for k, v in rows.items()}


def put_states(dx, states: dict[str, np.ndarray], worlds: int) -> None:
    """World w gets sample w mod the number of samples, in every STATE_FIELDS array of the warp Data."""
    idx = np.arange(worlds) % len(states["qpos"])
    for k in STATE_FIELDS:
        getattr(dx, k).assign(states[k][idx].astype(np.float32))


def flatten(trace: dict, prefix: str = "") -> dict[str, list[float]]:
    """EventTracer's nested {name: (times, sub)} as {"a/b": times}."""
    out = {}
    for name, (times, sub) in trace.items():
        key = f"{prefix}{name}"
        out[key] = list(times)
        out.update(flatten(sub, key + "/"))
    return out


def measure(m: mujoco.MjModel, d: mujoco.MjData, worlds: int, variant: str, steps: int,
            substeps: int, states: dict[str, np.ndarray] | None = None) -> dict:
    nconmax, njmax, overrides = 256, 768, []
    if variant != "base":
        for item in variant.split(";"):
            key, _, value = item.partition("=")
            if key == "nconmax":
                nconmax = int(value)
            elif key == "njmax":
                njmax = int(value)
            else:
                overrides.append(item)
    mx = mjw.put_model(m)
    if overrides:
        mjw_io.override_model(mx, overrides)
    dx = mjw.put_data(m, d, nworld=worlds, nconmax=nconmax, njmax=njmax)
    if states is not None:
        put_states(dx, states, worlds)
    cuda = wp.get_device().is_cuda
    sums: dict[str, float] = {}
    with warp_util.EventTracer(enabled=cuda) as tracer:
        t0 = time.perf_counter()
        if cuda:
            with wp.ScopedCapture() as capture:
                mjw.step(mx, dx)
            run = lambda: wp.capture_launch(capture.graph)  # noqa: E731
        else:
            run = lambda: mjw.step(mx, dx)  # noqa: E731
        run()
        wp.synchronize()
        compile_s = time.perf_counter() - t0
        wall = 0.0
        for _ in range(steps):
            t = time.perf_counter()
            run()
            wp.synchronize()
            wall += time.perf_counter() - t
            for k, v in flatten(tracer.trace()).items():
                sums[k] = sums.get(k, 0.0) + sum(v)
    ms = wall / steps * 1e3
    nacon = int(dx.nacon.numpy()[0])
    return {"variant": variant, "worlds": worlds, "steps": steps, "compile_s": round(compile_s, 1),
            "ms_per_substep": round(ms, 3), "env_steps_per_s": round(worlds / (substeps * ms * 1e-3), 1),
            "contacts_per_world": nacon / worlds, "constraints_per_world": float(dx.nefc.numpy().mean()),
            "solver_niter_mean": float(dx.solver_niter.numpy().mean()),
            "solver_niter_max": int(dx.solver_niter.numpy().max()),
            "functions_ms": {k: round(v / steps, 4) for k, v in sums.items()}}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--worlds", type=int, default=4096)
    p.add_argument("--variants", default="base", help="comma-separated; see the module docstring")
    p.add_argument("--steps", type=int, default=20, help="substeps timed per variant")
    p.add_argument("--suite", default="libero_spatial")
    p.add_argument("--task", type=int, default=0)
    p.add_argument("--expert-inits", default=None,
                   help="trace the CPU expert's states along its episodes from these init states (e.g. 0-7) "
                        "instead of the settled one")
    p.add_argument("--expert-max-steps", type=int, default=None, help="control steps per expert episode")
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    wp.init()
    m, d = held_state(a.suite, a.task)
    substeps = int(round(0.05 / m.opt.timestep))
    states = None
    if a.expert_inits:
        lo, _, hi = a.expert_inits.partition("-")
        inits = list(range(int(lo), int(hi or lo) + 1))
        states = expert_states(a.suite, a.task, inits, m.nq, a.expert_max_steps)
    meta = {"device": wp.get_device().name, "date": datetime.date.today().isoformat(),
            "git_commit": paths.git_commit(), "suite": a.suite, "task": a.task,
            "state": f"expert:{a.expert_inits} ({len(states['qpos'])} samples)" if states else "held",
            "command": "python bench/warp_trace.py " + " ".join(sys.argv[1:] if argv is None else argv)}
    for variant in a.variants.split(","):
        rec = {**meta, **measure(m, d, a.worlds, variant, a.steps, substeps, states)}
        top = sorted(rec["functions_ms"].items(), key=lambda kv: -kv[1])[:12]
        print(json.dumps({k: v for k, v in rec.items() if k != "functions_ms"}), flush=True)
        for k, v in top:
            print(f"   {v:9.3f} ms  {k}", flush=True)
        if a.out:
            paths.append_jsonl(a.out, rec)


if __name__ == "__main__":
    main()
