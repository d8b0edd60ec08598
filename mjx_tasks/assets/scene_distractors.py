"""Distractor objects for the LIBERO-Plus layout axis, added to a scene before it is compiled.

`add(spec, raw, n)` attaches `n` objects of the LIBERO object set (read from the asset packages
through LIBERO's own object classes, so they carry the same meshes, collision geoms, masses and
contact parameters as the task objects) whose categories are not already in the scene. Each gets a
free joint and is parked upright on the floor 3 m behind the agentview camera, 0.5 m apart, where
it touches nothing but the floor and no camera sees it. perturbations/layout.py moves a world's
distractors onto the table through `qpos_delta` at reset.

The new joints come after all of the scene's own joints, so a stored init state of the scene extends
to the edited model by appending the parked poses (`pad_states`). Visual meshes and textures are
shrunk as the scene's own (`FACES`, `TEXTURE_SIZE`), so a bundle stays small enough to travel.
"""
from __future__ import annotations

import contextlib
import io
import xml.etree.ElementTree as ET

import mujoco
import numpy as np

from mjx_tasks.assets import meshes

PREFIX = "distractor"
# Small LIBERO objects that rest stably upright, in the order they are added (varied shapes and
# colours first). Categories already in a scene are skipped.
CANDIDATES = ("ketchup", "popcorn", "red_coffee_mug", "chocolate_pudding", "white_bowl", "macaroni_and_cheese",
              "bbq_sauce", "butter", "porcelain_mug", "cream_cheese", "yellow_bowl", "alphabet_soup")
PARK_X, PARK_Y0, PARK_DY = 3.0, -1.0, 0.5      # behind the agentview camera (x ~ 0.5 - 0.9, looking to -x)
DROP_CLEARANCE = 0.002                         # parked / placed this far above the surface, then it settles
FACES, TEXTURE_SIZE = 2000, 256                # as the scene's default edits (scene.SceneEdits)


# ---------------------------------------------------------------------------------------------
# Geometry shared with the layout axis
# ---------------------------------------------------------------------------------------------

def geom_points(m: mujoco.MjModel, g: int) -> tuple[np.ndarray, float]:
    """Points in the geom's frame whose hull, grown by the returned radius, contains the geom."""
    t, s = int(m.geom_type[g]), m.geom_size[g]
    if t == mujoco.mjtGeom.mjGEOM_MESH:
        i = int(m.geom_dataid[g])
        return m.mesh_vert[m.mesh_vertadr[i]:m.mesh_vertadr[i] + m.mesh_vertnum[i]].astype(np.float64), 0.0
    if t == mujoco.mjtGeom.mjGEOM_BOX:
        return np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * s, 0.0
    if t == mujoco.mjtGeom.mjGEOM_SPHERE:
        return np.zeros((1, 3)), float(s[0])
    if t == mujoco.mjtGeom.mjGEOM_CAPSULE:
        return np.array([[0.0, 0.0, -s[1]], [0.0, 0.0, s[1]]]), float(s[0])
    if t == mujoco.mjtGeom.mjGEOM_CYLINDER:
        a = np.linspace(0.0, 2 * np.pi, 24, endpoint=False)
        rim = np.stack([np.cos(a), np.sin(a)], 1) * s[0] / np.cos(np.pi / 24)  # circumscribed polygon
        return np.concatenate([np.c_[rim, np.full(24, -s[1])], np.c_[rim, np.full(24, s[1])]]), 0.0
    if t == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
        return np.zeros((1, 3)), float(np.max(s[:3]))
    raise ValueError(f"geom {g} has type {t}, which the layout geometry does not handle")


def collision_geoms(m: mujoco.MjModel, body: int) -> list[int]:
    return [g for g in range(m.ngeom)
            if m.geom_bodyid[g] == body and (m.geom_contype[g] or m.geom_conaffinity[g])]


def body_points(m: mujoco.MjModel, body: int) -> tuple[np.ndarray, np.ndarray]:
    """A body's collision geometry as points in the body frame plus a radius per point."""
    pts, pads = [], []
    for g in collision_geoms(m, body):
        p, r = geom_points(m, g)
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, m.geom_quat[g])
        pts.append(p @ rot.reshape(3, 3).T + m.geom_pos[g])
        pads.append(np.full(len(p), r))
    if not pts:
        raise ValueError(f"body {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, body)!r} has no collision geoms")
    return np.concatenate(pts), np.concatenate(pads)


def quat_rotate(q: np.ndarray, p: np.ndarray) -> np.ndarray:
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, np.asarray(q, np.float64))
    return p @ rot.reshape(3, 3).T


def rest_height(m: mujoco.MjModel, body: int, quat: np.ndarray) -> float:
    """Height of the body origin above a flat surface it stands on with orientation `quat` (wxyz)."""
    pts, pads = body_points(m, body)
    return float(-np.min(quat_rotate(quat, pts)[:, 2] - pads))


# ---------------------------------------------------------------------------------------------
# LIBERO objects
# ---------------------------------------------------------------------------------------------

def libero_quat(rotation, axis: str | None) -> np.ndarray:
    """The qpos quaternion LIBERO's placement sampler writes for an object's `rotation` spec, with
    ranges at their midpoint. LIBERO builds it in robosuite's (x, y, z, w) order and writes it into
    the free joint's (w, x, y, z) slot unchanged; the task objects' stored init states carry exactly
    these values, so the distractors rest the way LIBERO would place them."""
    def axis_quat(angle: float, ax: str) -> np.ndarray:
        v = np.zeros(4)
        v["xyz".index(ax)], v[3] = np.sin(angle / 2), np.cos(angle / 2)
        return v

    def xyzw_mul(a, b):  # robosuite's quat_multiply, (x, y, z, w)
        x0, y0, z0, w0 = a
        x1, y1, z1, w1 = b
        return np.array([x1 * w0 + y1 * z0 - z1 * y0 + w1 * x0, -x1 * z0 + y1 * w0 + z1 * x0 + w1 * y0,
                         x1 * y0 - y1 * x0 + z1 * w0 + w1 * z0, -x1 * x0 - y1 * y0 - z1 * z0 + w1 * w0])

    if isinstance(rotation, dict):
        q = np.array([0.0, 0.0, 0.0, 1.0])
        for ax, rng in rotation.items():
            q = xyzw_mul(axis_quat(0.5 * (min(rng) + max(rng)), ax), q)
        return q
    angle = 0.5 * (min(rotation) + max(rotation)) if isinstance(rotation, (tuple, list)) else float(rotation)
    return axis_quat(angle, axis or "z")


def _libero_object(category: str, name: str):
    with contextlib.redirect_stdout(io.StringIO()):
        from libero.libero.envs import objects
    try:
        return objects.get_object_fn(category)(name=name)
    except KeyError:
        raise ValueError(f"{category!r} is not a LIBERO object category") from None


def _object_xml(obj) -> str:
    body, asset = obj.get_obj(), obj.asset
    return ("<mujoco><asset>" + "".join(ET.tostring(a, encoding="unicode") for a in asset) + "</asset><worldbody>"
            + ET.tostring(body, encoding="unicode") + "</worldbody></mujoco>")


def _shrink_textures(spec: mujoco.MjSpec, size: int) -> None:
    """Downscale file textures in memory (area filter), as the scene's own textures are."""
    import cv2

    for tex in spec.textures:
        if not tex.file:
            continue
        img = cv2.imread(tex.file, cv2.IMREAD_COLOR)
        if img is None:
            raise FileNotFoundError(f"texture {tex.name!r}: cannot read {tex.file}")
        h, w = img.shape[:2]
        s = min(1.0, size / max(h, w))
        img = cv2.resize(img, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
        rgb = np.ascontiguousarray(img[:, :, ::-1])
        tex.file = ""
        tex.width, tex.height, tex.nchannel = rgb.shape[1], rgb.shape[0], 3
        tex.data = rgb.tobytes()


def scene_categories(raw: mujoco.MjModel) -> set[str]:
    """Categories of the scene's free objects (LIBERO names instances `<category>_<k>`)."""
    out = set()
    for j in range(raw.njnt):
        if raw.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
            body = mujoco.mj_id2name(raw, mujoco.mjtObj.mjOBJ_BODY, int(raw.jnt_bodyid[j])) or ""
            out.add(body.removesuffix("_main").rsplit("_", 1)[0])
    return out


def choose(raw: mujoco.MjModel, n: int) -> list[str]:
    """The first `n` candidate categories not already in the scene."""
    present = scene_categories(raw)
    free = [c for c in CANDIDATES if c not in present]
    if n > len(free):
        raise ValueError(f"asked for {n} distractors; only {len(free)} candidate categories are not in this scene")
    return free[:n]


def add(spec: mujoco.MjSpec, raw: mujoco.MjModel, n: int) -> list[str]:
    """Attach `n` parked distractors to `spec` (the scene being edited; `raw` its compiled original).
    Returns their instance names (`distractor<i>_<category>`; bodies `<name>_main`)."""
    if n < 0:
        raise ValueError(f"distractor count must be >= 0, got {n}")
    if any(mujoco.mj_id2name(raw, mujoco.mjtObj.mjOBJ_BODY, b).startswith(PREFIX) for b in range(1, raw.nbody)):
        raise ValueError("the scene already has distractors")
    floor = _floor_height(raw)
    names = []
    for i, cat in enumerate(choose(raw, n)):
        name, prefix = f"{PREFIX}{i}_{cat}", f"{PREFIX}{i}_"
        obj = _libero_object(cat, cat)
        xml = _object_xml(obj)
        child, compiled = mujoco.MjSpec.from_string(xml), mujoco.MjModel.from_xml_string(xml)
        meshes.decimate_meshes(child, compiled, FACES)  # the scene's own visual-mesh decimation
        _shrink_textures(child, TEXTURE_SIZE)
        quat = libero_quat(obj.rotation, obj.rotation_axis)
        z = floor + rest_height(compiled, 1, quat) + DROP_CLEARANCE
        frame = spec.worldbody.add_frame(pos=[PARK_X, PARK_Y0 + PARK_DY * i, z], quat=quat.tolist())
        frame.attach_body(child.body(f"{cat}_main"), prefix, "")
        names.append(name)
    return names


def _floor_height(m: mujoco.MjModel) -> float:
    planes = [g for g in range(m.ngeom) if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE
              and m.body_weldid[m.geom_bodyid[g]] == 0 and (m.geom_contype[g] or m.geom_conaffinity[g])]
    if not planes:
        raise ValueError("the scene has no collidable floor plane to park distractors on")
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    return float(min(d.geom_xpos[g][2] for g in planes))


# ---------------------------------------------------------------------------------------------
# The edited model
# ---------------------------------------------------------------------------------------------

def names(m: mujoco.MjModel) -> list[str]:
    """Instance names of the distractors in a compiled model, in qpos order."""
    out = []
    for j in range(m.njnt):
        body = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, int(m.jnt_bodyid[j])) or ""
        if body.startswith(PREFIX) and m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
            out.append(body.removesuffix("_main"))
    return out


def joints(m: mujoco.MjModel) -> np.ndarray:
    """Joint ids of the distractors' free joints, in qpos order."""
    return np.array([j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE and (
        mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, int(m.jnt_bodyid[j])) or "").startswith(PREFIX)], np.int64)


def pad_states(states: np.ndarray, m: mujoco.MjModel) -> np.ndarray:
    """Extend flattened [time, qpos, qvel] states of the original scene to the model with distractors:
    the distractors' qpos at their parked pose (qpos0), their qvel zero. States that already fit pass."""
    states = np.asarray(states)
    width = 1 + m.nq + m.nv
    if states.shape[-1] == width:
        return states
    jd = joints(m)
    nq_d, nv_d = 7 * len(jd), 6 * len(jd)
    if len(jd) == 0 or states.shape[-1] != width - nq_d - nv_d:
        raise ValueError(f"states have {states.shape[-1]} columns; the model needs {width}, or "
                         f"{width - nq_d - nv_d} before its {len(jd)} distractors")
    if int(m.jnt_qposadr[jd[0]]) != m.nq - nq_d or int(m.jnt_dofadr[jd[0]]) != m.nv - nv_d:
        raise ValueError("the distractors' joints are not the last in qpos / qvel")
    nq0, lead = m.nq - nq_d, states.shape[:-1]
    parked = np.broadcast_to(m.qpos0[nq0:], lead + (nq_d,))
    return np.concatenate([states[..., :1 + nq0], parked, states[..., 1 + nq0:],
                           np.zeros(lead + (nv_d,))], axis=-1).astype(states.dtype)
