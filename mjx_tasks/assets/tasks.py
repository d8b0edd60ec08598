"""Task specs from the scene cache, and what the perturbation axes read about a scene.

`load_task(suite, index)` is a task's JSON (scene, goal predicates, fixture poses, language) as the export
wrote it, exported first where the cache lacks it and the LIBERO packages are installed. `init_states(suite,
index, m)` are its stored init states in the layout of the model `m` (own scene, distractors, union). `SceneInfo` is
what every LIBERO-Plus axis may read about the scene of an env (perturbations.base.scene_info builds it
from a LiberoEnv); `scene_info_from_cache` builds the same without an MJX env.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from mjx_tasks.assets import export, paths, scene_distractors, scene_union
from mjx_tasks.assets import scene as scene_lib


def load_task(suite: str, index: int) -> dict[str, Any]:
    p = paths.task_dir(suite) / f"{index:02d}.json"
    if not p.exists():
        try:
            export.export_task(suite, index)
        except ImportError as e:
            raise FileNotFoundError(f"{p} is not in the scene cache and the LIBERO packages needed to export it "
                                    f"are missing ({e}); carry the cache or install the assets") from None
    return json.loads(p.read_text())


def task_scene(suite: str, index: int, union: bool = False) -> str:
    """The scene id a world of a task runs in: its union's (mjx_tasks.assets.scene_union) when `union` and it
    has one, else its own."""
    name = scene_union.group_of(suite, index) if union else None
    return scene_union.load(name)["scene"] if name is not None else load_task(suite, index)["scene"]


def init_states(suite: str, index: int, m: mujoco.MjModel) -> np.ndarray:
    """A task's stored init states [50, 1 + nq + nv] in the layout of `m`: its own scene, that scene with
    distractors (parked at qpos0), or the suite's union scene (scene_union.map_states)."""
    return states_in_model(np.load(paths.task_dir(suite) / f"{index:02d}_init.npy"), suite, index, m)


def own_state_width(suite: str, index: int) -> int:
    """1 + nq + nv of a task's own scene: the width of its stored states (and of the reference's)."""
    return int(np.load(paths.task_dir(suite) / f"{index:02d}_init.npy", mmap_mode="r").shape[1])


def states_in_model(states: np.ndarray, suite: str, index: int, m: mujoco.MjModel) -> np.ndarray:
    """States [N, 1 + nq + nv] in the task's own scene's layout, moved to the layout of `m` as `init_states`
    moves the stored ones."""
    union = scene_union.union_of_model(m)
    if union is None:
        return scene_distractors.pad_states(states, m)
    if scene_union.group_of(suite, index) != union:
        raise ValueError(f"the model is the union scene {union}, which does not hold {suite} task {index}")
    return scene_union.map_states(states, scene_union.load(union), index, m)


@dataclass(frozen=True, eq=False)
class SceneInfo:
    """What axes may read about the env's scene (built once per env by `perturbations.base.scene_info(env)`)."""
    mj_model: Any                      # mujoco.MjModel of the scene (bundle)
    task_specs: tuple[dict, ...]       # the env's task JSONs (goal, predicates, fixture poses, language)
    instructions: tuple[str, ...]
    arm_qpos_adr: np.ndarray           # [7] qpos addresses of the arm joints
    nominal_arm_qpos: np.ndarray       # [7]
    suite: str
    task_ids: tuple[int, ...]


def scene_info_from_cache(suite: str, tasks: tuple[int, ...], edits=None, union: bool = False) -> SceneInfo:
    """The same SceneInfo straight from the scene cache (task JSONs + bundle), without building an MJX env:
    for drawing and inspecting perturbations on the host (tools, tests). `union`: the tasks' union scene."""
    tasks = tuple(int(t) for t in tasks)
    specs = tuple(json.loads((paths.task_dir(suite) / f"{t:02d}.json").read_text()) for t in tasks)
    scenes = {task_scene(suite, t, union) for t in tasks}
    if len(scenes) != 1:
        raise ValueError(f"tasks {tasks} of {suite} use {len(scenes)} scenes; a SceneInfo describes one")
    sid = scenes.pop()
    m = scene_lib.load_model(sid, scene_lib.DEFAULT_EDITS if edits is None else edits)
    robot = scene_lib.robot_spec(sid)
    adr = np.array([m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j)] for j in robot["arm_joints"]])
    return SceneInfo(mj_model=m, task_specs=specs, instructions=tuple(s["language"] for s in specs),
                     arm_qpos_adr=adr, nominal_arm_qpos=np.asarray(robot["init_qpos"]), suite=suite, task_ids=tasks)
