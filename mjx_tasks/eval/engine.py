"""Runs an evaluation grid: one env per scene, cells of the scene batched together, one jitted program
per batch (mjx_tasks.eval.rollout.batch_program), results appended per finished cell, resumable.

Perturbations of a batch: every axis of the grid gets a per-world tree for ALL worlds of the scene's
batches (the identity where a world belongs to another axis or to the unperturbed cell), and the trees
are merged world by world. So all batches of a scene share one perturbation structure (one compile), and
cells of different axes share a batch. A cell's key is the seed folded with a hash of its id, and
perturbations.cells folds in each world's (suite task, episode): a cell draws the same perturbations in
any batch.

Across processes (EngineConfig.process_id / num_processes, eval.py --num-processes): each process plans and
runs only its share of the unfinished cells (grid.share) and appends to its own record file.
"""
from __future__ import annotations

import dataclasses
import functools
import sys
import time
import zlib
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from mjx_tasks.assets import scene
from mjx_tasks.assets.progress import Progress
from mjx_tasks.assets.tasks import task_scene
from mjx_tasks.eval import grid as grid_lib
from mjx_tasks.eval import rerun_log, video
from mjx_tasks.eval.rollout import batch_program, check_batch, over_devices
from mjx_tasks.sim.batched import BatchedEnv, RenderConfig
from mjx_tasks.sim.env import EnvConfig, LiberoEnv
from mjx_tasks.sim.perturbation import Perturbation
from mjx_tasks.sim.policy import PolicySpec
from perturbations import base, cells as pcells

PolicyFactory = Callable[[Any], PolicySpec]   # LiberoEnv -> PolicySpec (the expert's tables depend on the env)


@dataclass
class EngineConfig:
    cells: list[grid_lib.Cell]
    seed: int = 0
    max_steps: int | None = None         # cap per episode (None: the suite's horizon)
    max_worlds: int = 4096               # worlds per batch (all devices together)
    devices: int | None = None           # local devices to split worlds over (None: all)
    render_size: int = 128
    cameras: tuple[str, ...] = ("agentview", "wrist")
    modes: dict[str, str] = field(default_factory=dict)   # axis modes (init / layout variants)
    record: int = 0                      # episodes per cell traced for video / rerun
    video_dir: Path | None = None
    rerun: Any = None                    # an open rerun recording stream, or None
    show_progress: bool = True
    time_budget: float | None = None     # seconds: start no new batch after this (the run stays resumable)
    prefetch: bool = True                # build + compile the next batch while the current one runs
    process_id: int = 0                  # this process of a multi-process run (jax.distributed) ...
    num_processes: int = 1               # ... of this many: each runs its share of the unfinished cells
    union_scenes: bool = False           # tasks with a union scene (mjx_tasks.assets.scene_union) run in it
    contacts_per_world: int | None = None   # EnvConfig.contacts_per_world (None: its default)


def cell_key(seed: int, cell: grid_lib.Cell) -> jax.Array:
    return jax.random.fold_in(jax.random.PRNGKey(seed), zlib.crc32(cell.id.encode()) & 0x7FFFFFFF)


def merge_worlds(acc: Perturbation, tree: Perturbation, mask: np.ndarray) -> Perturbation:
    """World-wise merge: where `mask`, take `tree`'s leaves; parts (and model fields, dict entries) only
    one side sets are kept whole (the other side's worlds hold that side's identity there)."""
    return dataclasses.replace(acc, **{k: _merge(getattr(acc, k), v, mask) for k, v in tree.parts().items()})


def _merge(acc: Any, tree: Any, mask: np.ndarray) -> Any:
    if acc is None:
        return tree
    if isinstance(tree, dict):
        out = dict(acc)
        for k, v in tree.items():
            out[k] = _merge(out[k], v, mask) if k in out else v
        return out
    m = jnp.asarray(mask).reshape((-1,) + (1,) * (jnp.ndim(tree) - 1))
    return jnp.where(m, tree, acc)


def batch_perturbation(batch: grid_lib.Batch, cells: list[grid_lib.Cell], axes: list[str], info: Any,
                       seed: int, modes: dict[str, str]) -> tuple[Perturbation, list[str]]:
    """(perturbation [N, ...] for BatchedEnv.reset, each world's instruction)."""
    n = batch.num_worlds
    jobs = list(batch.jobs) + [batch.jobs[-1]] * (n - len(batch.jobs))
    pos = np.asarray([batch.scene_tasks.index(j.task) for j in jobs])
    eps = np.asarray([j.episode for j in jobs])
    cell_of = np.asarray([j.cell for j in jobs])
    merged = Perturbation()
    for axis in axes:
        tree = pcells.cell(axis, jax.random.PRNGKey(0), 0, info, pos, eps, mode=modes.get(axis))  # identity
        for ci in sorted({int(c) for c in cell_of}):
            c = cells[ci]
            if c.axis != axis or c.level == 0:
                continue
            sel = np.flatnonzero(cell_of == ci)
            part = pcells.cell(axis, cell_key(seed, c), c.level, info, pos[sel], eps[sel], mode=modes.get(axis))
            tree = jax.tree.map(lambda full, p: jnp.asarray(full).at[sel].set(p), tree, part)
        mask = np.asarray([cells[int(c)].axis == axis for c in cell_of])
        merged = merge_worlds(merged, tree, mask)
    return merged, pcells.instructions(merged, info, pos)


def _recorded(batch: grid_lib.Batch, per_cell: int, first_batch_of: dict[int, int]) -> list[int]:
    """World positions traced for video / rerun: the first `per_cell` episodes of each cell (in its first batch)."""
    out, seen = [], {}
    for w, j in enumerate(batch.jobs):
        if first_batch_of[j.cell] == batch.index and seen.get(j.cell, 0) < per_cell:
            seen[j.cell] = seen.get(j.cell, 0) + 1
            out.append(w)
    return out


@dataclass
class SceneRuntime:
    env: Any
    benv: Any
    info: Any
    policy: PolicySpec
    programs: dict = field(default_factory=dict)   # record positions -> compiled program


def build_scene(cfg: EngineConfig, suite: str, scene_tasks: tuple[int, ...], worlds_per_device: int,
                axes: list[str], policy_factory: PolicyFactory) -> SceneRuntime:
    req = pcells.env_requirements(axes, cfg.modes) if axes else {"edits": {}, "render": {}, "image_transform": None}
    sizes = {} if cfg.contacts_per_world is None else {"contacts_per_world": cfg.contacts_per_world}
    env = LiberoEnv(EnvConfig(suite=suite, tasks=scene_tasks, edits=scene.SceneEdits(**req["edits"]),
                              union_scene=cfg.union_scenes, **sizes), num_worlds=worlds_per_device)
    policy = policy_factory(env)
    render = None
    if policy.needs_images or cfg.record:
        render = RenderConfig(cameras=cfg.cameras, resolution=cfg.render_size, **req["render"])
    benv = BatchedEnv(env, render, image_transform=req["image_transform"])
    return SceneRuntime(env, benv, base.scene_info(env), policy)


def device_list(cfg: EngineConfig, policy: PolicySpec) -> list:
    devs = jax.local_devices()
    if cfg.devices is not None:
        if not 1 <= cfg.devices <= len(devs):
            raise SystemExit(f"--devices {cfg.devices}: this machine has {len(devs)} local device(s)")
        devs = devs[:cfg.devices]
    if policy.host_callback and len(devs) > 1:
        devs = devs[:1]   # a host callback runs on one device
    return devs


def batch_size(cfg: EngineConfig) -> tuple[int, int]:
    """(devices, worlds per batch): batches hold a multiple of the device count, so each device gets the
    same number of worlds."""
    n_dev = len(jax.local_devices()) if cfg.devices is None else cfg.devices
    step = max(1, n_dev)
    return n_dev, max(step, cfg.max_worlds // step * step)


def scene_runtime(cfg: EngineConfig, suite: str, scene_tasks: tuple[int, ...], worlds: int, axes: list[str],
                  policy_factory: PolicyFactory, n_dev: int) -> SceneRuntime:
    """A scene's env for batches of `worlds` worlds split over the devices (all on one device for a
    host-callback policy)."""
    d = len(jax.local_devices()[:n_dev])
    rt = build_scene(cfg, suite, scene_tasks, -(-worlds // d), axes, policy_factory)
    if len(device_list(cfg, rt.policy)) != d:   # a host-callback policy runs on one device
        rt = build_scene(cfg, suite, scene_tasks, worlds, axes, policy_factory)
    return rt


def horizon_of(cfg: EngineConfig, env: Any) -> int:
    return env.horizon if cfg.max_steps is None else min(cfg.max_steps, env.horizon)


def program(rt: SceneRuntime, devs: list, horizon: int, local: tuple[int, ...], args: tuple) -> Any:
    """The scene's batch program for (traced worlds, horizon), lowered and compiled on first use."""
    key = (local, horizon)
    if key not in rt.programs:
        fn = over_devices(batch_program(rt.benv, rt.policy, horizon, local), devs)
        rt.programs[key] = fn.lower(*args).compile() if hasattr(fn, "lower") else fn
    return rt.programs[key]


@dataclass
class _Prepared:
    """A batch ready to run: its scene runtime, padded batch, program arguments and compiled program."""
    batch: grid_lib.Batch
    rt: SceneRuntime
    devs: list
    horizon: int
    rec: list[int]
    local: tuple[int, ...]
    instructions: list[str]
    inits: Any
    args: tuple
    program: Any
    compile_s: float
    prefetched: bool = False


def _prepare(cfg: EngineConfig, b: grid_lib.Batch, ctx: dict) -> _Prepared:
    """Build (or reuse) the batch's scene env, its arguments and its compiled program. Runs on the main thread
    or, with cfg.prefetch, on a worker thread while the previous batch runs on the device."""
    cells, runtimes, n_dev = cfg.cells, ctx["runtimes"], ctx["n_dev"]
    key = (b.suite, b.scene_tasks)
    rt = runtimes.get(key)
    if rt is None:
        if cfg.max_worlds > 64:
            # Big batches: one scene's env at a time (GPU memory); a prefetch keeps the running one alive.
            for k in [k for k in runtimes if k != ctx.get("running")]:
                del runtimes[k]
        rt = scene_runtime(cfg, b.suite, b.scene_tasks, b.num_worlds, ctx["axes"], ctx["policy_factory"], n_dev)
        runtimes[key] = rt
    devs = device_list(cfg, rt.policy)
    n_local = rt.env.num_worlds
    n = n_local * len(devs)
    if n < b.num_worlds:
        raise RuntimeError(f"batch of {b.num_worlds} worlds does not fit {len(devs)} x {n_local} worlds")
    b = dataclasses.replace(b, num_worlds=n)
    horizon = horizon_of(cfg, rt.env)
    rec = _recorded(b, cfg.record, ctx["first_batch_of"]) if cfg.record else []
    local = tuple(sorted({w % n_local for w in rec}))
    pert, instructions = batch_perturbation(b, cells, ctx["axes"], rt.info, cfg.seed, cfg.modes)
    jobs = list(b.jobs) + [b.jobs[-1]] * (n - len(b.jobs))
    tasks = jnp.asarray([b.scene_tasks.index(j.task) for j in jobs], jnp.int32)
    inits = jnp.asarray([j.episode % rt.env.num_init_states for j in jobs], jnp.int32)
    extra = {k: jnp.asarray(v) for k, v in (rt.policy.encode(instructions) if rt.policy.encode else {}).items()}
    args = (rt.policy.params, jax.random.fold_in(jax.random.PRNGKey(cfg.seed), b.index), tasks, inits, pert, extra)
    t0 = time.perf_counter()
    fn = program(rt, devs, horizon, local, args)
    return _Prepared(b, rt, devs, horizon, rec, local, instructions, inits, args, fn, time.perf_counter() - t0)


def run(cfg: EngineConfig, policy_factory: PolicyFactory, store: grid_lib.ResultStore,
        record_extra: dict, runtimes: dict | None = None) -> dict:
    """Run every unfinished cell; returns {"records": all finished cell records (in grid order), stats}.
    `runtimes`: a cache of scene envs and compiled programs to reuse across calls (same policy and config).
    With cfg.prefetch the next batch is built and compiled on a worker thread while the current one runs
    (the results are the same; only the wall time changes)."""
    cells = cfg.cells
    axes = [a for a in dict.fromkeys(c.axis for c in cells) if a != grid_lib.NONE_AXIS]
    n_dev, max_worlds = batch_size(cfg)
    done = store.finished()
    batches = _batches(cfg, done, max_worlds)
    first_batch_of: dict[int, int] = {}
    for b in batches:
        for j in b.jobs:
            first_batch_of.setdefault(j.cell, b.index)
    todo = [b for b in batches if any(cells[c].id not in done for c in b.cells)]
    pending: dict[int, list[dict]] = {}
    timing: dict[int, dict] = {}
    runtimes = {} if runtimes is None else runtimes
    ctx = {"runtimes": runtimes, "n_dev": n_dev, "axes": axes, "policy_factory": policy_factory,
           "first_batch_of": first_batch_of, "running": None}
    t_start = time.perf_counter()
    stats = {"batches_run": len(todo), "batches_total": len(batches), "cells_skipped": len(done),
             "compile_s": 0.0, "compile_overlapped_s": 0.0, "rollout_s": 0.0, "env_steps": 0, "sim_steps": 0}
    bar = Progress(len(todo), desc="eval batches", unit="batch") if cfg.show_progress and todo else None
    stats["stopped_early"] = False
    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="eval-prefetch") if cfg.prefetch else None
    ahead: Future | None = None
    try:
        for i, b in enumerate(todo):
            if cfg.time_budget is not None and time.perf_counter() - t_start > cfg.time_budget:
                stats["stopped_early"] = True   # the remaining batches run when the same command is given again
                break
            prep = _take(ahead, cfg, b, ctx) if ahead is not None else _prepare(cfg, b, ctx)
            ahead = None
            b, rt = prep.batch, prep.rt
            t1 = time.perf_counter()
            out = prep.program(*prep.args)   # dispatched; runs on the device while the next batch compiles
            within_budget = cfg.time_budget is None or time.perf_counter() - t_start <= cfg.time_budget
            if pool is not None and i + 1 < len(todo) and within_budget:
                ctx["running"] = (b.suite, b.scene_tasks)
                ahead = pool.submit(_prepare, cfg, todo[i + 1], ctx)
            summary, trace = out
            summary = jax.tree.map(np.asarray, summary)
            t2 = time.perf_counter()
            check_batch(summary, rt.policy.name, rt.env.config)
            wall = t2 - t1
            stats["compile_s"] += prep.compile_s
            stats["compile_overlapped_s"] += prep.compile_s if prep.prefetched else 0.0
            stats["rollout_s"] += wall
            n = b.num_worlds
            steps = summary["t"][:len(b.jobs)]
            stats["env_steps"] += int(steps.sum())
            stats["sim_steps"] += int(n * summary["t"].max())
            for w, j in enumerate(b.jobs):
                pending.setdefault(j.cell, []).append(
                    {"task": j.task, "episode": j.episode, "init_index": int(prep.inits[w]),
                     "success": bool(summary["success"][w]), "steps": int(steps[w]),
                     "instruction": prep.instructions[w],
                     "final_eef_pos": [round(float(x), 5) for x in summary["eef_pos"][w]]})
                tm = timing.setdefault(j.cell, {"wall_s": 0.0, "env_steps": 0, "batches": [], "compile_s": 0.0})
                tm["wall_s"] += wall / len(b.jobs)
                tm["env_steps"] += int(steps[w])
                if b.index not in tm["batches"]:
                    tm["batches"].append(b.index)
                    tm["compile_s"] += prep.compile_s / len(b.cells)   # apportioned: sums to the run's compile time
            if trace is not None and prep.rec:
                _write_recordings(cfg, rt, b, cells, prep.rec, prep.local, rt.env.num_worlds,
                                  jax.tree.map(np.asarray, trace), prep.instructions)
            for ci in b.cells:
                c = cells[ci]
                if c.id in done or len(pending.get(ci, [])) < c.episodes:
                    continue
                tm = timing[ci]
                rec_ = grid_lib.cell_record(c, pending.pop(ci), tm["wall_s"], tm["env_steps"],
                                            {**record_extra, "batches": tm["batches"], "compile_s": tm["compile_s"],
                                             "batch_worlds": n, "devices": len(prep.devs), "max_steps": prep.horizon})
                store.append(rec_)
                done[c.id] = rec_
            if bar:
                bar.update(1, postfix=f"batch {b.index} ({b.suite}, {len(b.cells)} cells, {n} worlds) "
                                      f"{wall:.1f}s + compile {prep.compile_s:.1f}s"
                                      f"{' (ahead)' if prep.prefetched else ''}")
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
    if bar:
        bar.close()
    stats["wall_s"] = time.perf_counter() - t_start
    records = [done[c.id] for c in cells if c.id in done]
    return {"records": records, "stats": stats}


def _batches(cfg: EngineConfig, done: dict, max_worlds: int) -> list[grid_lib.Batch]:
    """This process's batches. One process: the whole grid's plan (a resumed run re-runs the very same
    batches). Several: the plan of this process's share of the cells unfinished now; every process must
    have read the same finished cells, so none writes before all have read (the barrier)."""
    scene_of = functools.partial(task_scene, union=cfg.union_scenes)
    if cfg.num_processes == 1:
        return grid_lib.plan(cfg.cells, scene_of, max_worlds)
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices("eval: finished cells read")
    mine = grid_lib.share(cfg.cells, done, cfg.num_processes, cfg.process_id)
    return grid_lib.plan_share(cfg.cells, mine, scene_of, max_worlds)


def _take(ahead: Future, cfg: EngineConfig, b: grid_lib.Batch, ctx: dict) -> _Prepared:
    """The prefetched batch; if preparing it on the worker failed, prepare it again here (a real error then
    raises on the main thread, with its own traceback)."""
    try:
        prep = ahead.result()
    except Exception as e:  # noqa: BLE001 - reported, then retried where it surfaces normally
        print(f"[eval] preparing batch {b.index} ahead failed ({type(e).__name__}: {e}); preparing it again",
              file=sys.stderr)
        return _prepare(cfg, b, ctx)
    return dataclasses.replace(prep, prefetched=True)


def _write_recordings(cfg: EngineConfig, rt: SceneRuntime, b: grid_lib.Batch, cells: list, rec: list[int],
                      local: tuple[int, ...], n_local: int, trace: dict, instructions: list[str]) -> None:
    """Trace columns are (device, local position) pairs: device-major over `local`."""
    import mujoco


    m = rt.env.mj_model
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, i) or f"body{i}" for i in range(m.nbody)]
    free = sorted({int(m.jnt_bodyid[j]) for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE})
    cams = rt.benv.render_config_cameras()
    for w in rec:
        col = (w // n_local) * len(local) + local.index(w % n_local)
        one = {k: v[:, col] for k, v in trace.items()}
        j = b.jobs[w]
        c = cells[j.cell]
        label = f"{c.suite}-{c.axis}-L{c.level}-task{j.task}-ep{j.episode}"
        if cfg.video_dir is not None:
            video.write_episode(cfg.video_dir / f"{label}.mp4", {k: one[k] for k in cams}, one["success"],
                                one["done"], instructions[w], title=f"{c.axis} L{c.level}")
        if cfg.rerun is not None:
            rerun_log.log_episode(cfg.rerun, f"{c.id}/task{j.task}_ep{j.episode}", one, cams, instructions[w],
                                  names, free)
