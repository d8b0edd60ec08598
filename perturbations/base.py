"""What every LIBERO-Plus axis provides, and how a cell's per-world perturbations are assembled.

An axis is a module with
    sample(key, level, scene: SceneInfo) -> dict      # ONE world's perturbation (a pytree)
    identity(scene: SceneInfo) -> dict                # the same structure, changing nothing
deterministic in `key`; `level` 0 is the identity, 1..5 harder. The returned dict uses the keys the env
understands (mjx_tasks.sim.env.PERTURBATION_KEYS: "model", "qpos_delta", "nullspace_target") plus
axis-specific entries for wrappers and policies ("image" for sensor noise, "instruction" for language).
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

LEVELS = (0, 1, 2, 3, 4, 5)


def scene_info(env) -> SceneInfo:
    return SceneInfo(mj_model=env.mj_model, task_specs=tuple(env.specs), instructions=env.instructions,
                     arm_qpos_adr=np.asarray(env.arm.qpos_adr[:7]), nominal_arm_qpos=np.asarray(env.init_qpos_nominal),
                     suite=env.config.suite, task_ids=env.task_ids)


class Axis(Protocol):
    NAME: str

    def sample(self, key: jax.Array, level: int, scene: SceneInfo) -> dict: ...

    def identity(self, scene: SceneInfo) -> dict: ...


def check_level(level: int) -> int:
    if int(level) not in LEVELS:
        raise ValueError(f"perturbation level must be one of {LEVELS}, got {level}")
    return int(level)


def batch(axis: Axis, key: jax.Array, level: int, scene: SceneInfo, task: jax.Array, episode: jax.Array) -> dict:
    """Per-world perturbations for worlds running (task[i], episode[i]): leading axis = worlds."""
    level = check_level(level)
    keys = jax.vmap(lambda t, e: jax.random.fold_in(jax.random.fold_in(key, t), e))(
        jnp.asarray(task, jnp.uint32), jnp.asarray(episode, jnp.uint32))
    if level == 0:
        one = axis.identity(scene)
        return jax.tree.map(lambda x: jnp.broadcast_to(jnp.asarray(x), (len(keys),) + jnp.shape(x)), one)
    return jax.vmap(lambda k: axis.sample(k, level, scene))(keys)
