"""perturbations.cells: the grid entry point (axis names, levels, env requirements, per-world cells,
instructions). No MJX: scene infos are built from the bundles directly, cells are checked as pytrees."""
from __future__ import annotations


import jax
import mujoco
import numpy as np
import pytest

from mjx_tasks.assets import scene as scene_lib, scene_union
from mjx_tasks.assets.tasks import scene_info_from_cache
from perturbations import base, cells, language, layout, noise

SUITE = "libero_spatial"
ALL = ("camera", "init", "noise", "light", "background", "layout", "language")


def _scene_info(tasks: tuple[int, ...], edits=scene_lib.DEFAULT_EDITS, suite: str = SUITE) -> base.SceneInfo:
    return scene_info_from_cache(suite, tasks, edits)


@pytest.fixture(scope="module")
def grid_scene():
    """libero_spatial tasks 0, 1 in the scene every axis can use (one env for the whole grid)."""
    return _scene_info((0, 1), scene_lib.SceneEdits(**cells.env_requirements(ALL)["edits"]))


def _equal(a, b) -> bool:
    return jax.tree.structure(a) == jax.tree.structure(b) and all(
        np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_names_and_levels_parse_and_bad_ones_are_rejected():
    assert set(cells.AXES) == set(ALL)
    assert cells.parse_axes("camera, init,camera") == ["camera", "init"]
    assert cells.parse_axes("all") == list(cells.AXES)
    assert cells.parse_levels("1-5") == [1, 2, 3, 4, 5]
    assert cells.parse_levels("0,3,5,3") == [0, 3, 5]
    assert cells.parse_levels([2]) == [2]
    with pytest.raises(ValueError, match="unknown perturbation axis 'lighting'"):
        cells.parse_axes("camera,lighting")
    with pytest.raises(ValueError, match="no perturbation axis"):
        cells.parse_axes(" , ")
    for bad, msg in [("1-6", "level"), ("5-1", "range"), ("one", "bad level"), ("", "no perturbation level")]:
        with pytest.raises(ValueError, match=msg):
            cells.parse_levels(bad)
    with pytest.raises(ValueError, match="mode"):
        cells.axis_object("init", "sideways")
    with pytest.raises(ValueError, match="no modes"):
        cells.axis_object("camera", "reference")


def test_env_requirements_are_the_union_of_the_axes_needs():
    plain = cells.env_requirements(["camera", "init", "language"])
    assert plain == {"edits": {}, "render": {}, "image_transform": None}
    req = cells.env_requirements(ALL)
    assert req["edits"] == {"background_pool": True, "distractors": max(layout.COUNT)}
    assert req["render"] == {"shadows": True}
    assert req["image_transform"] is noise.apply
    assert cells.env_requirements(["layout"], {"layout": "shift"})["edits"] == {}
    from mjx_tasks.sim.batched import RenderConfig

    scene_lib.SceneEdits(**req["edits"]), RenderConfig(**req["render"])    # the kwargs exist
    with pytest.raises(ValueError, match="mode"):
        cells.env_requirements(["init"], {"init": "bogus"})


@pytest.mark.parametrize("axis", ALL)
def test_level_zero_is_the_identity_and_cells_are_deterministic(grid_scene, axis):
    tasks, eps = np.array([0, 1, 0, 1]), np.array([0, 0, 7, 7])
    key = jax.random.PRNGKey(3)
    zero = cells.cell(axis, key, 0, grid_scene, tasks, eps)
    obj = cells.axis_object(axis)
    ident = obj.identity(grid_scene)
    if hasattr(obj, "resolve"):   # level 0 resolves to no change at all
        assert not np.any(np.asarray(zero.qpos_delta))
    else:
        for w in range(len(tasks)):
            assert _equal(jax.tree.map(lambda x: x[w], zero), ident)
    a = cells.cell(axis, key, 4, grid_scene, tasks, eps)
    b = cells.cell(axis, key, 4, grid_scene, tasks[::-1], eps[::-1])
    assert _equal(a, jax.tree.map(lambda x: x[::-1], b))                  # batch order does not matter
    c = cells.cell(axis, jax.random.PRNGKey(4), 4, grid_scene, tasks, eps)
    assert not _equal(a, c)                                                # the seed does
    assert jax.tree.structure(a) == jax.tree.structure(zero)               # one compiled reset per grid
    assert a.parts()                                                       # the axis sets some part


def test_worlds_are_keyed_by_suite_task_not_env_position():
    """libero_object has one env per task: position 0 of an env holding task 1 must draw what task 1 draws
    in an env holding tasks 0 and 1."""
    both, only1 = _scene_info((0, 1)), _scene_info((1,))
    key = jax.random.PRNGKey(11)
    for axis in ("camera", "init", "language", "noise"):
        a = cells.cell(axis, key, 3, both, [1, 1], [2, 5])
        b = cells.cell(axis, key, 3, only1, [0, 0], [2, 5])
        assert _equal(a, b), axis
        c = cells.cell(axis, key, 3, both, [0, 0], [2, 5])
        assert not _equal(a, c), axis


def test_init_cells_are_resolved_against_the_worlds_start_state(grid_scene):
    tasks, eps = np.array([0, 1, 1]), np.array([4, 9, 60])
    states = cells._stored_states(grid_scene)
    np.testing.assert_array_equal(cells.init_index(grid_scene, eps), [4, 9, 10])
    adr = grid_scene.arm_qpos_adr
    for mode in ("true", "reference"):
        p = cells.cell("init", jax.random.PRNGKey(0), 5, grid_scene, tasks, eps, mode=mode)
        target = np.asarray(p.nullspace_target)
        np.testing.assert_allclose(np.linalg.norm(target - grid_scene.nominal_arm_qpos, axis=1), 0.5, atol=1e-5)
        start = states[tasks, cells.init_index(grid_scene, eps), 1:1 + grid_scene.mj_model.nq] + np.asarray(p.qpos_delta)
        if mode == "true":
            np.testing.assert_allclose(start[:, adr], target, atol=1e-6)    # the arm starts at the target
        else:
            assert not np.any(np.asarray(p.qpos_delta))                    # only the controller moves
        assert not np.any(np.delete(np.asarray(p.qpos_delta), adr, axis=1))
    with pytest.raises(ValueError, match="init_states"):
        cells.cell("init", jax.random.PRNGKey(0), 2, grid_scene, tasks, eps, init_states=np.zeros((3, 5)))


def test_layout_cells_shift_objects_and_place_distractors(grid_scene):
    p = cells.cell("layout", jax.random.PRNGKey(2), 3, grid_scene, [0, 1], [0, 1], mode="both")
    assert np.asarray(p.layout["placed"]).sum(axis=1).tolist() == [layout.COUNT[3]] * 2
    assert np.asarray(p.layout["shifted"]).any(axis=1).all()
    one = cells.cell("layout", jax.random.PRNGKey(2), 3, grid_scene, [0, 1] * 4, list(range(8)))   # default: either
    placed, shifted = np.asarray(one.layout["placed"]).any(axis=1), np.asarray(one.layout["shifted"]).any(axis=1)
    assert not np.any(placed & shifted) and np.all(placed | shifted)
    plain = _scene_info((0, 1))
    with pytest.raises(ValueError, match="distractors"):
        cells.cell("layout", jax.random.PRNGKey(2), 3, plain, [0], [0])
    shift = cells.cell("layout", jax.random.PRNGKey(2), 3, plain, [0], [0], mode="shift")
    assert 0 < np.abs(np.asarray(shift.qpos_delta)).max() <= layout.shift_radius("libero_spatial", 3) + 1e-6


def test_instructions_are_rewritten_only_by_the_language_axis(grid_scene):
    tasks, eps = [0, 1, 1], [0, 3, 4]
    for axis in ("camera", "light", "noise"):
        p = cells.cell(axis, jax.random.PRNGKey(1), 5, grid_scene, tasks, eps)
        assert cells.instructions(p, grid_scene, tasks) == [grid_scene.instructions[t] for t in tasks]
    assert cells.instructions(None, grid_scene, tasks) == [grid_scene.instructions[t] for t in tasks]
    p = cells.cell("language", jax.random.PRNGKey(1), 5, grid_scene, tasks, eps)
    texts = cells.instructions(p, grid_scene, tasks)
    for t, x, i in zip(tasks, texts, np.asarray(p.instruction)):
        assert x != grid_scene.instructions[t] and language.level_of(int(i)) == 5
        assert x in language.pool(SUITE, t)
    zero = cells.cell("language", jax.random.PRNGKey(1), 0, grid_scene, tasks, eps)
    assert cells.instructions(zero, grid_scene, tasks) == [grid_scene.instructions[t] for t in tasks]
    summary = cells.describe(p)
    assert [s["instruction_index"] for s in summary] == np.asarray(p.instruction).tolist()


def test_bad_worlds_are_rejected(grid_scene):
    with pytest.raises(ValueError, match="out of range"):
        cells.cell("camera", jax.random.PRNGKey(0), 1, grid_scene, [0, 2], [0, 0])
    with pytest.raises(ValueError, match=">= 0"):
        cells.cell("camera", jax.random.PRNGKey(0), 1, grid_scene, [0], [-1])
    with pytest.raises(ValueError, match="level"):
        cells.cell("camera", jax.random.PRNGKey(0), 7, grid_scene, [0], [0])
    with pytest.raises(ValueError, match="unknown perturbation axis"):
        cells.cell("weather", jax.random.PRNGKey(0), 1, grid_scene, [0], [0])


def test_combine_applies_several_axes_to_the_same_worlds(grid_scene):
    tasks, eps, key = [0, 1], [2, 3], jax.random.PRNGKey(5)
    parts = {a: cells.cell(a, key, 2, grid_scene, tasks, eps) for a in ("camera", "light", "init", "layout", "noise")}
    both = cells.combine(list(parts.values()))
    assert _equal(both.model["cam_pos"], parts["camera"].model["cam_pos"])
    assert _equal(both.model["light_dir"], parts["light"].model["light_dir"])
    np.testing.assert_array_equal(np.asarray(both.qpos_delta),
                                  np.asarray(parts["init"].qpos_delta) + np.asarray(parts["layout"].qpos_delta))
    assert _equal(both.image, parts["noise"].image) and _equal(both.layout, parts["layout"].layout)
    with pytest.raises(ValueError, match="cam_pos"):
        cells.combine([parts["camera"], parts["camera"]])
    with pytest.raises(ValueError, match="'image'"):
        cells.combine([parts["noise"], parts["noise"]])


def test_every_axis_draws_for_the_libero_object_union_scene():
    """The union scene (mjx_tasks.assets.scene_union) with what every axis needs: cells of every axis for
    two tasks of different own scenes, and the layout moves neither the parked objects nor their pose."""
    info = scene_info_from_cache("libero_object", (0, 1), scene_lib.SceneEdits(**cells.env_requirements(ALL)["edits"]),
                                 union=True)
    for axis in ALL:
        p = cells.cell(axis, jax.random.PRNGKey(1), 5, info, [0, 1], [0, 0])
        floats = [np.asarray(x) for x in jax.tree.leaves(p) if np.asarray(x).dtype.kind == "f"]
        assert all(np.isfinite(x).all() for x in floats), axis
    p = cells.cell("layout", jax.random.PRNGKey(1), 5, info, [0, 1], [0, 0], mode="both")
    m, delta = info.mj_model, np.asarray(p.qpos_delta)
    for w, spec in enumerate(info.task_specs):
        parked = [o for o in scene_union.load("libero_object")["objects"] if o not in spec["objects"]]
        assert len(parked) == 4
        for o in parked:
            a = m.jnt_qposadr[m.body_jntadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"{o}_main")]]
            assert not delta[w, a:a + 7].any(), f"task {spec['index']}: parked {o} moved"
    assert np.asarray(p.layout["placed"]).sum(axis=1).tolist() == [layout.COUNT[5]] * 2
