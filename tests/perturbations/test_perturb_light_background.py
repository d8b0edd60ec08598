"""Lighting and background axes: their ranges, the texture pool in the scene model, and in the env:
pixels change where they should, the physics not at all."""
from __future__ import annotations

import json
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjx_tasks.assets import paths, scene, scene_background
from mjx_tasks.sim.perturbation import Perturbation
from perturbations import background, base, light

POOL = scene.SceneEdits(background_pool=True)


def _scene_id(suite: str, task: int = 0) -> str:
    return json.loads((paths.task_dir(suite) / f"{task:02d}.json").read_text())["scene"]


def _info(m: mujoco.MjModel) -> base.SceneInfo:
    return base.SceneInfo(mj_model=m, task_specs=(), instructions=(), arm_qpos_adr=np.arange(7),
                          nominal_arm_qpos=np.zeros(7), suite="", task_ids=(0,))


@pytest.fixture(scope="module")
def models():
    sid = _scene_id("libero_spatial")
    return SimpleNamespace(plain=scene.load_model(sid), pool=scene.load_model(sid, POOL),
                           floor_scene=scene.load_model(_scene_id("libero_object"), POOL))


# -- lighting --------------------------------------------------------------------------------------

def test_light_ranges_per_level(models):
    m = models.plain
    si = _info(m)
    keys = jax.random.split(jax.random.PRNGKey(0), 300)
    every = jax.jit(lambda ks: [jax.vmap(lambda k: light.sample(k, lv, si))(ks) for lv in range(1, 6)])(keys)
    for level in range(1, 6):
        p = every[level - 1].model
        lo, hi = (level - 0.75) / 5, level / 5
        f = np.asarray(p["light_diffuse"]) / m.light_diffuse            # one factor per world, all lights
        assert np.allclose(f, f[:, :1, :1], rtol=1e-5)
        f = f[:, 0, 0]
        up, down = f > 1, f < 1
        assert up.any() and down.any()
        u = np.where(up, np.log(f) / np.log(light.DIFFUSE_UP), np.log(f) / np.log(light.DIFFUSE_DOWN))
        assert np.all((u > lo - 1e-4) & (u < hi + 1e-4)), (u.min(), u.max())
        d = np.asarray(p["light_dir"])
        np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-5)
        tilt = np.degrees(np.arccos(np.clip((d * m.light_dir).sum(-1), -1, 1)))
        want = np.broadcast_to(u[:, None] * light.TILT_MAX_DEG, tilt.shape)    # up to 60 deg at level 5
        np.testing.assert_allclose(tilt, want, atol=0.05)
        shift = np.asarray(p["light_pos"]) - m.light_pos
        assert np.abs(shift[..., 2]).max() < 1e-5
        assert np.all(np.linalg.norm(shift, axis=-1) <= u[:, None] * light.SHIFT_MAX + 1e-5)
        amb = np.asarray(p["light_ambient"])
        assert np.all((amb >= 0) & (amb <= u[:, None, None] * light.AMBIENT_MAX + 1e-6))
        cast = np.asarray(p["light_castshadow"])
        assert cast.dtype == bool and abs(cast.mean() - u.mean()) < 0.08
    zero = light.sample(keys[0], 0, si).model
    np.testing.assert_array_equal(zero["light_diffuse"], m.light_diffuse.astype(np.float32))
    jax.tree.map(np.testing.assert_array_equal, light.sample(keys[1], 4, si), light.sample(keys[1], 4, si))
    with pytest.raises(ValueError, match="level"):
        light.sample(keys[0], -1, si)


# -- the texture pool in the scene model -------------------------------------------------------------

PHYSICS_FIELDS = ("body_pos", "body_quat", "body_mass", "body_inertia", "geom_type", "geom_size", "geom_pos",
                  "geom_quat", "geom_contype", "geom_conaffinity", "geom_friction", "geom_margin", "jnt_range",
                  "dof_damping", "actuator_gainprm", "qpos0")


def test_pool_is_added_without_touching_the_physics(models):
    m, p = models.plain, models.pool
    for f in PHYSICS_FIELDS:
        np.testing.assert_array_equal(getattr(p, f), getattr(m, f), err_msg=f)
    np.testing.assert_array_equal(p.geom_matid, m.geom_matid)      # nothing is swapped until a world asks
    roles = scene_background.surfaces(p)
    names = {r: [mujoco.mj_id2name(p, mujoco.mjtObj.mjOBJ_GEOM, int(g)) for g in ids] for r, ids in roles.items()}
    assert names["table"] == ["table_visual"] and names["floor"] == ["floor"]
    assert sorted(names["wall"]) == sorted(f"wall_{w}_visual" for w in ("left", "right", "rear", "front",
                                                                         "leftcorner", "rightcorner"))
    n_tex = len(list(scene_background.texture_dir().glob("*.png")))
    assert n_tex >= 30 and p.ntex == m.ntex + n_tex and p.nmat == m.nmat + 3 * n_tex
    pool = scene_background.pool(p)
    for role, mats in pool.items():
        assert len(mats) == n_tex
        tpl = scene_background.nominal_material(p, roles[role])
        for mat in mats:
            np.testing.assert_array_equal(p.mat_texrepeat[mat], p.mat_texrepeat[tpl])
            assert p.mat_texuniform[mat] == p.mat_texuniform[tpl] and p.mat_specular[mat] == p.mat_specular[tpl]
            tex = p.mat_texid[mat, mujoco.mjtTextureRole.mjTEXROLE_RGB]
            assert max(p.tex_width[tex], p.tex_height[tex]) <= POOL.texture_size
    # libero_object: objects stand on the floor, which is then the "table".
    fs = scene_background.surfaces(models.floor_scene)
    assert fs["floor"].size == 0 and [mujoco.mj_id2name(models.floor_scene, mujoco.mjtObj.mjOBJ_GEOM, int(g))
                                      for g in fs["table"]] == ["floor"]


def test_pool_errors(models, tmp_path):
    spec = mujoco.MjSpec.from_string("<mujoco><worldbody/></mujoco>")
    with pytest.raises(FileNotFoundError, match="no .png"):
        scene_background.add_pool(spec, models.plain, tmp_path, 64, textures=tmp_path)
    with pytest.raises(ValueError, match="background_pool"):
        background.sample(jax.random.PRNGKey(0), 2, _info(models.plain))


def test_background_levels(models):
    p = models.pool
    si = _info(p)
    roles, pool = scene_background.surfaces(p), scene_background.pool(p)
    role_of = {int(mat): r for r, mats in pool.items() for mat in mats}
    own = {r: scene_background.texture_mean(p, scene_background.nominal_material(p, g)) for r, g in roles.items()}
    keys = jax.random.split(jax.random.PRNGKey(0), 40)
    every = jax.jit(lambda ks: {lv: jax.vmap(lambda k: background.sample(k, lv, si))(ks).model["geom_matid"]
                                for lv in background.LEVEL_PLAN})(keys)
    for level, (changed, half) in background.LEVEL_PLAN.items():
        matid = np.asarray(every[level])
        for role, geoms in roles.items():
            if role not in changed:
                assert np.all(matid[:, geoms] == p.geom_matid[geoms]), (level, role)
                continue
            chosen = matid[:, geoms]
            assert np.all(chosen == chosen[:, :1]), "one material per surface"
            assert all(role_of[int(c)] == role for c in chosen[:, 0])
            def dist_to_own(mats):
                return np.array([np.linalg.norm(scene_background.texture_mean(p, int(c)) - own[role]) for c in mats])

            dist, all_dist = dist_to_own(chosen[:, 0]), np.sort(dist_to_own(pool[role]))
            median = np.median(all_dist[all_dist >= background.SAME_TEXTURE])
            assert (dist <= median + 1e-9).all() if half == "near" else (dist >= median - 1e-9).all(), (level, role)
            assert dist.min() >= background.SAME_TEXTURE and len(np.unique(chosen[:, 0])) > 3
        others = np.setdiff1d(np.arange(p.ngeom), np.concatenate([roles[r] for r in changed]))
        assert np.all(matid[:, others] == p.geom_matid[others])
    jax.tree.map(np.testing.assert_array_equal, background.sample(keys[0], 3, si), background.sample(keys[0], 3, si))
    np.testing.assert_array_equal(background.sample(keys[0], 0, si).model["geom_matid"], p.geom_matid)


# -- in the env ------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def sim():
    """Two worlds of libero_spatial task 0 (init states 0 and 3) in the scene with the pool, rendered with
    shadows on (so the per-light castshadow flags matter); the light and background perturbations share
    one structure (identity for the axis not under test): one compile."""
    from mjx_tasks.sim.batched import BatchedEnv, RenderConfig
    from mjx_tasks.sim.env import EnvConfig, LiberoEnv

    env = LiberoEnv(EnvConfig(suite="libero_spatial", tasks=(0,), edits=POOL, settle_steps=2), num_worlds=2)
    benv = BatchedEnv(env, RenderConfig(resolution=128, shadows=True))
    tasks, inits, key = jnp.array([0, 0]), jnp.array([0, 3]), jax.random.PRNGKey(0)
    plain = jax.jit(lambda k: benv.reset(k, tasks, inits))(key)
    perturbed = jax.jit(lambda k, p: benv.reset(k, tasks, inits, perturbation=p))
    si = base.scene_info(env)
    ident = Perturbation(model={**light.identity(si).model, **background.identity(si).model})

    def world1(axis, level, k=jax.random.PRNGKey(4)):
        """World 0 unperturbed, world 1 `axis` at `level`."""
        one = Perturbation(model={**ident.model, **axis.sample(k, level, si).model})
        return jax.tree.map(lambda a, b: jnp.stack([a, b]), ident, one)

    return SimpleNamespace(env=env, plain=plain, si=si, ident=ident, world1=world1,
                           reset=lambda p: perturbed(key, p))


def _same_physics(s, plain):
    np.testing.assert_array_equal(np.asarray(s.data.qpos), np.asarray(plain.data.qpos))
    np.testing.assert_array_equal(np.asarray(s.data.qvel), np.asarray(plain.data.qvel))


def test_level_zero_is_the_unperturbed_env(sim):
    both = jax.tree.map(lambda x: jnp.stack([x, x]), sim.ident)
    s = sim.reset(both)
    for k in ("agentview", "wrist"):
        np.testing.assert_array_equal(np.asarray(s.obs[k]), np.asarray(sim.plain.obs[k]))
    _same_physics(s, sim.plain)
    for axis in (light, background):   # what batch() gives at level 0 is that identity
        cell = base.batch(axis, jax.random.PRNGKey(2), 0, sim.si, jnp.array([0, 0]), jnp.array([0, 3]))
        for f, v in cell.model.items():
            np.testing.assert_array_equal(v, both.model[f])


def test_light_changes_pixels_not_physics(sim):
    s = sim.reset(sim.world1(light, 5))
    for k in ("agentview", "wrist"):
        img, ref = np.asarray(s.obs[k]).astype(int), np.asarray(sim.plain.obs[k]).astype(int)
        np.testing.assert_array_equal(img[0], ref[0])
        assert np.abs(img[1] - ref[1]).mean() > 5, k
    _same_physics(s, sim.plain)


def test_shadows_are_per_world(sim):
    """The scene's lights cast no shadows; turning them on in world 1 darkens some pixels there only."""
    on = Perturbation(model={**sim.ident.model, "light_castshadow": jnp.ones_like(sim.ident.model["light_castshadow"])})
    s = sim.reset(jax.tree.map(lambda a, b: jnp.stack([a, b]), sim.ident, on))
    img, ref = np.asarray(s.obs["agentview"]).astype(int), np.asarray(sim.plain.obs["agentview"]).astype(int)
    np.testing.assert_array_equal(img[0], ref[0])
    darker, brighter = (img[1] < ref[1] - 10).any(-1), (img[1] > ref[1] + 10).any(-1)
    assert darker.mean() > 0.01 and brighter.mean() < 0.001, (darker.mean(), brighter.mean())
    _same_physics(s, sim.plain)


def _segmentation(env, qpos: np.ndarray) -> np.ndarray:
    """Geom id per agentview pixel (-1: none), from CPU MuJoCo's OpenGL renderer in the same pose."""
    m = env.mj_model
    saved = m.body_pos.copy(), m.body_quat.copy()
    try:
        for name, pose in env.specs[0].get("fixture_poses", {}).items():
            b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
            m.body_pos[b], m.body_quat[b] = pose["pos"], pose["quat"]
        d = mujoco.MjData(m)
        d.qpos[:] = qpos
        mujoco.mj_forward(m, d)
        opt = mujoco.MjvOption()
        opt.geomgroup[:] = [int(g in (1, 2)) for g in range(len(opt.geomgroup))]   # the env's render groups
        try:
            r = mujoco.Renderer(m, 128, 128)
        except Exception as e:  # no OpenGL (install.sh installs OSMesa)
            pytest.skip(f"CPU renderer unavailable: {e}")
        try:
            r.enable_segmentation_rendering()
            r.update_scene(d, "agentview", scene_option=opt)
            seg = r.render()
        finally:
            r.close()
    finally:
        m.body_pos[:], m.body_quat[:] = saved
    return np.where(seg[..., 1] == mujoco.mjtObj.mjOBJ_GEOM, seg[..., 0], -1)


def test_background_changes_surfaces_only(sim):
    import cv2

    s = sim.reset(sim.world1(background, 4))                    # table and walls
    _same_physics(s, sim.plain)
    img, ref = np.asarray(s.obs["agentview"]).astype(int), np.asarray(sim.plain.obs["agentview"]).astype(int)
    np.testing.assert_array_equal(img[0], ref[0])
    changed = np.abs(img[1] - ref[1]).max(-1) > 12
    m = sim.env.mj_model
    seg = _segmentation(sim.env, np.asarray(sim.plain.data.qpos[1], np.float64))
    roles = scene_background.surfaces(m)
    fixtures = set(scene.fixture_bodies(m)) | {0}
    body = np.where(seg >= 0, m.geom_bodyid[np.maximum(seg, 0)], -1)
    erode = lambda mask: cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)  # noqa: E731
    surface = erode(np.isin(seg, np.concatenate([roles["table"], roles["wall"]])))
    foreground = erode((body >= 0) & ~np.isin(body, list(fixtures)))    # robot and objects
    floor = erode(np.isin(seg, roles["floor"]))
    assert surface.sum() > 2000 and foreground.sum() > 300, (surface.sum(), foreground.sum())
    assert changed[surface].mean() > 0.6, changed[surface].mean()
    assert changed[foreground].mean() < 0.05, changed[foreground].mean()
    assert changed[floor].mean() < 0.05 if floor.any() else True      # level 4 leaves the floor alone
