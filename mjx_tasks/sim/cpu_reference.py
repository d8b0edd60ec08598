"""The reference execution model on one CPU MuJoCo process: robosuite 1.4's OSC_POSE loop in numpy.

This is LIBERO's simulator loop without robosuite or LIBERO: it needs only `mujoco` and `numpy` and a
compiled scene model (e.g. a bundle MJB), so it runs wherever the batched env runs. It is the CPU
baseline of the throughput benchmarks and the yardstick for the scene edits (tests/assets/test_scene_edits.py);
tests/sim/test_cpu_reference.py checks it step for step against the reference `ControlEnv`.

Per 20 Hz control step, 25 substeps of (as robosuite's `base.step` -> `SingleArm.control`):
  mj_forward; on the first substep set the OSC goal from the action; OSC torques from the state just
  computed, clipped to the torque limits; gripper "current action" += [-1, 1] * 0.01 * sign(a[6]);
  ctrl <- (torques, finger positions); mj_step.
The arithmetic follows robosuite's order of operations (full-nv Jacobian products, `mj_fullM`, float32
`quat2mat`) so that both runs agree to float64 round-off. Semantics are those of
`mjx_tasks.sim.controller` + `mjx_tasks.sim.env.LiberoEnv.physics_step`, including the stale controller cache on
the first control step after a state load (`reference_first_step`).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import mujoco
import numpy as np

from mjx_tasks.assets.scene import with_fixture_poses

ACTION_DIM = 7
_ROBOT_KEYS = ("arm_joints", "arm_actuators", "gripper_joints", "gripper_actuators", "eef_site", "init_qpos",
               "torque_low", "torque_high", "kp", "kd", "output_max", "output_min", "nullspace_kp",
               "gripper_speed", "control_freq")
_EPS = np.finfo(np.float64).eps * 4.0   # robosuite's transform_utils.EPS


def _rotation_delta(v: np.ndarray) -> np.ndarray:
    """robosuite's quat2mat(axisangle2quat(v)) with the same rounding: robosuite's (numba-compiled)
    quat2mat keeps the quaternion and its outer product in float32 but forms the diagonal terms
    1 - a - b in float64. Checked bit for bit against robosuite in tests/sim/test_cpu_reference.py."""
    angle = float(np.linalg.norm(v))
    if angle == 0.0:  # robosuite's math.isclose(angle, 0.0) is exact equality (no abs_tol)
        return np.eye(3)
    half = angle / 2.0
    q = np.concatenate([[np.cos(half)], (v / angle) * np.sin(half)]).astype(np.float32)  # w, x, y, z
    n = np.dot(q, q)  # float32
    if n < _EPS:
        return np.eye(3)
    q = (q.astype(np.float64) * np.sqrt(2.0 / float(n))).astype(np.float32)
    o = np.outer(q, q)  # float32: o[i, j] = 2 q_i q_j / |q|^2
    w, x, y, z = 0, 1, 2, 3
    # Off-diagonal sums in float32 (np.float32 scalars), diagonal 1 - a - b in float64.
    return np.array([
        [1.0 - float(o[y, y]) - float(o[z, z]), float(o[x, y] - o[z, w]), float(o[x, z] + o[y, w])],
        [float(o[x, y] + o[z, w]), 1.0 - float(o[x, x]) - float(o[z, z]), float(o[y, z] - o[x, w])],
        [float(o[x, z] - o[y, w]), float(o[y, z] + o[x, w]), 1.0 - float(o[x, x]) - float(o[y, y])],
    ])


def _orientation_error(desired: np.ndarray, current: np.ndarray) -> np.ndarray:
    """Axis-angle-like error between two rotation matrices, summed column by column as robosuite does."""
    e = np.cross(current[:, 0], desired[:, 0]) + np.cross(current[:, 1], desired[:, 1])
    return 0.5 * (e + np.cross(current[:, 2], desired[:, 2]))


@dataclass
class _Sensed:
    """What robosuite's controller reads in `update()`: eef frame, its velocity, Jacobians, arm mass matrix."""
    pos: np.ndarray
    rot: np.ndarray
    vel_pos: np.ndarray
    vel_rot: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    jac: np.ndarray        # [6, n_arm] (position rows, then rotation rows)
    mass: np.ndarray       # [n_arm, n_arm]


class CpuOSCEnv:
    """One LIBERO scene stepped on CPU MuJoCo with robosuite's OSC_POSE controller and Panda gripper.

    `model` is not modified (with `fixture_poses` a copy is edited). `robot` is the scene's robot.json
    (`mjx_tasks.assets.export.robot_spec`); `fixture_poses` the task JSON's {"body": {"pos", "quat"}} placements.
    Controller state is public: `goal_pos`, `goal_rot`, `gripper` (robosuite's current_action),
    `nullspace_target`, and `stale` (the next step still sees the reset-time cache).
    """

    def __init__(self, model: mujoco.MjModel, robot: dict, fixture_poses: dict | None = None):
        missing = [k for k in _ROBOT_KEYS if k not in robot]
        if missing:
            raise ValueError(f"robot spec lacks {missing}; pass the scene's robot.json")
        if fixture_poses:
            model = with_fixture_poses(model, fixture_poses)
        self.model, self.robot = model, robot
        m = model
        self.data = mujoco.MjData(m)
        self._qadr = self._joint_addr(robot["arm_joints"], m.jnt_qposadr)
        self._dadr = self._joint_addr(robot["arm_joints"], m.jnt_dofadr)
        self._finger_qadr = self._joint_addr(robot["gripper_joints"], m.jnt_qposadr)
        self._arm_act = self._ids(mujoco.mjtObj.mjOBJ_ACTUATOR, robot["arm_actuators"])
        self._grip_act = self._ids(mujoco.mjtObj.mjOBJ_ACTUATOR, robot["gripper_actuators"])
        self._site = self._ids(mujoco.mjtObj.mjOBJ_SITE, [robot["eef_site"]])[0]
        self.n_arm = len(self._qadr)
        self._kp, self._kd = np.asarray(robot["kp"], float), np.asarray(robot["kd"], float)
        out_max, out_min = np.asarray(robot["output_max"], float), np.asarray(robot["output_min"], float)
        # robosuite's scale_action for inputs in [-1, 1]: |out_max - out_min| / |1 - -1|, centred on the mean.
        self._scale, self._offset = np.abs(out_max - out_min) / 2.0, (out_max + out_min) / 2.0
        self._tau_low, self._tau_high = np.asarray(robot["torque_low"], float), np.asarray(robot["torque_high"], float)
        self._null_kp = float(robot["nullspace_kp"])
        self._grip_speed = float(robot["gripper_speed"])
        rng = m.actuator_ctrlrange[self._grip_act]
        self._grip_mid, self._grip_half = 0.5 * (rng[:, 1] + rng[:, 0]), 0.5 * (rng[:, 1] - rng[:, 0])
        self.substeps = int(round(1.0 / float(robot["control_freq"]) / m.opt.timestep))
        self.init_qpos = np.asarray(robot["init_qpos"], float)
        if self.init_qpos.shape != (self.n_arm,):
            raise ValueError(f"init_qpos has {self.init_qpos.size} entries for {self.n_arm} arm joints")
        self._cache = self._nominal_cache()
        self._jacp, self._jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        self._fullm = np.zeros((m.nv, m.nv))
        self.reset_to(self._default_state())

    # -- public API -------------------------------------------------------------------------------

    @property
    def qpos(self) -> np.ndarray:
        return self.data.qpos.copy()

    @property
    def eef_pos(self) -> np.ndarray:
        """The grip site's position from the last physics forward (as robosuite's robot0_eef_pos)."""
        return self.data.site_xpos[self._site].copy()

    @property
    def arm_qpos_adr(self) -> np.ndarray:
        return self._qadr.copy()

    def reset_to(self, flat_state: np.ndarray, nullspace_target: np.ndarray | None = None) -> None:
        """Load a flattened [time, qpos, qvel] state as LIBERO's `set_init_state` does right after
        `env.reset()`: fresh data, mj_forward, gripper action 0, and the controller still holding what
        it cached at reset (nominal pose at rest) until the first control step has set its goal."""
        m = self.model
        flat = np.asarray(flat_state, dtype=np.float64)
        if flat.shape != (1 + m.nq + m.nv,):
            raise ValueError(f"state must have shape (1 + nq + nv,) = ({1 + m.nq + m.nv},), got {flat.shape}")
        if not np.all(np.isfinite(flat)):
            raise ValueError("state contains NaN or inf")
        target = self.init_qpos if nullspace_target is None else np.asarray(nullspace_target, dtype=np.float64)
        if target.shape != (self.n_arm,):
            raise ValueError(f"nullspace_target must have shape ({self.n_arm},), got {target.shape}")
        d = self.data
        mujoco.mj_resetData(m, d)
        d.time, d.qpos[:], d.qvel[:] = flat[0], flat[1:1 + m.nq], flat[1 + m.nq:]
        mujoco.mj_forward(m, d)
        self.nullspace_target = target.copy()
        self.goal_pos, self.goal_rot = self._cache.pos.copy(), self._cache.rot.copy()
        self.gripper = np.zeros(2)
        self.stale = True

    def step(self, action: np.ndarray) -> None:
        """One control step: `substeps` physics steps of 2 ms under one action [dx, dy, dz, rx, ry, rz, grip]."""
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (ACTION_DIM,):
            raise ValueError(f"action must have shape ({ACTION_DIM},), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action contains NaN or inf: {a}")
        m, d = self.model, self.data
        for i in range(self.substeps):
            mujoco.mj_forward(m, d)
            # robosuite's controller caches its robot state at env.reset() and set_init_state does not
            # refresh it: the first goal and the first substep's torques use that cache (bias stays live).
            seen = self._cache if (self.stale and i == 0) else self._sense()
            if i == 0:
                self._set_goal(seen, a)
            tau = np.clip(self._torques(seen, d.qfrc_bias[self._dadr]), self._tau_low, self._tau_high)
            self.gripper = np.clip(self.gripper + np.array([-1.0, 1.0]) * self._grip_speed * np.sign(a[6]), -1.0, 1.0)
            d.ctrl[self._grip_act] = self._grip_mid + self._grip_half * self.gripper
            d.ctrl[self._arm_act] = tau
            mujoco.mj_step(m, d)
        self.stale = False

    # -- controller ---------------------------------------------------------------------------------

    def _set_goal(self, s: _Sensed, a: np.ndarray) -> None:
        delta = np.clip(a[:6], -1.0, 1.0) * self._scale + self._offset
        if np.any(delta[3:] != 0.0):  # robosuite leaves the orientation goal alone for a zero rotation
            self.goal_rot = _rotation_delta(delta[3:]) @ s.rot
        self.goal_pos = s.pos + delta[:3]

    def _torques(self, s: _Sensed, bias: np.ndarray) -> np.ndarray:
        force = (self.goal_pos - s.pos) * self._kp[:3] + (-s.vel_pos) * self._kd[:3]
        torque = _orientation_error(self.goal_rot, s.rot) * self._kp[3:] + (-s.vel_rot) * self._kd[3:]
        jp, jr, jf = s.jac[:3], s.jac[3:], s.jac
        m_inv = np.linalg.inv(s.mass)
        lam_full = np.linalg.pinv(jf @ m_inv @ jf.T)
        lam_pos = np.linalg.pinv(jp @ m_inv @ jp.T)
        lam_ori = np.linalg.pinv(jr @ m_inv @ jr.T)
        null = np.eye(self.n_arm) - (m_inv @ jf.T @ lam_full) @ jf
        wrench = np.concatenate([lam_pos @ force, lam_ori @ torque])
        tau = jf.T @ wrench + bias
        # Posture torques toward nullspace_target, critically damped, mapped into the nullspace.
        kv = np.sqrt(self._null_kp) * 2.0
        posture = s.mass @ (self._null_kp * (self.nullspace_target - s.q) - kv * s.qd)
        return tau + null.T @ posture

    def _sense(self) -> _Sensed:
        m, d = self.model, self.data
        mujoco.mj_jacSite(m, d, self._jacp, self._jacr, self._site)
        mujoco.mj_fullM(m, d, self._fullm)
        jac = np.vstack([self._jacp[:, self._dadr], self._jacr[:, self._dadr]])
        return _Sensed(pos=d.site_xpos[self._site].copy(), rot=d.site_xmat[self._site].reshape(3, 3).copy(),
                       vel_pos=self._jacp @ d.qvel, vel_rot=self._jacr @ d.qvel,  # full-nv products, as robosuite
                       q=d.qpos[self._qadr].copy(), qd=d.qvel[self._dadr].copy(), jac=jac,
                       mass=self._fullm[np.ix_(self._dadr, self._dadr)].copy())

    def _nominal_cache(self) -> _Sensed:
        """The controller state robosuite caches at env.reset(): arm at init_qpos, fingers at qpos0 (the
        gripper is posed after the controller is built), everything at rest."""
        m = self.model
        scratch = mujoco.MjData(m)
        scratch.qpos[self._qadr] = self.init_qpos
        mujoco.mj_forward(m, scratch)
        jacp, jacr, full = np.zeros((3, m.nv)), np.zeros((3, m.nv)), np.zeros((m.nv, m.nv))
        mujoco.mj_jacSite(m, scratch, jacp, jacr, self._site)
        mujoco.mj_fullM(m, scratch, full)
        return _Sensed(pos=scratch.site_xpos[self._site].copy(), rot=scratch.site_xmat[self._site].reshape(3, 3).copy(),
                       vel_pos=np.zeros(3), vel_rot=np.zeros(3), q=self.init_qpos.copy(), qd=np.zeros(self.n_arm),
                       jac=np.vstack([jacp[:, self._dadr], jacr[:, self._dadr]]),
                       mass=full[np.ix_(self._dadr, self._dadr)].copy())

    # -- helpers ------------------------------------------------------------------------------------

    def _default_state(self) -> np.ndarray:
        q = self.model.qpos0.copy()
        q[self._qadr] = self.init_qpos
        return np.concatenate([[0.0], q, np.zeros(self.model.nv)])

    def _ids(self, kind: mujoco.mjtObj, names: list[str]) -> np.ndarray:
        ids = np.array([mujoco.mj_name2id(self.model, kind, n) for n in names], dtype=np.int64)
        if (ids < 0).any():
            raise ValueError(f"{kind.name[6:].lower()} {names[int(np.argmin(ids))]!r} not in the model")
        return ids

    def _joint_addr(self, names: list[str], table: np.ndarray) -> np.ndarray:
        return table[self._ids(mujoco.mjtObj.mjOBJ_JOINT, names)].astype(np.int64)


# A scripted reach-rotate-grasp-lift sequence for comparing two executions of a scene (the reference
# against this env, an edited scene against the raw one): (phase, control steps). Actions are computed
# from one run's state and fed to both, so both see the same action sequence.
PROBE_PLAN: tuple[tuple[str, int], ...] = (
    ("settle", 10), ("above", 18), ("rotate", 2), ("down", 10), ("close", 6), ("lift", 6), ("open", 2))


def probe_action(phase: str, k: int, eef: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Action of step `k` of `phase`: move the grip site toward 8 cm above / 1 cm above `target` (an
    object's position), rotate, close the gripper, lift, open. Translations saturate at full speed."""
    a = np.zeros(ACTION_DIM)
    a[6] = 1.0 if phase in ("close", "lift") else -1.0
    if phase in ("above", "down"):
        goal = np.asarray(target, float) + [0.0, 0.0, 0.08 if phase == "above" else 0.01]
        a[:3] = np.clip((goal - np.asarray(eef, float)) / 0.05, -1.0, 1.0)
    elif phase == "rotate":
        a[3:6] = [0.0, 0.0, 0.6] if k % 2 == 0 else [0.3, -0.3, 0.0]
    elif phase == "lift":
        a[2] = 1.0
    elif phase not in ("settle", "close", "open"):
        raise ValueError(f"unknown probe phase {phase!r}; phases: {[p for p, _ in PROBE_PLAN]}")
    return a


def steps_per_second(model: mujoco.MjModel, robot: dict, flat_state: np.ndarray, steps: int = 200, *,
                     action: np.ndarray | None = None, fixture_poses: dict | None = None) -> float:
    """Wall-clock control steps per second of one CpuOSCEnv from `flat_state` (default action: hold
    still, gripper open, as LIBERO's settling steps). Pass the task's fixture poses: unplaced fixtures
    interpenetrate and add hundreds of contacts in the raw scenes."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    env = CpuOSCEnv(model, robot, fixture_poses)
    env.reset_to(flat_state)
    a = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]) if action is None else np.asarray(action, float)
    env.step(a)  # outside the timing: first-call overheads
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(a)
    return steps / (time.perf_counter() - t0)
