"""Export LIBERO tasks from the reference simulator into the scene cache.

For each task this writes the compiled MJCF of its scene (shared by tasks whose XML is identical: the
10 libero_spatial tasks share one, as do the 10 libero_goal tasks), the 50 fixed init states, and a
task JSON whose BDDL goal is *compiled* into numeric predicate specs by reading the live LIBERO
objects (region sizes, parent fixtures, contact geoms, articulation thresholds). The JAX predicates
evaluate those specs, so no LIBERO code is needed at run time.

    python -m mjx_tasks.assets.export --suites libero_spatial,libero_object,libero_goal,libero_10
"""
from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import json
import re
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from mjx_tasks.assets import paths, reference
from mjx_tasks.assets.suites import EVAL_SUITES, get_suite, parse_tasks

EXPORT_VERSION = 3


# ---------------------------------------------------------------------------------------------
# Goal compilation: LIBERO predicate objects -> JSON specs with every number the check needs.
# ---------------------------------------------------------------------------------------------

def _threshold(fn: Callable[[float], bool], lo: float, hi: float, hints: list[float]) -> dict[str, Any]:
    """Recover the single comparison `q OP t` behind a LIBERO articulation check by probing it."""
    grid = np.linspace(lo, hi, 4001)
    vals = np.array([bool(fn(float(q))) for q in grid])
    flips = np.flatnonzero(vals[1:] != vals[:-1])
    if len(flips) != 1:
        raise ValueError(f"articulation check is not a single threshold on [{lo}, {hi}] ({len(flips)} flips)")
    a, b = grid[flips[0]], grid[flips[0] + 1]
    t = next((h for h in hints if a <= h <= b), None)
    if t is None:  # no constant of the object matches: bisect
        for _ in range(80):
            mid = 0.5 * (a + b)
            a, b = (mid, b) if bool(fn(mid)) == vals[flips[0]] else (a, mid)
        t = 0.5 * (a + b)
    true_above = bool(vals[-1])
    at = bool(fn(float(t)))
    op = ("ge" if at else "gt") if true_above else ("le" if at else "lt")
    return {"op": op, "threshold": float(t)}


def _numbers(tree: Any) -> list[float]:
    if isinstance(tree, dict):
        return [x for v in tree.values() for x in _numbers(v)]
    if isinstance(tree, (list, tuple)):
        return [x for v in tree for x in _numbers(v)]
    return [float(tree)] if isinstance(tree, (int, float)) and not isinstance(tree, bool) else []


def _joint_spec(env, model, obj, joint_names: list[str], method: str) -> list[dict[str, Any]]:
    import mujoco

    out = []
    hints = _numbers(obj.object_properties.get("articulation", {}))
    for jn in joint_names:
        j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, jn)
        if j < 0:
            raise ValueError(f"joint {jn!r} of {obj.name} not in the model")
        lo, hi = model.jnt_range[j]
        span = max(hi - lo, 1.0)
        spec = _threshold(getattr(obj, method), lo - span, hi + span, hints)
        out.append({"joint": jn, **spec})
    return out


def compile_goal(env) -> list[dict[str, Any]]:
    """One spec per goal atom of the task (success = AND of all)."""
    e = env.env
    model = e.sim.model._model
    states = e.object_states_dict

    def body_of(name: str) -> str:
        import mujoco

        return mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, int(e.obj_body_id[name]))

    def geoms_of(name: str) -> list[str] | None:
        obj = e.get_object(name)
        return None if obj is None else list(obj.contact_geoms)

    specs = []
    for atom in e.parsed_problem["goal_state"]:
        pred, args = atom[0].lower(), atom[1:]
        st = [states[a] for a in args]
        if pred == "on":
            support = st[1]
            if support.object_state_type == "site":
                site = e.object_sites_dict[args[1]]
                parent = e.get_object(support.parent_name)
                specs.append({
                    "kind": "on_site", "args": args, "site": args[1], "size": list(map(float, site.size)),
                    "item": body_of(args[0]), "item_geoms": geoms_of(args[0]),
                    "parent_geoms": None if parent is None else list(parent.contact_geoms),
                })
            else:
                specs.append({
                    "kind": "on_object", "args": args, "support": body_of(args[1]), "item": body_of(args[0]),
                    "support_geoms": geoms_of(args[1]), "item_geoms": geoms_of(args[0]), "xy_tol": 0.03,
                })
        elif pred == "in":
            container = st[1]
            if container.object_state_type != "site":
                raise NotImplementedError(f"In({args[0]}, {args[1]}): containment in an object body is not "
                                          "used by the evaluation suites and not compiled")
            site = e.object_sites_dict[args[1]]
            specs.append({"kind": "in_site", "args": args, "site": args[1], "size": list(map(float, site.size)),
                          "item": body_of(args[0])})
        elif pred in ("open", "close", "turnon", "turnoff"):
            s = st[0]
            if s.object_state_type == "site":
                site = e.object_sites_dict[args[0]]
                obj, joints = e.get_object(s.parent_name), list(site.joints)
            else:
                obj = e.get_object(args[0])
                joints = list(obj.joints)
            method = {"open": "is_open", "close": "is_close", "turnon": "turn_on", "turnoff": "turn_off"}[pred]
            # LIBERO: Open / TurnOn hold if ANY joint satisfies the check, Close / TurnOff if ALL do.
            reduce = "any" if pred in ("open", "turnon") else "all"
            specs.append({"kind": "joints", "args": args, "predicate": pred, "reduce": reduce,
                          "joints": _joint_spec(env, model, obj, joints, method)})
        else:
            raise NotImplementedError(f"goal predicate {atom[0]!r} is not supported")
    return specs


# ---------------------------------------------------------------------------------------------
# Export
# ---------------------------------------------------------------------------------------------

def scene_id(xml: str) -> str:
    """Content hash of a scene's XML, independent of where the asset packages are installed."""
    portable = re.sub(r'file="[^"]*?(site|dist)-packages/', 'file="', xml)
    return "scene_" + hashlib.sha1(portable.encode()).hexdigest()[:12]


def robot_spec(env) -> dict[str, Any]:
    """What the controller needs to know about the Panda, read off the reference robot."""
    r = env.env.robots[0]
    c = r.controller
    lo, hi = r.torque_limits
    return {
        "arm_joints": list(r.robot_joints),
        "arm_actuators": [env.env.sim.model.actuator_id2name(i) for i in r._ref_joint_actuator_indexes],
        "gripper_joints": list(r.gripper.joints),
        "gripper_actuators": list(r.gripper.actuators),
        "gripper_speed": float(r.gripper.speed),
        "eef_site": c.eef_name,
        "init_qpos": [float(x) for x in r.init_qpos],
        "torque_low": [float(x) for x in lo], "torque_high": [float(x) for x in hi],
        "kp": [float(x) for x in c.kp], "kd": [float(x) for x in c.kd],
        "output_max": [float(x) for x in c.output_max], "output_min": [float(x) for x in c.output_min],
        "nullspace_kp": 10.0,
        "control_freq": float(env.env.control_freq),
        "model_timestep": float(env.env.model_timestep),
    }


def fixture_poses(env) -> dict[str, dict[str, list[float]]]:
    """Poses of the bodies that LIBERO places at reset by editing the model (fixtures: cabinets, stoves,
    racks...), after `env.seed(0); env.reset()` as LIBERO evaluation seeds it. They are not part of the
    init states, and the reference draws them anew at every reset (within about 1.5 cm and a few degrees)."""
    import mujoco

    with contextlib.redirect_stdout(io.StringIO()):
        env.seed(0)
        env.reset()
    m = env.sim.model._model
    raw = mujoco.MjModel.from_xml_string(env.env.model.get_xml())
    moved = (np.abs(m.body_pos - raw.body_pos).max(1) > 0) | (np.abs(m.body_quat - raw.body_quat).max(1) > 0)
    return {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, int(b)): {"pos": m.body_pos[b].tolist(),
                                                                     "quat": m.body_quat[b].tolist()}
            for b in np.flatnonzero(moved)}


def export_task(suite: str, index: int, *, force: bool = False) -> Path:
    out_dir = paths.task_dir(suite)
    out = out_dir / f"{index:02d}.json"
    if out.exists() and not force and json.loads(out.read_text()).get("version") == EXPORT_VERSION:
        return out
    env, info = reference.make_env(suite, index)
    try:
        xml = env.env.model.get_xml()
        sid = scene_id(xml)
        sdir = paths.scene_dir() / sid
        sdir.mkdir(parents=True, exist_ok=True)
        if not (sdir / "scene.xml").exists():
            paths.write_atomic(sdir / "scene.xml", xml)
            paths.write_atomic(sdir / "robot.json", json.dumps(robot_spec(env), indent=1))
        spec = {
            "version": EXPORT_VERSION, "suite": suite, "index": index, "name": info["name"],
            "language": info["language"], "scene": sid, "horizon": get_suite(suite).horizon,
            "goal": [list(a) for a in env.env.parsed_problem["goal_state"]],
            "predicates": compile_goal(env),
            "objects": sorted(env.env.objects_dict), "fixtures": sorted(env.env.fixtures_dict),
        }
        spec["fixture_poses"] = fixture_poses(env)  # last: it resets the env
        out_dir.mkdir(parents=True, exist_ok=True)
        np.save(out_dir / f"{index:02d}_init.npy", info["init_states"].astype(np.float64))
        paths.write_atomic(out, json.dumps(spec, indent=1))
    finally:
        env.close()
    return out


def export(suites: list[str], tasks: str | None = None, force: bool = False) -> list[Path]:
    jobs = [(s, t) for s in suites for t in parse_tasks(tasks, get_suite(s))]
    outs = []
    t0 = time.time()
    for k, (s, t) in enumerate(jobs):
        outs.append(export_task(s, t, force=force))
        print(f"\r[export] {k + 1}/{len(jobs)} {s} task {t} ({time.time() - t0:.0f}s)", end="", file=sys.stderr)
    print(file=sys.stderr)
    return outs


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suites", default=",".join(EVAL_SUITES))
    p.add_argument("--tasks", default=None, help="task indices, e.g. '0,3-5' (default: all)")
    p.add_argument("--force", action="store_true", help="re-export tasks already in the cache")
    a = p.parse_args(argv)
    outs = export(a.suites.split(","), a.tasks, a.force)
    print(f"exported {len(outs)} tasks to {paths.libero_root()}")


if __name__ == "__main__":
    main()
