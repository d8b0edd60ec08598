"""LIBERO-Plus object layout: the task's objects shifted, and distractor objects moved onto the table.

The reference (sylvestf/LIBERO-plus, bddl_files/<suite>/*_level<K>_sample<j>.bddl and *_add_<n>.bddl)
has two kinds of layout tasks:
- level K: the centre of every placement region on the table (the regions the BDDL :init puts objects
  and fixtures in) moves by its own random 2-D offset, uniform in a disk whose radius grows with K
  (max 1..5 cm in libero_spatial and libero_10, 3..15 cm in libero_object), and new init states are
  sampled in the moved regions; what rests on an object or in a fixture moves with it;
- add n: n = 1..5 objects of LIBERO-Plus's new object set at fixed points of the table.
Here, per world at reset, from the task's own init state and scene:
- each group of task objects standing on the table (an object and what rests on it) moves by its own
  random offset, uniform in a disk of the reference's radius for the suite and level (`shift_radius`:
  K cm in libero_spatial and libero_10, 3K in libero_object, 2K in libero_goal, at level K). An offset is
  rejected when it would bring the group's footprints closer than MARGIN to another object, a fixture or
  the robot (or closer than they already were), or further outside the placement area; after TRIES
  rejected draws the group stays (`layout["shifted"]` says which moved). Objects in or on fixtures stay: the
  env places fixtures per task (body_pos) and they do not move here (the reference moves fixture regions
  too).
- COUNT[level] distractors (a scene built with `SceneEdits(distractors=5)`, mjx_tasks/assets/scene_distractors.py),
  in a random order, go to random free cells of the placement area, clear of every object after the
  shift and of each other, upright with a random yaw (`layout["placed"]` says which).
`mode`: "either" (default) makes each world one kind of reference task or the other, as every reference
layout task is (a fair coin per world; the reference's layout tasks are ~55% add, ~45% shift), "shift" or
"distractors" one kind only, "both" both kinds on the same world.

`sample` only draws the key; `resolve(pert, scene, task, init_state)` turns it into this world's
`qpos_delta` (pure JAX, vmappable) using perturbations/layout_geometry.py's per-scene tables.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from mjx_tasks.assets import scene_distractors
from mjx_tasks.sim.perturbation import Perturbation
from perturbations.base import SceneInfo, check_level
from perturbations.layout_geometry import FAR, MARGIN, rect_distance, tables

NAME = "layout"
# The reference's shift radius per level, cm per level K, by suite (its BDDL generator's disks).
SHIFT_CM_PER_LEVEL = {"libero_spatial": 1.0, "libero_object": 3.0, "libero_goal": 2.0, "libero_10": 1.0}
COUNT = (0, 1, 2, 3, 4, 5)                      # distractors per level
MODES = ("either", "both", "shift", "distractors")
TRIES = 24                                      # random directions tried per object group


def shift_radius(suite: str, level: int) -> float:
    """Metres: the radius of the disk a group's offset is drawn in at `level` (suites outside the
    reference's four, e.g. libero_90, take libero_spatial's)."""
    return 0.01 * SHIFT_CM_PER_LEVEL.get(suite, 1.0) * check_level(level)


@dataclass(frozen=True)
class Layout:
    mode: str = "either"
    NAME: ClassVar[str] = NAME

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"layout mode must be one of {MODES}, got {self.mode!r}")

    def sample(self, key: jax.Array, level: int, scene: SceneInfo) -> Perturbation:
        """One world: the shift radius, the number of distractors, and the key `resolve` draws from."""
        level = check_level(level)
        count = COUNT[level] if self.mode != "shift" else 0
        have = len(tables(scene).d_names)
        if count > have:
            raise ValueError(f"layout level {level} places {count} distractors; this scene has {have}. Build the env "
                             "with edits=SceneEdits(distractors=5), or use layout.axis('shift')")
        radius = jnp.float32(shift_radius(scene.suite, level) if self.mode != "distractors" and level else 0.0)
        count = jnp.int32(count)
        raw = jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key
        raw = jnp.asarray(raw, jnp.uint32)
        if self.mode == "either":
            is_shift = jax.random.bernoulli(jax.random.fold_in(raw, 0x1A70))
            radius, count = jnp.where(is_shift, radius, 0.0), jnp.where(is_shift, 0, count)
        return _perturbation(scene, raw, radius, count)

    def identity(self, scene: SceneInfo) -> Perturbation:
        return _perturbation(scene, jnp.zeros(2, jnp.uint32), 0.0, 0)

    def resolve(self, pert: Perturbation, scene: SceneInfo, task: jax.Array, init_state: jax.Array) -> Perturbation:
        return resolve(pert, scene, task, init_state)

    def resolved_identity(self, pert: Perturbation, scene: SceneInfo) -> Perturbation:
        return resolved_identity(pert, scene)


def _perturbation(scene: SceneInfo, key: jax.Array, radius, count) -> Perturbation:
    return Perturbation(qpos_delta=jnp.zeros(scene.mj_model.nq, jnp.float32),
                        layout={"key": key, "radius": jnp.float32(radius), "count": jnp.int32(count)})


def _quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
    """Hamilton product of (w, x, y, z) quaternions."""
    w0, x0, y0, z0 = a
    w1, x1, y1, z1 = b
    return jnp.stack([w0 * w1 - x0 * x1 - y0 * y1 - z0 * z1, w0 * x1 + x0 * w1 + y0 * z1 - z0 * y1,
                      w0 * y1 - x0 * z1 + y0 * w1 + z0 * x1, w0 * z1 + x0 * y1 - y0 * x1 + z0 * w1])


def _rotate_xy(q: jax.Array, v: jax.Array) -> jax.Array:
    """xy of the (w, x, y, z) quaternion q [..., 4] applied to v [..., 3]."""
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * jnp.cross(u, v)
    return (v + w * t + jnp.cross(u, t))[..., :2]


def _outside(p: jax.Array, area: jax.Array) -> jax.Array:
    """How far points p[..., 2] lie outside the area rectangle (0 inside)."""
    return jnp.maximum(jnp.max(jnp.stack([area[0] - p[..., 0], area[1] - p[..., 1], p[..., 0] - area[2],
                                          p[..., 1] - area[3]]), axis=0), 0.0)


def _shifts(key, radius, xy, root, rad, rects, area):
    """[N, 2] shifts and [N] moved-flags: group by group, the first of TRIES random offsets uniform in
    the disk of `radius` that keeps every footprint clear (positions xy are footprint centres)."""
    n = len(xy)
    angles = jax.random.uniform(key, (n, TRIES), maxval=2 * jnp.pi)
    lengths = radius * jnp.sqrt(jax.random.uniform(jax.random.fold_in(key, 1), (n, TRIES)))   # area-uniform
    need_pair = jnp.minimum(rad[:, None] + rad[None] + MARGIN, jnp.linalg.norm(xy[:, None] - xy[None], axis=-1))
    need_rect = jnp.minimum(rad[:, None] + MARGIN, rect_distance(xy[:, None], rects[None], jnp))
    out_old = _outside(xy, area)
    shift, moved = jnp.zeros((n, 2), jnp.float32), jnp.zeros(n, bool)
    for j in range(n):
        members = root == j
        cand = lengths[j][:, None] * jnp.stack([jnp.cos(angles[j]), jnp.sin(angles[j])], -1)  # [TRIES, 2]
        pos = xy + jnp.where(members[None, :, None], cand[:, None], shift[None])            # [TRIES, N, 2]
        d_new = jnp.linalg.norm(pos[:, :, None] - pos[:, None], axis=-1)
        cross = members[:, None] & ~members[None]
        ok = jnp.all(jnp.where(cross, d_new >= need_pair - 1e-6, True), axis=(1, 2))
        r_new = rect_distance(pos[:, :, None], rects[None, None], jnp)
        ok &= jnp.all(jnp.where(members[:, None], r_new >= need_rect - 1e-6, True), axis=(1, 2))
        ok &= jnp.all(jnp.where(members, _outside(pos, area) <= out_old + 1e-6, True), axis=1)
        pick, found = jnp.argmax(ok), jnp.any(ok) & jnp.any(members)
        shift = jnp.where((members & found)[:, None], cand[pick], shift)
        moved = moved | (members & found & (radius > 0))
    return shift, moved


def _distractors(tb, task, key, count, obj_xy, rad):
    """[D, 7] qpos targets and [D] placed-flags for the distractors."""
    nd = len(tb.d_names)
    k_order, k_cell, k_yaw = jax.random.split(key, 3)
    cells, cell_ok = jnp.asarray(tb.cells)[task], jnp.asarray(tb.cell_ok)[task]
    d_rad, d_rest = jnp.asarray(tb.d_radius), jnp.asarray(tb.d_rest)
    parked, centre = jnp.asarray(tb.d_parked), jnp.asarray(tb.d_center)
    order = jnp.argsort(jax.random.uniform(k_order, (nd,)))
    prio = jax.random.uniform(k_cell, cell_ok.shape)
    yaw = jax.random.uniform(k_yaw, (nd,), maxval=2 * jnp.pi)
    spots = jnp.full((nd, 2), FAR, jnp.float32)
    placed, targets = jnp.zeros(nd, bool), parked
    for p in range(nd):
        k = order[p]
        gap_obj = jnp.linalg.norm(cells[:, None, :2] - obj_xy[None], axis=-1) - rad[None] - d_rad[k] - MARGIN
        gap_d = jnp.linalg.norm(cells[:, None, :2] - spots[None], axis=-1) - d_rad[None] - d_rad[k] - MARGIN
        ok = cell_ok[k] & jnp.all(gap_obj >= 0, axis=1) & jnp.all(gap_d >= 0, axis=1)
        c = jnp.argmax(jnp.where(ok, prio[k], -1.0))
        good = (jnp.sum(placed) < count) & ok[c]
        quat = _quat_mul(jnp.stack([jnp.cos(yaw[k] / 2), 0.0, 0.0, jnp.sin(yaw[k] / 2)]), parked[k, 3:])
        origin = cells[c, :2] - _rotate_xy(quat, centre[k])        # the footprint centre goes on the cell
        target = jnp.concatenate([origin, cells[c, 2:3] + d_rest[k] + scene_distractors.DROP_CLEARANCE, quat])
        spots = spots.at[k].set(jnp.where(good, cells[c, :2], spots[k]))
        placed = placed.at[k].set(good)
        targets = targets.at[k].set(jnp.where(good, target, parked[k]))
    return targets, placed


def resolve(pert: Perturbation, scene: SceneInfo, task: jax.Array, init_state: jax.Array) -> Perturbation:
    """This world's `qpos_delta` for the layout drawn in `pert` (see the module docstring), given its
    task (position in the scene's tasks) and flattened init state. Adds `layout["shifted"]` [N] (objects
    moved) and `layout["placed"]` [D] (distractors on the table)."""
    tb = tables(scene)
    lay = pert.layout
    k_shift, k_dist = jax.random.split(jnp.asarray(lay["key"], jnp.uint32))
    q = jnp.asarray(init_state, jnp.float32)[1:1 + scene.mj_model.nq]
    qadr = np.asarray(tb.obj_qadr)
    quat = q[qadr[:, None] + np.arange(3, 7)]
    centres = q[qadr[:, None] + np.arange(2)] + _rotate_xy(quat, jnp.asarray(tb.obj_center))
    rad = jnp.asarray(tb.radius)[task]
    shift, moved = _shifts(k_shift, jnp.asarray(lay["radius"], jnp.float32), centres, jnp.asarray(tb.root)[task],
                           rad, jnp.asarray(tb.rects)[task], jnp.asarray(tb.area)[task])
    delta = jnp.zeros_like(q).at[qadr[:, None] + np.arange(2)].set(shift)
    placed = jnp.zeros(len(tb.d_names), bool)
    if tb.d_names:
        targets, placed = _distractors(tb, task, k_dist, jnp.asarray(lay["count"], jnp.int32), centres + shift, rad)
        for k, a in enumerate(np.asarray(tb.d_qadr)):
            delta = delta.at[a:a + 7].set(jnp.where(placed[k], targets[k] - jnp.asarray(tb.d_parked[k]), 0.0))
    return dataclasses.replace(pert, qpos_delta=delta, layout={**lay, "shifted": moved, "placed": placed})


def resolved_identity(pert: Perturbation, scene: SceneInfo) -> Perturbation:
    """What `resolve` gives level-0 worlds (`pert`: the identity with a leading world axis), without running
    it: at radius 0 and count 0 nothing moves and nothing is placed. Run op by op, `resolve` compiles each of
    its few hundred primitives for every new batch shape (~30 s a scene on CPU) just to return zeros."""
    tb = tables(scene)
    n = np.shape(pert.qpos_delta)[0]
    return dataclasses.replace(pert, qpos_delta=jnp.zeros((n, scene.mj_model.nq), jnp.float32),
                               layout={**pert.layout, "shifted": jnp.zeros((n, len(tb.obj_names)), bool),
                                       "placed": jnp.zeros((n, len(tb.d_names)), bool)})


_DEFAULT = Layout()
sample = _DEFAULT.sample
identity = _DEFAULT.identity


def axis(mode: str = "either") -> Layout:
    """The axis in `mode`: "either" (each world one kind), "both", "shift" (task objects only) or
    "distractors" (added objects only)."""
    return Layout(mode)
