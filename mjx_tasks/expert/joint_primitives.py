"""The expert's primitives on articulated objects: PULL (a drawer's handle), PUSH (a drawer shut), TWIST (a
knob about its joint), DOOR (a door pushed about its hinge). Pure JAX over one world, as the grasp-based
primitives of mjx_tasks.expert.primitives (phases there, with PICK and INSERT); each ends when its joint
reaches the atom's goal (`joint_reached`) or the goal holds.

  PULL  0 pre-grasp (6 cm in front of the handle, gripper horizontal)  1 insert  2 close  3 pull
        (a carrot 5 cm ahead of the moving handle)  4 release  5 retreat
  PUSH  0 pre-push (closed fingers 10 cm in front of the handle, pointing down and 30 degrees toward the
        drawer so the fingertips lead the palm)  1 push  2 retreat
  TWIST 0 approach  1 descend  2 close (on the knob's fin)  3 twist (about the joint axis)  4 release  5 retreat
  DOOR  0 pre-push (beside the door face that must advance)  1 push (a carrot 0.3 rad ahead along the
        door's arc)  2 retreat
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mjx_tasks.expert import geom_jax as G
from mjx_tasks.expert.primitives import (ALIGNED, CLOSE, CLOSE_STEPS, DOWN, EMPTY_GAP, HOVER, OPEN, PUSH_PITCH,
                                        RELEASE_STEPS, Cmd, Latch, Obs, Tables, choose_grasp, path_target,
                                        phase_cmd, stalled)


def joint_reached(r: dict, ob: Obs) -> jax.Array:
    """The atom's joint is at or past its goal, in the direction it moves."""
    return r["jsign"] * (ob.qpos[r["jadr"]] - r["jgoal"]) >= 0.0


def pull(tb: Tables, r: dict, ps, ob: Obs, holds: jax.Array) -> Cmd:
    phase, t = ps.phase, ps.timer
    entry = t == 0
    xb, Rb = ob.xpos[r["body"]], ob.xmat[r["body"]]
    handle, out = xb + Rb @ r["point"], Rb @ r["out_dir"]
    Rg = G.grip_frame(Rb @ r["finger"], -out, tb.home, tb.site_finger, tb.site_approach)
    anchor = jnp.where(entry & ((phase == 2) | (phase == 4)), ob.eef, ps.anchor)
    pre, grasp = handle + 0.06 * out, handle + 0.004 * out
    back = anchor + 0.08 * out + jnp.array([0.0, 0.0, 0.04])
    near = lambda p, tol: jnp.linalg.norm(ob.eef - p) < tol  # noqa: E731
    rot_err = G.rotation_error(Rg, ob.R)
    aligned = rot_err < ALIGNED
    done = joint_reached(r, ob) | holds
    f = jnp.zeros((), bool)
    adv = [(near(pre, 0.015) & aligned & (t >= 2)) | (t >= 100),
           near(grasp, 0.006) | (stalled(ps, ob) & near(grasp, 0.03) & (t > 4)) | (t >= 40),
           t >= CLOSE_STEPS, done | (t >= 60), t >= RELEASE_STEPS, near(back, 0.02) | (t >= 25)]
    fails = [f, f, f, (jnp.linalg.norm(ob.eef - handle) > 0.04) | (ob.gap < EMPTY_GAP), f, f]
    targets = [path_target(ob.eef, pre, rot_err), grasp, anchor, handle + 0.05 * out, anchor, back]
    grips = [OPEN, OPEN, CLOSE, CLOSE, OPEN, OPEN]
    vmax = [0.05, 0.03, 0.02, 0.03, 0.02, 0.04]
    return phase_cmd(phase, targets, [Rg] * 6, grips, vmax, adv, fails, Latch(ps.cand, anchor, ps.offset, ps.height, ps.rot))


def push(tb: Tables, r: dict, ps, ob: Obs, holds: jax.Array) -> Cmd:
    phase, t = ps.phase, ps.timer
    entry = t == 0
    xb, Rb = ob.xpos[r["body"]], ob.xmat[r["body"]]
    handle, out = xb + Rb @ r["point"], Rb @ r["out_dir"]
    approach = G.normalize(np.cos(PUSH_PITCH) * DOWN - np.sin(PUSH_PITCH) * G.horizontal(out))
    Rg = G.grip_frame(G.horizontal(jnp.cross(G.UP, out)), approach, tb.home, tb.site_finger, tb.site_approach)
    anchor = jnp.where(entry & (phase == 2), ob.eef, ps.anchor)
    pre = handle + 0.10 * out
    near = lambda p, tol: jnp.linalg.norm(ob.eef - p) < tol  # noqa: E731
    rot_err = G.rotation_error(Rg, ob.R)
    aligned = rot_err < ALIGNED
    f = jnp.zeros((), bool)
    adv = [(near(pre, 0.015) & aligned & (t >= 2)) | (t >= 100), joint_reached(r, ob) | holds | (t >= 60),
           near(anchor + 0.10 * out, 0.02) | (t >= 25)]
    targets = [path_target(ob.eef, pre, rot_err), handle - 0.04 * out, anchor + 0.10 * out]
    return phase_cmd(phase, targets, [Rg] * 3, [CLOSE] * 3, [0.05, 0.03, 0.04], adv, [f, f, f],
                Latch(ps.cand, anchor, ps.offset, ps.height, ps.rot))


def twist(tb: Tables, r: dict, ps, ob: Obs, holds: jax.Array) -> Cmd:
    phase, t = ps.phase, ps.timer
    entry = t == 0
    xb, Rb = ob.xpos[r["body"]], ob.xmat[r["body"]]
    cw, ca, best = choose_grasp(tb, r, ps, ob, xb, Rb)
    cand = jnp.where((phase == 0) & entry, best, ps.cand)
    gpos = cw[cand]
    Rg = G.grip_frame(ca[cand], DOWN, tb.home, tb.site_finger, tb.site_approach)
    hover = gpos + jnp.array([0.0, 0.0, HOVER])
    anchor = jnp.where(entry & ((phase == 2) | (phase == 4)), ob.eef, ps.anchor)
    axis = Rb @ r["hinge_axis"]
    turn = G.rotation(axis, r["jsign"] * 0.3) @ ob.R
    held = jnp.where(entry & (phase == 4), ob.R, ps.rot)
    near = lambda p, tol: jnp.linalg.norm(ob.eef - p) < tol  # noqa: E731
    rot_err = G.rotation_error(Rg, ob.R)
    aligned = rot_err < ALIGNED
    f = jnp.zeros((), bool)
    # Twist on past the atom's threshold (within 0.2 rad of the goal, 0.15 past it): a knob released just
    # over the threshold is nudged back under it by the opening fingers.
    done = joint_reached(r, ob) | (holds & (r["jsign"] * (ob.qpos[r["jadr"]] - r["jgoal"]) >= -0.2))
    adv = [(near(hover, 0.012) & aligned & (t >= 2)) | (t >= 80),
           near(gpos, 0.006) | (stalled(ps, ob) & (t > 4)) | (t >= 40),
           t >= CLOSE_STEPS, done, t >= RELEASE_STEPS, near(anchor + jnp.array([0.0, 0.0, 0.08]), 0.02) | (t >= 25)]
    fails = [f, f, f, (t >= 40) | ((t >= 2) & (ob.gap < EMPTY_GAP)), f, f]
    targets = [path_target(ob.eef, hover, rot_err), gpos, anchor, anchor, anchor, anchor + jnp.array([0.0, 0.0, 0.08])]
    # Release and retreat command no rotation (the current one): the wrist lags the twist, and turning
    # back to a latched orientation with the fin still between the fingers turns the knob back.
    rots = [Rg, Rg, Rg, turn, ob.R, ob.R]
    grips = [OPEN, OPEN, CLOSE, CLOSE, OPEN, OPEN]
    vmax = [0.05, 0.025, 0.02, 0.02, 0.02, 0.04]
    return phase_cmd(phase, targets, rots, grips, vmax, adv, fails, Latch(cand, anchor, ps.offset, ps.height, held))


def door(tb: Tables, r: dict, ps, ob: Obs, holds: jax.Array) -> Cmd:
    g = tb.grip
    phase, t = ps.phase, ps.timer
    entry = t == 0
    xb, Rb = ob.xpos[r["body"]], ob.xmat[r["body"]]
    p, hinge, axis = xb + Rb @ r["point"], xb + Rb @ r["hinge_pos"], Rb @ r["hinge_axis"]
    normal = lambda x: G.horizontal(r["jsign"] * jnp.cross(axis, x - hinge))  # noqa: E731
    n = normal(p)
    ahead = hinge + G.rotation(axis, r["jsign"] * 0.3) @ (p - hinge)
    na = normal(ahead)
    low = jnp.array([0.0, 0.0, -0.03])
    rot_for = lambda nn: G.grip_frame(G.horizontal(jnp.cross(G.UP, nn)), DOWN, tb.home, tb.site_finger,  # noqa: E731
                                      tb.site_approach)
    anchor = jnp.where(entry & (phase == 2), ob.eef, ps.anchor)
    pre = p - (0.06 + g.hand_half_width) * n + low
    near = lambda q, tol: jnp.linalg.norm(ob.eef - q) < tol  # noqa: E731
    rot_err = G.rotation_error(rot_for(n), ob.R)
    aligned = rot_err < ALIGNED
    f = jnp.zeros((), bool)
    back = anchor - 0.08 * n + jnp.array([0.0, 0.0, 0.03])
    adv = [(near(pre, 0.015) & aligned & (t >= 2)) | (t >= 100), (holds & (t >= 2)) | (t >= 100),
           near(back, 0.02) | (t >= 25)]
    targets = [path_target(ob.eef, pre, rot_err), ahead - (g.hand_half_width - 0.005) * na + low, back]
    return phase_cmd(phase, targets, [rot_for(n), rot_for(na), rot_for(n)], [CLOSE] * 3, [0.05, 0.03, 0.04], adv, [f, f, f],
                Latch(ps.cand, anchor, ps.offset, ps.height, ps.rot))
