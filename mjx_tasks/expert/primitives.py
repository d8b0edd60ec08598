"""The expert's manipulation primitives: per phase, a target pose, a gripper command and the conditions
to advance or restart. Pure JAX over one world (vmapped by mjx_tasks.expert.expert). PICK and INSERT are
here with what every primitive shares (tables, observation, command, path, grasp choice); PULL, PUSH,
TWIST and DOOR, on articulated objects, are in mjx_tasks.expert.joint_primitives.

Every primitive returns a `Cmd` for the world's current phase and the values it latches (`Latch`):
the grasp candidate chosen on entering the approach, the eef position on entering a grasp / release,
the held object's offset and the carry height on entering the lift; INSERT also latches the targets it
searches the scene's boxes for (`goal`: where the object goes in, where the push ends).

  PICK  0 approach (hover 5 cm above the grasp, gripper aligned)  1 descend  2 close  3 lift (to a carry
        height that clears every box along the way)  4 carry (coming down as the boxes it had to clear fall
        behind)  5 lower (until the object is 1 cm above the surface under the target, or stalls on it)
        6 release  7 retreat
        Of the grasp candidates, those that keep the wrist within the arm's comfortable reach (reach.py)
        at the grasp and at the place win.
  INSERT (into a cavity under a roof, e.g. a microwave) 0-3 as PICK, with the grasp whose hand trails the
        object furthest (`expert_geometry.hand_lead`)  4 carry (to the entry, in front of the opening)  5 lower (the
        object 2 cm over the cavity floor)  6 insert (horizontally, to the deepest point where the hand
        stays out from under the roof)  7 set down  8 release  9 rise  10 pre-push (closed fingers in front
        of the object, low)  11 push (along the opening direction, as deep as the hand clears the roof)
        12 back out
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mjx_tasks.expert import geom_jax as G
from mjx_tasks.expert import plan as P
from mjx_tasks.expert import reach as RM
from mjx_tasks.expert.geometry import GripperGeometry, hand_lead

PICK_PHASES = ("approach", "descend", "close", "lift", "carry", "lower", "release", "retreat")
PULL_PHASES = ("pre-grasp", "insert", "close", "pull", "release", "retreat")
PUSH_PHASES = ("pre-push", "push", "retreat")
TWIST_PHASES = ("approach", "descend", "close", "twist", "release", "retreat")
DOOR_PHASES = ("pre-push", "push", "retreat")
INSERT_PHASES = ("approach", "descend", "close", "lift", "carry", "lower", "insert", "set down", "release", "rise",
                 "pre-push", "push", "back out")
OPEN, CLOSE = -1.0, 1.0
HOVER = 0.05           # approach height above a grasp (m), and at least CLEAR above the object's top
CLEAR = 0.03
SWING_MARGIN = 0.03  # extra carry clearance for an object held off its centre (_carry_height)
HAND_CLEARANCE = 0.06  # half side of the square around the eef path that the palm must clear when carrying
CLOSE_STEPS, RELEASE_STEPS = 9, 6
PROBE_COST = 0.1       # per gripper probe point inside another box: a colliding grasp loses to any free one
REACH_COST = 10.0      # per metre the wrist would pass the comfortable reach (reach.py) at the grasp, its
                       # hover or the place: a 1 cm overreach outweighs the grasp search's own cost spread
TURN_IN_PLACE = 0.6    # rad: larger orientation errors are fixed before moving on
ALIGNED = 0.15         # rad: orientation error accepted at a waypoint (the OSC keeps ~0.1 rad in some poses)
PUSH_PITCH = np.radians(30.0)  # PUSH tilts the fingertips toward the drawer so they, not the palm, lead
EMPTY_GAP = 0.004      # finger qpos gap under which closed fingers hold no handle / knob fin
# INSERT: the object's bottom over the cavity floor while it goes in; the place search's depths along the
# opening (17: 1.4 cm apart across a microwave's region) and sideways offsets (a microwave's front panel
# juts out beside its opening: the hand, 21 cm wide, must pass beside it); how far the push may go and at
# what fraction of the object's height the fingertips push.
INSERT_CLEAR = 0.02
INSERT_DEPTHS, INSERT_SIDEWAYS = 17, (0.0, -0.02, 0.02, -0.04, 0.04)
PUSH_REACH, PUSH_HEIGHT, PUSH_SIDEWAYS = 0.25, 0.35, (0.0, -0.02, 0.02)
DOWN = jnp.array([0.0, 0.0, -1.0])
ROW_KEYS = ("kind", "check_atom", "check_jadr", "check_op", "check_thr", "prereq", "body", "excl", "cand_pos",
            "cand_axis", "cand_cost", "cand_ok", "bottom", "top", "radius", "target_type", "target_id", "target_top",
            "target_excl", "target_half", "jadr", "jsign", "jgoal", "point", "out_dir", "finger", "hinge_pos", "hinge_axis",
            "entry_dir", "hull")


class Tables(NamedTuple):
    arrays: dict
    eef_site: int
    grip: GripperGeometry
    site_finger: jax.Array
    site_approach: jax.Array
    probes: jax.Array      # [Q, 3] site-frame points on the fingers and the palm (collision probes)
    home: jax.Array        # [3, 3] eef rotation at the robot's init pose: of two equivalent gripper yaws
                           # the one nearer home keeps the wrist joint mid-range
    floor: float
    envelope: jax.Array    # [E, 3] site-frame points filling the hand's outline (INSERT's roof clearance)
    has_insert: bool       # some row is an INSERT: without one the (costly) primitive is left out of the graph
    reach: RM.ArmReach


def probe_points(g: GripperGeometry) -> np.ndarray:
    lat = np.cross(g.approach, g.finger_axis)
    pts = []
    # Each finger's pad face, mid-thickness and outer face: a thin wall between the rim and the finger
    # (a drawer's side, met at a slant) can cut the 2.7 cm thick finger clear of its mid line.
    for s in (-1.0, 1.0):
        for f in (0.0, 0.5, 1.0):
            for l in (-0.8, 0.0, 0.8):
                for h in (g.tip + 0.004, 0.5 * (g.tip + g.palm), g.palm - 0.004):
                    pts.append((s * (g.half_open + f * g.finger_thick), l * g.finger_half_width, h))
    for s in np.linspace(-0.95, 0.95, 21):  # 1 cm apart: a 6 mm drawer panel cannot slip between
        for l in (-0.9, 0.0, 0.9):
            # the palm at the grasp, the hand's top, and the corridor the hand lifts through
            for h in (g.palm + 0.004, g.palm + 0.04, g.palm + 0.09, g.palm + 0.14):
                pts.append((s * g.hand_half_len, l * g.hand_half_width, h))
    p = np.asarray(pts)
    return p[:, :1] * g.finger_axis + p[:, 1:2] * lat - p[:, 2:3] * g.approach


def hand_envelope(g: GripperGeometry) -> np.ndarray:
    """Site-frame points filling the hand from the palm to 10 cm above it (the Panda hand is 9 cm tall), the
    open fingers and the wrist above, at most 3 cm apart along the hand and 2 cm in height: unlike the
    probes, a 2 cm roof slab cannot pass between them (boxes count 3 mm grown)."""
    lat = np.cross(g.approach, g.finger_axis)
    pts = [(s, l, h) for s in np.linspace(-1.0, 1.0, 8) * g.hand_half_len
           for l in np.linspace(-1.0, 1.0, 3) * g.hand_half_width
           for h in np.linspace(g.palm, g.palm + 0.10, 6)]
    pts += [(sg * (g.half_open + 0.5 * g.finger_thick), l, h) for sg in (-1.0, 1.0)
            for l in (-g.finger_half_width, g.finger_half_width) for h in (g.tip, 0.5 * (g.tip + g.palm))]
    pts += [(s, l, g.palm + h) for s in (-0.04, 0.0, 0.04) for l in (-0.04, 0.04) for h in (0.13, 0.17)]
    p = np.asarray(pts)
    return p[:, :1] * g.finger_axis + p[:, 1:2] * lat - p[:, 2:3] * g.approach


def tables(plan: P.ExpertPlan, floor: float = 0.0) -> Tables:
    arr = {k: jnp.asarray(getattr(plan, k)) for k in ROW_KEYS + ("num_sub", "boxes", "box_size", "finger_qadr")}
    g = plan.grip
    return Tables(arr, plan.eef_site, g, jnp.asarray(g.finger_axis, jnp.float32),
                  jnp.asarray(g.approach, jnp.float32), jnp.asarray(probe_points(g), jnp.float32),
                  jnp.asarray(plan.home, jnp.float32), floor, jnp.asarray(hand_envelope(g), jnp.float32),
                  bool(np.any(plan.kind == P.INSERT)), plan.reach)


def row(tb: Tables, task: jax.Array, s) -> dict:
    return {k: tb.arrays[k][task, s] for k in ROW_KEYS}


class Obs(NamedTuple):
    xpos: jax.Array
    xmat: jax.Array
    site_xpos: jax.Array
    site_xmat: jax.Array
    qpos: jax.Array
    atoms: jax.Array
    eef: jax.Array        # grip site position
    R: jax.Array          # grip site rotation
    gap: jax.Array        # finger opening (qpos units)
    box_c: jax.Array
    box_R: jax.Array
    box_half: jax.Array   # world axis-aligned half extents


def observe(tb: Tables, ob: dict) -> Obs:
    site_xmat = ob["site_xmat"].reshape(-1, 3, 3)
    c, R, half = G.box_aabbs(ob["geom_xpos"], ob["geom_xmat"], tb.arrays["boxes"], tb.arrays["box_size"])
    q, fq = ob["qpos"], tb.arrays["finger_qadr"]
    return Obs(ob["xpos"], ob["xmat"].reshape(-1, 3, 3), ob["site_xpos"], site_xmat, q, ob["atoms"],
               ob["site_xpos"][tb.eef_site], site_xmat[tb.eef_site], q[fq[0]] - q[fq[1]], c, R, half)


class Latch(NamedTuple):
    cand: jax.Array
    anchor: jax.Array
    offset: jax.Array
    height: jax.Array
    rot: jax.Array
    goal: jax.Array | None = None   # None: the primitive keeps the state's (only INSERT latches one)


class Cmd(NamedTuple):
    pos: jax.Array
    rot: jax.Array
    grip: jax.Array
    vmax: jax.Array
    advance: jax.Array
    fail: jax.Array
    latch: Latch


def f32(x) -> jax.Array:
    return jnp.asarray(x, jnp.float32)


def by_phase(phase: jax.Array, options: list) -> jax.Array:
    """options[phase] (phase clipped to the list)."""
    idx = jnp.clip(phase, 0, len(options) - 1)
    return jnp.select([idx == i for i in range(len(options))], [jnp.asarray(o) for o in options])


def phase_cmd(phase, targets, rots, grips, vmaxes, advances, fails, latch) -> Cmd:
    return Cmd(by_phase(phase, targets), by_phase(phase, rots), f32(by_phase(phase, grips)),
               f32(by_phase(phase, vmaxes)), by_phase(phase, advances), by_phase(phase, fails), latch)


def path_target(eef: jax.Array, goal: jax.Array, rot_err: jax.Array, near: float = 0.02) -> jax.Array:
    """Waypoint toward `goal` that never moves down and sideways at once: rise first when below the goal,
    traverse at the higher of the two heights, descend only once above the goal; and while the gripper
    is still far from its orientation (a turn from horizontal to vertical), turn in place, rising a little."""
    far = jnp.linalg.norm(goal[:2] - eef[:2]) > near
    low = eef[2] < goal[2] - 0.02
    xy = jnp.where(far & low, eef[:2], goal[:2])
    z = jnp.where(far, jnp.maximum(eef[2], goal[2]), goal[2])
    turning = rot_err > TURN_IN_PLACE
    xy = jnp.where(turning, eef[:2], xy)
    z = jnp.where(turning, jnp.maximum(eef[2], z) + 0.005, z)
    return jnp.concatenate([xy, z[None]])


def idle(tb: Tables, ps, ob: Obs) -> Cmd:
    latch = Latch(ps.cand, ps.anchor, ps.offset, ps.height, ps.rot)
    f = jnp.zeros((), bool)
    return Cmd(ob.eef, ob.R, f32(OPEN), f32(0.0), f, f, latch)


def stalled(ps, ob: Obs) -> jax.Array:
    """The eef barely moved last step (pressing on something)."""
    return (ps.timer > 3) & (jnp.linalg.norm(ob.eef - ps.prev) < 0.0015)


def choose_grasp(tb: Tables, r: dict, ps, ob: Obs, xb: jax.Array, Rb: jax.Array, lead_dir: jax.Array | None = None
            ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Grasp candidates in the world: (positions [K, 3], finger axes [K, 3], best index) - best by the
    plan's cost, the yaw change from the current gripper, probe points of the open hand that would sit
    inside other boxes, how far the wrist would pass the arm's comfortable reach (`_overreach`), a penalty
    on the candidate that already failed, and with `lead_dir` how far the hand reaches past the object's
    origin that way (INSERT)."""
    cw = xb + r["cand_pos"] @ Rb.T
    ca = G.horizontal(r["cand_axis"] @ Rb.T)
    cur = tb.home @ tb.site_finger
    rots = jax.vmap(lambda a: G.grip_frame(a, DOWN, tb.home, tb.site_finger, tb.site_approach))(ca)
    probes = cw[:, None, :] + jnp.einsum("kij,qj->kqi", rots, tb.probes)
    K, Q = probes.shape[:2]
    hit = G.points_in_boxes(probes.reshape(-1, 3), ob.box_c, ob.box_R, tb.arrays["box_size"], r["excl"])
    pen = hit.reshape(K, Q).sum(1)
    cost = r["cand_cost"] + 0.03 * (1.0 - jnp.abs(ca @ cur)) + PROBE_COST * pen + jnp.where(r["cand_ok"], 0.0, 1e3)
    cost = cost + jnp.where((jnp.arange(K) == ps.cand) & (ps.tries > 0), 0.05, 0.0)
    cost = cost + REACH_COST * _overreach(tb, r, ob, cw, xb)
    if lead_dir is not None:
        cost = cost + P.LEAD_COST * hand_lead(cw - xb, ca, lead_dir, tb.grip.hand_half_len, tb.grip.hand_half_width)
    return cw, ca, jnp.argmin(cost).astype(jnp.int32)


def _overreach(tb: Tables, r: dict, ob: Obs, cw: jax.Array, xb: jax.Array) -> jax.Array:
    """[K] metres the wrist passes the comfortable reach at the worst of each grasp `cw` [K, 3], its hover
    and, for a PICK, the eef where the grasp puts the object's origin on the target point and above it
    (the place). Zero for grasps in easy reach: only candidates near the arm's limit are re-ranked."""
    rc = tb.reach
    up = jnp.array([0.0, 0.0, HOVER])
    place = _target_point(r, ob) + (cw - xb)
    pts = jnp.stack([cw, cw + up, place, place + up], 1)                                   # [K, 4, 3]
    d = RM.wrist_distance(jnp.asarray(rc.shoulder, jnp.float32), rc.wrist_up, rc.wrist_radius, pts)
    d = jnp.where((jnp.arange(4) < 2) | (r["kind"] == P.PICK), d, 0.0)
    return jnp.maximum(d.max(1) - rc.comfortable, 0.0)


def _surface(tb: Tables, ob: Obs, ignore: jax.Array, xy: jax.Array, radius, below=jnp.inf) -> jax.Array:
    return G.surface_height(ob.box_c, ob.box_half, ignore, xy, radius, f32(tb.floor), below)


def _target_point(r: dict, ob: Obs) -> jax.Array:
    return jnp.where(r["target_type"] == P.TARGET_SITE, ob.site_xpos[r["target_id"]], ob.xpos[r["target_id"]])


def _under_roof(r: dict, ob: Obs, target: jax.Array, ignore: jax.Array, n: int = 5) -> jax.Array:
    """The place point moved within the target region (its origin 1 cm inside) so that the item's footprint
    reaches least far under boxes above the region (the drawer above an open one: lowered there, the item
    lands on it); the nearest such point, so a region with nothing above keeps its centre."""
    g = jnp.linspace(-1.0, 1.0, n)
    grid = jnp.stack(jnp.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    off = grid * jnp.maximum(r["target_half"][:2] - 0.01, 0.0)
    xy = target[:2] + off
    top = target[2] + r["target_top"]
    bottom = ob.box_c[:, 2] - ob.box_half[:, 2]
    roof = (bottom > top - 0.005) & (bottom < top + 0.3) & ~ignore
    reach = ob.box_half[None, :, :2] + r["radius"] - jnp.abs(ob.box_c[None, :, :2] - xy[:, None, :])
    under = jnp.where(roof[None], jnp.maximum(reach.min(-1), 0.0), 0.0).max(1)
    best = jnp.argmin(under + 0.1 * jnp.linalg.norm(off, axis=1))
    return jnp.concatenate([xy[best], target[2:]])


def _hover(tb: Tables, grasp: jax.Array, top: jax.Array) -> jax.Array:
    """Above the grasp by HOVER, fingertips CLEAR above the object's top (low: a far reach stays feasible)."""
    z = jnp.maximum(grasp[2] + HOVER, top + CLEAR - tb.grip.tip)
    return jnp.concatenate([grasp[:2], z[None]])


class _Grasp(NamedTuple):
    """What PICK and INSERT share: the object's pose, the chosen grasp and the latches of phases 0-3."""
    xi: jax.Array
    cand: jax.Array
    gpos: jax.Array
    Rg: jax.Array
    hover: jax.Array
    held: jax.Array     # eef rotation latched when closing: the carry keeps it
    offset: jax.Array
    rot_err: jax.Array
    slip: jax.Array


def _grasp(tb: Tables, r: dict, ps, ob: Obs, lead_dir: jax.Array | None = None) -> _Grasp:
    phase, entry = ps.phase, ps.timer == 0
    xi, Ri = ob.xpos[r["body"]], ob.xmat[r["body"]]
    cw, ca, best = choose_grasp(tb, r, ps, ob, xi, Ri, lead_dir)
    cand = jnp.where((phase == 0) & entry, best, ps.cand)
    gpos, gaxis = cw[cand], ca[cand]
    Rg = G.grip_frame(gaxis, DOWN, tb.home, tb.site_finger, tb.site_approach)
    offset = jnp.where(entry & ((phase == 3) | (phase == 4)), xi - ob.eef, ps.offset)
    # A rim-held bowl swings about the grasp: its distance to the hand, not its offset, tells a drop.
    slip = jnp.abs(jnp.linalg.norm(xi - ob.eef) - jnp.linalg.norm(offset))
    return _Grasp(xi, cand, gpos, Rg, _hover(tb, gpos, xi[2] + r["top"]), jnp.where(entry & (phase == 2), Rg, ps.rot),
                  offset, G.rotation_error(Rg, ob.R), slip)


def _carry_height(tb: Tables, r: dict, ob: Obs, gr: _Grasp, goal_xy: jax.Array, rise: float | None = 0.04
                  ) -> jax.Array:
    """The object's bottom 4 cm above every box along the straight path from where it is to `goal_xy`, the
    palm 2 cm above every box within the hand's reach of the eef's path, and (`rise`) the eef at least that
    much above where it is."""
    g, ignore, xi, offset = tb.grip, r["excl"], gr.xi, gr.offset
    s = jnp.linspace(0.0, 1.0, 12)[:, None]
    path = xi[:2] * (1 - s) + goal_xy * s
    above_bottom = ob.eef[2] - (xi[2] + r["bottom"])
    # An object pinched off its centre (a bowl by its rim) swings about the fingers once lifted, its far
    # bottom edge as low as its distance from the grasp allows (libero_goal task 3: a rim-held bowl hung
    # 3.5 cm below the plan and dragged the open drawer shut on the way to it). Up to SWING_MARGIN more
    # clearance: the full bound (6 cm for a bowl) made the spatial tasks' carries worse.
    lever = jnp.linalg.norm(offset[:2])
    hang = jnp.sqrt((lever + r["radius"]) ** 2 + above_bottom ** 2)
    above_bottom = jnp.where(lever > 0.5 * r["radius"],
                             jnp.clip(hang, above_bottom, above_bottom + SWING_MARGIN), above_bottom)
    surf = jax.vmap(lambda p: _surface(tb, ob, ignore, p, r["radius"] + 0.02))(path).max()
    surf_hand = jax.vmap(lambda p: _surface(tb, ob, ignore, p - offset[:2], HAND_CLEARANCE))(path).max()
    clear = jnp.maximum(surf + 0.04 + above_bottom, surf_hand + 0.02 - g.palm)
    return clear if rise is None else jnp.maximum(clear, ob.eef[2] + rise)


def _grasp_phases(ps, ob: Obs, gr: _Grasp, anchor: jax.Array, height: jax.Array) -> tuple[list, ...]:
    """Phases 0-3 (approach, descend, close, lift): targets, rotations, grips, speeds, advance, fail."""
    t = ps.timer
    near = lambda p, tol: jnp.linalg.norm(ob.eef - p) < tol  # noqa: E731
    aligned = gr.rot_err < ALIGNED
    f = jnp.zeros((), bool)
    adv = [(near(gr.hover, 0.012) & aligned & (t >= 2)) | (t >= 80),
           near(gr.gpos, 0.006) | (stalled(ps, ob) & (t > 4)) | (t >= 40),
           t >= CLOSE_STEPS,
           (ob.eef[2] >= height - 0.01) | (t >= 40)]
    # The finger gap cannot tell a thin rim (3-5 mm) from nothing (closing fingers creep toward 0): the
    # object not following the hand is the test.
    blocked = (t >= 10) & (ob.eef[2] < anchor[2] + 0.02)   # something above stops the lift
    fails = [f, f, f, ((t > 2) & (gr.slip > 0.03)) | blocked]
    targets = [path_target(ob.eef, gr.hover, gr.rot_err), gr.gpos, anchor,
               jnp.concatenate([anchor[:2], height[None]])]
    return targets, [gr.Rg] * 3 + [gr.held], [OPEN, OPEN, CLOSE, CLOSE], [0.05, 0.025, 0.02, 0.03], adv, fails


def pick(tb: Tables, r: dict, ps, ob: Obs, holds: jax.Array) -> Cmd:
    phase, t = ps.phase, ps.timer
    entry = t == 0
    gr = _grasp(tb, r, ps, ob)
    anchor = jnp.where(entry & ((phase == 2) | (phase == 3) | (phase == 6)), ob.eef, ps.anchor)
    target = _under_roof(r, ob, _target_point(r, ob), r["excl"])
    height = jnp.where(entry & (phase == 3), _carry_height(tb, r, ob, gr, target[:2]), ps.height)
    place_xy = target[:2] - gr.offset[:2]
    held_above_bottom = -gr.offset[2] - r["bottom"]
    # Surfaces above the target region's top (a roof, the drawer above an open one) do not count.
    place_z = _surface(tb, ob, r["excl"], target[:2], 0.8 * r["radius"], target[2] + r["target_top"]) + 0.012 \
        + held_above_bottom
    place = jnp.concatenate([place_xy, place_z[None]])
    # The carry clears only the boxes still ahead: past an obstacle beside the start (a cabinet next to the
    # bowl) the hand comes down on its way instead of arriving high over a far target, where a raised hand
    # means a stretched arm (reach.py) that drifts off the place as it lowers.
    ahead = _carry_height(tb, r, ob, gr, target[:2], rise=None)
    carry = jnp.concatenate([place_xy, jnp.minimum(height, ahead)[None]])
    near = lambda p, tol: jnp.linalg.norm(ob.eef - p) < tol  # noqa: E731
    targets, rots, grips, vmax, adv, fails = _grasp_phases(ps, ob, gr, anchor, height)
    adv += [((jnp.linalg.norm(ob.eef[:2] - place_xy) < 0.008) & (t >= 2)) | (t >= 100),
            (ob.eef[2] <= place_z + 0.004) | (stalled(ps, ob) & (t > 3)) | (t >= 50),
            t >= RELEASE_STEPS,
            near(anchor + jnp.array([0.0, 0.0, 0.10]), 0.02) | (t >= 25)]
    f = jnp.zeros((), bool)
    fails += [gr.slip > 0.04, gr.slip > 0.04, f, f]
    targets += [carry, place, anchor, anchor + jnp.array([0.0, 0.0, 0.10])]
    grips += [CLOSE, CLOSE, OPEN, OPEN]
    lower_speed = jnp.where(ob.eef[2] - place_z > 0.05, 0.05, 0.02)
    vmax += [0.04, lower_speed, 0.02, 0.04]
    return phase_cmd(phase, targets, rots + [gr.held] * 4, grips, vmax, adv, fails,
                Latch(gr.cand, anchor, gr.offset, height, gr.held))


def _in_boxes(tb: Tables, r: dict, ob: Obs, pts: jax.Array) -> jax.Array:
    """[..., P] points -> [...] bool: some point inside a box other than the object's own."""
    hit = G.points_in_boxes(pts.reshape(-1, 3), ob.box_c, ob.box_R, tb.arrays["box_size"], r["excl"])
    return hit.reshape(pts.shape[:-1]).any(-1)


def _cavity_place(tb: Tables, r: dict, ob: Obs, n: jax.Array, gr: _Grasp, z_eef: jax.Array) -> jax.Array:
    """Where INSERT puts the object's origin (xy): the deepest point along `n` through the target region
    (depths from the region's far end back to beyond its near one, a little sideways too) at which the
    hand (its held rotation, the eef `gr.offset` from the origin at height `z_eef`) and the object's
    outline (`hull`, at its current rotation) are inside no box: the hand stays out from under the roof,
    the object clear of the walls. None free: the shallowest."""
    t = _target_point(r, ob)
    lat = jnp.array([-n[1], n[0], 0.0])
    half_n, half_l = jnp.abs(n) @ r["target_half"], jnp.abs(lat) @ r["target_half"]
    depth = jnp.linspace(-half_n - r["radius"], half_n - 0.01, INSERT_DEPTHS)
    side = jnp.clip(jnp.asarray(INSERT_SIDEWAYS), -half_l, half_l)
    origin = t[:2] + depth[:, None, None] * n[:2] + side[None, :, None] * lat[:2]        # [D, W, 2]
    z = jnp.broadcast_to(z_eef, origin.shape[:2])[..., None]
    eef = jnp.concatenate([origin - gr.offset[:2], z], -1)
    hand = eef[..., None, :] + tb.envelope @ gr.held.T                                    # [D, W, E, 3]
    outline = jnp.concatenate([origin, z + gr.offset[2]], -1)[..., None, :] + r["hull"] @ ob.xmat[r["body"]].T
    hit = _in_boxes(tb, r, ob, hand) | _in_boxes(tb, r, ob, outline)
    score = jnp.where(hit, -jnp.inf, depth[:, None] - 0.1 * jnp.abs(side)[None, :])   # sideways: a tie-break
    best = jnp.argmax(score.reshape(-1))
    return jnp.where(jnp.isfinite(score.reshape(-1)[best]), origin.reshape(-1, 2)[best], origin[0, 0])


def _push_end(tb: Tables, r: dict, ob: Obs, n: jax.Array, Rp: jax.Array, pre: jax.Array) -> jax.Array:
    """The end of INSERT's push: from `pre` (in front of the object) along `n`, on that line or one
    PUSH_SIDEWAYS beside it, as deep as the hand (rotation `Rp`) stays clear of every box; of the lines the
    one that goes deepest."""
    lat = jnp.array([-n[1], n[0], 0.0])
    n3 = jnp.concatenate([n[:2], jnp.zeros(1)])
    lines = pre + jnp.asarray(PUSH_SIDEWAYS)[:, None] * lat                                          # [L, 3]
    pts = lines[:, None, :] + jnp.linspace(0.0, PUSH_REACH, 26)[None, :, None] * n3                 # [L, 26, 3]
    free = jnp.cumprod(~_in_boxes(tb, r, ob, pts[..., None, :] + tb.envelope @ Rp.T), axis=1).astype(bool)
    reach = free.sum(1)
    best = jnp.argmax(reach)
    return pts[best, jnp.maximum(reach[best] - 1, 0)]


def insert(tb: Tables, r: dict, ps, ob: Obs, holds: jax.Array) -> Cmd:
    g = tb.grip
    phase, t = ps.phase, ps.timer
    entry = t == 0
    n = G.horizontal(ob.site_xmat[r["target_id"]] @ r["entry_dir"])
    n3 = jnp.concatenate([n[:2], jnp.zeros(1)])
    gr = _grasp(tb, r, ps, ob, n)
    xi = gr.xi
    anchor = jnp.where(entry & ((phase == 2) | (phase == 3) | (phase == 8) | (phase == 12)), ob.eef, ps.anchor)
    held_above_bottom = -gr.offset[2] - r["bottom"]
    target = _target_point(r, ob)
    floor = _surface(tb, ob, r["excl"], target[:2], 0.8 * r["radius"], target[2] + r["target_top"])
    z_in = floor + INSERT_CLEAR + held_above_bottom
    # The two box searches run once, on entering the carry (the place) and the pre-push (the push's end),
    # and are latched in `goal`: lax.cond skips them on the other steps (in an unbatched jit; vmapped, both
    # branches run).
    lat = jnp.array([-n[1], n[0], 0.0])
    Rp = G.grip_frame(lat, DOWN, tb.home, tb.site_finger, tb.site_approach)
    z_push = xi[2] + r["bottom"] + PUSH_HEIGHT * (r["top"] - r["bottom"]) - g.tip
    # In front of the object, on the line the hand let go on (the release point, `anchor`), fingertips low.
    ahead = (xi - anchor) @ n3 - r["radius"] - g.finger_half_width - 0.015
    pre = jnp.concatenate([anchor[:2] + ahead * n[:2], z_push[None]])
    goal = jax.lax.cond(entry & (phase == 4),
                        lambda: jnp.concatenate([_cavity_place(tb, r, ob, n, gr, z_in), jnp.zeros(1)]),
                        lambda: ps.goal)
    goal = jax.lax.cond(entry & (phase == 10), lambda: _push_end(tb, r, ob, n, Rp, pre), lambda: goal)
    # The pre-push on the line of the latched end (it may lie beside the release point).
    pre = jnp.where(phase >= 10, goal + ((pre - goal) @ n3) * n3, pre)
    origin = goal[:2]
    # The entry: the object's far side behind its near side at the place, so it comes down in the open. The
    # carry height (latched on lifting, before the place is known) clears boxes up to the region's front.
    start = origin - (2.0 * r["radius"] + 0.02) * n[:2]
    front = target[:2] - ((jnp.abs(n) @ r["target_half"]) + 2.0 * r["radius"] + 0.02) * n[:2]
    height = jnp.where(entry & (phase == 3), _carry_height(tb, r, ob, gr, front), ps.height)
    place_xy, start_xy = origin - gr.offset[:2], start - gr.offset[:2]
    place_z = floor + 0.012 + held_above_bottom
    # Back out, rising above the fixture (its top over the region): the next sub-goal (closing the door)
    # starts from a pose that clears it.
    top = _surface(tb, ob, r["excl"], target[:2], 0.8 * r["radius"])
    back = jnp.concatenate([anchor[:2] - 0.06 * n[:2], jnp.maximum(anchor[2] + 0.04, top + 0.04)[None]])
    rise = anchor + jnp.array([0.0, 0.0, 0.10])
    near = lambda p, tol: jnp.linalg.norm(ob.eef - p) < tol  # noqa: E731
    at_xy = lambda p: (jnp.linalg.norm(ob.eef[:2] - p) < 0.008) & (t >= 2)  # noqa: E731
    push_err = G.rotation_error(Rp, ob.R)
    targets, rots, grips, vmax, adv, fails = _grasp_phases(ps, ob, gr, anchor, height)
    adv += [at_xy(start_xy) | (t >= 100),
            (ob.eef[2] <= z_in + 0.004) | (stalled(ps, ob) & (t > 3)) | (t >= 50),
            at_xy(place_xy) | (stalled(ps, ob) & (t > 3)) | (t >= 80),
            (ob.eef[2] <= place_z + 0.004) | (stalled(ps, ob) & (t > 3)) | (t >= 30),
            t >= RELEASE_STEPS,
            near(rise, 0.02) | (t >= 25),
            (near(pre, 0.012) & (push_err < ALIGNED) & (t >= 2)) | (t >= 100),
            near(goal, 0.008) | (stalled(ps, ob) & (t > 5)) | (t >= 80),
            near(back, 0.02) | (t >= 25)]
    f = jnp.zeros((), bool)
    fails += [gr.slip > 0.04] * 4 + [f] * 5
    targets += [jnp.concatenate([start_xy, height[None]]), jnp.concatenate([start_xy, z_in[None]]),
                jnp.concatenate([place_xy, z_in[None]]), jnp.concatenate([place_xy, place_z[None]]), anchor, rise,
                path_target(ob.eef, pre, push_err), goal, back]
    rots += [gr.held] * 6 + [Rp] * 3
    grips += [CLOSE] * 4 + [OPEN] * 2 + [CLOSE] * 3
    lower_speed = jnp.where(ob.eef[2] - z_in > 0.05, 0.05, 0.02)
    vmax += [0.04, lower_speed, 0.02, 0.02, 0.02, 0.04, 0.05, 0.02, 0.04]
    return phase_cmd(phase, targets, rots, grips, vmax, adv, fails,
                Latch(gr.cand, anchor, gr.offset, height, gr.held, goal))
