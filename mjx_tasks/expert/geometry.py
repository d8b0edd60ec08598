"""Plan-time geometry for the scripted expert: numpy on the host, run once per task.

- `GripperGeometry`: the Panda hand measured off the scene model, in the end-effector (grip) site's frame:
  where the finger pads are when open, how far below the palm the fingertips reach, how wide the hand is.
- `box_points`: the object models are unions of collision boxes; their surfaces, sampled, stand in for the
  object's shape.
- `grasp_candidates`: top-down parallel-jaw grasps searched over the object's point cloud: a grasp is an
  eef position and a horizontal finger axis such that the open fingers descend without touching the
  object, the palm stays above it, the pads close on 0.8..7 cm of material, and the fingertips stay
  clear of the surface the object stands on. This gives rim grasps for bowls and mugs, centred grasps for
  cans and boxes, neck grasps for bottles, and a grasp across a stove knob's fin, from one rule.
"""
from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

BOX = int(mujoco.mjtGeom.mjGEOM_BOX)


@dataclass(frozen=True)
class GripperGeometry:
    """Distances in metres in the grip site's frame: s along the finger axis, l across it, h = height
    above the site along -approach (the approach axis points from the palm to the fingertips)."""
    finger_axis: np.ndarray      # [3] site-frame unit vector from finger 1 to finger 2
    approach: np.ndarray         # [3] site-frame unit vector, palm -> fingertips
    half_open: float             # |s| of the pads' inner faces with the fingers open
    pad_half_width: float        # |l| extent of a pad
    pad_lo: float                # pad extent in h
    pad_hi: float
    tip: float                   # lowest h of the fingers
    finger_thick: float          # finger extent in s outward from the pad's inner face
    finger_half_width: float     # |l| extent of a finger
    palm: float                  # lowest h of the hand
    hand_half_len: float         # |s| extent of the hand
    hand_half_width: float       # |l| extent of the hand


def geom_vertices(m: mujoco.MjModel, d: mujoco.MjData, g: int) -> np.ndarray:
    """World-frame vertices of a mesh geom, or the 8 corners of any other geom's local AABB."""
    R, c = d.geom_xmat[g].reshape(3, 3), d.geom_xpos[g]
    if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
        mid = m.geom_dataid[g]
        v = m.mesh_vert[m.mesh_vertadr[mid]:m.mesh_vertadr[mid] + m.mesh_vertnum[mid]]
    else:
        a = m.geom_aabb[g]
        v = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)]) * a[3:] + a[:3]
    return v @ R.T + c


def _named_geom(m: mujoco.MjModel, name: str) -> int:
    g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)
    if g < 0:
        raise ValueError(f"gripper geom {name!r} not in the scene; the expert knows robosuite's Panda hand")
    return g


def measure_gripper(m: mujoco.MjModel, d: mujoco.MjData, site: int) -> GripperGeometry:
    """Measure the hand at the configuration in `d` (fingers open, as after LIBERO's settling)."""
    R, p = d.site_xmat[site].reshape(3, 3), d.site_xpos[site]
    local = lambda g: (geom_vertices(m, d, g) - p) @ R  # noqa: E731  site-frame vertices
    pad1, pad2 = (local(_named_geom(m, f"gripper0_finger{i}_pad_collision")) for i in (1, 2))
    fin1, fin2 = (local(_named_geom(m, f"gripper0_finger{i}_collision")) for i in (1, 2))
    hand = local(_named_geom(m, "gripper0_hand_collision"))
    axis = pad2.mean(0) - pad1.mean(0)
    # The site's own axes: the finger axis and the approach (palm -> tips) are, for this hand, site x and z.
    ax = int(np.argmax(np.abs(axis)))
    finger_axis = np.eye(3)[ax] * np.sign(axis[ax])
    tips = np.concatenate([fin1, fin2])
    palm_to_tip = tips.mean(0) - hand.mean(0)
    az = int(np.argmax(np.abs(palm_to_tip)))
    approach = np.eye(3)[az] * np.sign(palm_to_tip[az])
    lat = np.cross(approach, finger_axis)
    s = lambda v: v @ finger_axis  # noqa: E731
    l = lambda v: v @ lat  # noqa: E731
    h = lambda v: -(v @ approach)  # noqa: E731
    half_open = 0.5 * (s(pad2).min() - s(pad1).max())
    return GripperGeometry(
        finger_axis=finger_axis, approach=approach, half_open=float(half_open),
        pad_half_width=float(0.5 * (np.ptp(l(pad1)) + np.ptp(l(pad2))) / 2),
        pad_lo=float(h(np.concatenate([pad1, pad2])).min()), pad_hi=float(h(np.concatenate([pad1, pad2])).max()),
        tip=float(h(tips).min()),
        finger_thick=float(max(s(pad1).max() - s(fin1).min(), s(fin2).max() - s(pad2).min())),
        finger_half_width=float(np.abs(l(tips)).max()),
        palm=float(h(hand).min()), hand_half_len=float(np.abs(s(hand)).max()),
        hand_half_width=float(np.abs(l(hand)).max()))


def subtree_geoms(m: mujoco.MjModel, body: int) -> list[int]:
    """Collision geoms of `body` and its descendants."""
    out = []
    for g in range(m.ngeom):
        if not (m.geom_contype[g] or m.geom_conaffinity[g]):
            continue
        b = int(m.geom_bodyid[g])
        while b not in (0, body):
            b = int(m.body_parentid[b])
        if b == body:
            out.append(g)
    return out


def box_points(m: mujoco.MjModel, d: mujoco.MjData, geoms: list[int], spacing: float = 0.004) -> np.ndarray:
    """World-frame points on the surfaces of the given geoms (boxes sampled on a grid, others by vertices)."""
    pts = []
    for g in geoms:
        R, c = d.geom_xmat[g].reshape(3, 3), d.geom_xpos[g]
        if m.geom_type[g] != BOX:
            pts.append(geom_vertices(m, d, g))
            continue
        e = m.geom_size[g]
        n = np.maximum(2, np.ceil(2 * e / spacing).astype(int) + 1)
        axes = [np.linspace(-e[i], e[i], n[i]) for i in range(3)]
        for k in range(3):  # the two faces normal to axis k
            i, j = [a for a in range(3) if a != k]
            u, v = np.meshgrid(axes[i], axes[j], indexing="ij")
            for sgn in (-1.0, 1.0):
                q = np.zeros((u.size, 3))
                q[:, i], q[:, j], q[:, k] = u.ravel(), v.ravel(), sgn * e[k]
                pts.append(q @ R.T + c)
    if not pts:
        raise ValueError("no collision geoms to sample")
    return np.concatenate(pts)


def voxel_downsample(p: np.ndarray, cell: float = 0.003) -> np.ndarray:
    _, idx = np.unique(np.floor(p / cell).astype(np.int64), axis=0, return_index=True)
    return p[np.sort(idx)]


@dataclass(frozen=True)
class Grasp:
    pos: np.ndarray     # [3] eef site position, in the frame of the points
    axis: np.ndarray    # [3] horizontal finger axis (sign irrelevant)
    width: float        # material between the pads
    cost: float


def grasp_candidates(points: np.ndarray, grip: GripperGeometry, centre_xy: np.ndarray, *, floor_z: float | None = None,
                     step: float = 0.005, angles: int = 12, max_keep: int = 16, slack: float = 0.02,
                     min_width: float = 0.004, max_width: float | None = None, min_span: float = 0.005,
                     raises: tuple[float, ...] = (0.0, 0.005, 0.01, 0.015, 0.02, 0.03)) -> list[Grasp]:
    """Top-down grasps on a point cloud whose z axis points up (world-aligned axes, any origin).

    For each (xy, angle) the lowest eef height at which the open fingers and the palm clear the points
    (and the fingertips clear `floor_z`, default the cloud's bottom, by 5 mm) is found, then that height
    raised by each of `raises`. A height is valid when the pads' band holds `min_width`..`max_width` of
    material spanning at least `min_span` vertically, and the closed fingers touch the object above the pads
    nowhere (a slanted wall that meets a finger's body above its pad makes the grip twist the object
    out; the short fingertip below the pads may touch). Cost: distance of the grasp's closing centre to
    `centre_xy`, its asymmetry and width, and the raise. The cheapest and up to `max_keep - 1` others (at
    least 2.5 cm or 25 degrees apart, within `slack` of the best) are returned, best first."""
    g = grip
    max_width = 2 * g.half_open - 0.008 if max_width is None else max_width
    floor = points[:, 2].min() if floor_z is None else floor_z
    lo, hi = points[:, :2].min(0), points[:, :2].max(0)
    xs = np.arange(lo[0], hi[0] + step / 2, step)
    ys = np.arange(lo[1], hi[1] + step / 2, step)
    cx, cy = (a.ravel() for a in np.meshgrid(xs, ys, indexing="ij"))
    found = []
    for phi in np.arange(angles) * np.pi / angles:
        a, b = np.array([np.cos(phi), np.sin(phi)]), np.array([-np.sin(phi), np.cos(phi)])
        # Points in hand coordinates (s along the fingers, l across), sorted by l: the points within a
        # lateral band of a cell are then one contiguous run, gathered as a padded [cells, M] block
        # instead of testing every (cell, point) pair (~10x less work than dense [cells, points]).
        order = np.argsort(points[:, :2] @ b)
        p_s, p_l, p_z = points[order, :2] @ a, points[order, :2] @ b, points[order, 2]
        c_s, c_l = cx * a[0] + cy * a[1], cx * b[0] + cy * b[1]

        def lane(half_width: float, cells: np.ndarray):
            i0 = np.searchsorted(p_l, c_l[cells] - half_width, side="right")
            i1 = np.searchsorted(p_l, c_l[cells] + half_width, side="left")
            width = max(1, int((i1 - i0).max()))
            idx = i0[:, None] + np.arange(width)
            valid = idx < i1[:, None]
            idx = np.minimum(idx, len(p_l) - 1)
            return p_s[idx] - c_s[cells, None], p_l[idx] - c_l[cells, None], p_z[idx], valid

        # The hand's footprint is wide: a dense float32 test is cheaper than gathering its lane.
        f32 = np.float32
        in_hand = (np.abs(p_s.astype(f32)[None] - c_s.astype(f32)[:, None]) < f32(g.hand_half_len)) & \
                  (np.abs(p_l.astype(f32)[None] - c_l.astype(f32)[:, None]) < f32(g.hand_half_width))
        top_hand = np.where(in_hand, p_z[None], -np.inf).max(1)
        s, l, z, v = lane(g.finger_half_width, np.arange(len(cx)))
        in_finger = v & (np.abs(s) > g.half_open) & (np.abs(s) < g.half_open + g.finger_thick)
        top_finger = np.where(in_finger, z, -np.inf).max(1)
        h0_all = np.maximum.reduce([top_hand - g.palm + 0.006, top_finger - g.tip + 0.004,
                                    np.full_like(top_hand, floor - g.tip + 0.005)])
        pad_lane = v & (np.abs(l) < g.pad_half_width) & (np.abs(s) < g.half_open)
        live = np.flatnonzero(pad_lane.any(1))   # cells with no material between the pads cannot grasp
        if live.size == 0:
            continue
        s, l, z, v, pad_lane, h0 = s[live], l[live], z[live], v[live], pad_lane[live], h0_all[live]
        finger_lane = v  # |l| < finger_half_width by construction of the lane
        for dh in raises:
            h = (h0 + dh)[:, None]
            band = pad_lane & (z >= h + g.pad_lo) & (z <= h + g.pad_hi)
            s_hi = np.where(band, s, -np.inf).max(1)
            s_lo = np.where(band, s, np.inf).min(1)
            z_span = np.where(band, z, -np.inf).max(1) - np.where(band, z, np.inf).min(1)
            width = s_hi - s_lo
            # Closed fingers: the pads at s_lo / s_hi, the finger bodies outward from them.
            column = finger_lane & (z > h + g.pad_hi) & (z < h + g.palm)
            beyond_hi = (s > s_hi[:, None] + 0.003) & (s < s_hi[:, None] + g.finger_thick)
            beyond_lo = (s < s_lo[:, None] - 0.003) & (s > s_lo[:, None] - g.finger_thick)
            bumps = (column & (beyond_hi | beyond_lo)).sum(1)
            ok = np.isfinite(width) & (width >= min_width) & (width <= max_width) & (z_span >= min_span) & (bumps == 0)
            for k in np.flatnonzero(ok):
                i = live[k]
                mid = 0.5 * (s_hi[k] + s_lo[k])
                centre = np.array([cx[i], cy[i]]) + a * mid
                # Off-centre grasps tilt the object when lifted, asymmetric ones push it while closing,
                # wide ones leave the pads little travel, raised ones hold less of it.
                cost = float(np.linalg.norm(centre - centre_xy) + 0.5 * abs(mid) + 0.15 * width[k] + 0.3 * dh)
                found.append(Grasp(np.array([cx[i], cy[i], h0[k] + dh]), np.array([a[0], a[1], 0.0]),
                                   float(width[k]), cost))
    found.sort(key=lambda c: c.cost)
    keep: list[Grasp] = []
    for c in found:
        if c.cost > found[0].cost + slack or len(keep) >= max_keep:
            break
        if all(np.linalg.norm(c.pos[:2] - k.pos[:2]) > 0.025 or abs(c.axis[:2] @ k.axis[:2]) < np.cos(np.radians(25))
               for k in keep):
            keep.append(c)
    return keep


def hand_lead(pos, axis, n, half_len: float, half_width: float):
    """How far the footprint of a top-down hand at grasp `pos` with horizontal finger axis `axis` reaches
    past the origin of the grasped body along the horizontal unit vector `n` (all in one frame, relative
    to the body's origin; leading axes broadcast). An item carried into a cavity under a roof can go no
    deeper than the roof's edge minus this: the hand must stay out from under the roof. Written with
    operators only, so numpy (plan time) and jax (run time) share it."""
    along = (axis[..., :2] * n[..., :2]).sum(-1)
    across = axis[..., 0] * n[..., 1] - axis[..., 1] * n[..., 0]   # (up x axis) . n
    return (pos[..., :2] * n[..., :2]).sum(-1) + half_len * abs(along) + half_width * abs(across)
