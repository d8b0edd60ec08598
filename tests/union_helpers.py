"""Shared by the union-scene tests: record the raw ctrl a CPU run steps with, replay it through plain
`mujoco.mj_step`, and match a task's own-scene joints to the union's by name."""
from __future__ import annotations

import contextlib

import mujoco
import numpy as np

from mjx_tasks.sim import cpu_reference


@contextlib.contextmanager
def recorded_ctrl(monkeypatch):
    """Within the block, every mj_step of mjx_tasks.sim.cpu_reference appends the ctrl it steps with."""
    ctrl: list[np.ndarray] = []

    class Recording:
        def __getattr__(self, name):
            return getattr(mujoco, name)

        def mj_step(self, m, d):
            ctrl.append(d.ctrl.copy())
            mujoco.mj_step(m, d)

    monkeypatch.setattr(cpu_reference, "mujoco", Recording())
    try:
        yield ctrl
    finally:
        monkeypatch.setattr(cpu_reference, "mujoco", mujoco)


def replay(m: mujoco.MjModel, state: np.ndarray, ctrl: list[np.ndarray]):
    """Load a flattened [time, qpos, qvel] state, then yield the data after each mj_step under `ctrl`."""
    d = mujoco.MjData(m)
    d.time, d.qpos[:], d.qvel[:] = state[0], state[1:1 + m.nq], state[1 + m.nq:]
    mujoco.mj_forward(m, d)
    for c in ctrl:
        d.ctrl[:] = c
        mujoco.mj_step(m, d)
        yield d


def joint_addresses(own: mujoco.MjModel, uni: mujoco.MjModel, dofs: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """qpos (or dof) addresses of every joint of `own` (robot, the task's objects), in `own` and in `uni`."""
    adr = "jnt_dofadr" if dofs else "jnt_qposadr"
    a, b = [], []
    for j in range(own.njnt):
        free = own.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE
        width = (6 if dofs else 7) if free else 1
        ju = mujoco.mj_name2id(uni, mujoco.mjtObj.mjOBJ_JOINT, mujoco.mj_id2name(own, mujoco.mjtObj.mjOBJ_JOINT, j))
        a += range(getattr(own, adr)[j], getattr(own, adr)[j] + width)
        b += range(getattr(uni, adr)[ju], getattr(uni, adr)[ju] + width)
    return np.array(a), np.array(b)
