"""What every LIBERO-Plus axis provides, and how a cell's per-world perturbations are assembled.

An axis is a module (or, for axes with modes, an object) with
    sample(key, level, scene: SceneInfo) -> Perturbation      # ONE world's perturbation (a pytree)
    identity(scene: SceneInfo) -> Perturbation                # the same structure, changing nothing
deterministic in `key`; `level` 0 is the identity, 1..5 harder. A Perturbation
(mjx_tasks.sim.perturbation) sets the parts the axis perturbs and leaves the others None: the env applies
`model`, `qpos_delta`, `nullspace_target` and `reset_qpos`, BatchedEnv's image transform reads `image`
(sensor noise), the policy's prompt `instruction` (language); `layout` is the layout axis's own
bookkeeping. Axes whose draw depends on the world's start state (init, layout) also have
    resolve(pert, scene, task, init_state) -> Perturbation    # `sample`'s draw made exact for that world
A cell (suite x axis x level) is one batch: `batch(axis, key, level, scene, task, episode)` draws one
perturbation per world from a key folded with (task, episode), so episode i of a task gets the same
perturbation whatever the batch size or order.
"""
from __future__ import annotations

from typing import Protocol

import jax
import jax.numpy as jnp
import numpy as np

from mjx_tasks.assets.tasks import SceneInfo
from mjx_tasks.sim.perturbation import Perturbation

LEVELS = (0, 1, 2, 3, 4, 5)


def scene_info(env) -> SceneInfo:
    return SceneInfo(mj_model=env.mj_model, task_specs=tuple(env.specs), instructions=env.instructions,
                     arm_qpos_adr=np.asarray(env.arm.qpos_adr[:7]), nominal_arm_qpos=np.asarray(env.init_qpos_nominal),
                     suite=env.config.suite, task_ids=env.task_ids)


class Axis(Protocol):
    NAME: str

    def sample(self, key: jax.Array, level: int, scene: SceneInfo) -> Perturbation: ...

    def identity(self, scene: SceneInfo) -> Perturbation: ...


def check_level(level: int) -> int:
    if int(level) not in LEVELS:
        raise ValueError(f"perturbation level must be one of {LEVELS}, got {level}")
    return int(level)


def batch(axis: Axis, key: jax.Array, level: int, scene: SceneInfo, task: jax.Array,
          episode: jax.Array) -> Perturbation:
    """Per-world perturbations for worlds running (task[i], episode[i]): leading axis = worlds."""
    level = check_level(level)
    keys = jax.vmap(lambda t, e: jax.random.fold_in(jax.random.fold_in(key, t), e))(
        jnp.asarray(task, jnp.uint32), jnp.asarray(episode, jnp.uint32))
    if level == 0:
        one = axis.identity(scene)
        return jax.tree.map(lambda x: jnp.broadcast_to(jnp.asarray(x), (len(keys),) + jnp.shape(x)), one)
    return jax.vmap(lambda k: axis.sample(k, level, scene))(keys)
