"""A union scene: one model for tasks of a suite whose scenes differ only in their free objects.

libero_object has one scene per task: the same floor, walls, robot and basket, and 7 of 11 grocery
objects. `build(name)` merges the exported scenes into one MJCF holding every object of every task, so
the tasks share one bundle, one batch and one compiled program (`EnvConfig(union_scene=True)`).
A union covers a whole suite (libero_object: its name is the suite's) or a group of its tasks
(`UNION_GROUPS`; libero_10's living-room tasks 0, 1, 4, 7 and its two stove tasks 2, 8, as `plan` found:
its other tasks differ in their fixtures or in where a goal's region sits, and keep their own scenes).
Names: `union_name(suite, tasks)`, e.g. "libero_10-0-1-4-7"; `group_of(suite, task)` finds a task's union.

Parking: in a task's worlds the objects it does not use float at their `qpos0`, outside the room behind
the front wall (no camera inside the room sees through it) and far from each other, with gravity
compensated (`body_gravcomp` 1, a per-world model field: the task's own objects get 0). So they have no
contacts at all and add no constraint rows. On CPU MuJoCo, whose constraint solver works island by
island, a task's physics in the union is then bit for bit its own scene's (tests/assets/test_scene_union.py),
provided that
- both use the same linear-algebra path: the union sets `jacobian="sparse"` (its nv would pick that anyway),
  while a task's own scene (nv 51) runs dense on CPU MuJoCo; dense row products group terms by dof address
  (mju_dot's 4 lanes), so moved dofs round differently there. MJX-warp runs sparse for both.
- the task's objects take the constants MuJoCo computes at `qpos0` from its own scene (`body_invweight0`,
  `dof_invweight0`, `dof_M0`): they depend on the objects' orientation at `qpos0` in round-off, and
  LIBERO's stiff contacts grow round-off to centimetres within a few hundred steps.
- bodies that one contact island may hold keep their own scene's relative order: every task puts its
  object into the basket, and every own scene lists the object before the basket, so goal supports and
  containers come last in the union.
These per-task values are the union's task fields (`task_fields`); the env applies them per world.

Init states: a task's stored states are in its own scene's qpos / qvel layout; `map_states` moves each
joint's values to the union's addresses (by joint name) and leaves the others at their parked pose.
The union's description (`unions/<suite>.json` in the scene cache) records, per task, its own layout and
those constants, so nothing but the union bundle is needed at run time.

    python -m mjx_tasks.assets.scene_union --suites libero_object,libero_10   # or on first use by the env
    python -m mjx_tasks.assets.scene_union --plan --suites libero_10          # which tasks could share one
"""
from __future__ import annotations

import copy
import json
import re
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from mjx_tasks.assets import export, paths, scene
from mjx_tasks.assets.suites import get_suite, parse_tasks

UNION_VERSION = 1
# Suites with union scenes and the task groups that share one (None: all the suite's tasks). The groups are
# what `plan` finds; a test checks that they still hold.
UNION_GROUPS: dict[str, tuple[tuple[int, ...] | None, ...]] = {
    "libero_object": (None,),
    "libero_10": ((0, 1, 4, 7), (2, 8)),
}
UNION_SUITES = tuple(UNION_GROUPS)
# Parked poses: behind the front wall (x = 3.0) of the LIBERO floor scenes, 0.5 m apart, 1 m up.
PARK_X, PARK_Y0, PARK_DY, PARK_Z = 3.5, -2.5, 0.5, 1.0
MARKER = "effvla_union"   # a custom text element of the union model; its data names the suite
_ASSET_REFS = ("mesh", "material", "texture", "hfield")


def union_name(suite: str, tasks: tuple[int, ...] | None) -> str:
    """A union's name: the suite's for a whole-suite union, else the suite and its tasks ("libero_10-0-1-4-7")."""
    return suite if tasks is None else "-".join([suite, *map(str, tasks)])


def union_names(suite: str | None = None) -> list[str]:
    """The unions of `suite` (of every suite with one when None)."""
    suites = UNION_SUITES if suite is None else ((suite,) if suite in UNION_GROUPS else ())
    return [union_name(s, g) for s in suites for g in UNION_GROUPS[s]]


def parse_name(name: str) -> tuple[str, tuple[int, ...] | None]:
    """(suite, tasks or None for all) of a union name; a ValueError names the unions there are."""
    for suite in UNION_SUITES:
        for group in UNION_GROUPS[suite]:
            if union_name(suite, group) == name:
                return suite, group
    raise ValueError(f"no union scene {name!r}; there are: {', '.join(union_names())}")


def group_of(suite: str, task: int) -> str | None:
    """The name of the union that holds `task` of `suite`, or None where it keeps its own scene."""
    for group in UNION_GROUPS.get(suite, ()):
        if group is None or int(task) in group:
            return union_name(suite, group)
    return None


def description_path(name: str) -> Path:
    return paths.libero_root() / "unions" / f"{name}.json"


# ---------------------------------------------------------------------------------------------
# Merging the exported scene XMLs
# ---------------------------------------------------------------------------------------------

def _object_bodies(root: ET.Element, objects: list[str]) -> dict[str, ET.Element]:
    """The top-level bodies `<instance>_main` of the task's free objects, in the scene's order."""
    found = {b.get("name", "").removesuffix("_main"): b for b in root.find("worldbody") if b.tag == "body"}
    missing = [o for o in objects if o not in found]
    if missing:
        raise ValueError(f"objects {missing} are not top-level bodies of the scene")
    return {o: b for o, b in found.items() if o in objects}   # in the scene's order


def _asset_closure(body: ET.Element, asset: ET.Element) -> list[ET.Element]:
    """The asset elements a body uses (meshes, materials and their textures), in asset order."""
    refs = {(k, e.get(k)) for e in body.iter() for k in _ASSET_REFS if e.get(k)}
    named = {(a.tag, a.get("name")): a for a in asset}
    for kind, name in list(refs):
        if kind == "material" and named.get(("material", name)) is not None and named[("material", name)].get("texture"):
            refs.add(("texture", named[("material", name)].get("texture")))
    return [a for a in asset if (a.tag, a.get("name")) in refs]


def _static_bodies(wb: ET.Element) -> list[ET.Element]:
    """worldbody and the bodies with no joint on their path to it (the floor, walls, tables)."""
    out, todo = [], [wb]
    while todo:
        b = todo.pop()
        if b is wb or not any(c.tag in ("joint", "freejoint") for c in b):
            out.append(b)
            todo += [c for c in b if c.tag == "body"]
    return out


def _portable(text: str) -> str:
    return re.sub(r'file="[^"]*?(site|dist)-packages/', 'file="', text)


def _without_objects(root: ET.Element, objects: list[str]) -> tuple[str, dict[str, dict]]:
    """The scene minus its objects and their assets, as text, and its remaining sites apart (LIBERO's
    placement regions: the same regions sit at different spots in different tasks)."""
    root = copy.deepcopy(root)
    wb, asset = root.find("worldbody"), root.find("asset")
    for body in _object_bodies(root, objects).values():
        for a in _asset_closure(body, asset):
            asset.remove(a)
        wb.remove(body)
    sites = {}
    for body in _static_bodies(wb):
        for s in [c for c in body if c.tag == "site"]:
            sites[s.get("name")] = dict(s.attrib)
            body.remove(s)
    return _portable(ET.tostring(root, encoding="unicode")), sites


def _difference(a: str, b: str) -> str:
    """What first tells two object-less scenes apart: bodies only one has, else the first body (or, failing
    that, asset or option) whose description differs."""
    ra, rb = ET.fromstring(a), ET.fromstring(b)
    bodies = [{e.get("name"): ET.tostring(e) for e in r.iter("body")} for r in (ra, rb)]
    only = sorted(set(bodies[0]) ^ set(bodies[1]))
    if only:
        return f"bodies in one scene only: {', '.join(map(str, only[:4]))}{' ...' if len(only) > 4 else ''}"
    changed = [n for n in bodies[0] if bodies[0][n] != bodies[1][n]]
    if changed:
        return f"body {changed[0]} differs"
    for tag in ("asset", "option", "default", "contact", "equality", "actuator"):
        ea, eb = ra.find(tag), rb.find(tag)
        if (ET.tostring(ea) if ea is not None else b"") != (ET.tostring(eb) if eb is not None else b""):
            return f"<{tag}> differs"
    return "other elements differ"


def _predicate_sites(spec: dict) -> set[str]:
    return {p["site"] for p in spec["predicates"] if "site" in p}


def _goal_supports(specs: list[dict], bodies: dict[str, ET.Element]) -> list[str]:
    """Objects that goals put something on or in (the site's or support body's object)."""
    out = []
    for spec in specs:
        for p in spec["predicates"]:
            if p["kind"] == "on_object":
                out.append(p["support"].removesuffix("_main"))
            elif "site" in p:
                out += [o for o, b in bodies.items() if any(s.get("name") == p["site"] for s in b.iter("site"))]
    return list(dict.fromkeys(o for o in out if o in bodies))


def union_xml(specs: list[dict], xmls: list[str], marker: str | None = None) -> tuple[str, list[str], list[str]]:
    """(union MJCF marked with the union's name `marker` (default the suite's), object order, names of sites
    whose pose differs between tasks). Raises where the scenes differ in anything but their objects and sites
    no goal uses."""
    roots = [ET.fromstring(x) for x in xmls]
    base_rest, base_sites = _without_objects(roots[0], specs[0]["objects"])
    differing: set[str] = set()
    bodies: dict[str, ET.Element] = {}
    assets: dict[str, list[ET.Element]] = {}
    for spec, root in zip(specs, roots):
        rest, sites = _without_objects(root, spec["objects"])
        if rest != base_rest:
            raise ValueError(f"{spec['suite']} task {spec['index']}'s scene differs from task {specs[0]['index']}'s "
                             f"in more than its free objects ({_difference(base_rest, rest)}): no union scene")
        differing |= {n for n in set(sites) | set(base_sites) if sites.get(n) != base_sites.get(n)}
        for name, body in _object_bodies(root, spec["objects"]).items():
            shape = copy.deepcopy(body)
            for key in ("pos", "quat"):   # the placement in that task, not part of the object
                shape.attrib.pop(key, None)
            if name in bodies:
                if ET.tostring(shape) != ET.tostring(bodies[name]):
                    raise ValueError(f"object {name} differs between the scenes of {spec['suite']}")
                continue
            bodies[name], assets[name] = shape, [copy.deepcopy(a) for a in _asset_closure(body, root.find("asset"))]
    used = [s for spec in specs for s in _predicate_sites(spec) if s in differing]
    if used:
        raise ValueError(f"goal sites {sorted(set(used))} sit differently in different tasks: no union scene")
    supports = _goal_supports(specs, bodies)
    order = [o for o in bodies if o not in supports] + supports

    root = copy.deepcopy(roots[0])
    wb, asset = root.find("worldbody"), root.find("asset")
    for body in _object_bodies(root, specs[0]["objects"]).values():
        wb.remove(body)
    names = {(a.tag, a.get("name")) for a in asset}
    for k, name in enumerate(order):
        for a in assets[name]:
            if (a.tag, a.get("name")) not in names:
                asset.append(a)
                names.add((a.tag, a.get("name")))
        body = copy.deepcopy(bodies[name])
        body.set("pos", f"{PARK_X} {PARK_Y0 + PARK_DY * k} {PARK_Z}")
        body.set("quat", "1 0 0 0")
        body.set("gravcomp", "1")
        wb.append(body)
    root.find("option").set("jacobian", "sparse")
    custom = root.find("custom")
    if custom is None:
        custom = ET.SubElement(root, "custom")
    ET.SubElement(custom, "text", name=MARKER, data=marker or specs[0]["suite"])
    return ET.tostring(root, encoding="unicode"), order, sorted(differing)


# ---------------------------------------------------------------------------------------------
# Each task's own scene: its state layout and its qpos0 constants
# ---------------------------------------------------------------------------------------------

_QPOS_WIDTH = {int(mujoco.mjtJoint.mjJNT_FREE): 7, int(mujoco.mjtJoint.mjJNT_BALL): 4}
_DOF_WIDTH = {int(mujoco.mjtJoint.mjJNT_FREE): 6, int(mujoco.mjtJoint.mjJNT_BALL): 3}


def _own_model(sid: str) -> mujoco.MjModel:
    """The task's own scene: its bundle where built, else the raw export (the fields read here are the
    same in both: tests/assets/test_scene_edits.py)."""
    if scene.bundle_path(sid).exists():
        return scene.load_model(sid)
    return mujoco.MjModel.from_xml_path(str(paths.scene_dir() / sid / "scene.xml"))


def own_layout(m: mujoco.MjModel) -> dict[str, Any]:
    """What a union needs of a task's own scene `m`: joint layout [name, qposadr, dofadr, nq, nv] and the
    constants MuJoCo computes at qpos0 (body_invweight0 by body, dof_invweight0 / dof_M0 by joint)."""
    name = lambda kind, i: mujoco.mj_id2name(m, kind, i)  # noqa: E731
    joints, dof_inv, dof_m0 = [], {}, {}
    for j in range(m.njnt):
        t = int(m.jnt_type[j])
        jn, qa, da = name(mujoco.mjtObj.mjOBJ_JOINT, j), int(m.jnt_qposadr[j]), int(m.jnt_dofadr[j])
        nq, nv = _QPOS_WIDTH.get(t, 1), _DOF_WIDTH.get(t, 1)
        joints.append([jn, qa, da, nq, nv])
        dof_inv[jn], dof_m0[jn] = m.dof_invweight0[da:da + nv].tolist(), m.dof_M0[da:da + nv].tolist()
    bodies = {name(mujoco.mjtObj.mjOBJ_BODY, b): m.body_invweight0[b].tolist() for b in range(1, m.nbody)}
    return {"nq": int(m.nq), "nv": int(m.nv), "joints": joints, "body_invweight0": bodies,
            "dof_invweight0": dof_inv, "dof_M0": dof_m0}


# ---------------------------------------------------------------------------------------------
# Build and load
# ---------------------------------------------------------------------------------------------

def _task_specs(suite: str, tasks: tuple[int, ...] | None = None) -> list[dict]:
    """The task JSONs of the suite (`tasks`, default all), exporting the missing ones."""
    tasks = parse_tasks(None, get_suite(suite)) if tasks is None else tasks
    return [json.loads(export.export_task(suite, t).read_text()) for t in tasks]


def build(name: str, force: bool = False) -> dict[str, Any]:
    """Write the union scene `name` (scenes/<id>/scene.xml, robot.json) and its description
    (unions/<name>.json) into the scene cache, exporting missing tasks first; returns the description.
    Reads every task's own scene once (its bundle, else its raw XML: a few seconds each)."""
    suite, group = parse_name(name)
    out = description_path(name)
    if out.exists() and not force:
        info = json.loads(out.read_text())
        if info.get("version") == UNION_VERSION:
            return info
    specs = _task_specs(suite, group)
    sids = [s["scene"] for s in specs]
    xmls = [(paths.scene_dir() / sid / "scene.xml").read_text() for sid in sids]
    robots = {(paths.scene_dir() / sid / "robot.json").read_text() for sid in set(sids)}
    if len(robots) != 1:
        raise ValueError(f"the tasks of {name} have {len(robots)} different robot specs: no union scene")
    xml, order, differing = union_xml(specs, xmls, name)
    uid = "union_" + export.scene_id(xml).removeprefix("scene_")
    udir = paths.scene_dir() / uid
    udir.mkdir(parents=True, exist_ok=True)
    paths.write_atomic(udir / "scene.xml", xml)
    paths.write_atomic(udir / "robot.json", robots.pop())
    layouts = {sid: own_layout(_own_model(sid)) for sid in dict.fromkeys(sids)}
    info = {"version": UNION_VERSION, "suite": suite, "name": name, "scene": uid, "objects": order,
            "sites_differing": differing,   # LIBERO placement regions, placed as in the first task
            "tasks": {str(s["index"]): {"scene": s["scene"], "objects": [o for o in s["objects"] if o in order],
                                        **layouts[s["scene"]]} for s in specs}}
    out.parent.mkdir(parents=True, exist_ok=True)
    paths.write_atomic(out, json.dumps(info))
    return info


def load(name: str) -> dict[str, Any]:
    """The description of union `name` (a suite's name for its whole-suite union), built on first use (needs
    the exported scenes and their assets)."""
    suite, _ = parse_name(name)
    p = description_path(name)
    if p.exists():
        info = json.loads(p.read_text())
        if info.get("version") == UNION_VERSION and not _stale(suite, info):
            return info
    return build(name, force=True)


def _stale(suite: str, info: dict) -> bool:
    """A task exported again into another scene (scene ids are content hashes) since the union was built."""
    for t, entry in info["tasks"].items():
        spec = paths.task_dir(suite) / f"{int(t):02d}.json"
        if spec.exists() and json.loads(spec.read_text())["scene"] != entry["scene"]:
            return True
    return False


def union_of_model(m: mujoco.MjModel) -> str | None:
    """The name of the union scene `m` is (its marker), or None for a task's own scene."""
    i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TEXT, MARKER)
    if i < 0:
        return None
    adr, size = int(m.text_adr[i]), int(m.text_size[i])
    return bytes(m.text_data[adr:adr + size - 1]).decode()


# ---------------------------------------------------------------------------------------------
# A task in the union
# ---------------------------------------------------------------------------------------------

def _id(m: mujoco.MjModel, kind: mujoco.mjtObj, name: str) -> int:
    i = mujoco.mj_name2id(m, kind, name)
    if i < 0:
        raise ValueError(f"{kind.name[6:].lower()} {name!r} is not in the union scene")
    return i


def task_fields(m: mujoco.MjModel, info: dict, task: int) -> dict[str, np.ndarray]:
    """Model fields of the union `m` as they are in a world of `task`: its objects not parked (no gravity
    compensation) and its own scene's qpos0 constants; everything else as compiled."""
    t = info["tasks"][str(task)]
    out = {"body_gravcomp": m.body_gravcomp.copy(), "body_invweight0": m.body_invweight0.copy(),
           "dof_invweight0": m.dof_invweight0.copy(), "dof_M0": m.dof_M0.copy()}
    for obj in t["objects"]:
        out["body_gravcomp"][_id(m, mujoco.mjtObj.mjOBJ_BODY, f"{obj}_main")] = 0.0
    for body, w in t["body_invweight0"].items():
        out["body_invweight0"][_id(m, mujoco.mjtObj.mjOBJ_BODY, body)] = w
    for joint, *_ in t["joints"]:
        a = int(m.jnt_dofadr[_id(m, mujoco.mjtObj.mjOBJ_JOINT, joint)])
        for key in ("dof_invweight0", "dof_M0"):
            out[key][a:a + len(t[key][joint])] = t[key][joint]
    return out


def task_model(m: mujoco.MjModel, info: dict, task: int) -> mujoco.MjModel:
    """A copy of the union `m` set up for `task` (CPU MuJoCo; the env sets the same fields per world)."""
    m = copy.deepcopy(m)
    for key, value in task_fields(m, info, task).items():
        getattr(m, key)[:] = value
    return m


def map_states(states: np.ndarray, info: dict, task: int, m: mujoco.MjModel) -> np.ndarray:
    """Flattened [time, qpos, qvel] states of `task`'s own scene in the layout of the union `m` (joints
    matched by name; the union's other joints, parked objects and any distractors, at qpos0, at rest)."""
    t = info["tasks"][str(task)]
    states = np.asarray(states)
    if states.shape[-1] != 1 + t["nq"] + t["nv"]:
        raise ValueError(f"states have {states.shape[-1]} columns; task {task}'s own scene has "
                         f"1 + nq + nv = {1 + t['nq'] + t['nv']}")
    lead = states.shape[:-1]
    out = np.concatenate([states[..., :1], np.broadcast_to(m.qpos0, lead + (m.nq,)), np.zeros(lead + (m.nv,))],
                         axis=-1).astype(states.dtype)
    for joint, qa, da, nq, nv in t["joints"]:
        j = _id(m, mujoco.mjtObj.mjOBJ_JOINT, joint)
        uq, uv = 1 + int(m.jnt_qposadr[j]), 1 + m.nq + int(m.jnt_dofadr[j])
        out[..., uq:uq + nq] = states[..., 1 + qa:1 + qa + nq]
        out[..., uv:uv + nv] = states[..., 1 + t["nq"] + da:1 + t["nq"] + da + nv]
    return out


def plan(suite: str) -> list[dict[str, Any]]:
    """Which of a suite's tasks could share a union scene: tasks in order, each joining the first group
    whose union (`union_xml`) still holds with it, else starting a group. Per group: its tasks, how many own
    scenes they have, and for each earlier group a task could not join, why (union_xml's one-line reason)."""
    specs = _task_specs(suite)
    xml = {s["scene"]: (paths.scene_dir() / s["scene"] / "scene.xml").read_text() for s in specs}
    groups: list[dict[str, Any]] = []
    for spec in specs:
        why: dict[str, str] = {}
        for g in groups:
            members = [specs[t] for t in g["tasks"]] + [spec]
            try:
                union_xml(members, [xml[m["scene"]] for m in members])
            except ValueError as e:
                why[f"the group of task {g['tasks'][0]}"] = str(e)
                continue
            g["tasks"].append(spec["index"])
            break
        else:
            groups.append({"tasks": [spec["index"]], "not_joined": why})
    for g in groups:
        g["own_scenes"] = len({specs[t]["scene"] for t in g["tasks"]})
    return groups


def main(argv: list[str] | None = None) -> None:
    import argparse

    p = argparse.ArgumentParser(description="Build the union scenes (and their bundles) in the scene cache.")
    p.add_argument("--suites", default=",".join(UNION_SUITES))
    p.add_argument("--force", action="store_true", help="rebuild a union already in the cache")
    p.add_argument("--plan", action="store_true",
                   help="build nothing: print which tasks of each suite could share a union scene, and why not")
    a = p.parse_args(argv)
    if a.plan:
        for suite in a.suites.split(","):
            for g in plan(suite):
                shared = "share one union scene" if g["own_scenes"] > 1 else "already share one scene"
                print(f"{suite}: tasks {g['tasks']}: " + (shared if len(g["tasks"]) > 1 else "its own scene only"))
                for other, why in g["not_joined"].items():
                    print(f"    not with {other}: {why}")
        return
    for suite in a.suites.split(","):
        names = union_names(suite)
        if not names:
            p.error(f"{suite} has no union scene; suites with one: {', '.join(UNION_SUITES)}")
        for name in names:
            info = build(name, force=a.force)
            scene.load_model(info["scene"])   # builds the bundle
            print(f"{name}: {info['scene']} with {len(info['objects'])} objects for tasks "
                  f"{', '.join(info['tasks'])}")


if __name__ == "__main__":
    main()
