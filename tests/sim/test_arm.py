"""The robot's kinematics and dynamics in JAX agree with CPU MuJoCo (what robosuite's OSC reads)."""
from __future__ import annotations

import json

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjx_tasks.assets import scene
from mjx_tasks.assets.export import export_task
from mjx_tasks.sim import arm as arm_lib

JOINTS = [f"robot0_joint{i}" for i in range(1, 8)] + ["gripper0_finger_joint1", "gripper0_finger_joint2"]


@pytest.fixture(scope="module")
def model():
    spec = json.loads(export_task("libero_spatial", 0).read_text())
    return scene.load_model(spec["scene"])


def test_matches_mujoco(model):
    m = model
    arm = arm_lib.build(m, JOINTS, "gripper0_grip_site")
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "gripper0_grip_site")
    lo, hi = m.jnt_range[[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in JOINTS]].T
    for _ in range(5):
        q, qd = rng.uniform(lo, hi), rng.normal(0, 1.5, len(JOINTS))
        d.qpos[arm.qpos_adr], d.qvel[arm.dof_adr] = q, qd
        mujoco.mj_forward(m, d)
        p, r, jp, jr = arm_lib.site_frame(arm, jnp.asarray(q, jnp.float32))
        np.testing.assert_allclose(p, d.site_xpos[sid], atol=2e-6)
        np.testing.assert_allclose(r, d.site_xmat[sid].reshape(3, 3), atol=2e-6)
        JP, JR = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, JP, JR, sid)
        np.testing.assert_allclose(jp, JP[:, arm.dof_adr], atol=2e-6)
        np.testing.assert_allclose(jr, JR[:, arm.dof_adr], atol=2e-6)
        M = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, M)
        ours_m = np.asarray(arm_lib.mass_matrix(arm, jnp.asarray(q, jnp.float32)))
        np.testing.assert_allclose(ours_m, M[np.ix_(arm.dof_adr, arm.dof_adr)], atol=5e-5)
        bias = np.asarray(arm_lib.bias_force(arm, jnp.asarray(q, jnp.float32), jnp.asarray(qd, jnp.float32)))
        np.testing.assert_allclose(bias, d.qfrc_bias[arm.dof_adr], atol=2e-4, rtol=1e-4)


def test_coriolis_term_is_exercised(model):
    """The velocity-dependent part of the bias is not negligible at these speeds, so the test above checks it."""
    m = model
    arm = arm_lib.build(m, JOINTS, "gripper0_grip_site")
    q = jnp.asarray(m.qpos0[arm.qpos_adr], jnp.float32) + 0.3
    still = arm_lib.bias_force(arm, q, jnp.zeros(len(JOINTS)))
    moving = arm_lib.bias_force(arm, q, jnp.full(len(JOINTS), 1.5))
    assert float(jnp.max(jnp.abs(moving - still))) > 0.1


def test_bad_names(model):
    with pytest.raises(ValueError, match="not in the model"):
        arm_lib.build(model, JOINTS[:-1] + ["nope"], "gripper0_grip_site")
    with pytest.raises(ValueError, match="not in the model"):
        arm_lib.build(model, JOINTS, "nope_site")
