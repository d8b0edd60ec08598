"""mjx_tasks.sim.perturbation.Perturbation: a JAX pytree (flatten / unflatten, vmap, jit, tree.map; unset
parts have no leaves), with fixed fields (a misspelt part raises); the unperturbed default is the env without
a perturbation bit for bit; perturbations.cells.combine / describe on Perturbations give what they gave on
the free-form dicts they replace."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_tasks.sim.perturbation import Perturbation

TASKS, INITS = (0, 1), (0, 3)


def _world(i: int = 0) -> Perturbation:
    """One world's perturbation with every kind of part (values made up, shapes as the axes give them)."""
    return Perturbation(model={"cam_pos": jnp.full((3, 3), 0.5 + i, jnp.float32)},
                        qpos_delta=jnp.arange(5, dtype=jnp.float32) * i,
                        image={"kind": jnp.int32(i), "severity": jnp.int32(2), "seed": jnp.uint32(7),
                               "redraw": jnp.int32(0)},
                        instruction=jnp.int32(3 + i))


def _same(a, b) -> bool:
    return jax.tree.structure(a) == jax.tree.structure(b) and all(
        np.asarray(x).dtype == np.asarray(y).dtype and np.array_equal(np.asarray(x), np.asarray(y))
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


# -- the pytree ----------------------------------------------------------------------------------

def test_the_pytree_round_trips_and_unset_parts_have_no_leaves():
    assert jax.tree.leaves(Perturbation()) == [] and Perturbation().parts() == {}
    p = _world(1)
    leaves, treedef = jax.tree.flatten(p)
    assert len(leaves) == 1 + 1 + 4 + 1                           # cam_pos, qpos_delta, image's four, instruction
    back = jax.tree.unflatten(treedef, leaves)
    assert isinstance(back, Perturbation) and _same(back, p)
    assert list(back.parts()) == ["model", "qpos_delta", "image", "instruction"]
    assert back.nullspace_target is None and back.reset_qpos is None and back.layout is None
    # two perturbations map together when they set the same parts, and not otherwise
    doubled = jax.tree.map(lambda a, b: a + b, p, _world(2))
    np.testing.assert_array_equal(np.asarray(doubled.qpos_delta), np.arange(5) * 3.0)
    with pytest.raises(ValueError):
        jax.tree.map(lambda a, b: a + b, p, dataclasses.replace(p, reset_qpos=jnp.zeros(7)))


def test_vmap_and_jit_see_a_perturbation_as_its_leaves():
    worlds = jax.vmap(_world)(jnp.arange(3))                       # a batch: every leaf gets the world axis
    assert isinstance(worlds, Perturbation) and worlds.layout is None
    assert worlds.model["cam_pos"].shape == (3, 3, 3) and worlds.image["kind"].shape == (3,)
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *[_world(i) for i in range(3)])
    assert _same(worlds, stacked)
    one = jax.vmap(lambda p: p)(worlds)
    assert _same(one, worlds)
    second = jax.tree.map(lambda x: x[1], worlds)
    assert _same(second, _world(1))
    out = jax.jit(lambda p: dataclasses.replace(p, qpos_delta=p.qpos_delta + 1.0, reset_qpos=jnp.zeros(7)))(second)
    np.testing.assert_array_equal(np.asarray(out.qpos_delta), np.arange(5) + 1.0)
    assert out.reset_qpos.shape == (7,) and _same(out.image, second.image)


def test_a_misspelt_part_raises():
    p = _world()
    with pytest.raises(TypeError, match="qpos_detla"):
        Perturbation(qpos_detla=jnp.zeros(5))
    with pytest.raises(TypeError, match="nullspace"):
        dataclasses.replace(p, nullspace=jnp.zeros(7))
    with pytest.raises(AttributeError, match="insruction"):
        p.insruction
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.instruction = jnp.int32(1)
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.reset_qpso = jnp.zeros(7)


# -- in the env ------------------------------------------------------------------------------------

def test_the_unperturbed_default_is_the_env_without_a_perturbation(spatial_env, spatial_benv):
    """Load + one control step (the physics, the controller cache, the goals): with no perturbation, with
    `Perturbation()`, and with every part the env reads set to its no-change value (the parts it does not
    read set to anything): the same states bit for bit."""
    env, m = spatial_env, spatial_env.mj_model
    tasks, inits = jnp.asarray(TASKS), jnp.asarray(INITS)
    flat = jnp.asarray(env.init_states)[tasks, inits]
    action = jnp.tile(jnp.asarray([0.3, -0.2, 0.1, 0.05, 0.0, -0.05, 1.0], jnp.float32), (2, 1))

    def run(p):
        load = jax.vmap(lambda f, t, i, w, q: env.reset_to(f, t, i, w, perturbation=q))
        s = load(flat, tasks, inits, jnp.arange(2), p)
        return spatial_benv.step(s, action, render=False)

    nominal = jnp.asarray(env.init_qpos_nominal, jnp.float32)
    one = Perturbation(model={"cam_pos": jnp.asarray(m.cam_pos, jnp.float32),
                              "light_diffuse": jnp.asarray(m.light_diffuse, jnp.float32)},
                       qpos_delta=jnp.zeros(m.nq, jnp.float32), nullspace_target=nominal, reset_qpos=nominal,
                       instruction=jnp.int32(9), layout={"radius": jnp.float32(0.03)})
    identity = jax.tree.map(lambda x: jnp.broadcast_to(x, (2,) + jnp.shape(x)), one)
    plain = jax.jit(run)(None)
    assert plain.perturbation.parts() == {}
    assert np.abs(np.asarray(plain.data.qpos) - np.asarray(flat[:, 1:1 + m.nq])).max() > 1e-4   # the step moves
    for p in (Perturbation(), identity):
        same = jax.jit(run)(p)
        assert _same(same.perturbation, p)
        for name in ("qpos", "qvel", "qacc", "act", "ctrl", "xpos", "xquat", "site_xpos", "site_xmat", "cam_xpos"):
            np.testing.assert_array_equal(np.asarray(getattr(same.data, name)), np.asarray(getattr(plain.data, name)),
                                          err_msg=name)
        for what in ("osc", "obs", "metrics", "nullspace_target", "success", "done", "t", "error"):
            assert _same(getattr(plain, what), getattr(same, what)), what
    with pytest.raises(TypeError, match="Perturbation"):                                 # the old dicts are refused
        env.reset_to(flat[0], 0, 0, perturbation={"qpos_delta": jnp.zeros(m.nq)})


# -- combine and describe (perturbations.cells) ------------------------------------------------------

@pytest.fixture(scope="module")
def grid_scene():
    from mjx_tasks.assets import scene as scene_lib
    from mjx_tasks.assets.tasks import scene_info_from_cache
    from perturbations import cells

    edits = scene_lib.SceneEdits(**cells.env_requirements(list(cells.AXES))["edits"])   # the scene every axis can use
    return scene_info_from_cache("libero_spatial", TASKS, edits)


def test_combine_puts_two_axes_on_the_same_worlds(grid_scene):
    from perturbations import cells

    key, eps = jax.random.PRNGKey(5), [2, 3]
    arm = cells.cell("init", key, 5, grid_scene, TASKS, eps)
    lay = cells.cell("layout", key, 3, grid_scene, TASKS, eps, mode="both")
    both = cells.combine([arm, lay])
    assert list(both.parts()) == ["qpos_delta", "nullspace_target", "reset_qpos", "layout"]
    np.testing.assert_array_equal(np.asarray(both.qpos_delta),
                                  np.asarray(arm.qpos_delta) + np.asarray(lay.qpos_delta))
    assert _same(both.nullspace_target, arm.nullspace_target) and _same(both.reset_qpos, arm.reset_qpos)
    assert _same(both.layout, lay.layout) and both.model == {}
    cam = cells.cell("camera", key, 2, grid_scene, TASKS, eps)
    light = cells.cell("light", key, 2, grid_scene, TASKS, eps)
    models = cells.combine([cam, light]).model
    assert set(models) == set(cam.model) | set(light.model) and _same(models["cam_pos"], cam.model["cam_pos"])
    assert _same(cells.combine([Perturbation(), arm]), arm)
    with pytest.raises(ValueError, match="'nullspace_target'"):
        cells.combine([arm, arm])
    with pytest.raises(ValueError, match="cam_pos"):
        cells.combine([cam, cam])


def test_describe_of_a_combined_cell_is_unchanged(grid_scene):
    """The summary the free-form dicts gave (recorded at df4bce7, before the Perturbation type) for the same
    cells: noise, language rewrite, layout moves, the init axis's posture target."""
    from perturbations import cells

    key, eps = jax.random.PRNGKey(5), [2, 3]
    parts = [cells.cell("init", key, 5, grid_scene, TASKS, eps), cells.cell("noise", key, 3, grid_scene, TASKS, eps),
             cells.cell("layout", key, 3, grid_scene, TASKS, eps, mode="both"),
             cells.cell("language", key, 2, grid_scene, TASKS, eps),
             cells.cell("camera", key, 1, grid_scene, TASKS, eps)]
    assert cells.describe(cells.combine(parts)) == [
        {"noise": {"corruption": "fog", "severity": 6}, "instruction_index": 9,
         "layout": {"shifted": 5, "distractors": 3},
         "init_target": [-0.26095, -0.05827, -0.05848, -2.60356, -0.18855, 2.50362, 0.61091]},
        {"noise": {"corruption": "motion_blur", "severity": 6}, "instruction_index": 14,
         "layout": {"shifted": 5, "distractors": 3},
         "init_target": [0.08684, -0.17683, 0.09184, -2.40218, 0.08611, 2.45693, 0.37118]}]
    assert cells.describe(parts[-1]) == [{}, {}]                  # camera: nothing to summarise
    assert cells.describe(Perturbation()) == [] and cells.describe(None) == []
    texts = cells.instructions(cells.combine(parts), grid_scene, TASKS)
    assert texts != list(grid_scene.instructions)
    assert cells.instructions(Perturbation(), grid_scene, TASKS) == list(grid_scene.instructions)
