"""Fidelity of the MJX-warp env to the reference LIBERO simulator: same init state + same actions.

For one task and init state an action sequence is produced in our MJX env (closed loop: a scripted probe
that reaches, grasps and lifts an object, or the scripted expert; or a recorded `.npy`), then replayed
open loop from the same init state
  - in the reference `ControlEnv` (robosuite 1.4 + CPU MuJoCo) with LIBERO's evaluation protocol:
    `env.seed(0); env.reset(); set_init_state`, 10 settling steps of [0, 0, 0, 0, 0, 0, -1];
  - in `CpuOSCEnv` (our controller, float64 numpy over CPU MuJoCo), on our edited scene model ("cpu")
    and on the unedited one ("cpu_raw"),
so that a difference splits into MJX-warp physics (mjx vs cpu), our scene edits (cpu vs cpu_raw) and
our controller (cpu_raw vs reference). Per step (step 0 = after settling) each run records the EEF (grip site) position, every free
object's position, the contact of every goal atom that has a contact term, each goal atom and success.
Fixture poses are drawn by the reference at every reset; the scene cache holds those of a seed-0 reset
(mjx_tasks/assets/export.py), and the replay checks that the reference drew the same ones (or copies ours in).

Two ways to run it:
  - one shot, on CPU (MJX one world stepped from the host, then the replays):
        python eval.py fidelity --suite libero_spatial --task 0 --init 0 --steps 60 [--source expert]
  - split, because the GPU machine has no LIBERO: `record` runs the expert batched in MJX, one batch per
    scene, and writes an .npz (mjx_tasks.fidelity.record); `replay` (CPU, LIBERO installed) replays each
    recorded episode and appends one record per episode; `report` prints the headline numbers:
        python eval.py fidelity record --suite libero_goal --tasks 0-9 --init 0 --out runs/fidelity/goal.npz
        python eval.py fidelity replay runs/fidelity/*.npz --out bench/results/fidelity.jsonl
        python eval.py fidelity report bench/results/fidelity.jsonl --source expert
`replay --jitter N` adds N CPU replays per episode from the init state with the free objects' x, y moved
by ~10 um (mjx_tasks.fidelity.floor): an episode whose jittered replays disagree on success is chaotic
there, and an MJX outcome they reach is no evidence against MJX-warp's physics (`--tasks 4,5` picks
episodes of a recording).

The parts: fidelity_trace (what a run records, how two runs compare), fidelity_sims (the MJX, CPU and
reference runners), fidelity_sources (probe, expert, recorded actions), fidelity_record (batched MJX
recordings), fidelity_floor (the jitter floor); this module ties them into episodes, replays and the CLI.
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import functools
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import jax
import mujoco
import numpy as np

from mjx_tasks.assets import paths
from mjx_tasks.fidelity import floor as fidelity_floor
from mjx_tasks.fidelity.record import Episode, free_bodies
from mjx_tasks.fidelity.sims import (MjxRunner, ReferenceRunner, body_pose_with_fixtures, raw_model, run_cpu,
                                     runner_for, with_solver)
from mjx_tasks.assets import scene
from mjx_tasks.assets.suites import get_suite, parse_tasks
from mjx_tasks.assets.tasks import load_task
from mjx_tasks.fidelity import record as fidelity_record
from mjx_tasks.fidelity.sources import Recorded, expert_source, probe_factory
from mjx_tasks.fidelity.trace import EEF_TOL_M, OBJ_TOL_M, ActionSource, Readout, Trace, check_actions, compare


# ---------------------------------------------------------------------------------------------
# One episode, end to end
# ---------------------------------------------------------------------------------------------

def episode(runner: MjxRunner, ref: ReferenceRunner | None, init_index: int, steps: int,
            source: ActionSource | Callable[..., ActionSource] | None = None, *, cpu: bool = True,
            flat_state: np.ndarray | None = None, ref_state: np.ndarray | None = None,
            after_success: int | None = None, eef_tol: float = EEF_TOL_M, obj_tol: float = OBJ_TOL_M
            ) -> dict[str, Any]:
    """Record `source`'s actions in MJX (default: the probe), replay them in the reference and in CpuOSCEnv,
    and compare. `ref_state` replaces the reference's start state (to check that a wrong replay is caught);
    `after_success`: see MjxRunner.run."""
    env = runner.env
    flat = runner.init_state(init_index) if flat_state is None else np.asarray(flat_state, np.float64)
    source = probe_factory() if source is None else source
    mjx_trace, actions = runner.run(flat, source, steps, init_index, after_success)
    ours = Ours(env.config.suite, int(env.task_ids[runner.pos]), env.scene_id, env.mj_model, env.robot, runner.spec,
                list(runner.objects))
    out = replay_against(ours, init_index, flat, actions, mjx_trace, ref, cpu=cpu, ref_state=ref_state,
                         check_init=flat_state is None, eef_tol=eef_tol, obj_tol=obj_tol)
    out["steps_requested"] = steps
    return out


@dataclass(frozen=True)
class Ours:
    """Our side of one task, as a replay needs it: the scene model the MJX env ran, its robot and goal spec,
    and the free bodies compared (in the recording's order)."""
    suite: str
    task: int
    scene_id: str
    model: mujoco.MjModel
    robot: dict
    spec: dict
    objects: list[str]


def replay_against(ours: Ours, init_index: int, flat: np.ndarray, actions: np.ndarray, mjx_trace: Trace,
                   ref: ReferenceRunner | None, *, cpu: bool = True, ref_state: np.ndarray | None = None,
                   check_init: bool = True, eef_tol: float = EEF_TOL_M, obj_tol: float = OBJ_TOL_M,
                   jitter: int = 0, jitter_sigma: float = fidelity_floor.JITTER_SIGMA_M) -> dict[str, Any]:
    """Replay the MJX run's actions open loop in the reference and in CpuOSCEnv (edited and raw scene) and
    compare every pair. `ref_state` replaces the reference's start state (to check that a wrong replay is
    caught); `check_init`: the reference's own init state must equal `flat`. `jitter` > 0 (with `cpu`):
    that many more CPU replays from the init state with the free objects' x, y moved by N(0,
    `jitter_sigma`), summarized in out["jitter"] (mjx_tasks.fidelity.floor)."""
    spec, objects = ours.spec, ours.objects
    if ref is not None and check_init and not np.array_equal(ref.init_states[init_index], flat):
        raise ValueError(f"init state {init_index} of the cache differs from LIBERO's: re-export the task")
    traces = {"mjx": mjx_trace}
    if cpu:
        traces["cpu"] = run_cpu(ours.model, ours.robot, spec, objects, flat, actions)
        raw = raw_model(ours.scene_id)
        if raw is not None:  # the unedited scene: separates our scene edits from our controller
            traces["cpu_raw"] = run_cpu(raw, ours.robot, spec, objects, flat, actions, sim="cpu_raw")
        # The sensitivity floor: the same float64 replay from the init state rounded to float32, as MJX
        # loads it. Contact-rich episodes amplify a 1e-8 m change into mm; MJX errors of that size are not
        # attributable to MJX-warp's physics.
        traces["cpu_f32"] = run_cpu(ours.model, ours.robot, spec, objects, flat.astype(np.float32).astype(np.float64),
                                    actions, sim="cpu_f32")
        # The CG solver (EnvConfig(solver="CG"), ~1.2x faster physics in MJX-warp) on the same CPU replay:
        # what switching from Newton would do to outcomes, before it is offered as the default.
        traces["cpu_cg"] = run_cpu(with_solver(ours.model, mujoco.mjtSolver.mjSOL_CG), ours.robot, spec, objects,
                                   flat, actions, sim="cpu_cg")
    floor = None
    if cpu and jitter > 0:
        floor = fidelity_floor.jitter_floor(
            lambda f: run_cpu(ours.model, ours.robot, spec, objects, f, actions, sim="cpu_jitter"), ours.model,
            flat, traces["cpu"], mjx_trace, jitter, jitter_sigma)
    if ref is not None:
        expected = body_pose_with_fixtures(ours.model, spec.get("fixture_poses", {}))
        traces["reference"] = ref.run(spec, objects, ours.robot["eef_site"], flat if ref_state is None else ref_state,
                                      actions, expected)
    if len(traces) < 2:
        raise ValueError("nothing to compare the MJX run with: enable the CPU or the reference replay")
    # mjx-cpu: MJX-warp physics; cpu-cpu_raw: our scene edits; cpu_raw-reference: our controller;
    # cpu_f32-cpu: how far float32 rounding of the init state alone carries the same replay; cpu_cg-cpu: the
    # CG solver instead of Newton.
    pairs = [("mjx", "reference"), ("cpu", "reference"), ("cpu_raw", "reference"), ("mjx", "cpu"), ("cpu", "cpu_raw"),
             ("cpu_f32", "cpu"), ("cpu_cg", "cpu")]
    comps = {f"{x}-{y}": compare(traces[x], traces[y], objects, eef_tol, obj_tol)
             for x, y in pairs if x in traces and y in traces}
    out: dict[str, Any] = {"suite": ours.suite, "task": ours.task, "init_index": int(init_index),
                           "steps": len(actions), "steps_requested": len(actions),
                           "source": mjx_trace.extra.get("source", "recorded"), "objects": list(objects),
                           "comparisons": comps, "wall_s": {k: round(t.wall_s, 2) for k, t in traces.items()},
                           "mjx_first_step_s": mjx_trace.extra.get("first_step_s")}
    if "reference" in traces:
        r = traces["reference"]
        out["fixtures_copied"] = r.extra["fixtures_copied"]
        out["ref_fixture_pose_err"] = r.extra["fixture_pose_err"]
        # Our predicates on the reference's own state vs LIBERO's verdict: isolates the predicate code.
        out["predicates_agree_on_reference"] = float((r.extra["our_atoms"] == r.atoms).all(axis=1).mean())
    headline = comps.get("mjx-reference") or comps.get("mjx-cpu")
    out.update({k: headline[k] for k in ("success_agree", "eef_err_max_m", "obj_err_end_m", "obj_err_end_median_m",
                                         "obj_err_end_per_object_m", "first_divergence_step")})
    out["reference_sim"] = "reference" if "mjx-reference" in comps else "cpu"
    if floor is not None:
        out["jitter"] = floor
    out["traces"], out["actions"] = traces, actions  # dropped from JSON records; kept for callers
    return out


# ---------------------------------------------------------------------------------------------
# Replaying recordings made elsewhere (fidelity_record: MJX on the GPU machine, which has no LIBERO)
# ---------------------------------------------------------------------------------------------

@functools.lru_cache(maxsize=8)
def ours_for(suite: str, task: int, scene_id: str) -> Ours:
    """Our scene model (with the env's default edits), robot and goal spec of a task, from the cache."""
    spec = load_task(suite, task)
    if spec["scene"] != scene_id:
        raise ValueError(f"{suite} task {task} uses scene {spec['scene']} in this cache, the recording {scene_id}")
    model = scene.load_model(scene_id)
    return Ours(suite, task, scene_id, model, scene.robot_spec(scene_id), spec, free_bodies(model))


def recorded_trace(ep: Episode, ours: Ours) -> Trace:
    """The MJX trajectory of a recording as a Trace over the task's own atoms and contact terms."""
    if list(ep.object_names) != ours.objects:
        raise ValueError(f"the recording's free bodies {ep.object_names} are not this scene's {ours.objects}")
    ro = Readout(ours.model, ours.spec, ours.objects, ours.robot["eef_site"])
    atoms = np.asarray(ep.atoms[:, :ro.num_atoms], bool)
    return Trace(sim="mjx", eef=ep.eef, objects=ep.objects, contacts=np.asarray(ep.contacts[:, ro.contact_atoms], bool),
                 atoms=atoms, success=atoms.all(axis=1), wall_s=float(ep.meta.get("batch_wall_s", 0.0)),
                 extra={"source": ep.source})


def replay_recordings(files: Sequence[str | Path], out: str | Path, *, cpu: bool = True, reference: bool = True,
                      argv: Sequence[str] = (), eef_tol: float = EEF_TOL_M, obj_tol: float = OBJ_TOL_M,
                      log: Callable[[str], None] = print, jitter: int = 0,
                      only: Callable[[Episode], bool] | None = None) -> list[dict]:
    """Replay every episode of the recordings; one JSON line per episode is appended to `out` as it
    finishes. A record's `device` is where MJX ran; `replay_device` where the replays ran. `jitter`: see
    replay_against; `only`: replay just the episodes it accepts."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    records: list[dict] = []
    ref: ReferenceRunner | None = None
    try:
        for f in files:
            episodes, header = fidelity_record.load(f)
            for ep in episodes:
                if only is not None and not only(ep):
                    continue
                if "error_step" in ep.meta:
                    log(f"{ep.suite} task {ep.task} init {ep.init_index}: skipped, MJX's policy sent a non-finite "
                        f"action at step {ep.meta['error_step']} (the recording stops before it)")
                    continue
                ours = ours_for(ep.suite, ep.task, ep.scene)
                if reference and (ref is None or (ref.suite, ref.task) != (ep.suite, ep.task)):
                    if ref is not None:
                        ref.close()
                    ref = ReferenceRunner(ep.suite, ep.task)
                res = replay_against(ours, ep.init_index, ep.flat_state, ep.actions, recorded_trace(ep, ours),
                                     ref if reference else None, cpu=cpu, eef_tol=eef_tol, obj_tol=obj_tol,
                                     jitter=jitter)
                res["mjx_first_success_step"] = ep.first_success_step
                log(format_table(res))
                rec = to_record(res, argv)
                rec.update(device=ep.meta.get("device", "unknown"), replay_device="cpu (" + _device() + ")",
                           date=ep.meta.get("date", rec["date"]), replay_date=rec["date"],
                           # The GPU machine's copy of the tree may have no .git: then the replay's commit.
                           git_commit=header.get("git_commit") if header.get("git_commit", "unknown") != "unknown"
                           else rec["git_commit"], replay_git_commit=rec["git_commit"],
                           command=header.get("command", ""), replay_command=rec["command"],
                           mjx_batch={k: ep.meta.get(k) for k in ("batch_worlds", "batch_wall_s",
                                                                  "batch_first_block_s", "steps_cap", "after_success")},
                           recording=str(f))
                records.append(rec)
                with out.open("a") as fh:  # one line per finished episode
                    fh.write(json.dumps(rec) + "\n")
    finally:
        if ref is not None:
            ref.close()
    log(f"{len(records)} record(s) appended to {out}")
    return records


def summarize(records: Sequence[dict]) -> dict[str, Any]:
    """The issue's headline numbers over records: success agreement and end-of-episode object error."""
    if not records:
        raise ValueError("no fidelity records to summarize")
    end = np.array([r["obj_err_end_m"] for r in records])
    by_suite = {}
    for s in sorted({r["suite"] for r in records}):
        rs = [r for r in records if r["suite"] == s]
        by_suite[s] = {"episodes": len(rs), "success_agree": float(np.mean([r["success_agree"] for r in rs])),
                       "obj_err_end_median_m": float(np.median([r["obj_err_end_m"] for r in rs])),
                       "obj_err_end_max_m": float(np.max([r["obj_err_end_m"] for r in rs]))}
    return {"episodes": len(records), "success_agree": float(np.mean([r["success_agree"] for r in records])),
            "obj_err_end_median_m": float(np.median(end)), "obj_err_end_max_m": float(end.max()),
            "eef_err_max_median_m": float(np.median([r["eef_err_max_m"] for r in records])),
            # Over the records that replayed the reference (None where none did, e.g. --no-reference).
            "reference_success_rate": (float(np.mean(ref_ok)) if (ref_ok := [
                r["comparisons"]["mjx-reference"]["success"][1] for r in records
                if "mjx-reference" in r["comparisons"]]) else None),
            "mjx_success_rate": float(np.mean([r["comparisons"][next(iter(r["comparisons"]))]["success"][0]
                                               for r in records])),
            "by_suite": by_suite, "jitter_floor": fidelity_floor.summarize_floor(list(records)),
            # Context for the MJX numbers: the same statistic for other pairs, where the records have them.
            "pairs_obj_err_end_median_m": {p: float(np.median(v)) for p, v in _pair_values(records, "obj_err_end_m").items()}}


def _pair_values(records: Sequence[dict], key: str) -> dict[str, list[float]]:
    out: dict[str, list[float]] = {}
    for r in records:
        for p, c in r["comparisons"].items():
            out.setdefault(p, []).append(c[key])
    return out


# ---------------------------------------------------------------------------------------------
# Command line: python eval.py fidelity ...
# ---------------------------------------------------------------------------------------------

def parse_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="eval.py fidelity", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suite", default="libero_spatial")
    p.add_argument("--task", type=int, default=0)
    p.add_argument("--init", default="0", help="init-state indices, e.g. '0' or '0,3-5'")
    p.add_argument("--steps", type=int, default=None, help="control steps after settling (default: 60, or all "
                   "of --actions)")
    p.add_argument("--actions", default=None, help="a recorded [steps, 7] .npy to replay instead of the probe")
    p.add_argument("--source", default="probe", choices=["probe", "expert"], help="closed-loop action source in MJX")
    p.add_argument("--target", default=None, help="free body the probe grasps (default: the goal's first item)")
    p.add_argument("--no-cpu", action="store_true", help="skip the CpuOSCEnv replay")
    p.add_argument("--no-reference", action="store_true", help="skip the LIBERO replay (MJX vs CpuOSCEnv only)")
    p.add_argument("--after-success", type=int, default=5,
                   help="stop this many steps after the MJX run first succeeds, as LIBERO's evaluation ends an "
                        "episode at success (-1: run all --steps)")
    p.add_argument("--eef-tol", type=float, default=EEF_TOL_M)
    p.add_argument("--obj-tol", type=float, default=OBJ_TOL_M)
    p.add_argument("--save-actions", default=None,
                   help="directory for the recorded actions (<suite>_<task>_<init>.npy)")
    p.add_argument("--out", default="runs/fidelity.jsonl", help="JSON-lines file the records are appended to")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> list[dict] | dict:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in SUBCOMMANDS:
        return SUBCOMMANDS[argv[0]](argv)
    a = parse_args(argv)
    suite = get_suite(a.suite)
    parse_tasks(str(a.task), suite)
    actions = None if a.actions is None else check_actions(np.load(a.actions))
    steps = a.steps if a.steps is not None else (len(actions) if actions is not None else 60)
    if steps < 0 or (actions is not None and steps > len(actions)):
        raise SystemExit(f"--steps must be in 0..{len(actions) if actions is not None else 'any'}, got {steps}")
    runner = runner_for(a.suite, a.task)
    inits = parse_tasks(a.init, dataclasses.replace(suite, num_tasks=runner.env.num_init_states))
    ref = None if a.no_reference else ReferenceRunner(a.suite, a.task)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    records = []
    try:
        for k in inits:
            if actions is not None:
                source = Recorded(actions[:steps])
            else:
                source = expert_source(runner) if a.source == "expert" else probe_factory(a.target)
            res = episode(runner, ref, k, steps, source, cpu=not a.no_cpu, eef_tol=a.eef_tol, obj_tol=a.obj_tol,
                          after_success=None if a.after_success < 0 else a.after_success)
            if a.save_actions:
                d = Path(a.save_actions)
                d.mkdir(parents=True, exist_ok=True)
                np.save(d / f"{a.suite}_{a.task:02d}_{k:02d}.npy", res["actions"])
            print(format_table(res))
            records.append(to_record(res, argv))
            with out.open("a") as f:  # one line per finished episode
                f.write(json.dumps(records[-1]) + "\n")
    finally:
        if ref is not None:
            ref.close()
    print(f"{len(records)} record(s) appended to {out}")
    return records


def record_main(argv: list[str]) -> list[dict]:
    """`fidelity record`: the MJX half, batched per scene (GPU or CPU; needs no LIBERO packages)."""
    p = argparse.ArgumentParser(prog="eval.py fidelity record", description=fidelity_record.__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suite", default="libero_spatial")
    p.add_argument("--tasks", default="0-4", help="task indices, e.g. '0-4' (each with every --init)")
    p.add_argument("--init", default="0", help="init-state indices, e.g. '0' or '0-4'")
    p.add_argument("--steps", type=int, default=None, help="cap on control steps after settling (default: horizon)")
    p.add_argument("--after-success", type=int, default=5, help="steps recorded after an episode's first success")
    p.add_argument("--source", default="expert", choices=["expert", "zero", "random"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="the .npz (default runs/fidelity/<suite>.npz)")
    a = p.parse_args(argv[1:])
    suite = get_suite(a.suite)
    tasks = parse_tasks(a.tasks, suite)
    inits = [int(i) for i in parse_tasks(a.init, dataclasses.replace(suite, num_tasks=10 ** 6))]
    if a.steps is not None and a.steps < 1:
        raise SystemExit(f"--steps must be >= 1, got {a.steps}")
    out = Path(a.out or f"runs/fidelity/{a.suite}.npz")
    eps = fidelity_record.record(a.suite, [(t, i) for t in tasks for i in inits], out, steps=a.steps,
                                 after_success=a.after_success, source=a.source, seed=a.seed,
                                 command="python eval.py fidelity " + " ".join(argv), git_commit=paths.git_commit())
    print(f"{len(eps)} episode(s) written to {out}")
    return [{"task": e.task, "init_index": e.init_index, "steps": e.steps, "first_success_step": e.first_success_step}
            for e in eps]


def replay_main(argv: list[str]) -> list[dict]:
    """`fidelity replay`: the CPU half, reading recordings; appends one record per episode."""
    p = argparse.ArgumentParser(prog="eval.py fidelity replay")
    p.add_argument("recordings", nargs="+", help=".npz files written by `fidelity record`")
    p.add_argument("--out", default="bench/results/fidelity.jsonl")
    p.add_argument("--no-cpu", action="store_true", help="skip the CpuOSCEnv replays (reference only)")
    p.add_argument("--no-reference", action="store_true", help="skip the LIBERO replay (MJX vs CpuOSCEnv only)")
    p.add_argument("--eef-tol", type=float, default=EEF_TOL_M)
    p.add_argument("--obj-tol", type=float, default=OBJ_TOL_M)
    p.add_argument("--jitter", type=int, default=0, help="N more CPU replays per episode from the init state with "
                   "the free objects' x, y moved by N(0, 10 um): tells chaotic episodes from systematic errors")
    p.add_argument("--tasks", default=None, help="replay only these task indices of the recordings, e.g. '4,5'")
    a = p.parse_args(argv[1:])
    if a.jitter < 0 or (a.jitter and a.no_cpu):
        raise SystemExit("--jitter needs the CPU replays (no --no-cpu) and a count >= 0")
    tasks = None if a.tasks is None else {int(t) for t in parse_tasks(a.tasks, dataclasses.replace(
        get_suite("libero_spatial"), num_tasks=10 ** 6))}
    missing = [f for f in a.recordings if not Path(f).exists()]
    if missing:
        raise SystemExit(f"no such recording: {missing[0]}")
    recs = replay_recordings(a.recordings, a.out, cpu=not a.no_cpu, reference=not a.no_reference, argv=argv,
                             eef_tol=a.eef_tol, obj_tol=a.obj_tol, jitter=a.jitter,
                             only=None if tasks is None else (lambda ep: ep.task in tasks))
    print(format_summary(summarize(recs)))
    return recs


def report_main(argv: list[str]) -> dict:
    """`fidelity report`: the headline numbers over the records of a JSON-lines file (optionally filtered)."""
    p = argparse.ArgumentParser(prog="eval.py fidelity report")
    p.add_argument("records", nargs="?", default="bench/results/fidelity.jsonl")
    p.add_argument("--device", default=None, help="only records whose MJX device contains this (e.g. H100)")
    p.add_argument("--source", default=None, help="only records of this action source (e.g. expert)")
    a = p.parse_args(argv[1:])
    recs = [json.loads(line) for line in Path(a.records).read_text().splitlines() if line.strip()]
    recs = [r for r in recs if "success_agree" in r and (a.device is None or a.device in r.get("device", ""))
            and (a.source is None or r.get("source") == a.source)]
    summary = summarize(recs)
    print(format_summary(summary))
    return summary


def format_summary(s: dict[str, Any]) -> str:
    lines = [f"{'suite':<16}{'episodes':>9}{'success agree':>15}{'obj end median':>16}{'obj end max':>13}"]
    rows = [*s["by_suite"].items(), ("all", s)]
    for name, r in rows:
        lines.append(f"{name:<16}{r['episodes']:>9}{r['success_agree']:>15.0%}{1000 * r['obj_err_end_median_m']:>13.2f} mm"
                     f"{1000 * r['obj_err_end_max_m']:>10.2f} mm")
    ref = s["reference_success_rate"]
    lines.append(f"success rate: MJX {s['mjx_success_rate']:.0%}, reference "
                 f"{'- (not replayed)' if ref is None else f'{ref:.0%}'}")
    lines.append("median object error at the end, by pair: " + ", ".join(
        f"{p} {1000 * v:.2f} mm" for p, v in s["pairs_obj_err_end_median_m"].items()))
    f = s.get("jitter_floor")
    if f:
        lines.append(f"jitter floor: {f['chaotic']}/{f['episodes']} episodes chaotic (jittered CPU replays disagree on "
                     f"success); {f['success_disagree_within_floor']}/{f['success_disagree']} success disagreements of "
                     "MJX (with the reference, or the CPU replay without it) are reached by a jittered CPU replay")
    return "\n".join(lines)


SUBCOMMANDS: dict[str, Callable[[list[str]], Any]] = {"record": record_main, "replay": replay_main,
                                                     "report": report_main}


def to_record(res: dict, argv: Sequence[str]) -> dict:
    rec = {k: v for k, v in res.items() if k not in ("traces", "actions")}
    # Per-step series only for the headline pair (MJX vs the reference): keeps a 500-step record small.
    head = "mjx-reference" if "mjx-reference" in rec["comparisons"] else "mjx-cpu"
    rec["comparisons"] = {k: (c if k == head else {n: v for n, v in c.items() if n != "per_step"})
                          for k, c in rec["comparisons"].items()}
    rec.update(device=_device(), date=datetime.date.today().isoformat(), git_commit=paths.git_commit(),
               command="python eval.py fidelity " + " ".join(argv))
    return rec


def format_table(res: dict) -> str:
    head = (f"{res['suite']} task {res['task']} init {res['init_index']}: {res['steps']} steps of {res['source']} "
            f"actions (wall {', '.join(f'{k} {v:.1f}s' for k, v in res['wall_s'].items())})")
    cols = f"{'pair':<18}{'eef@0':>9}{'eef max':>9}{'obj@0':>9}{'obj end':>9}{'obj max':>9}  {'contact':>7}" \
           f"{'success':>13}{'diverge@':>9}  worst object"
    lines = [head, cols, "-" * len(cols)]
    mm = lambda x: f"{1000 * x:9.3g}"  # noqa: E731
    for c in res["comparisons"].values():
        s = "/".join("-" if v is None else str(v) for v in c["first_success_step"])
        d = c["first_divergence_step"]
        lines.append(f"{c['pair']:<18}{mm(c['eef_err_step0_m'])}{mm(c['eef_err_max_m'])}{mm(c['obj_err_step0_m'])}"
                     f"{mm(c['obj_err_end_m'])}{mm(c['obj_err_max_m'])}  {c['contact_agree']:>6.0%} "
                     f"{s:>12}{'-' if d is None else d:>9}  {c['worst_object']}")
    lines.append("errors in mm; success = first success step of each run (- = none); diverge@ = first step where "
                 "eef/object/contact/atom tolerances are exceeded")
    lines.append("attribution: mjx-cpu = MJX-warp physics, cpu-cpu_raw = our scene edits, cpu_raw-reference = our "
                 "controller; cpu_f32-cpu = sensitivity floor (init state rounded to float32, CPU replay); cpu_cg-cpu = the "
                 "CG solver instead of Newton")
    if res.get("jitter"):
        lines.append(fidelity_floor.format_floor(res["jitter"]))
    if "predicates_agree_on_reference" in res:
        lines.append(f"our predicates vs LIBERO's on the reference state: {res['predicates_agree_on_reference']:.0%} "
                     f"of steps agree; fixtures copied into the reference: {res['fixtures_copied'] or 'none'}")
    return "\n".join(lines)


def _device() -> str:
    return jax.devices()[0].device_kind


if __name__ == "__main__":
    main()
