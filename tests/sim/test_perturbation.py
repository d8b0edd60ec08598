"""mjx_tasks.sim.perturbation.Perturbation: a JAX pytree (flatten / unflatten, vmap, jit, tree.map; unset
parts have no leaves), with fixed fields (a misspelt part raises)."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_tasks.sim.perturbation import Perturbation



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
