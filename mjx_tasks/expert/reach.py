"""How far the arm reaches with a top-down hand: plan-time measurement (numpy) and run-time queries (JAX).

The Panda's elbow stops just short of straight (joint 4's upper limit), past the elbow angle at which the
wrist is farthest from the shoulder. A target beyond that farthest reach drives the operational-space
controller through the maximum onto the joint limit, and from there it cannot pull the wrist back in: the
wrist's distance from the shoulder only shrinks by first growing, so the arm stays stretched and stalls
short of any nearer target (the carry of a bowl picked at the back of the table stops centimetres short
of the plate). The expert therefore keeps the wrist well inside that distance.

For a top-down hand the wrist centre (joint 6's anchor) lies `wrist_up` above the grip site and
`wrist_radius` from the vertical through it, on a circle whose point nearest the shoulder is the best the
arm can do; `wrist_distance` is the shoulder's distance to that point.
"""
from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import mujoco
import numpy as np

# Wrist distance kept below the elbow-limit distance by this much: the arm's own choice of wrist point on
# the circle, the servo's overshoot and a tilted hand each add up to about a centimetre.
REACH_MARGIN = 0.025


@dataclass(frozen=True)
class ArmReach:
    shoulder: np.ndarray    # [3] world: anchor of the arm's 2nd joint (the shoulder pitch)
    wrist_up: float         # wrist centre above the grip site, hand pointing down
    wrist_radius: float     # wrist centre's horizontal distance from the vertical through the grip site
    limit: float            # wrist distance from the shoulder with the elbow at its extension limit
    comfortable: float      # the most the expert plans for: limit - REACH_MARGIN


def _joint(m: mujoco.MjModel, name: str) -> int:
    j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
    if j < 0:
        raise ValueError(f"arm joint {name!r} not in the scene model")
    return j


def measure_reach(m: mujoco.MjModel, robot: dict, eef_site: int) -> ArmReach:
    """The arm at its init pose (hand pointing down) gives the wrist offset; the elbow (4th arm joint) at
    the end of its range nearer straight gives the limit distance."""
    arm = [_joint(m, n) for n in robot["arm_joints"]]
    if len(arm) != 7:
        raise ValueError("the reach model knows a 7-joint arm (the Panda)")
    shoulder_j, elbow_j, wrist_j = arm[1], arm[3], arm[5]
    d = mujoco.MjData(m)
    q0 = np.asarray(robot["init_qpos"], float)
    d.qpos[m.jnt_qposadr[arm]] = q0
    mujoco.mj_kinematics(m, d)
    # In the hand's own frame: the init pose tilts the hand a little off vertical, the expert holds it level.
    R = d.site_xmat[eef_site].reshape(3, 3)
    w = R.T @ (d.xanchor[wrist_j] - d.site_xpos[eef_site])
    approach = R.T @ np.array([0.0, 0.0, -1.0])        # site-frame axis pointing down at the init pose
    axis = np.eye(3)[int(np.argmax(np.abs(approach)))] * np.sign(approach[int(np.argmax(np.abs(approach)))])
    up = -float(w @ axis)
    shoulder = d.xanchor[shoulder_j].copy()

    def distance(q_elbow: float) -> float:
        d.qpos[m.jnt_qposadr[arm]] = q0
        d.qpos[m.jnt_qposadr[elbow_j]] = q_elbow
        mujoco.mj_kinematics(m, d)
        return float(np.linalg.norm(d.xanchor[wrist_j] - d.xanchor[shoulder_j]))

    lo, hi = m.jnt_range[elbow_j]
    q_straight = hi if abs(hi) < abs(lo) else lo    # the range end nearer a straight elbow (q = 0)
    limit = distance(q_straight)
    return ArmReach(shoulder=shoulder, wrist_up=up, wrist_radius=float(np.linalg.norm(w + up * axis)),
                    limit=limit, comfortable=limit - REACH_MARGIN)


def wrist_distance(shoulder: jnp.ndarray, wrist_up: float, wrist_radius: float, eef: jnp.ndarray) -> jnp.ndarray:
    """[..., 3] grip-site positions of a top-down hand -> [...] least shoulder-to-wrist distance."""
    rel = eef - shoulder
    rho = jnp.linalg.norm(rel[..., :2], axis=-1)
    return jnp.sqrt(jnp.maximum(rho - wrist_radius, 0.0) ** 2 + (rel[..., 2] + wrist_up) ** 2)
