"""Static plan tables of the scripted expert, built once per env from the compiled goals and the scene model.

Each task's BDDL goal becomes an ordered list of sub-goals, each one manipulation primitive:
- PICK  an object and put it on an object / on a region / into a region (On, In atoms);
- PULL  a drawer open by its handle (Open atoms, and the drawer of an In region that is still closed);
- PUSH  a drawer closed (Close of a drawer);
- TWIST a knob by its fin (TurnOn / TurnOff);
- DOOR  push a hinged door closed along its arc (Close of the microwave);
- INSERT an object into a region enclosed from above (In the microwave): a pick whose place enters the
  cavity horizontally through its open side, then pushes the object deeper (`cavity_entry`).
Order: prerequisites and Open / TurnOn / TurnOff first, pick-and-place next, Close last (a drawer or door
is closed after something was put inside). Every number the primitives need - body, site and joint ids,
grasp candidates in the object's own frame, handle points, push points, heights - is read off the model
here and padded into arrays [tasks, sub-goals, ...], so worlds running different tasks of one scene share
one batch and the policy (mjx_tasks.expert.expert) is a pure function of these tables and the state.
"""
from __future__ import annotations

import copy
import hashlib
import os
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from mjx_tasks.assets import paths
from mjx_tasks.expert import geometry as geo
from mjx_tasks.expert import reach as reach_model

NONE, PICK, PULL, PUSH, TWIST, DOOR, INSERT = range(7)
KIND_NAMES = ("none", "pick", "pull", "push", "twist", "door", "insert")
OPS = {"lt": 0, "le": 1, "gt": 2, "ge": 3}
TARGET_BODY, TARGET_SITE = 0, 1
NUM_CANDIDATES = 16
HULL_DIRECTIONS, HULL_HEIGHTS = 16, (0.3, 0.8)
ROBOT_PREFIXES = ("robot0_", "gripper0_", "mount0_")
# INSERT: cost per metre that the hand's footprint reaches past the item's origin toward the cavity (it
# outweighs the grasp search's own costs: a mug held by its handle, the hand behind it, goes ~5 cm deeper
# than one held by the rim), and the candidate pool the kept grasps are picked from by that cost.
LEAD_COST, LEAD_POOL, LEAD_SLACK = 1.0, 48, 0.06


@dataclass(frozen=True, eq=False)
class ExpertPlan:
    """Arrays [T, S, ...]: tasks T, sub-goals S (padded with NONE), grasp candidates K; boxes B."""
    num_sub: np.ndarray       # [T]
    kind: np.ndarray          # [T, S]
    check_atom: np.ndarray    # [T, S] goal atom that marks the sub-goal done, -1: the joint test below
    check_jadr: np.ndarray    # [T, S] qpos address for the joint test
    check_op: np.ndarray      # [T, S]
    check_thr: np.ndarray     # [T, S]
    prereq: np.ndarray        # [T, S] bool: derived (not a goal atom), not revisited once passed
    body: np.ndarray          # [T, S] the manipulated body (item, drawer, knob, door)
    excl: np.ndarray          # [T, S, B] boxes of that body (ignored by obstacle and height queries)
    cand_pos: np.ndarray      # [T, S, K, 3] eef grasp positions in the body frame
    cand_axis: np.ndarray     # [T, S, K, 3] finger axes in the body frame
    cand_cost: np.ndarray     # [T, S, K]
    cand_ok: np.ndarray       # [T, S, K] bool
    bottom: np.ndarray        # [T, S] item: world z of its lowest point minus its origin's (upright)
    top: np.ndarray           # [T, S]
    radius: np.ndarray        # [T, S] item: horizontal reach of its points from its origin
    hull: np.ndarray          # [T, S, H, 3] item: its outline (support points in 16 horizontal directions, at
                              # 30% and 80% of its height), body frame
    target_type: np.ndarray   # [T, S] TARGET_BODY / TARGET_SITE
    target_id: np.ndarray     # [T, S]
    target_excl: np.ndarray   # [T, S, B] boxes of the target object itself (on_object: not an obstacle)
    target_top: np.ndarray    # [T, S] how far above the target point a supporting surface may be
    target_half: np.ndarray   # [T, S, 3] a target region's world half extents (0 for an object)
    jadr: np.ndarray          # [T, S] joint to move (PULL/PUSH/TWIST/DOOR)
    jsign: np.ndarray         # [T, S] +1: the goal needs q to increase
    jgoal: np.ndarray         # [T, S] q to drive the joint to
    point: np.ndarray         # [T, S, 3] handle (PULL/PUSH) or push point (DOOR), body frame
    out_dir: np.ndarray       # [T, S, 3] PULL/PUSH: direction the handle faces, body frame
    finger: np.ndarray        # [T, S, 3] PULL/PUSH: finger axis, body frame
    hinge_pos: np.ndarray     # [T, S, 3] DOOR/TWIST: joint anchor, body frame
    hinge_axis: np.ndarray    # [T, S, 3] joint axis, body frame
    entry_dir: np.ndarray     # [T, S, 3] INSERT: horizontal direction into the cavity through its open side,
                              # target site frame
    boxes: np.ndarray         # [B] geom ids of the scene's collision boxes (robot excluded)
    box_size: np.ndarray      # [B, 3]
    eef_site: int
    home: np.ndarray          # [3, 3] eef rotation at the robot's init pose
    finger_qadr: np.ndarray   # [2]
    grip: geo.GripperGeometry
    reach: reach_model.ArmReach

    def subgoal_names(self, task: int) -> list[str]:
        return [KIND_NAMES[k] for k in self.kind[task, : self.num_sub[task]]]


def _task_data(model: mujoco.MjModel, spec: dict, flat_state: np.ndarray) -> tuple[mujoco.MjModel, mujoco.MjData]:
    m = copy.deepcopy(model)
    for name, pose in spec.get("fixture_poses", {}).items():
        b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
        if b < 0:
            raise ValueError(f"fixture body {name!r} not in the scene")
        m.body_pos[b], m.body_quat[b] = pose["pos"], pose["quat"]
    d = mujoco.MjData(m)
    d.qpos[:] = flat_state[1:1 + m.nq]
    mujoco.mj_forward(m, d)
    return m, d


def _id(m: mujoco.MjModel, kind: mujoco.mjtObj, name: str) -> int:
    i = mujoco.mj_name2id(m, kind, name)
    if i < 0:
        raise ValueError(f"{kind.name[6:].lower()} {name!r} not in the scene model")
    return i


def _slide_joint_of(m: mujoco.MjModel, body: int) -> int:
    """The slide joint moving `body` (a drawer), searching up its ancestors; -1 if none."""
    while body > 0:
        for j in range(m.body_jntadr[body], m.body_jntadr[body] + m.body_jntnum[body]):
            if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE:
                return j
        body = int(m.body_parentid[body])
    return -1


def _row(**kw) -> dict[str, Any]:
    return kw


def _upright_frame(R: np.ndarray) -> np.ndarray:
    """Columns, in the body frame: two horizontal axes and world up, at the body's orientation R. It
    depends on the body's tilt only, so grasps found in it hold for any yaw (and can be cached)."""
    up = R.T @ np.array([0.0, 0.0, 1.0])
    seed = np.eye(3)[int(np.argmin(np.abs(up)))]
    x = seed - (seed @ up) * up
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(up, x), up], axis=1)


# Bump when geo.grasp_candidates changes: cached results are keyed by its exact inputs and this version.
GRASP_VERSION = 1


def grasp_cache_dir() -> Path:
    return paths.cache_root() / "expert_grasps"


def cached_grasps(points: np.ndarray, grip: geo.GripperGeometry, centre_xy: np.ndarray, min_span: float = 0.005,
                  max_keep: int = 16, slack: float = 0.02) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """geo.grasp_candidates as arrays (positions [K, 3], axes [K, 3], costs [K]), memoised on disk: the
    search takes seconds per object and every env build of a scene repeats it. The key hashes the exact
    inputs, so a cached entry is always the search's own answer."""
    h = hashlib.sha1(f"v{GRASP_VERSION}".encode())
    for arr in (points, centre_xy, *(np.atleast_1d(getattr(grip, f.name)) for f in fields(grip))):
        h.update(np.ascontiguousarray(arr, np.float64).tobytes())
    if min_span != 0.005:  # the default stays out of the key: entries cached before it existed stay valid
        h.update(np.float64(min_span).tobytes())
    if (max_keep, slack) != (16, 0.02):
        h.update(np.array([max_keep, slack], np.float64).tobytes())
    path = grasp_cache_dir() / f"{h.hexdigest()}.npz"
    if path.exists():
        with np.load(path) as z:
            return z["pos"], z["axis"], z["cost"]
    cands = geo.grasp_candidates(points, grip, centre_xy, min_span=min_span, max_keep=max_keep, slack=slack)
    pos = np.array([c.pos for c in cands]).reshape(-1, 3)
    axis = np.array([c.axis for c in cands]).reshape(-1, 3)
    cost = np.array([c.cost for c in cands], np.float64)
    try:  # a read-only or full cache only costs the next build the search again
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
        np.savez(tmp, pos=pos, axis=axis, cost=cost)
        os.replace(tmp, path)
    except OSError:
        pass
    return pos, axis, cost


# A flat dish wider than the open hand (a plate: lower than FLAT, radius over DISH_RADIUS half openings)
# offers the pads only its rim's lip, 2 mm tall: searched with LIP_SPAN, and each grasp moved LIP_INSET
# toward the dish's centre and LIP_DROP down. The inner pad closes onto the sloped rim and rides up it;
# centred a little inside the lip, the outer pad meets the lip's edge first and pins it, and lower, the
# pads overlap all of the lip (the search keeps the fingertips 4 mm over the dish floor; the descent
# stops on it anyway). CPU trials on the LIBERO plate: 12/12 episodes (init states 0-11), 2/6 without
# the drop, 0/3 with the default search (tangential pinches of the lip's outer edge, which slip).
FLAT, DISH_RADIUS, LIP_SPAN, LIP_INSET, LIP_DROP = 0.025, 1.5, 0.0015, 0.005, 0.004


def _lip_grasps(pos: np.ndarray, axis: np.ndarray, centre_xy: np.ndarray) -> np.ndarray:
    """Grasp positions [K, 3] moved LIP_INSET along their (horizontal) finger axes toward `centre_xy`
    and LIP_DROP down."""
    toward = np.sign(np.einsum("kj,kj->k", centre_xy - pos[:, :2], axis[:, :2]))[:, None]
    return pos + LIP_INSET * toward * axis - np.array([0.0, 0.0, LIP_DROP])


def body_grasps(m, d, body: int, grip, centre_local: np.ndarray, cache: dict,
                lead_dir: np.ndarray | None = None) -> dict[str, Any]:
    """Grasp candidates of a body (eef positions and finger axes in its own frame) and its upright extent
    (bottom / top / horizontal radius around its origin), cached per body and tilt. With `lead_dir` (world,
    horizontal: the way the body will be pushed into a cavity), the candidates are the NUM_CANDIDATES of a
    wider pool whose hands trail the body furthest (least `geo.hand_lead`, at the body's current yaw)."""
    R = d.xmat[body].reshape(3, 3)
    F = _upright_frame(R)
    key = (body, tuple(np.round(F[:, 2], 2)), None if lead_dir is None else tuple(np.round(lead_dir, 3)))
    if key not in cache:
        geoms = geo.subtree_geoms(m, body)
        pts = geo.voxel_downsample(geo.box_points(m, d, geoms))
        up_pts = ((pts - d.xpos[body]) @ R) @ F          # body frame, then upright-frame coordinates
        centre_xy = (F.T @ centre_local)[:2]
        dish = np.ptp(up_pts[:, 2]) < FLAT and \
            np.linalg.norm(up_pts[:, :2] - centre_xy, axis=1).max() > DISH_RADIUS * grip.half_open
        pool = {} if lead_dir is None else dict(max_keep=LEAD_POOL, slack=LEAD_SLACK)
        pos, axis, cost = cached_grasps(up_pts, grip, centre_xy, LIP_SPAN if dish else 0.005, **pool)
        if dish and len(cost):
            pos = _lip_grasps(pos, axis, centre_xy)
        if lead_dir is not None and len(cost):
            n_up = F.T @ (R.T @ lead_dir)
            lead = geo.hand_lead(pos, axis, n_up, grip.hand_half_len, grip.hand_half_width)
            keep = np.argsort(cost + LEAD_COST * lead, kind="stable")[:NUM_CANDIDATES]
            pos, axis, cost = pos[keep], axis[keep], cost[keep]
        if not len(cost):
            name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, body)
            raise ValueError(f"no top-down grasp found for {name}")
        bottom, top = float(up_pts[:, 2].min()), float(up_pts[:, 2].max())
        a = np.arange(HULL_DIRECTIONS) * 2 * np.pi / HULL_DIRECTIONS
        support = up_pts[np.argmax(up_pts[:, :2] @ np.stack([np.cos(a), np.sin(a)]), axis=0), :2]
        hull = np.array([(x, y, bottom + f * (top - bottom)) for x, y in support for f in HULL_HEIGHTS])
        cache[key] = dict(cand_pos=list(pos @ F.T), cand_axis=list(axis @ F.T),
                          cand_cost=list(cost), bottom=bottom, top=top, hull=hull @ F.T,
                          radius=float(np.linalg.norm(up_pts[:, :2], axis=1).max()))
    return cache[key]


def _static_boxes(m: mujoco.MjModel, d: mujoco.MjData) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Collision boxes welded to the world, robot excluded: centres [B, 3], rotations [B, 3, 3], sizes [B, 3]."""
    gs = [g for g in scene_boxes(m) if m.body_weldid[m.geom_bodyid[g]] == 0]
    return d.geom_xpos[gs].copy(), d.geom_xmat[gs].reshape(-1, 3, 3).copy(), m.geom_size[gs].copy()


def _robot_base(m: mujoco.MjModel, d: mujoco.MjData) -> np.ndarray:
    for b in range(m.nbody):
        if (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or "").startswith(ROBOT_PREFIXES[0]):
            return d.xpos[b].copy()
    raise ValueError("no robot body in the scene")


def cavity_entry(m: mujoco.MjModel, d: mujoco.MjData, site: int, size: np.ndarray) -> np.ndarray | None:
    """For a region enclosed from above (a microwave's cavity: a world-fixed box over it, walls around it):
    the horizontal direction into it through its open side, in the site frame; None for a region that a
    top-down hand reaches (no roof, or a region that moves: a drawer is pulled out from under its roof).
    A side is open when a ray from the region's centre, at the cavity's mid height, meets no world-fixed
    box within 15 cm beyond the region; of several open sides the one facing the robot."""
    if m.body_weldid[m.site_bodyid[site]] != 0:
        return None
    c, Rs = d.site_xpos[site], d.site_xmat[site].reshape(3, 3)
    half = np.abs(Rs @ size)
    bc, bR, bs = _static_boxes(m, d)
    bhalf = np.einsum("bij,bj->bi", np.abs(bR), bs)
    over = np.all(np.abs(bc[:, :2] - c[:2]) < bhalf[:, :2], axis=1)
    bottom, top = bc[:, 2] - bhalf[:, 2], bc[:, 2] + bhalf[:, 2]
    roof = over & (bottom >= c[2]) & (bottom < c[2] + half[2] + 0.15)
    if not roof.any():
        return None
    floor = top[over & (top <= c[2])].max(initial=c[2] - half[2])
    z_mid = 0.5 * (floor + bottom[roof].min())
    toward = _robot_base(m, d)[:2] - c[:2]
    best, best_dot = None, -np.inf
    for k in range(2):
        axis = Rs[:, k] * np.array([1.0, 1.0, 0.0])
        if np.linalg.norm(axis) < 0.5:   # a tilted site: no horizontal side along this axis
            continue
        for sign in (1.0, -1.0):
            u = sign * axis / np.linalg.norm(axis)
            ray = c[None, :] + np.linspace(0.0, np.abs(half) @ np.abs(u) + 0.15, 60)[:, None] * u
            ray[:, 2] = z_mid
            local = np.einsum("bji,pbj->pbi", bR, ray[:, None, :] - bc[None])
            if np.any(np.all(np.abs(local) < bs[None], axis=-1)):
                continue                 # a wall on this side
            if u[:2] @ toward > best_dot:
                best, best_dot = -u, u[:2] @ toward
    return None if best is None else Rs.T @ best


def _pick_row(m, d, grip, atom_index, atom, box_index, cache) -> dict[str, Any]:
    item = _id(m, mujoco.mjtObj.mjOBJ_BODY, atom["item"])
    geoms = geo.subtree_geoms(m, item)
    entry = None
    if atom["kind"] == "in_site":
        sid = _id(m, mujoco.mjtObj.mjOBJ_SITE, atom["site"])
        entry = cavity_entry(m, d, sid, np.asarray(atom["size"], float))
    lead_dir = None if entry is None else d.site_xmat[sid].reshape(3, 3) @ entry
    grasps = body_grasps(m, d, item, grip, m.body_ipos[item], cache, lead_dir)
    if atom["kind"] == "on_object":
        ttype, tid = TARGET_BODY, _id(m, mujoco.mjtObj.mjOBJ_BODY, atom["support"])
        texcl, ttop, thalf = box_index(geo.subtree_geoms(m, tid)), 1.0, np.zeros(3)
    else:
        ttype, tid = TARGET_SITE, _id(m, mujoco.mjtObj.mjOBJ_SITE, atom["site"])
        texcl = box_index([])
        size = np.asarray(atom["size"], float)
        thalf = np.abs(d.site_xmat[tid].reshape(3, 3) @ size)
        if atom["kind"] == "in_site":   # the region's own box (predicates.in_site)
            ttop = float(np.abs(d.site_xmat[tid].reshape(3, 3) @ size)[2])
        else:                           # on_site: up to 10 cm above the region (SiteObject.under)
            ttop = float(size[2] + 0.10)
    extra = {} if entry is None else dict(entry_dir=entry)
    return _row(kind=PICK if entry is None else INSERT, check_atom=atom_index, body=item, excl=box_index(geoms),
                **grasps, target_type=ttype, target_id=tid, target_excl=texcl, target_top=ttop, target_half=thalf,
                **extra)


def _joint_goal(m: mujoco.MjModel, j: int, sign: int, thr: float, margin: float) -> float:
    lo, hi = m.jnt_range[j] if m.jnt_limited[j] else (-np.inf, np.inf)
    return float(np.clip(thr + sign * margin, lo, hi))


def _drawer_row(m, d, j, opening: bool, check: dict, box_index) -> dict[str, Any]:
    """PULL (opening) or PUSH: the handle is the part of the drawer that sticks out furthest."""
    body = int(m.jnt_bodyid[j])
    geoms = geo.subtree_geoms(m, body)
    pts = geo.box_points(m, d, geoms)
    axis_w = d.xaxis[j]
    lo, hi = m.jnt_range[j]
    # Opening moves q toward the range limit farther from the closed position (qpos0).
    open_sign = 1 if abs(hi - m.qpos0[m.jnt_qposadr[j]]) > abs(lo - m.qpos0[m.jnt_qposadr[j]]) else -1
    out_w = open_sign * axis_w
    proj = pts @ out_w
    handle = pts[proj >= proj.max() - 0.006]
    centre = 0.5 * (handle.min(0) + handle.max(0))
    ext = handle.max(0) - handle.min(0)
    lateral = np.cross(np.array([0.0, 0.0, 1.0]), out_w)
    lateral /= np.linalg.norm(lateral)
    bar_horizontal = abs(ext @ lateral) >= ext[2]
    if opening:  # close the fingers across the bar
        finger_w = np.array([0.0, 0.0, 1.0]) if bar_horizontal else lateral
    else:        # push with the hand's narrow side vertical, clear of the table and the drawer above
        finger_w = lateral
    R = d.xmat[body].reshape(3, 3)
    sign = open_sign if opening else -open_sign
    goal = (lo if sign < 0 else hi) - sign * 0.003
    return _row(kind=PULL if opening else PUSH, body=body, excl=box_index(geoms), jadr=int(m.jnt_qposadr[j]),
                jsign=sign, jgoal=float(goal), point=R.T @ (centre - d.xpos[body]), out_dir=R.T @ out_w,
                finger=R.T @ finger_w, **check)


def _twist_row(m, d, grip, j, sign: int, thr: float, check: dict, box_index, cache) -> dict[str, Any]:
    """TWIST: grasp the knob's fin near the joint axis (its anchor is the grasps' centre)."""
    body = int(m.jnt_bodyid[j])
    grasps = body_grasps(m, d, body, grip, m.jnt_pos[j], cache)
    grasps = {k: v for k, v in grasps.items() if k.startswith("cand_")}
    return _row(kind=TWIST, body=body, excl=box_index(geo.subtree_geoms(m, body)), **grasps,
                jadr=int(m.jnt_qposadr[j]), jsign=sign, jgoal=_joint_goal(m, j, sign, thr, 0.35),
                hinge_pos=m.jnt_pos[j].copy(), hinge_axis=m.jnt_axis[j].copy(), **check)


def _door_row(m, d, j, sign: int, thr: float, check: dict, box_index) -> dict[str, Any]:
    """Push point: on the door face that leads when q moves the wrong way, halfway out, mid height."""
    body = int(m.jnt_bodyid[j])
    geoms = geo.subtree_geoms(m, body)
    pts = geo.box_points(m, d, geoms)
    anchor, axis = d.xanchor[j], d.xaxis[j]
    arm = pts - anchor
    radial = arm - np.outer(arm @ axis, axis)
    r = np.linalg.norm(radial, axis=1)
    v = sign * np.cross(axis, radial)                   # velocity of each point for a closing motion
    centre = pts[r > 0.5 * r.max()].mean(0)
    vc = sign * np.cross(axis, centre - anchor)
    vc /= np.linalg.norm(vc)
    mid_z = 0.5 * (pts[:, 2].min() + pts[:, 2].max())
    band = (r > 0.45 * r.max()) & (r < 0.7 * r.max()) & (np.abs(pts[:, 2] - mid_z) < 0.03)
    if not band.any():
        raise ValueError("door geometry has no push band")
    face = band & (pts @ vc <= (pts[band] @ vc).min() + 0.005)
    point = pts[face].mean(0)
    del v
    R = d.xmat[body].reshape(3, 3)
    return _row(kind=DOOR, body=body, excl=box_index(geoms), jadr=int(m.jnt_qposadr[j]), jsign=sign,
                jgoal=_joint_goal(m, j, sign, thr, 0.2), point=R.T @ (point - d.xpos[body]),
                hinge_pos=m.jnt_pos[j].copy(), hinge_axis=m.jnt_axis[j].copy(), **check)


def task_subgoals(m: mujoco.MjModel, d: mujoco.MjData, grip: geo.GripperGeometry, predicates: list[dict],
                  box_index, cache: dict | None = None) -> list[dict[str, Any]]:
    """Ordered sub-goal rows of one task (`cache`: grasps already found, shared across a scene's tasks)."""
    cache = {} if cache is None else cache
    first, middle, last = [], [], []
    for ai, atom in enumerate(predicates):
        check = dict(check_atom=ai)
        if atom["kind"] in ("on_object", "on_site", "in_site"):
            if atom["kind"] == "in_site":  # a region inside a drawer: open the drawer first
                sid = _id(m, mujoco.mjtObj.mjOBJ_SITE, atom["site"])
                j = _slide_joint_of(m, int(m.site_bodyid[sid]))
                if j >= 0:
                    lo, hi = m.jnt_range[j]
                    q0 = m.qpos0[m.jnt_qposadr[j]]
                    sign = 1 if abs(hi - q0) > abs(lo - q0) else -1
                    limit = hi if sign > 0 else lo
                    thr = float(limit - sign * 0.1 * (hi - lo))
                    pre = dict(check_atom=-1, check_jadr=int(m.jnt_qposadr[j]), check_op=OPS["gt" if sign > 0 else "lt"],
                               check_thr=thr, prereq=True)
                    first.append(_drawer_row(m, d, j, True, pre, box_index))
            middle.append(_pick_row(m, d, grip, ai, atom, box_index, cache))
            continue
        if atom["kind"] != "joints":
            raise NotImplementedError(f"the expert has no primitive for goal kind {atom['kind']!r}")
        js = atom["joints"][0]
        j = _id(m, mujoco.mjtObj.mjOBJ_JOINT, js["joint"])
        sign = 1 if js["op"] in ("gt", "ge") else -1
        pred = atom["predicate"]
        if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE and pred in ("open", "close"):
            row = _drawer_row(m, d, j, pred == "open", check, box_index)
            (first if pred == "open" else last).append(row)
        elif m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE and pred in ("turnon", "turnoff"):
            first.append(_twist_row(m, d, grip, j, sign, js["threshold"], check, box_index, cache))
        elif m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE and pred == "close":
            last.append(_door_row(m, d, j, sign, js["threshold"], check, box_index))
        else:
            raise NotImplementedError(f"the expert has no primitive for {pred} of a "
                                      f"{mujoco.mjtJoint(m.jnt_type[j]).name} joint")
    return first + middle + last


def scene_boxes(m: mujoco.MjModel) -> np.ndarray:
    """Collision boxes that are not part of the robot: the obstacles and supports of the scene."""
    out = []
    for g in range(m.ngeom):
        if m.geom_type[g] != geo.BOX or not (m.geom_contype[g] or m.geom_conaffinity[g]):
            continue
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, int(m.geom_bodyid[g])) or ""
        if not name.startswith(ROBOT_PREFIXES):
            out.append(g)
    return np.asarray(out, np.int32)


def build_plan(model: mujoco.MjModel, robot: dict, specs: list[dict], flat_states: np.ndarray) -> ExpertPlan:
    """Plan tables for the tasks `specs` of one scene; `flat_states[t]` is a [time, qpos, qvel] state of
    task t (its first init state) fixing the objects' upright frames and the fixtures' poses."""
    if len(specs) != len(flat_states):
        raise ValueError(f"{len(specs)} task specs but {len(flat_states)} states")
    boxes = scene_boxes(model)
    pos_of = {int(g): i for i, g in enumerate(boxes)}

    def box_index(geoms: list[int]) -> np.ndarray:
        mask = np.zeros(len(boxes), bool)
        for g in geoms:
            if g in pos_of:
                mask[pos_of[g]] = True
        return mask

    eef_site = _id(model, mujoco.mjtObj.mjOBJ_SITE, robot["eef_site"])
    finger_qadr = np.array([model.jnt_qposadr[_id(model, mujoco.mjtObj.mjOBJ_JOINT, j)]
                            for j in robot["gripper_joints"]], np.int32)
    rows, grip, home, cache = [], None, None, {}
    for spec, flat in zip(specs, flat_states):
        m, d = _task_data(model, spec, np.asarray(flat, np.float64))
        if grip is None:
            grip = _measure_open_gripper(m, d, robot, eef_site, finger_qadr)
            home = _home_rotation(m, robot, eef_site)
        rows.append(task_subgoals(m, d, grip, spec["predicates"], box_index, cache))
    return _pad(rows, boxes, model.geom_size[boxes].astype(np.float32), eef_site, home, finger_qadr, grip,
                reach_model.measure_reach(model, robot, eef_site))


def _home_rotation(m: mujoco.MjModel, robot: dict, eef_site: int) -> np.ndarray:
    d = mujoco.MjData(m)
    for name, q in zip(robot["arm_joints"], robot["init_qpos"]):
        d.qpos[m.jnt_qposadr[_id(m, mujoco.mjtObj.mjOBJ_JOINT, name)]] = q
    mujoco.mj_kinematics(m, d)
    return d.site_xmat[eef_site].reshape(3, 3).copy()


def _measure_open_gripper(m: mujoco.MjModel, d: mujoco.MjData, robot: dict, eef_site: int,
                          finger_qadr: np.ndarray) -> geo.GripperGeometry:
    """The hand with its fingers where the open command holds them (init states may have them half closed)."""
    act = [_id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, a) for a in robot["gripper_actuators"]]
    rng = m.actuator_ctrlrange[act]
    # Open = the end of each finger's ctrl range away from the other finger; the fingers settle ~3% short.
    open_q = np.where(np.abs(rng[:, 1]) > np.abs(rng[:, 0]), rng[:, 1], rng[:, 0]) * 0.97
    d2 = mujoco.MjData(m)
    d2.qpos[:] = d.qpos
    d2.qpos[finger_qadr] = open_q
    mujoco.mj_forward(m, d2)
    return geo.measure_gripper(m, d2, eef_site)


_DEFAULTS = dict(kind=NONE, check_atom=-1, check_jadr=0, check_op=0, check_thr=0.0, prereq=False, body=0,
                 bottom=0.0, top=0.0, radius=0.0, target_type=TARGET_BODY, target_id=0, target_top=1.0, jadr=0, jsign=1,
                 jgoal=0.0)
_VEC = ("point", "out_dir", "finger", "hinge_pos", "hinge_axis", "target_half", "entry_dir")


def _pad(rows: list[list[dict]], boxes, box_size, eef_site, home, finger_qadr, grip, reach) -> ExpertPlan:
    T, S, K, B = len(rows), max(1, max(len(r) for r in rows)), NUM_CANDIDATES, len(boxes)
    out: dict[str, np.ndarray] = {
        k: np.full((T, S), v, np.float32 if isinstance(v, float) else (bool if isinstance(v, bool) else np.int32))
        for k, v in _DEFAULTS.items()}
    out.update({k: np.zeros((T, S, 3), np.float32) for k in _VEC})
    out.update(hull=np.zeros((T, S, HULL_DIRECTIONS * len(HULL_HEIGHTS), 3), np.float32),
               excl=np.zeros((T, S, B), bool), target_excl=np.zeros((T, S, B), bool),
               cand_pos=np.zeros((T, S, K, 3), np.float32), cand_axis=np.zeros((T, S, K, 3), np.float32),
               cand_cost=np.full((T, S, K), 1e3, np.float32), cand_ok=np.zeros((T, S, K), bool))
    for t, task_rows in enumerate(rows):
        for s, row in enumerate(task_rows):
            for k, v in row.items():
                if k.startswith("cand_"):
                    n = min(K, len(v))
                    out[k][t, s, :n] = np.asarray(v[:n])
                    if k == "cand_pos":
                        out["cand_ok"][t, s, :n] = True
                else:
                    out[k][t, s] = v
    names = {f.name for f in fields(ExpertPlan)}
    return ExpertPlan(num_sub=np.array([len(r) for r in rows], np.int32),
                      **{k: v for k, v in out.items() if k in names},
                      boxes=boxes, box_size=box_size, eef_site=int(eef_site), home=home.astype(np.float32),
                      finger_qadr=finger_qadr, grip=grip, reach=reach)
