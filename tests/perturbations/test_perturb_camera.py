"""Camera axis: the reference's camera move, per-level ranges, and in the env: only agentview changes."""
from __future__ import annotations

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from perturbations import base, camera

NOMINAL_POS = np.array([0.6586131746834771, 0.0, 1.6103500240372423])      # LIBERO's tabletop agentview
NOMINAL_QUAT = np.array([0.6380177736282349, 0.3048497438430786, 0.30484986305236816, 0.6380177736282349])
PIVOT = np.array(camera.PIVOT)


def _pose(h=0.0, v=0.0, s=1.0, r=0.0, e=0.0):
    p, q = camera.agentview_pose(NOMINAL_POS, NOMINAL_QUAT, h, v, s, r, e)
    return np.asarray(p, np.float64), np.asarray(q, np.float64)


def _fwd(q):
    return np.asarray(camera.forward(jnp.asarray(q, jnp.float32)), np.float64)


def _line_dist(p, f, x):
    d = x - p
    return np.linalg.norm(d - (d @ f) * f)


def _scipy_pose(h, v, s, r, e):
    """The same sequence written with scipy rotations (world-frame rotations compose on the left)."""
    rot = Rotation.from_quat(NOMINAL_QUAT[[1, 2, 3, 0]])
    tilt = Rotation.from_rotvec(np.radians(-v) * np.array([0, 1, 0]))
    pos, rot = PIVOT + tilt.apply(NOMINAL_POS - PIVOT), tilt * rot
    yaw = Rotation.from_euler("z", h, degrees=True)
    pos, rot = yaw.apply(pos), yaw * rot
    pos = PIVOT + s * (pos - PIVOT)
    rot = Rotation.from_rotvec(np.radians(-e) * np.array([0, 1, 0])) * Rotation.from_euler("z", r, degrees=True) * rot
    q = rot.as_quat()[[3, 0, 1, 2]]
    return pos, q * np.sign(q[0])


@pytest.mark.parametrize("hvsre", [(0, 0, 1, 0, 0), (35, 0, 1, 0, 0), (-70, 15, 1, 0, 0), (0, 0, 1.8, 0, 0),
                                   (0, 0, 1, -6, 8), (20, 15, 1.3, 4, -5)])
def test_pose_matches_the_reference_composition(hvsre):
    p, q = _pose(*hvsre)
    rp, rq = _scipy_pose(*hvsre)
    np.testing.assert_allclose(p, rp, atol=2e-6)
    np.testing.assert_allclose(q * np.sign(q[0]), rq, atol=2e-6)


def test_orbit_keeps_the_camera_aimed_at_the_pivot_region():
    f0 = _fwd(NOMINAL_QUAT)
    miss0 = _line_dist(NOMINAL_POS, f0, PIVOT)            # the nominal axis passes ~0.22 m from the pivot
    r0 = np.linalg.norm(NOMINAL_POS - PIVOT)
    for h, v in [(30, 0), (-75, 0), (50, 15), (-10, 15)]:
        p, q = _pose(h=h, v=v)
        f = _fwd(q)
        assert abs(_line_dist(p, f, PIVOT) - miss0) < 1e-5                 # still aimed at the same spot
        assert abs(np.linalg.norm(p - PIVOT) - r0) < 1e-5                   # on the sphere about the pivot
        assert (PIVOT - p) @ f > 0.9 * np.linalg.norm(PIVOT - p)            # the pivot is in front
        az = np.degrees(np.arctan2(p[1], p[0]) - np.arctan2(NOMINAL_POS[1], NOMINAL_POS[0]))
        assert abs((az - h + 180) % 360 - 180) < 1e-3                       # orbited by H about world z
    p, q = _pose(v=15)
    assert p[2] > NOMINAL_POS[2] + 0.1 and np.degrees(np.arcsin(-_fwd(q)[2])) > np.degrees(np.arcsin(-f0[2])) + 14


def test_scale_and_in_place_turns():
    p, q = _pose(s=1.6)
    np.testing.assert_allclose(p - PIVOT, 1.6 * (NOMINAL_POS - PIVOT), atol=1e-6)
    np.testing.assert_allclose(q, NOMINAL_QUAT, atol=1e-6)
    assert abs(_line_dist(p, _fwd(q), PIVOT) - 1.6 * _line_dist(NOMINAL_POS, _fwd(NOMINAL_QUAT), PIVOT)) < 1e-5
    f0 = _fwd(NOMINAL_QUAT)
    p, q = _pose(r=7.0)
    np.testing.assert_allclose(p, NOMINAL_POS, atol=1e-6)
    f = _fwd(q)
    assert abs(np.degrees(np.arctan2(f[1], f[0]) - np.arctan2(f0[1], f0[0])) - 7.0) < 1e-3 and abs(f[2] - f0[2]) < 1e-6
    p, q = _pose(e=6.0)                                    # -E about world y: this camera pitches 6 deg down
    f = _fwd(q)
    assert abs(np.degrees(np.arccos(np.clip(f @ f0, -1, 1))) - 6.0) < 1e-3 and f[2] < f0[2]


def test_draw_ranges_per_level():
    keys = jax.random.split(jax.random.PRNGKey(0), 600)
    every = jax.jit(lambda ks: [jax.vmap(lambda k: camera.draw(k, lv))(ks) for lv in range(1, 6)])(keys)
    for level in range(1, 6):
        hvsre = np.asarray(every[level - 1])
        h, v, s, r, e = hvsre.T
        orbit, scale, turn = h != 0, s != 1, (r != 0) | (e != 0)
        assert np.all(orbit.astype(int) + scale + turn == 1), "exactly one group per world"
        lo, hi = (level - 1) / 5, level / 5
        def band(rng, x):
            return (rng[0] + (rng[1] - rng[0]) * lo - 1e-4 <= x) & (x <= rng[0] + (rng[1] - rng[0]) * hi + 1e-4)
        assert band(camera.H_RANGE, np.abs(h[orbit])).all() and band(camera.S_RANGE, s[scale]).all()
        assert band(camera.TURN_RANGE, np.abs(r[turn])).all() and band(camera.TURN_RANGE, np.abs(e[turn])).all()
        assert set(np.unique(v)) <= {0.0, camera.TILT_DEG} and not v[~orbit].any()
        freq = np.array([orbit.mean(), scale.mean(), turn.mean()])
        np.testing.assert_allclose(freq, np.array(camera.GROUP_FREQ) / sum(camera.GROUP_FREQ), atol=0.07)
        assert (h[orbit] > 0).mean() == pytest.approx(0.5, abs=0.1)
    np.testing.assert_array_equal(np.asarray(camera.draw(keys[0], 0)), [0, 0, 1, 0, 0])


def test_determinism_levels_and_bad_input(sim_scene):
    si = sim_scene
    k = jax.random.PRNGKey(3)
    a, b = camera.sample(k, 3, si), camera.sample(k, 3, si)
    jax.tree.map(np.testing.assert_array_equal, a, b)
    tasks, eps = jnp.array([0, 1, 0]), jnp.array([5, 5, 6])
    cell = jax.jit(lambda key: base.batch(camera, key, 3, si, tasks, eps))
    b1, b2 = cell(k), cell(jax.random.PRNGKey(3))
    jax.tree.map(np.testing.assert_array_equal, b1, b2)
    assert not np.array_equal(b1.model["cam_pos"][0], b1.model["cam_pos"][2])   # another episode, another view
    m, c = si.mj_model, camera.camera_id(si.mj_model)
    others = np.arange(m.ncam) != c
    for p in (a, b1):
        pos, quat = np.asarray(p.model["cam_pos"]), np.asarray(p.model["cam_quat"])
        np.testing.assert_array_equal(pos[..., others, :], np.broadcast_to(m.cam_pos[others].astype(np.float32),
                                                                          pos[..., others, :].shape))
        np.testing.assert_array_equal(quat[..., others, :], np.broadcast_to(m.cam_quat[others].astype(np.float32),
                                                                            quat[..., others, :].shape))
    zero = camera.sample(k, 0, si)
    np.testing.assert_array_equal(zero.model["cam_pos"], m.cam_pos.astype(np.float32))
    with pytest.raises(ValueError, match="level"):
        camera.sample(k, 6, si)
    bad = mujoco.MjModel.from_xml_string("<mujoco><worldbody><camera name='other'/></worldbody></mujoco>")
    with pytest.raises(ValueError, match="agentview"):
        camera.camera_id(bad)


# -- in the env ------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def sim():
    from mjx_tasks.sim.batched import BatchedEnv, RenderConfig
    from mjx_tasks.sim.env import EnvConfig, LiberoEnv

    env = LiberoEnv(EnvConfig(suite="libero_spatial", tasks=(0, 1), settle_steps=2), num_worlds=2)
    benv = BatchedEnv(env, RenderConfig(resolution=128))
    tasks, inits, key = jnp.array([0, 1]), jnp.array([0, 3]), jax.random.PRNGKey(0)
    plain = jax.jit(lambda k: benv.reset(k, tasks, inits))(key)
    perturbed = jax.jit(lambda k, p: benv.reset(k, tasks, inits, perturbation=p))
    return SimpleNamespace(env=env, plain=plain, reset=lambda p: perturbed(key, p), si=base.scene_info(env))


@pytest.fixture(scope="module")
def sim_scene():
    """SceneInfo without the simulator (the scene's compiled model only)."""
    from mjx_tasks.assets import scene

    m = scene.load_model(_spatial_scene_id())
    return base.SceneInfo(mj_model=m, task_specs=(), instructions=(), arm_qpos_adr=np.arange(7),
                          nominal_arm_qpos=np.zeros(7), suite="libero_spatial", task_ids=(0,))


def _spatial_scene_id() -> str:
    import json

    from mjx_tasks.assets import paths

    return json.loads((paths.task_dir("libero_spatial") / "00.json").read_text())["scene"]


def _stack(*trees):
    return jax.tree.map(lambda *x: jnp.stack(x), *trees)


def test_level_zero_is_the_unperturbed_env(sim):
    s = sim.reset(base.batch(camera, jax.random.PRNGKey(1), 0, sim.si, jnp.array([0, 1]), jnp.array([0, 3])))
    for k in ("agentview", "wrist", "eef_pos", "joint_pos"):
        np.testing.assert_array_equal(np.asarray(s.obs[k]), np.asarray(sim.plain.obs[k]))
    np.testing.assert_array_equal(np.asarray(s.data.qpos), np.asarray(sim.plain.data.qpos))


def test_only_the_agentview_of_the_perturbed_world_changes(sim):
    moved = camera.sample(jax.random.PRNGKey(7), 4, sim.si)
    s = sim.reset(_stack(camera.identity(sim.si), moved))         # world 0 unperturbed, world 1 level 4
    c = camera.camera_id(sim.env.mj_model)
    ag, ag0 = np.asarray(s.obs["agentview"]).astype(int), np.asarray(sim.plain.obs["agentview"]).astype(int)
    np.testing.assert_array_equal(ag[0], ag0[0])
    assert np.abs(ag[1] - ag0[1]).mean() > 10, "the moved camera should see the scene differently"
    assert ag[1].std() > 20, "the moved camera should still see the scene"
    np.testing.assert_array_equal(np.asarray(s.obs["wrist"]), np.asarray(sim.plain.obs["wrist"]))
    np.testing.assert_array_equal(np.asarray(s.data.qpos), np.asarray(sim.plain.data.qpos))   # physics untouched
    # The env's kinematics placed the camera where the perturbation says.
    np.testing.assert_allclose(np.asarray(s.data.cam_xpos[1, c]), np.asarray(moved.model["cam_pos"][c]), atol=1e-5)
    want = np.zeros(9)
    mujoco.mju_quat2Mat(want, np.asarray(moved.model["cam_quat"][c], np.float64))
    np.testing.assert_allclose(np.asarray(s.data.cam_xmat[1, c]).reshape(9), want, atol=1e-5)
    np.testing.assert_allclose(np.asarray(s.data.cam_xpos[0, c]), sim.env.mj_model.cam_pos[c], atol=1e-5)
