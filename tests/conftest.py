"""Shared fixtures. MJX-warp compiles kernels per scene model (about a minute on CPU the first time,
cached in ~/.cache/warp), so the simulator fixtures are session-scoped and small (2 worlds)."""
from __future__ import annotations

import os

import pytest

os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])


@pytest.fixture(scope="session")
def spatial_env():
    from mjx_tasks.sim.env import EnvConfig, LiberoEnv

    return LiberoEnv(EnvConfig(suite="libero_spatial", tasks=(0, 1)), num_worlds=2)


@pytest.fixture(scope="session")
def spatial_benv(spatial_env):
    from mjx_tasks.sim.batched import BatchedEnv, RenderConfig

    return BatchedEnv(spatial_env, RenderConfig(resolution=128))


@pytest.fixture(scope="session")
def spatial_reset(spatial_benv):
    """Both worlds reset (task 0 init 0, task 1 init 3) and settled, with images."""
    import jax
    import jax.numpy as jnp

    reset = jax.jit(lambda k: spatial_benv.reset(k, jnp.array([0, 1]), jnp.array([0, 3])))
    return reset(jax.random.PRNGKey(0))


@pytest.fixture(scope="session")
def object_union_env():
    """libero_object tasks 0 and 1 (two scenes of their own) in the suite's union scene, 2 worlds."""
    from mjx_tasks.sim.env import EnvConfig, LiberoEnv

    return LiberoEnv(EnvConfig(suite="libero_object", tasks=(0, 1), union_scene=True), num_worlds=2)
