"""LiberoEnv over tasks of different libero_object scenes in the suite's union scene
(`EnvConfig(union_scene=True)`, mjx_tasks.assets.scene_union): one model, one batch, each world's task
deciding which objects are parked; MJX-warp on CPU, 2 worlds."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjx_tasks.assets import scene_union
from mjx_tasks.sim.batched import BatchedEnv
from mjx_tasks.sim.env import EnvConfig, LiberoEnv

# Measured: a union world and the task's own-scene env agree to 6e-8 (float32 round-off: MJX-warp's solver
# is not split into islands, so the parked objects' inertia enters its convergence scale) after settling
# and 20 control steps.
TOL_OWN_SCENE = 1e-5


def _parked_qpos(env: LiberoEnv, world_task: int) -> np.ndarray:
    m, parked = env.mj_model, env._task_fields["body_gravcomp"][world_task] == 1
    return np.concatenate([m.jnt_qposadr[m.body_jntadr[b]] + np.arange(7) for b in np.flatnonzero(parked)])


def _qpos_by_name(a: mujoco.MjModel, b: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
    ia, ib = [], []
    for j in range(a.njnt):
        jb = mujoco.mj_name2id(b, mujoco.mjtObj.mjOBJ_JOINT, mujoco.mj_id2name(a, mujoco.mjtObj.mjOBJ_JOINT, j))
        width = 7 if a.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE else 1
        ia += range(a.jnt_qposadr[j], a.jnt_qposadr[j] + width)
        ib += range(b.jnt_qposadr[jb], b.jnt_qposadr[jb] + width)
    return np.array(ia), np.array(ib)


@pytest.fixture(scope="module")
def union_run(object_union_env):
    benv = BatchedEnv(object_union_env, render=None)
    state = jax.jit(lambda k: benv.reset(k, jnp.array([0, 1]), jnp.array([0, 3]), render=False))(jax.random.PRNGKey(0))
    settled = state
    step = jax.jit(lambda s, a: benv.step(s, a, render=False))
    action = jnp.array([[0.3, 0.2, -0.5, 0.0, 0.0, 0.0, -1.0]] * 2)
    for _ in range(20):
        state = step(state, action)
    return benv, settled, state


def test_union_env_holds_both_scenes_in_one_batch(object_union_env, union_run):
    env, (_, settled, state) = object_union_env, union_run
    assert env.scene_id == scene_union.load("libero_object")["scene"]
    assert env.init_states.shape == (2, 50, 1 + env.mj_model.nq + env.mj_model.nv)
    m = env.mj_model
    for s in (settled, state):
        q = np.asarray(s.data.qpos)
        assert np.all(np.isfinite(q)) and not np.asarray(s.metrics["overflow"]).any()
        assert not np.asarray(s.success).any() and not np.asarray(s.error).any()
        for w in (0, 1):
            parked = _parked_qpos(env, w)
            assert len(parked) == 4 * 7          # 7 of the 11 objects are the task's
            np.testing.assert_allclose(q[w, parked], m.qpos0[parked], atol=1e-5, err_msg=f"world {w}: parked moved")
    # No contact in the shared buffer touches a parked object of its world.
    impl = state.data._impl
    n = int(np.asarray(impl.nacon)[0])
    geoms, worlds = np.asarray(impl.contact__geom)[:n], np.asarray(impl.contact__worldid)[:n]
    gravcomp = env._task_fields["body_gravcomp"]
    for (g1, g2), w in zip(geoms, worlds):
        assert gravcomp[w, m.geom_bodyid[g1]] == 0 and gravcomp[w, m.geom_bodyid[g2]] == 0
    assert n > 0, "no contacts at all: the objects should rest on the floor"
    # The worlds run their own tasks' objects: each task's goal item sits where its init state put it.
    for w, t in enumerate((0, 1)):
        item = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, env.specs[t]["predicates"][0]["item"])
        adr = m.jnt_qposadr[m.body_jntadr[item]]
        start = env.init_states[t, (0, 3)[w], 1 + adr:1 + adr + 2]
        assert np.abs(np.asarray(settled.data.qpos)[w, adr:adr + 2] - start).max() < 0.01


def test_union_world_matches_the_task_own_scene_env(object_union_env, union_run):
    """Task 1 in the union (world 1) against an env of task 1's own scene: same init state, same actions."""
    _, settled_u, state_u = union_run
    own = LiberoEnv(EnvConfig(suite="libero_object", tasks=(1,)), num_worlds=1)
    assert own.scene_id != object_union_env.scene_id
    benv = BatchedEnv(own, render=None)
    state = jax.jit(lambda k: benv.reset(k, jnp.array([0]), jnp.array([3]), render=False))(jax.random.PRNGKey(0))
    settled = state
    step = jax.jit(lambda s, a: benv.step(s, a, render=False))
    for _ in range(20):
        state = step(state, jnp.array([[0.3, 0.2, -0.5, 0.0, 0.0, 0.0, -1.0]]))
    io, iu = _qpos_by_name(own.mj_model, object_union_env.mj_model)
    for a, b, when in ((settled, settled_u, "settled"), (state, state_u, "after 20 steps")):
        dev = np.abs(np.asarray(a.data.qpos)[0, io] - np.asarray(b.data.qpos)[1, iu]).max()
        assert dev <= TOL_OWN_SCENE, f"{when}: union world and own scene {dev:.3g} apart"
        print(f"libero_object task 1, {when}: union world vs own-scene env {dev:.2e}")


def test_union_scene_leaves_tasks_without_one_in_their_own_scene():
    from mjx_tasks.assets.tasks import load_task, task_scene

    assert task_scene("libero_spatial", 0, union=True) == load_task("libero_spatial", 0)["scene"]
    assert task_scene("libero_10", 3, union=True) == load_task("libero_10", 3)["scene"]
    assert task_scene("libero_10", 8, union=True) == scene_union.load("libero_10-2-8")["scene"]
    assert task_scene("libero_10", 8, union=False) == load_task("libero_10", 8)["scene"]


def test_libero_10_tasks_share_their_group_s_union():
    """libero_10's stove tasks 2 and 8 in one env (their union), each world parking the other task's objects;
    a task outside the unions keeps its own scene; tasks of two different scenes are refused."""
    from mjx_tasks.assets.tasks import load_task

    env = LiberoEnv(EnvConfig(suite="libero_10", tasks=(2, 8), union_scene=True), num_worlds=2)
    info = scene_union.load("libero_10-2-8")
    assert env.scene_id == info["scene"] and scene_union.union_of_model(env.mj_model) == "libero_10-2-8"
    m = env.mj_model
    for w, t in enumerate((2, 8)):
        free = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b).removesuffix("_main")
                for b in np.flatnonzero(env._task_fields["body_gravcomp"][w] == 0) if m.body_jntadr[b] >= 0
                and m.jnt_type[m.body_jntadr[b]] == mujoco.mjtJoint.mjJNT_FREE}
        assert free == set(load_task("libero_10", t)["objects"]) & set(info["objects"])
    assert env.init_states.shape == (2, 50, 1 + m.nq + m.nv)
    own = LiberoEnv(EnvConfig(suite="libero_10", tasks=(3,), union_scene=True), num_worlds=1)
    assert own.scene_id == load_task("libero_10", 3)["scene"] and not own._task_fields
    with pytest.raises(ValueError, match=r"tasks \[0, 2\] of libero_10 use 2 different scenes"):
        LiberoEnv(EnvConfig(suite="libero_10", tasks=(0, 2), union_scene=True), num_worlds=1)
