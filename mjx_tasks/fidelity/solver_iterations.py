"""How many constraint-solver iterations a LIBERO physics substep needs, and what capping them changes.

A batch of worlds steps together: MJX-warp's Newton loop runs until the slowest world of the batch has
converged, so a substep costs the batch's *largest* iteration count, while one world on CPU MuJoCo pays its
own. This tool measures the per-substep count on CPU MuJoCo (Newton, the scene's tolerance, which MJX-warp
uses too; constraint islands off, since MJX-warp solves each world's constraints as one problem, where CPU
MuJoCo would solve and count each island apart) along the scripted expert's episodes, the count a batch of N worlds would then wait for
(`expected_batch_max`: the expectation of the largest of N independent draws of that distribution), and,
for each cap K (`MjOption.iterations`, what `EnvConfig.solver_iterations` sets on the GPU), how the expert's
actions replayed open loop with the cap compare with the uncapped replay, beside the sensitivity floor
(the same replay from the init state rounded to float32, as `fidelity replay`'s cpu_f32).

    python -m mjx_tasks.fidelity.solver_iterations --suite libero_spatial --tasks 0-9 --caps 3,5,8 \
        --record bench/results/solver_iterations.jsonl
"""
from __future__ import annotations

import argparse
import contextlib
import copy
import datetime
import json
import sys
import time
from pathlib import Path
from typing import Any, Iterator, Sequence

import mujoco
import numpy as np

from mjx_tasks.assets import paths
from mjx_tasks.assets.suites import get_suite, parse_tasks
from mjx_tasks.expert.cpu import CpuExpert
from mjx_tasks.fidelity.record import free_bodies
from mjx_tasks.fidelity.sims import run_cpu
from mjx_tasks.fidelity.trace import compare

BATCH_SIZES = (64, 1024, 4096)
# Control steps appended to the replays, the arm still and the gripper as it last was: the expert's episode
# ends at its first success, so without them a replay that succeeds one step later would count as failed.
HOLD_STEPS = 10


@contextlib.contextmanager
def counting_iterations() -> Iterator[list[int]]:
    """Within the block, the solver iteration count of every `mj_step` of one MjData (the largest over its
    constraint islands where islands are on) is appended to the yielded list. MuJoCo calls mjcb_control inside every forward
    pass before its solve: the first callback at a new simulation time follows the step that advanced the
    time, whose count the data still holds (a CpuOSCEnv substep is mj_forward, new ctrl, mj_step: the
    forward's own solve, at the old ctrl, is overwritten by the step's); the last step is added on exit."""
    counts: list[int] = []
    last: dict[str, Any] = {"time": None, "data": None}

    def on_control(m: mujoco.MjModel, d: mujoco.MjData) -> None:
        if last["time"] is not None and d.time != last["time"]:
            counts.append(iterations(d))
        last["time"], last["data"] = d.time, d

    previous = mujoco.get_mjcb_control()
    mujoco.set_mjcb_control(on_control)
    try:
        yield counts
    finally:
        mujoco.set_mjcb_control(previous)
        if last["data"] is not None and last["data"].time != last["time"]:
            counts.append(iterations(last["data"]))


def iterations(d: mujoco.MjData) -> int:
    """The last solve's iteration count: island 0's slot holds the whole problem's when islands are off."""
    return int(d.solver_niter[:max(1, int(d.nisland))].max())


def one_problem(model: mujoco.MjModel) -> None:
    """Solve `model`'s constraints as one problem per step (islands off), as MJX-warp does: in place."""
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_ISLAND)


def expected_batch_max(counts: Sequence[int], worlds: int) -> float:
    """E[max of `worlds` independent draws] from the empirical distribution of `counts`:
    sum over k >= 0 of P(max > k) = 1 - P(count <= k) ** worlds."""
    c = np.asarray(counts)
    if c.size == 0:
        raise ValueError("no iteration counts")
    ks = np.arange(int(c.max()) + 1)
    cdf = np.searchsorted(np.sort(c), ks, side="right") / c.size
    return float(np.sum(1.0 - cdf ** worlds))


def with_iterations(model: mujoco.MjModel, cap: int) -> mujoco.MjModel:
    """A copy of `model` whose solver stops after `cap` iterations (the rest of its options unchanged)."""
    if cap < 1:
        raise ValueError(f"an iteration cap must be >= 1, got {cap}")
    m = copy.copy(model)   # MjModel's copy is a full one
    m.opt.iterations = cap
    return m


def distribution(counts: Sequence[int], caps: Sequence[int]) -> dict[str, Any]:
    c = np.asarray(counts)
    return {"substeps": int(c.size), "niter_mean": float(c.mean()), "niter_p99": float(np.percentile(c, 99)),
            "niter_max": int(c.max()), "niter_hist": {int(k): int(n) for k, n in zip(*np.unique(c, return_counts=True))},
            "over_cap": {int(k): float((c > k).mean()) for k in caps},
            "expected_batch_max": {n: expected_batch_max(c, n) for n in BATCH_SIZES}}


def islands_off_expert(suite: str, task: int) -> CpuExpert:
    """The CPU expert of a task, its models solving each step's constraints as one problem (`one_problem`)."""
    ex = CpuExpert(suite, task)
    for m in {id(ex.model): ex.model, id(ex.env.model): ex.env.model}.values():
        one_problem(m)
    return ex


def study_episode(ex: CpuExpert, init_index: int, caps: Sequence[int], max_steps: int | None = None) -> dict[str, Any]:
    """The expert (`islands_off_expert`) closed loop from `init_index` (counting iterations), then its actions
    replayed open loop uncapped, under each cap, and from the float32-rounded init state (the floor), each
    HOLD_STEPS longer."""
    t0 = time.perf_counter()
    actions, success = [], False
    with counting_iterations() as counts:
        for _, _, _, action, atoms, _ in ex.episode(init_index, max_steps):
            actions.append(action)
            success = bool(atoms.all())
    acts = np.clip(np.asarray(actions, np.float64), -1.0, 1.0)
    hold = np.zeros((HOLD_STEPS, acts.shape[1]))
    hold[:, -1] = acts[-1, -1]
    acts = np.concatenate([acts, hold])
    flat = np.asarray(ex.init_states[init_index], np.float64)
    objects = free_bodies(ex.env.model)
    replay = lambda m, f, sim: run_cpu(m, ex.robot, ex.spec, objects, f, acts, sim=sim)  # noqa: E731
    base = replay(ex.model, flat, "cpu")
    keep = ("success_agree", "obj_err_end_m", "obj_err_max_m", "eef_err_max_m", "first_divergence_step")
    floor = compare(replay(ex.model, flat.astype(np.float32).astype(np.float64), "cpu_f32"), base, objects)
    capped = {}
    for k in caps:
        capped[int(k)] = {key: compare(replay(with_iterations(ex.model, k), flat, f"cpu_iter{k}"), base,
                                       objects)[key] for key in keep}
    return {"suite": ex.suite, "task": ex.task, "init_index": int(init_index), "expert_success": success,
            "replay_success": bool(base.success.any()), "steps": len(acts) - HOLD_STEPS, **distribution(counts, caps),
            "floor": {key: floor[key] for key in keep}, "caps": capped, "wall_s": time.perf_counter() - t0}


def summarize(records: Sequence[dict]) -> dict[str, Any]:
    """Pooled over episodes: the iteration distribution (from the episodes' histograms) and, per cap, replays
    whose success agreed and the median end-of-episode object error next to the floor's."""
    pooled = np.concatenate([np.repeat(np.array(list(r["niter_hist"]), int), list(r["niter_hist"].values()))
                             for r in records])
    caps = sorted({int(k) for r in records for k in r["caps"]})
    out = distribution(pooled, caps)
    out["episodes"] = len(records)
    out["floor_obj_err_end_median_m"] = float(np.median([r["floor"]["obj_err_end_m"] for r in records]))
    out["per_cap"] = {k: {"success_agree": sum(r["caps"][k]["success_agree"] for r in records),
                          "obj_err_end_median_m": float(np.median([r["caps"][k]["obj_err_end_m"] for r in records]))}
                      for k in caps}
    return out


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suite", default="libero_spatial")
    p.add_argument("--tasks", default=None, help="task indices (default all)")
    p.add_argument("--inits", default="0", help="init-state indices per task (comma list)")
    p.add_argument("--caps", default="3,5,8", help="iteration caps to replay under (comma list)")
    p.add_argument("--max-steps", type=int, default=None, help="stop each episode after this many control steps")
    p.add_argument("--record", default=None, help="append one JSON line per episode and one summary line here")
    a = p.parse_args(argv)
    try:
        tasks = parse_tasks(a.tasks, get_suite(a.suite))
        inits = [int(x) for x in a.inits.split(",") if x.strip()]
        caps = [int(x) for x in a.caps.split(",") if x.strip()]
        if any(k < 1 for k in caps) or any(i < 0 for i in inits):
            raise ValueError("--caps must be >= 1 and --inits >= 0")
    except ValueError as e:
        raise SystemExit(f"solver_iterations: {e}") from None
    prov = {"device": "cpu", "mujoco": mujoco.__version__, "date": datetime.date.today().isoformat(),
            "git_commit": paths.git_commit(),
            "command": "python -m mjx_tasks.fidelity.solver_iterations " + " ".join(sys.argv[1:] if argv is None else argv)}
    records = []
    for t in tasks:
        ex = islands_off_expert(a.suite, t)
        for i in inits:
            rec = study_episode(ex, i, caps, a.max_steps)
            records.append({**rec, **prov})
            caps_text = "  ".join(f"cap {k}: agree {int(c['success_agree'])} end {1e3 * c['obj_err_end_m']:.2f} mm"
                                  for k, c in rec["caps"].items())
            print(f"{a.suite} {t} init {i}: success {rec['expert_success']}, {rec['substeps']} substeps, niter mean "
                  f"{rec['niter_mean']:.2f} max {rec['niter_max']}; floor end {1e3 * rec['floor']['obj_err_end_m']:.2f}"
                  f" mm; {caps_text}", flush=True)
    summary = {"kind": "summary", "suite": a.suite, "tasks": tasks, "inits": inits, **summarize(records), **prov}
    print(json.dumps({k: v for k, v in summary.items() if k not in ("niter_hist", "command")}))
    if a.record:
        Path(a.record).parent.mkdir(parents=True, exist_ok=True)
        with open(a.record, "a") as f:
            for r in records + [summary]:
                f.write(json.dumps(r) + "\n")
    return records + [summary]


if __name__ == "__main__":
    main()
