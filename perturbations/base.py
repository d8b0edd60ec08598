"""What every LIBERO-Plus axis provides, and how a cell's per-world perturbations are assembled.

An axis is a module with
    sample(key, level, scene: SceneInfo) -> dict      # ONE world's perturbation (a pytree)
    identity(scene: SceneInfo) -> dict                # the same structure, changing nothing
deterministic in `key`; `level` 0 is the identity, 1..5 harder. The returned dict uses the keys the env
understands (mjx_tasks.env.PERTURBATION_KEYS: "model", "qpos_delta", "nullspace_target") plus
axis-specific entries for wrappers and policies ("image" for sensor noise, "instruction" for language).
A cell (suite x axis x level) is one batch: `batch(axis, key, level, scene, task, episode)` draws one
perturbation per world from a key folded with (task, episode), so episode i of a task gets the same
perturbation whatever the batch size or order.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import jax
import jax.numpy as jnp
import numpy as np

LEVELS = (0, 1, 2, 3, 4, 5)


@dataclass(frozen=True, eq=False)
class SceneInfo:
    """What axes may read about the env's scene (built once per env by `scene_info(env)`)."""
    mj_model: Any                      # mujoco.MjModel of the scene (bundle)
    task_specs: tuple[dict, ...]       # the env's task JSONs (goal, predicates, fixture poses, language)
    instructions: tuple[str, ...]
    arm_qpos_adr: np.ndarray           # [7] qpos addresses of the arm joints
    nominal_arm_qpos: np.ndarray       # [7]
    suite: str
    task_ids: tuple[int, ...]


def scene_info(env) -> SceneInfo:
    return SceneInfo(mj_model=env.mj_model, task_specs=tuple(env.specs), instructions=env.instructions,
                     arm_qpos_adr=np.asarray(env.arm.qpos_adr[:7]), nominal_arm_qpos=np.asarray(env.init_qpos_nominal),
                     suite=env.config.suite, task_ids=env.task_ids)


def scene_info_from_cache(suite: str, tasks: tuple[int, ...], edits=None) -> SceneInfo:
    """The same SceneInfo straight from the scene cache (task JSONs + bundle), without building an MJX env:
    for drawing and inspecting perturbations on the host (tools, tests)."""
    import json

    import mujoco

    from mjx_tasks import paths, scene as scene_lib

    tasks = tuple(int(t) for t in tasks)
    specs = tuple(json.loads((paths.task_dir(suite) / f"{t:02d}.json").read_text()) for t in tasks)
    scenes = {s["scene"] for s in specs}
    if len(scenes) != 1:
        raise ValueError(f"tasks {tasks} of {suite} use {len(scenes)} scenes; a SceneInfo describes one")
    sid = scenes.pop()
    m = scene_lib.load_model(sid, scene_lib.DEFAULT_EDITS if edits is None else edits)
    robot = scene_lib.robot_spec(sid)
    adr = np.array([m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j)] for j in robot["arm_joints"]])
    return SceneInfo(mj_model=m, task_specs=specs, instructions=tuple(s["language"] for s in specs),
                     arm_qpos_adr=adr, nominal_arm_qpos=np.asarray(robot["init_qpos"]), suite=suite, task_ids=tasks)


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
