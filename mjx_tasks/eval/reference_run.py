"""`eval.py --protocol libero-plus`: the reference's own task list, every task one episode from init state 0
of its base task, scored per task with the reference's task-count-weighted Total.

The table (perturbations.reference, imported from a LIBERO-plus checkout) gives the tasks;
perturbations.reference.protocol turns each into one world of our env. Here the worlds of one scene, all
axes together, are cut into chunks of at most `max_worlds`: every chunk of a scene carries the perturbation
trees of all the scene's axes (the identity where a world belongs to another axis, as the grid engine
does), so one scene is one compiled program whatever its axes. A chunk's record (one line of cells.jsonl,
keyed by the chunk's id) holds each task's outcome; the chunks are a pure function of the table,
`max_worlds` and the task selection (`bases`, `per_axis`: eval.py's --tasks, --max-tasks, which also name the
run directory), so the same command resumes where it stopped.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mjx_tasks.assets.progress import Progress
from mjx_tasks.eval import engine, grid as grid_lib
from mjx_tasks.eval.rollout import check_batch
from mjx_tasks.sim.perturbation import Perturbation
from perturbations import cells as pcells
from perturbations.reference import names, protocol, scoring
from perturbations.reference.table import ReferenceTable, Task

# Modes of our axes under the reference's protocol: its evaluation loop restores the stored arm pose
# (init "reference"); layout "either" builds the env with the distractors its add tasks need.
MODES = {"init": "reference", "layout": "either"}


@dataclass(frozen=True)
class Chunk:
    """Reference tasks of one scene that run as one batch of worlds."""
    index: int                  # within its scene
    suite: str
    scene: str
    task_ids: tuple[int, ...]   # the env's tasks
    tasks: tuple[Task, ...]     # one world each

    @property
    def id(self) -> str:
        return f"{self.suite}/{self.scene}/{self.index}"

    @property
    def axes(self) -> list[str]:
        """Our axes of its worlds that change the env (language changes only the instruction)."""
        return sorted({names.OUR_AXIS[t.axis] for t in self.tasks} - {"language"})


def chunks(table: ReferenceTable, suites: Sequence[str], axes: Sequence[str] | None, max_worlds: int,
           bases: Sequence[int] | None = None, per_axis: int | None = None
           ) -> tuple[list[Chunk], dict[tuple[str, str], list[str]]]:
    """The chunks in plan order, and each scene's axes (what its env is built for); `bases`, `per_axis`
    select tasks as protocol.plan does."""
    if max_worlds < 1:
        raise ValueError(f"--max-worlds must be >= 1, got {max_worlds}")
    per_scene: dict[tuple[str, str], list[protocol.Batch]] = {}
    for b in protocol.plan(table, suites, axes, bases, per_axis):
        per_scene.setdefault((b.suite, b.scene), []).append(b)
    out, scene_axes = [], {}
    for (suite, scene), batches in per_scene.items():
        tasks = [t for b in batches for t in b.tasks]
        scene_axes[suite, scene] = sorted({b.our_axis for b in batches} - {"language"})
        for i in range(0, len(tasks), max_worlds):
            out.append(Chunk(i // max_worlds, suite, scene, batches[0].task_ids, tuple(tasks[i:i + max_worlds])))
    return out, scene_axes


def _fill(full: Any, part: Any, sel: np.ndarray) -> Any:
    """`full` (the identity perturbation of every world) with rows `sel` taken from `part` where `part` has
    the leaf: a reference world sets what it fixes (e.g. a layout world its qpos_delta and flags) and keeps
    the identity elsewhere."""
    if isinstance(full, Perturbation):
        return dataclasses.replace(full, **{k: _fill(v, getattr(part, k), sel) for k, v in full.parts().items()
                                            if getattr(part, k) is not None})
    if isinstance(full, dict):
        return {k: (_fill(v, part[k], sel) if k in part else v) for k, v in full.items()}
    return jnp.asarray(full).at[sel].set(jnp.asarray(part).astype(jnp.asarray(full).dtype))


def chunk_perturbation(worlds: list[protocol.World], info: Any, axes: Sequence[str],
                       num_worlds: int) -> Perturbation:
    """[num_worlds, ...] perturbation of a chunk: every axis of the scene, each world's own axis set from its
    World, padding worlds repeat the last one."""
    ws = list(worlds) + [worlds[-1]] * (num_worlds - len(worlds))
    pos = np.asarray([info.task_ids.index(w.task.base) for w in ws])
    eps = np.zeros(len(ws), np.int32)
    own = np.asarray([names.OUR_AXIS[w.task.axis] for w in ws])
    merged = Perturbation()
    for axis in axes:
        tree = pcells.cell(axis, jax.random.PRNGKey(0), 0, info, pos, eps, mode=MODES.get(axis))   # identity
        sel = np.flatnonzero(own == axis)
        if len(sel):
            part = jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]),
                                *[ws[i].perturbation for i in sel])
            tree = _fill(tree, part, sel)
        merged = engine.merge_worlds(merged, tree, own == axis)
    return merged


def run(table: ReferenceTable, suites: Sequence[str], axes: Sequence[str] | None, cfg: engine.EngineConfig,
        policy_factory: engine.PolicyFactory, store: grid_lib.ResultStore, record_extra: dict,
        instructions: str = "reference", runtimes: dict | None = None, *, bases: Sequence[int] | None = None,
        per_axis: int | None = None) -> dict:
    """Run every unfinished chunk; returns {"tasks": [(Task, success)] of all finished chunks, "records",
    "stats"}. cfg supplies seed, max_steps, max_worlds, devices, rendering, progress and time budget;
    `bases`, `per_axis` select tasks as protocol.plan does."""
    n_dev, max_worlds = engine.batch_size(cfg)
    plan, scene_axes = chunks(table, suites, axes, max_worlds, bases, per_axis)
    sizes: dict[tuple[str, str], int] = {}     # worlds of a scene's batches: its largest chunk (one program)
    for c in plan:
        sizes[c.suite, c.scene] = max(sizes.get((c.suite, c.scene), 0), len(c.tasks))
    done = store.finished()
    todo = [c for c in plan if c.id not in done]
    runtimes = {} if runtimes is None else runtimes
    stats = {"batches_run": 0, "batches_total": len(plan), "cells_skipped": len(plan) - len(todo),
             "compile_s": 0.0, "compile_overlapped_s": 0.0, "rollout_s": 0.0, "env_steps": 0, "sim_steps": 0,
             "stopped_early": False}
    bar = Progress(len(todo), desc="reference tasks", unit="batch") if cfg.show_progress and todo else None
    t_start = time.perf_counter()
    for c in todo:
        if cfg.time_budget is not None and time.perf_counter() - t_start > cfg.time_budget:
            stats["stopped_early"] = True
            break
        rec = _run_chunk(c, scene_axes[c.suite, c.scene], sizes[c.suite, c.scene], table, cfg, policy_factory,
                         runtimes, n_dev, instructions, stats)
        store.append({**rec, **record_extra})
        done[c.id] = rec
        stats["batches_run"] += 1
        if bar:
            bar.update(1, postfix=f"{c.id} ({len(c.tasks)} tasks)")
    if bar:
        bar.close()
    stats["wall_s"] = time.perf_counter() - t_start
    by_key = {(t.suite, t.index): t for t in table.tasks}
    records = [done[c.id] for c in plan if c.id in done]
    results = [(by_key[r["suite"], r["index"]], bool(r["success"])) for rec in records for r in rec["tasks"]]
    return {"tasks": results, "records": records, "stats": stats}


def _run_chunk(c: Chunk, axes: list[str], size: int, table: ReferenceTable, cfg: engine.EngineConfig,
               policy_factory: engine.PolicyFactory, runtimes: dict, n_dev: int, instructions: str,
               stats: dict) -> dict:
    key = ("libero-plus", c.suite, c.scene)
    rt = runtimes.get(key)
    if rt is None:
        if cfg.max_worlds > 64:
            runtimes.clear()   # big batches: one scene's env at a time (GPU memory)
        scene_cfg = dataclasses.replace(cfg, modes={a: MODES[a] for a in axes if a in MODES})
        rt = runtimes[key] = engine.scene_runtime(scene_cfg, c.suite, c.task_ids, size, axes, policy_factory, n_dev)
    devs = engine.device_list(cfg, rt.policy)
    n = rt.env.num_worlds * len(devs)
    worlds = [protocol.world_perturbation(t, rt.info, table, instructions=instructions, seed=cfg.seed)
              for t in c.tasks]
    pert = chunk_perturbation(worlds, rt.info, axes, n)
    padded = worlds + [worlds[-1]] * (n - len(worlds))
    prompts = [w.instruction for w in padded]
    tasks = jnp.asarray([c.task_ids.index(w.task.base) for w in padded], jnp.int32)
    inits = jnp.zeros(n, jnp.int32)                       # every reference task starts from init state 0
    extra = {k: jnp.asarray(v) for k, v in (rt.policy.encode(prompts) if rt.policy.encode else {}).items()}
    horizon = engine.horizon_of(cfg, rt.env)
    args = (rt.policy.params, jax.random.fold_in(jax.random.PRNGKey(cfg.seed), c.index), tasks, inits, pert, extra)
    t0 = time.perf_counter()
    fn = engine.program(rt, devs, horizon, (), args)
    t1 = time.perf_counter()
    summary, _ = fn(*args)
    summary = jax.tree.map(np.asarray, summary)
    wall = time.perf_counter() - t1
    check_batch(summary, rt.policy.name, rt.env.config)
    steps = summary["t"][:len(worlds)]
    stats["compile_s"] += t1 - t0
    stats["rollout_s"] += wall
    stats["env_steps"] += int(steps.sum())
    stats["sim_steps"] += int(n * summary["t"].max())
    results = [{"suite": w.task.suite, "index": w.task.index, "axis": w.task.axis, "level": w.task.level,
                "success": bool(summary["success"][i]), "steps": int(steps[i]),
                "source": w.provenance["source"]} for i, w in enumerate(worlds)]
    return {"cell": c.id, "suite": c.suite, "scene": c.scene, "tasks": results, "episodes": len(results),
            "successes": sum(r["success"] for r in results), "wall_s": wall, "compile_s": t1 - t0,
            "env_steps": int(steps.sum()), "batch_worlds": n, "devices": len(devs), "max_steps": horizon}


def markdown(scores: scoring.Scores, sources: dict[str, set[str]], title: str = "LIBERO-Plus (reference protocol)"
             ) -> str:
    """The reference's table: rows per suite and Total, columns per axis and Total (task-count weighted);
    an axis whose worlds are not all the reference's is marked (* ours: light, background, layout add)."""
    axes = [a for a in names.AXES if a in scores.by_axis]
    mark = {a: " *" if sources.get(a, set()) - {"reference"} else "" for a in axes}
    head = ["suite", *[f"{a}{mark[a]}" for a in axes], "total"]
    lines = [f"### {title}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]

    def fmt(r: scoring.Rate | None) -> str:
        return "-" if r is None else f"{100 * r.rate:.1f} ({r.tasks})"

    for s in sorted(scores.by_suite):
        lines.append("| " + " | ".join([s, *[fmt(scores.by_suite_axis.get((s, a))) for a in axes],
                                        fmt(scores.by_suite[s])]) + " |")
    lines.append("| " + " | ".join(["total", *[fmt(scores.by_axis[a]) for a in axes], fmt(scores.total)]) + " |")
    lines += ["", "success % (tasks); Total weighted by task count, as the reference's leaderboard."]
    if any(mark.values()):
        lines.append("* some of this axis's worlds use our perturbation where the reference's needs its asset "
                     "pack (light, background, added objects) or moves fixtures.")
    levels = sorted({lv for _, lv in scores.by_level if lv is not None})
    head = ["axis", *[f"L{lv}" for lv in levels]]
    lines += ["", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for a in axes:
        lines.append("| " + " | ".join([a, *[fmt(scores.by_level.get((a, lv))) for lv in levels]]) + " |")
    lines += ["", "levels: the reference's difficulty labels (from measured model accuracy, not perturbation size)."]
    return "\n".join(lines)


def sources_by_axis(records: Sequence[dict]) -> dict[str, set[str]]:
    out: dict[str, set[str]] = {}
    for rec in records:
        for r in rec["tasks"]:
            out.setdefault(r["axis"], set()).add(r["source"])
    return out
