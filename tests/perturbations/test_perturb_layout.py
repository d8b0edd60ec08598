"""Layout axis: distractors parked in the scene model, task objects shifted by the level's distance,
distractors moved onto free table cells; no interpenetration at reset, stable after settling.

Physics checks run on CPU MuJoCo with robosuite's controller (mjx_tasks.sim.cpu_reference, the same
execution model as the env) on the libero_spatial scene built with 5 distractors; the MJX env is used
only to check that the axis goes through `reset` unchanged (level 0 bit for bit, level 3 = CPU qpos)."""
from __future__ import annotations


import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjx_tasks.assets import paths, scene as scene_lib, scene_distractors
from mjx_tasks.assets.suites import SETTLE_ACTION
from mjx_tasks.assets.tasks import init_states, scene_info_from_cache
from mjx_tasks.sim import cpu_reference
from mjx_tasks.sim.perturbation import Perturbation
from perturbations import base, layout
from perturbations.layout_geometry import tables

SUITE, TASKS = "libero_spatial", (0, 3, 5, 7)   # on the table, stacked on an object, on the ramekin, on the stove
EDITS = scene_lib.SceneEdits(distractors=5)
BOTH = layout.axis("both")   # both kinds on every world: what most checks here need


def _scene_info(suite: str, tasks: tuple[int, ...], edits) -> base.SceneInfo:
    return scene_info_from_cache(suite, tasks, edits)


@pytest.fixture(scope="module")
def scene():
    return _scene_info(SUITE, TASKS, EDITS)


@pytest.fixture(scope="module")
def states(scene):
    return np.stack([scene_distractors.pad_states(np.load(paths.task_dir(SUITE) / f"{t:02d}_init.npy"), scene.mj_model)
                     for t in TASKS])


@pytest.fixture(scope="module")
def resolve(scene):
    return jax.jit(lambda p, t, s: layout.resolve(p, scene, t, s))


def _cpu(scene, ti: int, flat: np.ndarray) -> cpu_reference.CpuOSCEnv:
    env = cpu_reference.CpuOSCEnv(scene.mj_model, scene_lib.robot_spec(scene.task_specs[0]["scene"]),
                                  scene.task_specs[ti].get("fixture_poses"))
    env.reset_to(flat)
    return env


def _penetration(m: mujoco.MjModel, d: mujoco.MjData) -> dict[tuple[int, int], float]:
    """Deepest contact per pair of root bodies (negative = penetration)."""
    out: dict[tuple[int, int], float] = {}
    for c in d.contact[:d.ncon]:
        a, b = (int(m.body_rootid[m.geom_bodyid[g]]) for g in c.geom)
        key = (min(a, b), max(a, b))
        out[key] = min(out.get(key, 0.0), float(c.dist))
    return out


def _z_axis(q: np.ndarray) -> np.ndarray:
    r = np.zeros(9)
    mujoco.mju_quat2Mat(r, q / np.linalg.norm(q))
    return r.reshape(3, 3)[:, 2]


def test_distractors_are_parked_out_of_sight_touching_only_the_floor(scene, states):
    m = scene.mj_model
    raw = scene_lib.load_model(scene.task_specs[0]["scene"])
    names = scene_distractors.names(m)
    assert len(names) == 5 and m.nq == raw.nq + 35 and m.nv == raw.nv + 30
    assert not {n.split("_", 1)[1] for n in names} & scene_distractors.scene_categories(raw)
    assert states.shape[-1] == 1 + m.nq + m.nv
    for k, t in enumerate(TASKS):  # the scene's own columns are the stored states
        stored = np.load(paths.task_dir(SUITE) / f"{t:02d}_init.npy")
        np.testing.assert_array_equal(states[k, :, :1 + raw.nq], stored[:, :1 + raw.nq])
        np.testing.assert_array_equal(states[k, :, 1 + m.nq:1 + m.nq + raw.nv], stored[:, 1 + raw.nq:])
    # Small textures and meshes, as the scene's own.
    bodies = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"{n}_main") for n in names]
    for g in range(m.ngeom):
        if m.geom_bodyid[g] in bodies and m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH and not m.geom_contype[g]:
            assert m.mesh_facenum[m.geom_dataid[g]] <= scene_distractors.FACES
    assert max(m.tex_width.max(), m.tex_height.max()) <= max(raw.tex_width.max(), raw.tex_height.max())
    # Behind the agentview camera.
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "agentview")
    forward = -d.cam_xmat[cam].reshape(3, 3)[:, 2]
    assert all(np.dot(d.xpos[b] - d.cam_xpos[cam], forward) < 0 for b in bodies)
    # Through settling they touch nothing but the floor, and stay put.
    env = _cpu(scene, 0, states[0, 0])
    for _ in range(10):
        env.step(np.asarray(SETTLE_ACTION))
    pairs = _penetration(m, env.data)
    for b in bodies:
        assert {a if a != b else c for a, c in pairs if b in (a, c)} <= {0}, "a distractor touches a non-floor body"
    for k, a in enumerate(scene_distractors.joints(m)):
        qa = m.jnt_qposadr[a]
        assert np.linalg.norm(env.data.qpos[qa:qa + 3] - m.qpos0[qa:qa + 3]) < 3e-3
        assert np.dot(_z_axis(env.data.qpos[qa + 3:qa + 7]), _z_axis(m.qpos0[qa + 3:qa + 7])) > 0.999


def test_level_zero_is_the_identity_and_keys_are_deterministic(scene, states, resolve):
    tasks, eps = jnp.arange(len(TASKS)), jnp.array([0, 9, 4, 30])
    flat = jnp.asarray(states[np.arange(len(TASKS)), np.asarray(eps)], jnp.float32)
    res = jax.jit(jax.vmap(lambda p, t, s: layout.resolve(p, scene, t, s)))
    zero = res(base.batch(layout, jax.random.PRNGKey(1), 0, scene, tasks, eps), tasks, flat)
    assert not np.any(np.asarray(zero.qpos_delta))
    assert not np.any(np.asarray(zero.layout["shifted"])) and not np.any(np.asarray(zero.layout["placed"]))
    a = res(base.batch(layout, jax.random.PRNGKey(1), 4, scene, tasks, eps), tasks, flat).qpos_delta
    b = res(base.batch(layout, jax.random.PRNGKey(1), 4, scene, tasks, eps), tasks, flat).qpos_delta
    c = res(base.batch(layout, jax.random.PRNGKey(2), 4, scene, tasks, eps), tasks, flat).qpos_delta
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.abs(np.asarray(a) - np.asarray(c)).max() > 1e-3
    assert set(layout.identity(scene).parts()) == set(layout.sample(jax.random.PRNGKey(0), 3, scene).parts())


def test_level_zero_cells_skip_resolve_and_match_it(scene, states):
    """cells.cell at level 0 returns `resolved_identity` (no op-by-op resolve): the same tree, shapes,
    dtypes and values as resolving the identity."""
    from perturbations import cells

    tasks, eps = np.arange(len(TASKS)), np.array([0, 9, 4, 30])
    got = cells.cell("layout", jax.random.PRNGKey(1), 0, scene, tasks, eps)
    flat = jnp.asarray(states[tasks, eps], jnp.float32)
    want = jax.jit(jax.vmap(lambda p, t, s: layout.resolve(p, scene, t, s)))(
        base.batch(layout, jax.random.PRNGKey(1), 0, scene, jnp.asarray(TASKS), jnp.asarray(eps)),
        jnp.asarray(tasks, jnp.int32), flat)
    assert jax.tree.structure(got) == jax.tree.structure(want)
    for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        assert (g.shape, g.dtype) == (w.shape, w.dtype)
        np.testing.assert_array_equal(np.asarray(g), np.asarray(w))
    with pytest.raises(ValueError, match="init_states must be"):     # still checked at level 0
        cells.cell("layout", jax.random.PRNGKey(1), 0, scene, tasks, eps, init_states=flat[:, :5])


def test_reference_radii_and_one_kind_per_world_by_default(scene):
    """Shift radii are the reference's per suite (K, 3K, 2K, K cm at level K); the default mode makes every
    world one kind of layout task, shifted or given distractors, never both, about half each."""
    assert [layout.shift_radius(s, 4) for s in ("libero_spatial", "libero_object", "libero_goal", "libero_10")] \
        == pytest.approx([0.04, 0.12, 0.08, 0.04])
    keys = jax.random.split(jax.random.PRNGKey(3), 400)
    for level in (1, 5):
        lay = jax.vmap(lambda k: layout.sample(k, level, scene))(keys).layout
        radius, count = np.asarray(lay["radius"]), np.asarray(lay["count"])
        shift = radius > 0
        assert np.all(shift != (count > 0))                          # exactly one kind per world
        assert np.all(radius[shift] == np.float32(layout.shift_radius(SUITE, level)))
        assert np.all(count[~shift] == layout.COUNT[level])
        assert 0.4 < shift.mean() < 0.6, shift.mean()
    both = BOTH.sample(keys[0], 2, scene).layout
    assert float(both["radius"]) > 0 and int(both["count"]) == 2


def test_objects_move_by_the_level_distance(scene, states, resolve):
    tb = tables(scene)
    qadr = tb.obj_qadr
    counts = np.zeros((6, 2))
    for level in range(1, 6):
        for ti in range(len(TASKS)):
            for e in (0, 17):
                p = resolve(BOTH.sample(jax.random.PRNGKey(10 * level + e + ti), level, scene), ti, states[ti, e])
                delta = np.asarray(p.qpos_delta)
                moved = np.asarray(p.layout["shifted"])
                root = tb.root[ti]
                for i, a in enumerate(qadr):
                    dist = np.linalg.norm(delta[a:a + 2])
                    if moved[i]:
                        assert 0 < dist <= layout.shift_radius(SUITE, level) + 1e-6
                        np.testing.assert_array_equal(delta[a:a + 2], delta[qadr[root[i]]:qadr[root[i]] + 2])
                    else:
                        assert dist == 0
                    assert not np.any(delta[a + 2:a + 7])             # height and orientation kept
                    if root[i] < 0:
                        assert not moved[i]                           # in / on a fixture: stays
                counts[level] += [moved[root >= 0].sum(), (root >= 0).sum()]
    share = counts[1:, 0] / counts[1:, 1]
    print("share of movable objects shifted, levels 1-5:", np.round(share, 2))
    assert np.all(share[:3] == 1.0) and np.all(share >= 0.75), share
    # The stacked / contained objects of these tasks are classified as the scene says.
    names = [n.removesuffix("_main") for n in tb.obj_names]
    bowl, cookies, ramekin = names.index("akita_black_bowl_1"), names.index("cookies_1"), \
        names.index("glazed_rim_porcelain_ramekin_1")
    assert tb.root[0, bowl] == bowl and tb.root[1, bowl] == cookies and tb.root[2, bowl] == ramekin
    assert tb.root[3, bowl] == -1                                     # on the stove


@pytest.mark.parametrize("level", [1, 3, 5])
def test_no_penetration_at_reset_and_stable_after_settling(scene, states, resolve, level):
    m, tb = scene.mj_model, tables(scene)
    d_bodies = [int(m.jnt_bodyid[j]) for j in scene_distractors.joints(m)]
    for ti in range(len(TASKS)):
        e = (11 * level + 3 * ti) % states.shape[1]
        p = resolve(BOTH.sample(jax.random.PRNGKey(100 * level + ti), level, scene), ti, states[ti, e])
        delta = np.asarray(p.qpos_delta, np.float64)
        placed = np.asarray(p.layout["placed"])
        assert placed.sum() == layout.COUNT[level], placed
        base_env, env = _cpu(scene, ti, states[ti, e]), _cpu(scene, ti, states[ti, e] + np.r_[0, delta, np.zeros(m.nv)])
        # Reset: no contact penetrates deeper than 2 mm beyond what the unperturbed state already has.
        before, after = _penetration(m, base_env.data), _penetration(m, env.data)
        for pair, dist in after.items():
            assert dist > min(before.get(pair, 0.0), 0.0) - 2e-3, (pair, dist)
        for _ in range(15):
            base_env.step(np.asarray(SETTLE_ACTION))
            env.step(np.asarray(SETTLE_ACTION))
        q, q0 = env.data.qpos, base_env.data.qpos
        assert np.all(np.isfinite(q))
        # Shifted objects settle where the unperturbed ones do, moved by the shift.
        for i, a in enumerate(tb.obj_qadr):
            if np.linalg.norm(base_env.data.qpos[a:a + 2] - states[ti, e, 1 + a:3 + a]) > 0.01:
                continue  # already unstable without the perturbation (e.g. a bowl sliding off the ramekin)
            np.testing.assert_allclose(q[a:a + 2] - q0[a:a + 2], delta[a:a + 2], atol=0.01)
            assert abs(q[a + 2] - q0[a + 2]) < 0.01
        # Distractors on the table: resting, upright, at rest, inside their placement area.
        area = tb.d_area[ti]
        for k, (j, b) in enumerate(zip(scene_distractors.joints(m), d_bodies)):
            if not placed[k]:
                continue
            a = m.jnt_qposadr[j]
            target = states[ti, e, 1 + a:1 + a + 7] + delta[a:a + 7]
            assert abs(q[a + 2] - target[2]) < 0.01 and np.linalg.norm(q[a:a + 2] - target[:2]) < 0.01
            assert np.dot(_z_axis(q[a + 3:a + 7]), _z_axis(target[3:])) > np.cos(np.radians(10))
            assert np.linalg.norm(env.data.qvel[m.jnt_dofadr[j]:m.jnt_dofadr[j] + 3]) < 0.05
            assert area[0] <= q[a] <= area[2] and area[1] <= q[a + 1] <= area[3]


def test_goal_objects_stay_on_the_table(scene, states, resolve):
    """After the largest shift, the objects the goal is about are inside the placement area (which lies
    on the table top, within the robot's usual workspace) or, if they started outside it (in a fixture),
    no further out."""
    m, tb = scene.mj_model, tables(scene)
    names = list(tb.obj_names)

    def outside(x, y, area):
        return max(area[0] - x, area[1] - y, x - area[2], y - area[3], 0.0)

    for ti, spec in enumerate(scene.task_specs):
        goal = {p[k] for p in spec["predicates"] for k in ("item", "support") if k in p}
        for e in range(0, 50, 10):
            p = resolve(BOTH.sample(jax.random.PRNGKey(e + ti), 5, scene), ti, states[ti, e])
            q0 = states[ti, e, 1:1 + m.nq]
            q = q0 + np.asarray(p.qpos_delta)
            for body in goal:
                a = tb.obj_qadr[names.index(body)]
                assert outside(q[a], q[a + 1], tb.area[ti]) <= outside(q0[a], q0[a + 1], tb.area[ti]) + 1e-6, body
                if tb.root[ti, names.index(body)] >= 0:
                    assert outside(q[a], q[a + 1], tb.area[ti]) < 0.05, body   # movable: on the table


def test_through_the_mjx_env(scene, states):
    """The axis goes through LiberoEnv.reset_to: level 0 is the unperturbed load bit for bit, level 3's
    shift lands in the env's qpos (shift mode on the scene without distractors)."""
    from mjx_tasks.sim.env import EnvConfig, LiberoEnv

    env = LiberoEnv(EnvConfig(suite=SUITE, tasks=(0, 3)), num_worlds=2)
    info = base.scene_info(env)
    axis = layout.axis("shift")
    tasks, inits = jnp.array([0, 1]), jnp.array([2, 5])
    flat = jnp.asarray(env.init_states)[tasks, inits]

    def cell(level):
        pert = base.batch(axis, jax.random.PRNGKey(3), level, info, tasks, inits)
        return jax.vmap(lambda p, t, s: axis.resolve(p, info, t, s))(pert, tasks, flat)

    load = jax.jit(lambda p: jax.vmap(lambda f, t, i, w, q: env.reset_to(f, t, i, w, perturbation=q))(
        flat, tasks, inits, jnp.arange(2), p))
    plain, zero, three = load(Perturbation()), load(cell(0)), cell(3)
    for a, b in [(plain.data.qpos, zero.data.qpos), (plain.data.xpos, zero.data.xpos),
                 (plain.data.qvel, zero.data.qvel)]:
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    moved = load(three)
    np.testing.assert_allclose(np.asarray(moved.data.qpos) - np.asarray(plain.data.qpos),
                               np.asarray(three.qpos_delta), atol=1e-6)
    assert np.asarray(three.layout["shifted"]).any()
    with pytest.raises(ValueError, match="distractors"):
        layout.sample(jax.random.PRNGKey(0), 2, info)       # the default mode needs a scene with distractors


def test_bad_input_is_rejected(scene):
    m = scene.mj_model
    with pytest.raises(ValueError, match="mode"):
        layout.axis("upside-down")
    with pytest.raises(ValueError, match="level"):
        layout.sample(jax.random.PRNGKey(0), -1, scene)
    with pytest.raises(ValueError, match="columns"):
        scene_distractors.pad_states(np.zeros((3, 10)), m)
    plain = scene_lib.load_model(scene.task_specs[0]["scene"])
    assert scene_distractors.choose(plain, 2) == list(scene_distractors.CANDIDATES[:2])
    with pytest.raises(ValueError, match="only"):
        scene_distractors.choose(plain, len(scene_distractors.CANDIDATES) + 1)
    with pytest.raises(ValueError, match=">= 0"):
        scene_distractors.add(mujoco.MjSpec(), plain, -1)
    with pytest.raises(ValueError, match="already has distractors"):
        scene_distractors.add(mujoco.MjSpec(), m, 1)


def test_a_floor_scene_of_libero_object_shifts_and_places_without_penetration():
    """libero_object's objects stand on the floor (no table): the layout still shifts all of them by the
    level's distance and places every distractor, with no new penetration and objects settling in place."""
    sc = _scene_info("libero_object", (0,), EDITS)
    tb = tables(sc)
    st = scene_distractors.pad_states(np.load(paths.task_dir("libero_object") / "00_init.npy"), sc.mj_model)
    p = layout.resolve(BOTH.sample(jax.random.PRNGKey(5), 5, sc), sc, 0, st[0])
    delta = np.asarray(p.qpos_delta, np.float64)
    assert np.asarray(p.layout["placed"]).sum() == layout.COUNT[5]
    assert np.asarray(p.layout["shifted"]).all()
    for a in tb.obj_qadr:
        assert 0 < np.linalg.norm(delta[a:a + 2]) <= layout.shift_radius("libero_object", 5) + 1e-6
    base_env, env = _cpu(sc, 0, st[0]), _cpu(sc, 0, st[0] + np.r_[0, delta, np.zeros(sc.mj_model.nv)])
    before, after = _penetration(sc.mj_model, base_env.data), _penetration(sc.mj_model, env.data)
    for pair, dist in after.items():
        assert dist > min(before.get(pair, 0.0), 0.0) - 2e-3, (pair, dist)
    for _ in range(15):
        base_env.step(np.asarray(SETTLE_ACTION))
        env.step(np.asarray(SETTLE_ACTION))
    for a in tb.obj_qadr:
        np.testing.assert_allclose(env.data.qpos[a:a + 2] - base_env.data.qpos[a:a + 2], delta[a:a + 2], atol=0.01)


def test_the_union_scene_lays_out_only_the_task_objects():
    """libero_object's union scene (mjx_tasks.assets.scene_union): the objects a task does not use stay
    parked (never shifted, not counted in the placement areas), so the task's tables are its own scene's."""
    own = _scene_info("libero_object", (2,), scene_lib.DEFAULT_EDITS)
    uni = scene_info_from_cache("libero_object", (2,), scene_lib.DEFAULT_EDITS, union=True)
    to, tu = tables(own), tables(uni)
    for key in ("area", "d_area", "cells", "rects"):
        np.testing.assert_allclose(getattr(tu, key), getattr(to, key), atol=1e-6, err_msg=key)
    used = {f"{o}_main" for o in uni.task_specs[0]["objects"]}
    for i, name in enumerate(tu.obj_names):
        if name not in used:
            assert tu.root[0, i] == -1, f"{name} is parked: it must stay"
            continue
        k = to.obj_names.index(name)
        assert tu.radius[0, i] == pytest.approx(to.radius[0, k])
        assert (tu.root[0, i] >= 0) == (to.root[0, k] >= 0)
    st = init_states("libero_object", 2, uni.mj_model)
    p = layout.resolve(layout.axis("shift").sample(jax.random.PRNGKey(5), 5, uni), uni, 0, st[0])
    delta = np.asarray(p.qpos_delta)
    for name, a in zip(tu.obj_names, tu.obj_qadr):
        moved = np.linalg.norm(delta[a:a + 2])
        assert (moved > 0) == (name in used), f"{name}: shifted by {moved:.3f} m"
