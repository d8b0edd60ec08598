"""Robot-init axis: the arm starts exactly r from nominal (true mode) or keeps its stored pose while the
controller's targets move (reference mode); objects keep the task's init state; level 0 is the
unperturbed env bit for bit.

One 2-world libero_spatial env; the MJX-warp reset (10 settle steps) compiles twice (no perturbation,
and the perturbation structure, which every level and both modes share)."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjx_tasks.sim.env import EnvConfig, LiberoEnv
from mjx_tasks.sim.perturbation import Perturbation
from perturbations import base, init

TASKS, INITS = jnp.array([0, 1]), jnp.array([0, 3])


@pytest.fixture(scope="module")
def env():
    return LiberoEnv(EnvConfig(suite="libero_spatial", tasks=(0, 1)), num_worlds=2)


@pytest.fixture(scope="module")
def scene(env):
    return base.scene_info(env)


@pytest.fixture(scope="module")
def sim(env):
    """jitted batched reset (with settling) and load-only reset of the two worlds."""
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    flat = jnp.asarray(env.init_states)[TASKS, INITS]
    reset = jax.jit(lambda p: jax.vmap(env.reset)(keys, TASKS, INITS, jnp.arange(2), p))
    load = jax.jit(lambda p: jax.vmap(lambda f, t, i, w, q: env.reset_to(f, t, i, w, perturbation=q))(
        flat, TASKS, INITS, jnp.arange(2), p))
    return {"reset": reset, "load": load, "flat": flat, "base": reset(Perturbation())}


@pytest.fixture(scope="module")
def true5(scene, env, sim):
    """A level-5 true-mode cell and its settled reset."""
    pert = _cell(init.axis("true"), scene, env, 5)
    return pert, sim["reset"](pert)


def _cell(axis, scene, env, level, key=jax.random.PRNGKey(5)):
    pert = base.batch(axis, key, level, scene, TASKS, INITS)
    flat = jnp.asarray(env.init_states)[TASKS, INITS]
    return jax.vmap(lambda p, t, s: axis.resolve(p, scene, t, s))(pert, TASKS, flat)


def test_offsets_have_the_level_radius(scene, env):
    nominal = np.asarray(scene.nominal_arm_qpos, np.float32)
    lo, hi = env.mj_model.jnt_range[:7].T
    adr = np.asarray(scene.arm_qpos_adr)
    for level in range(1, 6):
        dirs = []
        for k in range(20):
            p = init.sample(jax.random.PRNGKey(k), level, scene)
            q = init.sample(jax.random.PRNGKey(k), level, scene)
            np.testing.assert_array_equal(np.asarray(p.nullspace_target), np.asarray(q.nullspace_target))
            np.testing.assert_array_equal(np.asarray(p.reset_qpos), np.asarray(p.nullspace_target))
            off = np.asarray(p.nullspace_target) - nominal
            assert abs(np.linalg.norm(off) - init.RADII[level]) < 2e-6
            assert np.all(np.asarray(p.nullspace_target) > lo) and np.all(np.asarray(p.nullspace_target) < hi)
            delta = np.asarray(p.qpos_delta)
            np.testing.assert_allclose(delta[adr], off, atol=1e-6)
            assert not np.any(np.delete(delta, adr))            # nothing but the arm
            dirs.append(off / np.linalg.norm(off))
        assert np.min(np.linalg.norm(np.diff(dirs, axis=0), axis=1)) > 1e-3   # keys give other directions
    ident = init.identity(scene)
    assert not np.any(np.asarray(ident.qpos_delta))
    np.testing.assert_array_equal(np.asarray(ident.nullspace_target), nominal)
    ref = init.axis("reference").sample(jax.random.PRNGKey(3), 4, scene)
    assert not np.any(np.asarray(ref.qpos_delta))
    with pytest.raises(ValueError, match="level"):
        init.sample(jax.random.PRNGKey(0), 9, scene)
    with pytest.raises(ValueError, match="mode"):
        init.axis("sideways")


def test_level_zero_is_the_unperturbed_env_bit_for_bit(scene, env, sim):
    zero = _cell(init.axis("true"), scene, env, 0)
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(np.array_equal(a, b)), zero,
                                     _cell(init.axis("reference"), scene, env, 0)))
    s, plain = sim["reset"](zero), sim["base"]
    for a, b in [(s.data.qpos, plain.data.qpos), (s.data.qvel, plain.data.qvel), (s.data.xpos, plain.data.xpos),
                 (s.obs["eef_pos"], plain.obs["eef_pos"]), (s.nullspace_target, plain.nullspace_target)]:
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_true_mode_starts_the_arm_exactly_r_from_nominal(scene, env, sim, true5):
    pert, settled = true5
    target = np.asarray(pert.nullspace_target)
    adr = np.asarray(scene.arm_qpos_adr)
    loaded = sim["load"](pert)
    q = np.asarray(loaded.data.qpos)
    np.testing.assert_allclose(q[:, adr], target, atol=1e-6)
    dist = np.linalg.norm(q[:, adr] - np.asarray(scene.nominal_arm_qpos, np.float32), axis=1)
    np.testing.assert_allclose(dist, 0.5, atol=1e-5)
    stored = np.asarray(sim["flat"])[:, 1:1 + env.mj_model.nq].astype(np.float32)
    np.testing.assert_array_equal(np.delete(q, adr, axis=1), np.delete(stored, adr, axis=1))   # objects untouched
    np.testing.assert_array_equal(np.asarray(loaded.nullspace_target), target)

    # Settling: no NaN, the objects settle as without the perturbation.
    qs = np.asarray(settled.data.qpos)
    assert np.all(np.isfinite(qs)) and not np.any(np.asarray(settled.metrics["nan_qpos"]))
    objects = np.arange(9, env.mj_model.nq)
    np.testing.assert_allclose(qs[:, objects], np.asarray(sim["base"].data.qpos)[:, objects], atol=5e-3)


def test_true_mode_holds_the_start_pose_through_settling(scene, env, sim, true5):
    """Needs the env to build its controller cache (orientation goal, first-step state) at `reset_qpos`,
    as robosuite does at the robot's init pose; with the nominal cache the zero-rotation settling steps
    turn the hand back toward the nominal orientation."""
    pert, settled = true5
    adr = np.asarray(scene.arm_qpos_adr)
    drift = np.linalg.norm(np.asarray(settled.data.qpos)[:, adr] - np.asarray(pert.nullspace_target), axis=1)
    print(f"true mode, r = 0.5: arm drift during settling {drift} rad")
    probe = dataclasses.replace(pert, reset_qpos=pert.reset_qpos + 0.2)
    if np.allclose(np.asarray(sim["load"](probe).osc.goal_rot), np.asarray(sim["load"](pert).osc.goal_rot)):
        pytest.xfail(f"mjx_tasks.sim.env ignores reset_qpos: the arm drifts {np.round(drift, 3)} rad while settling")
    assert np.all(drift < 1e-2), drift


def test_a_controller_built_at_the_start_pose_holds_it(scene, env):
    """CPU reference loop (robosuite's semantics): with the controller cache at `reset_qpos` the true start
    holds through settling; in reference mode the same cache drags the reloaded arm (the reference's effect)."""
    from mjx_tasks.sim import cpu_reference
    from mjx_tasks.assets.suites import SETTLE_ACTION

    adr = np.asarray(scene.arm_qpos_adr)
    for k, (task, e) in enumerate([(0, 0), (1, 3)]):
        flat = env.init_states[task, e]
        p = init.resolve(init.sample(jax.random.PRNGKey(40 + k), 5, scene), scene, task, flat)
        robot = dict(env.robot, init_qpos=np.asarray(p.reset_qpos, np.float64).tolist())
        runs = {}
        moved_start = flat + np.r_[0, np.asarray(p.qpos_delta, np.float64), np.zeros(env.mj_model.nv)]
        for name, start in [("true", moved_start), ("reference", flat)]:
            cpu = cpu_reference.CpuOSCEnv(env.mj_model, robot, env.specs[task].get("fixture_poses"))
            cpu.reset_to(start, nullspace_target=np.asarray(p.nullspace_target, np.float64))
            for _ in range(env.config.settle_steps):
                cpu.step(np.asarray(SETTLE_ACTION))
            runs[name] = cpu.qpos[adr]
        plain = cpu_reference.CpuOSCEnv(env.mj_model, env.robot, env.specs[task].get("fixture_poses"))
        plain.reset_to(flat)
        for _ in range(env.config.settle_steps):
            plain.step(np.asarray(SETTLE_ACTION))
        assert np.linalg.norm(runs["true"] - np.asarray(p.reset_qpos)) < 1e-3
        moved = np.linalg.norm(runs["reference"] - plain.qpos[adr])
        assert 0.1 < moved < 0.5, moved


def test_true_start_pose_does_not_touch_the_scene(scene, env):
    """CPU MuJoCo over many level-5 starts: the perturbed arm never penetrates the table or objects."""
    m, d = env.mj_model, mujoco.MjData(env.mj_model)
    robot = {b for b in range(m.nbody) if (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or "")
             .startswith(("robot0_", "gripper0_"))}
    adr = np.asarray(scene.arm_qpos_adr)
    worst = 0.0
    for k in range(40):
        task, e = k % 2, (7 * k) % env.num_init_states
        p = init.resolve(init.sample(jax.random.PRNGKey(100 + k), 5, scene), scene, task, env.init_states[task, e])
        d.qpos[:] = env.init_states[task, e, 1:1 + m.nq] + np.asarray(p.qpos_delta, np.float64)
        mujoco.mj_forward(m, d)
        assert abs(np.linalg.norm(d.qpos[adr] - scene.nominal_arm_qpos) - 0.5) < 1e-5
        for c in d.contact[:d.ncon]:
            b1, b2 = m.geom_bodyid[c.geom[0]], m.geom_bodyid[c.geom[1]]
            if (b1 in robot) != (b2 in robot):
                worst = min(worst, c.dist)
    assert worst > -1e-3, worst


def test_reference_mode_keeps_the_stored_arm_and_moves_the_controller_targets(scene, env, sim):
    ref, true = init.axis("reference"), init.axis("true")
    pert = _cell(ref, scene, env, 5)
    np.testing.assert_array_equal(np.asarray(pert.nullspace_target),
                                  np.asarray(_cell(true, scene, env, 5).nullspace_target))
    loaded = sim["load"](pert)
    stored = np.asarray(sim["flat"])[:, 1:1 + env.mj_model.nq].astype(np.float32)
    np.testing.assert_array_equal(np.asarray(loaded.data.qpos), stored)
    off = np.asarray(loaded.nullspace_target) - np.asarray(scene.nominal_arm_qpos, np.float32)
    np.testing.assert_allclose(np.linalg.norm(off, axis=1), 0.5, atol=1e-5)
    s = sim["reset"](pert)
    assert np.all(np.isfinite(np.asarray(s.data.qpos)))
    adr = np.asarray(scene.arm_qpos_adr)
    moved = np.linalg.norm(np.asarray(s.data.qpos)[:, adr] - np.asarray(sim["base"].data.qpos)[:, adr], axis=1)
    print(f"reference mode, r = 0.5: arm moved {moved} rad from the unperturbed settle")
    assert np.all(moved > 1e-2) and np.all(moved < 0.5 + 0.1), moved   # dragged toward a pose 0.5 rad away


@pytest.mark.parametrize("mode", ["true", "reference"])
def test_the_env_settles_as_robosuite_with_the_controller_built_at_the_start_pose(scene, env, sim, mode):
    """MJX env vs the CPU reference loop (robosuite's semantics, controller cache at `reset_qpos`) on the
    same level-5 worlds: the arm after settling agrees to a few mrad in both modes."""
    from mjx_tasks.sim import cpu_reference
    from mjx_tasks.assets.suites import SETTLE_ACTION

    pert = _cell(init.axis(mode), scene, env, 5)
    settled = sim["reset"](pert)
    adr = np.asarray(scene.arm_qpos_adr)
    for w in range(2):
        p = jax.tree.map(lambda x: np.asarray(x[w], np.float64), pert)
        robot = dict(env.robot, init_qpos=p.reset_qpos.tolist())
        cpu = cpu_reference.CpuOSCEnv(env.mj_model, robot, env.specs[int(TASKS[w])].get("fixture_poses"))
        flat = np.asarray(sim["flat"][w], np.float64)
        cpu.reset_to(flat + np.r_[0, p.qpos_delta, np.zeros(env.mj_model.nv)], nullspace_target=p.nullspace_target)
        for _ in range(env.config.settle_steps):
            cpu.step(np.asarray(SETTLE_ACTION))
        err = np.abs(np.asarray(settled.data.qpos)[w, adr] - cpu.qpos[adr]).max()
        print(f"{mode} mode, world {w}: MJX vs CPU reference arm after settling {err:.2e} rad")
        assert err < 5e-3, err
