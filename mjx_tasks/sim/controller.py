"""robosuite's OSC_POSE controller and Panda gripper, in JAX, with robosuite 1.4's exact semantics.

Per 20 Hz control step (25 physics substeps of 2 ms):
- on the first substep the goal is set from the action: position goal = eef pos + 0.05 * clip(a[:3]);
  orientation goal = R(0.5 * clip(a[3:6])) @ eef rot, *kept from the previous step when all three
  rotation deltas are exactly zero* (robosuite skips the update then);
- on every substep, from the state of that substep: wrench = Lambda_pos (kp e_pos - kd v) and
  Lambda_ori (kp e_ori - kd w) (uncoupled), tau = J^T wrench + qfrc_bias + nullspace torques that pull
  the joints toward `nullspace_target` (kp 10, critically damped), clipped to the torque limits;
- the gripper's "current action" moves by 0.01 * sign(a[6]) per substep (fingers opposite), and the
  fingers' position actuators get ctrl = mid + half_range * current.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mjx_tasks.sim import arm as arm_lib


@dataclass(frozen=True, eq=False)
class OSCParams:
    arm: arm_lib.ArmModel          # arm joints first, then the two finger joints
    n_arm: int
    kp: np.ndarray                 # [6]
    kd: np.ndarray                 # [6]
    out_scale: np.ndarray          # [6] |output_max - output_min| / 2 for inputs in [-1, 1]
    out_offset: np.ndarray         # [6]
    torque_low: np.ndarray         # [n_arm]
    torque_high: np.ndarray
    nullspace_kp: float
    gripper_speed: float
    gripper_mid: np.ndarray        # [2] ctrl-range midpoints of the finger actuators
    gripper_half: np.ndarray       # [2]

    @classmethod
    def from_spec(cls, arm: arm_lib.ArmModel, spec: dict, gripper_ctrlrange: np.ndarray) -> "OSCParams":
        out_max, out_min = np.asarray(spec["output_max"]), np.asarray(spec["output_min"])
        return cls(
            arm=arm, n_arm=len(spec["arm_joints"]),
            kp=np.asarray(spec["kp"]), kd=np.asarray(spec["kd"]),
            out_scale=np.abs(out_max - out_min) / 2.0, out_offset=(out_max + out_min) / 2.0,
            torque_low=np.asarray(spec["torque_low"]), torque_high=np.asarray(spec["torque_high"]),
            nullspace_kp=float(spec["nullspace_kp"]), gripper_speed=float(spec["gripper_speed"]),
            gripper_mid=gripper_ctrlrange.mean(axis=1), gripper_half=0.5 * (gripper_ctrlrange[:, 1] - gripper_ctrlrange[:, 0]),
        )


class OSCState(NamedTuple):
    goal_pos: jax.Array    # [3]
    goal_rot: jax.Array    # [3, 3]
    gripper: jax.Array     # [2] robosuite's gripper.current_action


def initial_state(p: OSCParams, q_robot: jax.Array) -> OSCState:
    """Goal = the current end-effector pose (robosuite's reset_goal); gripper action 0."""
    pos, rot, _, _ = arm_lib.site_frame(p.arm, q_robot)
    return OSCState(pos, rot, jnp.zeros(2, q_robot.dtype))


def axis_angle_matrix(v: jax.Array) -> jax.Array:
    """robosuite's quat2mat(axisangle2quat(v)): identity when |v| is (numerically) zero."""
    angle = jnp.linalg.norm(v)
    small = angle < 1e-8
    axis = v / jnp.where(small, 1.0, angle)
    k = jnp.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    r = jnp.eye(3) + jnp.sin(angle) * k + (1.0 - jnp.cos(angle)) * (k @ k)
    return jnp.where(small, jnp.eye(3), r)


def set_goal(p: OSCParams, s: OSCState, q_robot: jax.Array, action: jax.Array) -> OSCState:
    pos, rot, _, _ = arm_lib.site_frame(p.arm, q_robot)
    delta = jnp.clip(action[:6], -1.0, 1.0) * p.out_scale + p.out_offset
    rotate = jnp.any(delta[3:] != 0.0)
    goal_rot = jnp.where(rotate, axis_angle_matrix(delta[3:]) @ rot, s.goal_rot)
    return s._replace(goal_pos=pos + delta[:3], goal_rot=goal_rot)


def orientation_error(desired: jax.Array, current: jax.Array) -> jax.Array:
    return 0.5 * jnp.sum(jnp.cross(current.T, desired.T), axis=0)


def spd_inverse(a: jax.Array, floor: float = 1e-12) -> jax.Array:
    """Inverse of a small symmetric positive-definite matrix by an unrolled Cholesky factorisation.

    Elementwise ops only, so under vmap XLA fuses the whole thing into a few kernels; jnp.linalg.inv and
    pinv become batched solver library calls on GPU (pinv an SVD), once per substep. For the
    well-conditioned operational-space matrices here it equals robosuite's pinv to float rounding; a
    pivot below `floor` (a singular matrix) is clamped instead of producing NaN."""
    n = a.shape[-1]
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        d = jnp.sqrt(jnp.maximum(a[j, j] - sum(L[j][k] * L[j][k] for k in range(j)), floor))
        L[j][j] = d
        for i in range(j + 1, n):
            L[i][j] = (a[i, j] - sum(L[i][k] * L[j][k] for k in range(j))) / d
    # W = L^-1 by forward substitution (lower triangular), then A^-1 = W^T W.
    W = [[jnp.zeros((), a.dtype)] * n for _ in range(n)]
    for i in range(n):
        W[i][i] = 1.0 / L[i][i]
        for j in range(i):
            W[i][j] = -sum(L[i][k] * W[k][j] for k in range(j, i)) * W[i][i]
    w = jnp.stack([jnp.stack(row) for row in W])
    return jnp.einsum("ki,kj->ij", w, w)


def arm_torques(p: OSCParams, s: OSCState, q_robot: jax.Array, qd_robot: jax.Array,
                nullspace_target: jax.Array, bias: jax.Array | None = None) -> jax.Array:
    """Joint torques at the state (q_robot, qd_robot) the controller sees; `bias` (qfrc_bias on the arm)
    defaults to that state's, but robosuite always reads it live (see env.physics_step)."""
    n = p.n_arm
    pos, rot, jacp, jacr = arm_lib.site_frame(p.arm, q_robot)
    jp, jr = jacp[:, :n], jacr[:, :n]
    qd = qd_robot[:n]
    M = arm_lib.mass_matrix(p.arm, q_robot)[:n, :n]
    if bias is None:
        bias = arm_lib.bias_force(p.arm, q_robot, qd_robot)[:n]
    force = p.kp[:3] * (s.goal_pos - pos) - p.kd[:3] * (jp @ qd)
    torque = p.kp[3:] * orientation_error(s.goal_rot, rot) - p.kd[3:] * (jr @ qd)
    # robosuite: inv(M), then pinv of the three operational-space inertias (all SPD here).
    m_inv = spd_inverse(M)
    j_full = jnp.concatenate([jp, jr])
    lam_full = spd_inverse(j_full @ m_inv @ j_full.T)
    lam_pos = spd_inverse(jp @ m_inv @ jp.T)
    lam_ori = spd_inverse(jr @ m_inv @ jr.T)
    wrench = jnp.concatenate([lam_pos @ force, lam_ori @ torque])
    tau = j_full.T @ wrench + bias
    # Nullspace posture torques (robosuite's nullspace_torques with joint_kp = 10).
    j_bar = m_inv @ j_full.T @ lam_full
    null = jnp.eye(n) - j_bar @ j_full
    kv = 2.0 * np.sqrt(p.nullspace_kp)
    posture = M @ (p.nullspace_kp * (nullspace_target - q_robot[:n]) - kv * qd)
    tau = tau + null.T @ posture
    return jnp.clip(tau, p.torque_low, p.torque_high)


def gripper_ctrl(p: OSCParams, s: OSCState, grip_action: jax.Array) -> tuple[OSCState, jax.Array]:
    current = jnp.clip(s.gripper + jnp.array([-1.0, 1.0]) * p.gripper_speed * jnp.sign(grip_action), -1.0, 1.0)
    return s._replace(gripper=current), p.gripper_mid + p.gripper_half * current
