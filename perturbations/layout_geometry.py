"""The layout axis's view of a scene, computed once per scene on CPU MuJoCo (numpy).

For every task of the scene, from the task's fixture poses and its stored init states:
- what each free object rests on (a ray cast down through the object): the table (it may move), another
  object (it moves with that one), or a fixture / the robot (it stays);
- each object's footprint: a circle about a point fixed in the body, covering its collision geometry
  in every stored orientation;
- obstacles: axis-aligned rectangles around the fixture and robot geoms that reach down to the table;
- the placement area: where the movable objects start (all init states), grown by AREA_MARGIN and kept
  EDGE inside the table top (shifted objects stay in it);
- distractor cells: a CELL grid over a wider area (grown by DISTRACTOR_MARGIN), on the table surface,
  clear of the obstacles.
perturbations/layout.py reads these tables inside JAX.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import mujoco
import numpy as np

from mjx_tasks.assets import scene as scene_lib, scene_distractors
from mjx_tasks.assets.tasks import init_states
from perturbations.base import SceneInfo

MARGIN = 0.01           # clearance kept between footprints and obstacles (m)
AREA_MARGIN = 0.15      # placement area of the shifted objects: their start positions grown by this ...
DISTRACTOR_MARGIN = 0.25  # ... of the distractors: grown by this ...
EDGE = 0.05             # ... both kept this far inside the table top
CELL = 0.03             # grid step of the distractor cells
OBSTACLE_HEIGHT = 0.40  # fixture / robot geoms reaching lower than this above the table are obstacles
FAR = 1.0e3             # padding: a rectangle or point far away
_ROBOT_PREFIXES = ("robot0_", "gripper0_", "mount0_")


@dataclass(frozen=True, eq=False)
class Tables:
    obj_names: tuple[str, ...]   # the scene's free objects (distractors excluded), bodies
    obj_qadr: np.ndarray         # [N] qpos address of each object's free joint
    obj_center: np.ndarray       # [N, 3] footprint centre in the body frame
    root: np.ndarray             # [T, N] object whose shift it takes (itself when on the table), -1 = stays
    radius: np.ndarray           # [T, N] footprint radius
    rects: np.ndarray            # [T, F, 4] obstacles (xmin, ymin, xmax, ymax)
    area: np.ndarray             # [T, 4] placement area of shifted objects (xmin, ymin, xmax, ymax)
    d_area: np.ndarray           # [T, 4] placement area of distractors
    cells: np.ndarray            # [T, C, 3] distractor cells: x, y, surface height
    cell_ok: np.ndarray          # [T, D, C] on the surface, inside the area, clear of obstacles for distractor d
    d_names: tuple[str, ...]     # distractors, in qpos order
    d_qadr: np.ndarray           # [D]
    d_parked: np.ndarray         # [D, 7] parked qpos (position, quaternion)
    d_center: np.ndarray         # [D, 3] footprint centre in the body frame
    d_radius: np.ndarray         # [D]
    d_rest: np.ndarray           # [D] height of the body origin above the table when upright


def rect_distance(p, r, xp=np):
    """Distance from points p[..., 2] to rectangles r[..., 4] (0 inside); `xp` numpy or jax.numpy."""
    dx = xp.maximum(xp.maximum(r[..., 0] - p[..., 0], p[..., 0] - r[..., 2]), 0.0)
    dy = xp.maximum(xp.maximum(r[..., 1] - p[..., 1], p[..., 1] - r[..., 3]), 0.0)
    return xp.sqrt(dx * dx + dy * dy)


def footprint(m: mujoco.MjModel, body: int, quats: np.ndarray) -> tuple[np.ndarray, float]:
    """(centre in the body frame, radius): a circle covering the body's collision geometry seen from
    above, in each orientation of `quats` [K, 4] (the centre turns with the body)."""
    pts, pads = scene_distractors.body_points(m, body)
    centre = 0.5 * (pts.min(0) + pts.max(0))
    radius = max(float(np.max(np.linalg.norm(scene_distractors.quat_rotate(q, pts - centre)[:, :2], axis=1) + pads))
                 for q in np.atleast_2d(quats))
    return centre, radius


def free_objects(m: mujoco.MjModel) -> list[tuple[int, int]]:
    """(body, qpos address) of every free-joint body that is not a distractor."""
    out = []
    for j in range(m.njnt):
        b = int(m.jnt_bodyid[j])
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or ""
        if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE and not name.startswith(scene_distractors.PREFIX):
            out.append((b, int(m.jnt_qposadr[j])))
    return out


def _world_points(m: mujoco.MjModel, d: mujoco.MjData, g: int) -> np.ndarray:
    """Points bounding collision geom g in world coordinates (round shapes grown by their radius)."""
    p, r = scene_distractors.geom_points(m, g)
    w = p @ d.geom_xmat[g].reshape(3, 3).T + d.geom_xpos[g]
    if r > 0:
        w = np.concatenate([w + o for o in r * np.vstack([np.eye(3), -np.eye(3)])])
    return w


def _surface_geoms(m: mujoco.MjModel, d: mujoco.MjData, static: set[int]) -> dict[int, np.ndarray]:
    """Static collidable planes and table tops (world xy extent >= 0.4 m each way): {geom: xy bounds}."""
    out = {}
    for g in range(m.ngeom):
        if int(m.geom_bodyid[g]) not in static or not (m.geom_contype[g] or m.geom_conaffinity[g]):
            continue
        if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE:
            out[g] = np.array([-FAR, -FAR, FAR, FAR])
            continue
        w = _world_points(m, d, g)
        lo, hi = w.min(0), w.max(0)
        if (hi[:2] - lo[:2] >= 0.4).all():
            out[g] = np.array([lo[0], lo[1], hi[0], hi[1]])
    return out


def _ray_down(m: mujoco.MjModel, d: mujoco.MjData, xy, z: float, exclude: int) -> tuple[int, float]:
    """First collidable geom below (xy, z), ignoring body `exclude`: (geom or -1, hit height)."""
    gid = np.zeros(1, np.int32)
    dist = mujoco.mj_ray(m, d, np.array([xy[0], xy[1], z], np.float64), np.array([0.0, 0.0, -1.0]),
                         np.array([1, 1, 1, 1, 1, 0], np.uint8), 1, exclude, gid)
    return (int(gid[0]), z - dist) if dist >= 0 else (-1, -np.inf)


def _ray_model(m: mujoco.MjModel, fixture_poses: dict) -> mujoco.MjModel:
    """A copy with the task's fixture poses, in which rays see exactly the collidable geoms: the others
    go to group 5 (left out by _ray_down), collision geoms (often transparent: mj_ray skips those) opaque."""
    m = scene_lib.with_fixture_poses(m, fixture_poses)
    collidable = (m.geom_contype != 0) | (m.geom_conaffinity != 0)
    m.geom_group[~collidable] = 5
    m.geom_rgba[collidable, 3] = 1.0
    return m


def _roots(parent: np.ndarray) -> np.ndarray:
    """Follow 'rests on' links down to the object standing on the table; -1 for stacks that end on a
    fixture (or loop)."""
    root = np.full(len(parent), -1)
    for i in range(len(parent)):
        j, seen = i, set()
        while j >= 0 and parent[j] != j and j not in seen:
            seen.add(j)
            j = parent[j]
        root[i] = j if j >= 0 and parent[j] == j else -1
    return root


def task_tables(m: mujoco.MjModel, spec: dict, states: np.ndarray, objs: list[tuple[int, int]],
                d_radius: np.ndarray) -> dict:
    """One task's tables (see `Tables`); `states` its init states, padded to the model."""
    m = _ray_model(m, spec.get("fixture_poses", {}))
    d = mujoco.MjData(m)
    d.qpos[:] = states[0, 1:1 + m.nq]
    mujoco.mj_kinematics(m, d)
    fixed = {0, *scene_lib.fixture_bodies(m)}
    surfaces = _surface_geoms(m, d, {b for b in fixed if m.body_weldid[b] == 0})
    index = {b: i for i, (b, _) in enumerate(objs)}

    # What each object rests on: a ray down from its top, through itself (init states are not settled:
    # objects may hover above their support or dip into it).
    # Objects the task does not use (parked in a union scene, scene_union) stay where they are.
    parent, radius, heights = np.full(len(objs), -1), np.zeros(len(objs)), []
    listed = set(spec["objects"]) | set(spec.get("fixtures", []))
    for i, (b, a) in enumerate(objs):
        if mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b).removesuffix("_main") not in listed:
            continue
        pts = np.concatenate([_world_points(m, d, g) for g in scene_distractors.collision_geoms(m, b)])
        g, z = _ray_down(m, d, d.xpos[b][:2], pts[:, 2].max() + 1e-3, b)
        hit = int(m.body_rootid[m.geom_bodyid[g]]) if g >= 0 else -1
        if g in surfaces:
            parent[i] = i
            heights.append(z)
        elif hit in index:
            parent[i] = index[hit]
        radius[i] = footprint(m, b, states[:, 1 + a + 3:1 + a + 7])[1]
    root = _roots(parent)
    surface_z = float(np.median(heights)) if heights else float(np.min(d.xpos[[b for b, _ in objs], 2]))

    # Obstacles: fixture and robot geoms between the table and OBSTACLE_HEIGHT above it.
    robot = {b for b in range(1, m.nbody)
             if (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or "").startswith(_ROBOT_PREFIXES)}
    rects = []
    for g in range(m.ngeom):
        if (g in surfaces or int(m.geom_bodyid[g]) not in fixed | robot or m.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE
                or not (m.geom_contype[g] or m.geom_conaffinity[g])):
            continue
        w = _world_points(m, d, g)
        if w[:, 2].max() > surface_z + 0.002 and w[:, 2].min() < surface_z + OBSTACLE_HEIGHT:
            rects.append([w[:, 0].min(), w[:, 1].min(), w[:, 0].max(), w[:, 1].max()])
    rects = np.asarray(rects, np.float64).reshape(-1, 4)

    # Placement areas.
    movable = [objs[i][1] for i in range(len(objs)) if root[i] >= 0] or [a for _, a in objs]
    xy = np.concatenate([states[:, 1 + a:3 + a] for a in movable])
    tops = [r for g, r in surfaces.items() if m.geom_type[g] != mujoco.mjtGeom.mjGEOM_PLANE]
    top = max(tops, key=lambda r: (r[2] - r[0]) * (r[3] - r[1])) if tops else np.array([-FAR, -FAR, FAR, FAR])

    def grown(margin: float) -> np.ndarray:
        return np.r_[np.maximum(xy.min(0) - margin, top[:2] + EDGE), np.minimum(xy.max(0) + margin, top[2:] - EDGE)]

    area, d_area = grown(AREA_MARGIN), grown(DISTRACTOR_MARGIN)

    # Distractor cells.
    grid = np.stack(np.meshgrid(np.arange(d_area[0], d_area[2] + 1e-9, CELL),
                                np.arange(d_area[1], d_area[3] + 1e-9, CELL), indexing="ij"), -1).reshape(-1, 2)
    hits = [_ray_down(m, d, c, surface_z + 1.0, -1) for c in grid]
    on_surface = np.array([g in surfaces and abs(z - surface_z) < 0.01 for g, z in hits], bool)
    cells = np.c_[grid, np.where(on_surface, [z for _, z in hits], surface_z)]
    clear = rect_distance(grid[:, None], rects[None]).min(1) if len(rects) else np.full(len(grid), FAR)
    inside = np.min(np.stack([grid[:, 0] - d_area[0], grid[:, 1] - d_area[1], d_area[2] - grid[:, 0],
                              d_area[3] - grid[:, 1]]), axis=0)
    cell_ok = np.array([on_surface & (clear >= r + MARGIN) & (inside >= r) for r in d_radius], bool).reshape(
        len(d_radius), len(grid))
    return {"root": root, "radius": radius, "rects": rects, "area": area, "d_area": d_area, "cells": cells,
            "cell_ok": cell_ok}


def _distractors(m: mujoco.MjModel) -> dict:
    out = {"names": tuple(scene_distractors.names(m)), "qadr": [], "parked": [], "center": [], "radius": [],
           "rest": []}
    for j in scene_distractors.joints(m):
        b, a = int(m.jnt_bodyid[j]), int(m.jnt_qposadr[j])
        quat = m.qpos0[a + 3:a + 7]
        centre, radius = footprint(m, b, quat)  # a yaw turns the centre with the body, not the radius
        out["qadr"].append(a)
        out["parked"].append(m.qpos0[a:a + 7].copy())
        out["center"].append(centre)
        out["radius"].append(radius)
        out["rest"].append(scene_distractors.rest_height(m, b, quat))
    return out


def _pad(a: np.ndarray, n: int, fill, axis: int = 0) -> np.ndarray:
    shape = list(a.shape)
    shape[axis] = n - a.shape[axis]
    return np.concatenate([a, np.full(shape, fill, a.dtype)], axis=axis)


@functools.lru_cache(maxsize=8)
def tables(scene: SceneInfo) -> Tables:
    """The layout tables of every task of `scene` (cached per SceneInfo)."""
    m = scene.mj_model
    objs = free_objects(m)
    if not objs:
        raise ValueError("the scene has no free objects to lay out")
    dist = _distractors(m)
    d_radius = np.asarray(dist["radius"], np.float64)
    per_task = []
    for spec, tid in zip(scene.task_specs, scene.task_ids):
        states = init_states(scene.suite, tid, m)
        per_task.append(task_tables(m, spec, states, objs, d_radius))
    nf = max(1, max(len(t["rects"]) for t in per_task))
    nc = max(len(t["cells"]) for t in per_task)
    f32 = np.float32
    return Tables(
        obj_names=tuple(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) for b, _ in objs),
        obj_qadr=np.array([a for _, a in objs], np.int64),
        obj_center=np.array([footprint(m, b, np.array([1.0, 0, 0, 0]))[0] for b, _ in objs], f32),
        root=np.stack([t["root"] for t in per_task]).astype(np.int32),
        radius=np.stack([t["radius"] for t in per_task]).astype(f32),
        rects=np.stack([_pad(t["rects"], nf, FAR) for t in per_task]).astype(f32),
        area=np.stack([t["area"] for t in per_task]).astype(f32),
        d_area=np.stack([t["d_area"] for t in per_task]).astype(f32),
        cells=np.stack([_pad(t["cells"], nc, 0.0) for t in per_task]).astype(f32),
        cell_ok=np.stack([_pad(t["cell_ok"], nc, False, axis=1) for t in per_task]),
        d_names=dist["names"], d_qadr=np.array(dist["qadr"], np.int64),
        d_parked=np.array(dist["parked"], f32).reshape(-1, 7), d_center=np.array(dist["center"], f32).reshape(-1, 3),
        d_radius=d_radius.astype(f32), d_rest=np.array(dist["rest"], f32))
