"""The batched MJX-warp env: reset, controller, goal evaluation, episode bookkeeping, bad input."""
from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjx_tasks.assets.suites import SETTLE_ACTION
from mjx_tasks.eval.rollout import run_episodes
from mjx_tasks.sim import cpu_reference
from mjx_tasks.sim.batched import check_actions
from mjx_tasks.sim.env import EnvConfig, LiberoEnv, put_warp_model
from mjx_tasks.sim.policy import PolicySpec, policy_obs


def _cpu(env: LiberoEnv, task: int, init: int) -> cpu_reference.CpuOSCEnv:
    """robosuite's execution model on CPU MuJoCo (tests/sim/test_cpu_reference.py: equal to the reference env)."""
    cpu = cpu_reference.CpuOSCEnv(env.mj_model, env.robot, env.specs[task].get("fixture_poses"))
    cpu.reset_to(env.init_states[task, init])
    return cpu


def test_reset_loads_the_init_state(spatial_env):
    env = spatial_env
    s = jax.jit(lambda: env.reset_to(jnp.asarray(env.init_states[1, 7]), 1, 7))()
    m = env.mj_model
    np.testing.assert_array_equal(np.asarray(s.data.qpos), env.init_states[1, 7, 1:1 + m.nq].astype(np.float32))
    cpu = _cpu(env, 1, 7)
    np.testing.assert_allclose(np.asarray(s.data.xpos), cpu.data.xpos, atol=2e-5)
    assert int(s.task) == 1 and int(s.init_index) == 7 and not bool(s.success)


def test_settled_state_matches_cpu_reference(spatial_env, spatial_reset):
    cpu = _cpu(spatial_env, 0, 0)
    for _ in range(spatial_env.config.settle_steps):
        cpu.step(np.asarray(SETTLE_ACTION))
    np.testing.assert_allclose(np.asarray(spatial_reset.data.qpos[0, :9]), cpu.qpos[:9], atol=1e-4)
    np.testing.assert_allclose(np.asarray(spatial_reset.obs["eef_pos"][0]), cpu.eef_pos, atol=2e-4)


def test_controller_tracks_commanded_delta(spatial_benv, spatial_env, spatial_reset):
    """+x at half scale asks for 2.5 cm per step: the eef follows robosuite's own trajectory within 1 mm at
    every step, and moves along +x (robosuite's OSC lags its goal: ~1.7 cm after 4 steps)."""
    cpu = _cpu(spatial_env, 0, 0)
    for _ in range(spatial_env.config.settle_steps):
        cpu.step(np.asarray(SETTLE_ACTION))
    step = jax.jit(lambda s, a: spatial_benv.step(s, a, render=False))
    a = np.array([0.5, 0, 0, 0, 0, 0, -1.0], np.float32)
    s, start = spatial_reset, np.asarray(spatial_reset.obs["eef_pos"][0])
    for _ in range(4):
        s = step(s, jnp.tile(a, (2, 1)))
        cpu.step(a.astype(np.float64))
        np.testing.assert_allclose(np.asarray(s.obs["eef_pos"][0]), cpu.eef_pos, atol=1e-3)
    moved = np.asarray(s.obs["eef_pos"][0]) - start
    assert moved[0] > 0.012, moved
    assert abs(moved[1]) < 0.002 and abs(moved[2]) < 0.008, moved


def test_success_is_detected_and_latched(spatial_benv, spatial_env, spatial_reset):
    """Drop the black bowl of task 0 onto the plate: world 0 succeeds, world 1 (task 1's bowl) does not."""
    m = spatial_env.mj_model
    bowl_q = m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "akita_black_bowl_1_joint0")]
    plate = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "plate_1_main")
    s = spatial_reset
    plate_pos = s.data.xpos[0, plate]
    qpos = s.data.qpos.at[0, bowl_q:bowl_q + 3].set(plate_pos + jnp.array([0.0, 0.0, 0.04]))
    s = dataclasses.replace(s, data=s.data.replace(qpos=qpos, qvel=jnp.zeros_like(s.data.qvel)))
    step = jax.jit(lambda s, a: spatial_benv.step(s, a, render=False))
    hold = jnp.tile(jnp.asarray(SETTLE_ACTION), (2, 1))
    for _ in range(6):
        s = step(s, hold)
    assert bool(s.success[0]) and bool(s.done[0]) and not bool(s.success[1])
    t_done = int(s.t[0])
    # The unbatched step (per-world contact filtering) agrees with the batched one.
    one = jax.jit(jax.vmap(spatial_env.step))(s, hold)
    np.testing.assert_array_equal(np.asarray(one.metrics["atoms"]), np.asarray(step(s, hold).metrics["atoms"]))
    # Latched: moving the bowl away again does not undo the finished episode.
    qpos = s.data.qpos.at[0, bowl_q:bowl_q + 3].add(jnp.array([0.3, 0.0, 0.0]))
    s = step(dataclasses.replace(s, data=s.data.replace(qpos=qpos)), hold)
    assert bool(s.success[0]) and int(s.t[0]) == t_done


def test_bad_input_gives_clear_errors(spatial_benv, spatial_env, spatial_reset):
    with pytest.raises(ValueError, match="unknown suite"):
        LiberoEnv(EnvConfig(suite="libero_nope"))
    with pytest.raises(ValueError, match="out of range"):
        LiberoEnv(EnvConfig(suite="libero_spatial", tasks=(12,)))
    with pytest.raises(ValueError, match="graph_mode 'FAST'"):
        LiberoEnv(EnvConfig(suite="libero_spatial", graph_mode="FAST"))
    with pytest.raises(ValueError, match="broadphase 'SAP'"):
        LiberoEnv(EnvConfig(suite="libero_spatial", broadphase="SAP"))
    with pytest.raises(ValueError, match="solver_iterations"):
        LiberoEnv(EnvConfig(suite="libero_spatial", solver_iterations=0))
    with pytest.raises(ValueError, match="solver 'PGS'"):
        LiberoEnv(EnvConfig(suite="libero_spatial", solver="PGS"))
    with pytest.raises(ValueError, match=r"shape \(2, 7\)"):
        spatial_benv.step(spatial_reset, jnp.zeros((2, 6)), render=False)
    with pytest.raises(ValueError, match=r"shape \(7,\)"):
        spatial_env.physics_step(_world(spatial_reset, 0), jnp.zeros(8))
    with pytest.raises(ValueError, match="non-finite action for world"):
        check_actions(np.array([[np.nan] * 7, [0.0] * 7]), 2)
    # Inside jit a NaN cannot raise: the world is flagged, the physics stays finite, the rollout raises.
    s = jax.jit(lambda s, a: spatial_benv.step(s, a, render=False))(
        spatial_reset, jnp.array([[np.nan] * 7, [0.0] * 7]))
    assert bool(s.error[0]) and not bool(s.error[1])
    assert np.isfinite(np.asarray(s.data.qpos)).all()
    nan_policy = PolicySpec(lambda p, obs, k: jnp.full((2, 8, 7), jnp.nan), name="nan")
    with pytest.raises(ValueError, match="non-finite actions"):
        run_episodes(spatial_benv, nan_policy, [(0, 0), (1, 0)], max_steps=8, show_progress=False)


def test_speed_settings_reach_the_mjx_model_only():
    from mujoco.mjx.warp import types as mjxw_types

    env = LiberoEnv(EnvConfig(suite="libero_spatial", tasks=(0,), graph_mode="NONE", solver_iterations=7,
                              broadphase="SAP_TILE", solver="CG"), num_worlds=1)
    assert env.mx.opt.iterations == 7 and env.mx.opt._impl.graph_mode == mjxw_types.GraphMode.NONE
    assert env.mx.opt._impl.broadphase == 1  # mujoco_warp BroadphaseType.SAP_TILE
    assert env.mx.opt.solver == mujoco.mjtSolver.mjSOL_CG
    # the CPU model (reference comparisons) keeps LIBERO's settings
    assert env.mj_model.opt.iterations == 100 and env.mj_model.opt.solver == mujoco.mjtSolver.mjSOL_NEWTON
    native_off = int(mujoco.mjtDisableBit.mjDSBL_NATIVECCD)
    assert env.mx.opt.disableflags & native_off and not env.mj_model.opt.disableflags & native_off
    with pytest.raises(ValueError, match="box_box 'gjk' is not one of"):
        put_warp_model(env.mj_model, EnvConfig(box_box="gjk"))


def test_box_box_contacts_are_mujocos_manifold():
    """LIBERO's objects are compound boxes, and MJX-warp must collide box pairs as MuJoCo does. The case:
    libero_spatial task 5, init 2, where the black bowl drops ~11 cm onto the ramekin during LIBERO's
    settling; at the impact (substep 90 of free fall) MuJoCo has 62 bowl contacts over 48 box pairs: several
    points for some. mujoco_warp's default GJK route finds the same pairs with one point each (50 contacts),
    and its bowl then bounced 64 mm away from MuJoCo's; the "primitive" route finds MuJoCo's 62."""
    import copy

    env = LiberoEnv(EnvConfig(suite="libero_spatial", tasks=(5,)), num_worlds=1)
    m = copy.copy(env.mj_model)
    for name, pose in env.specs[0]["fixture_poses"].items():
        b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
        m.body_pos[b], m.body_quat[b] = pose["pos"], pose["quat"]
    d = mujoco.MjData(m)
    flat = env.init_states[0, 2].astype(np.float64)
    d.qpos[:], d.qvel[:] = flat[1:1 + m.nq], flat[1 + m.nq:]
    bowl = m.body_rootid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "akita_black_bowl_1_main")]

    def bowl_pairs(geoms):
        return sorted((int(a), int(b)) for a, b in geoms if bowl in (m.body_rootid[m.geom_bodyid[a]],
                                                                      m.body_rootid[m.geom_bodyid[b]]))

    for _ in range(120):   # free fall (no control) to the first substep the bowl touches the ramekin
        mujoco.mj_step(m, d)
        mujoco.mj_forward(m, d)
        if ref := bowl_pairs(d.contact.geom):
            break
    assert len(ref) > len(set(ref)) > 20   # several points for some of the pairs
    state = np.concatenate([[d.time], d.qpos, d.qvel])

    def warp_pairs(e):
        out = jax.jit(lambda f: e.reset_to(f, 0, 2))(jnp.asarray(state, jnp.float32)).data._impl
        n = int(np.asarray(out.nacon).ravel()[0])
        return bowl_pairs(np.asarray(out.contact__geom)[:n])

    assert warp_pairs(env) == ref
    convex = copy.copy(env)
    convex.mx = put_warp_model(env.mj_model, EnvConfig(box_box="convex"))
    got = warp_pairs(convex)
    assert sorted(set(got)) == sorted(set(ref)) and len(got) < len(ref)


def test_sweep_and_prune_finds_the_same_contacts(spatial_env, spatial_reset):
    from mujoco import mjx

    sap = put_warp_model(spatial_env.mj_model, dataclasses.replace(spatial_env.config, broadphase="SAP_TILE"))

    def substeps(mx, data):
        return jax.vmap(lambda d: jax.lax.fori_loop(0, 5, lambda i, x: mjx.step(mx, x), d))(data)

    a, b = (jax.jit(substeps)(mx, spatial_reset.data) for mx in (spatial_env.mx, sap))
    assert int(a._impl.nacon.ravel()[0]) == int(b._impl.nacon.ravel()[0]) > 40  # objects resting on the table
    np.testing.assert_allclose(np.asarray(a.qpos), np.asarray(b.qpos), atol=1e-6)  # contact order may differ


def _world(state, i):
    return jax.tree.map(lambda x: x[i] if hasattr(x, "shape") and x.shape[:1] == (2,) else x, state)


def test_simulator_math_uses_full_float32_matmuls(spatial_env, spatial_reset):
    """JAX lets GPUs run float32 dots in TF32 by default; the env's reset, step and the expert must not
    (mjx_tasks/sim/precision.py): every dot_general they lower to asks for HIGHEST precision."""
    import re

    from mjx_tasks.eval import rollout
    from mjx_tasks.expert import expert
    from mjx_tasks.sim.batched import BatchedEnv

    benv = BatchedEnv(spatial_env, render=None)
    policy = expert.expert_policy(spatial_env)
    obs = policy_obs(benv, policy, spatial_reset)[1]
    lowered = {
        "reset": jax.jit(lambda k: benv.reset(k, jnp.array([0, 1]), jnp.array([0, 0]), render=False)).lower(
            jax.random.PRNGKey(0)),
        "step": jax.jit(lambda s: benv.step(s, jnp.zeros((2, 7)), render=False)).lower(spatial_reset),
        "expert": jax.jit(lambda o: policy.fn(None, o, policy.init(o), jax.random.PRNGKey(0))).lower(obs),
    }
    for name, low in lowered.items():
        dots = re.findall(r"stablehlo\.dot_general[^\n]*", low.as_text())
        assert dots, name
        loose = [d for d in dots if "precision = [HIGHEST, HIGHEST]" not in d]
        assert not loose, f"{name}: {len(loose)} of {len(dots)} dots at default precision, e.g. {loose[0][:160]}"


_LOWER_RESET = """
import hashlib, jax, jax.numpy as jnp
from mjx_tasks.sim.batched import BatchedEnv
from mjx_tasks.sim.env import EnvConfig, LiberoEnv
env = LiberoEnv(EnvConfig(suite="libero_spatial", tasks=(0,)), num_worlds=1)
benv = BatchedEnv(env, render=None)
low = jax.jit(lambda k: benv.reset(k, jnp.zeros(1, jnp.int32), jnp.zeros(1, jnp.int32), render=False))
print("HASH", hashlib.sha256(low.lower(jax.random.PRNGKey(0)).as_text().encode()).hexdigest())
"""


def test_programs_are_the_same_in_every_process():
    """The env's constants (its MJX Data template is baked into every program) carry no uninitialised
    memory, so two processes lower the same program text: JAX's persistent compilation cache
    (paths.enable_jax_cache) can then reuse a compiled rollout across runs."""
    import subprocess
    import sys

    from mjx_tasks.assets import paths

    def run():
        out = subprocess.run([sys.executable, "-c", _LOWER_RESET], capture_output=True, text=True, check=True,
                             cwd=paths.REPO_ROOT, env={**os.environ, "PYTHONPATH": str(paths.REPO_ROOT)})
        return [line for line in out.stdout.splitlines() if line.startswith("HASH")]

    first, second = run(), run()
    assert len(first) == 1 and first == second
