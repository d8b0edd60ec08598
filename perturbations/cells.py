"""One entry point for an evaluation grid: (axis, level) -> the per-world perturbation of a batch.

    req = env_requirements(["camera", "layout", "light"])
    env = LiberoEnv(EnvConfig(suite, tasks, edits=SceneEdits(**req["edits"])), num_worlds=n)
    benv = BatchedEnv(env, RenderConfig(**req["render"]), image_transform=req["image_transform"])
    info = base.scene_info(env)
    pert = cell("layout", key, 3, info, tasks, episodes)          # tasks: positions in env.task_ids
    state = benv.reset(rng, tasks, init_index(info, episodes), perturbation=pert)
    prompts = instructions(pert, info, tasks)                     # the policy's instruction per world

`env_requirements` asks for the union of what the axes need, so one env (one compiled scene model)
serves every cell of a grid. A world's perturbation is drawn from `key` folded with its task's SUITE
index and its episode index (not its position in the env or the batch): libero_object has one env per
task, and the same (seed, task, episode) must give the same perturbation in any batch. Axes whose
perturbation depends on the world's init state (init, layout) are resolved against it here, so the
result goes to `BatchedEnv.reset(..., perturbation=...)` as it is.
"""
from __future__ import annotations

import dataclasses
import functools
from types import ModuleType
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mjx_tasks.assets.tasks import init_states
from mjx_tasks.sim.perturbation import Perturbation
from perturbations import background, base, camera, init, language, layout, light, noise

AXES: dict[str, ModuleType] = {"camera": camera, "init": init, "noise": noise, "light": light,
                               "background": background, "layout": layout, "language": language}
# Axes with variants (init: "true" / "reference" start pose; layout: "either" / "both" / "shift" / "distractors").
MODES: dict[str, tuple[str, ...]] = {"init": init.MODES, "layout": layout.MODES}


def check_axis(name: str) -> ModuleType:
    if name not in AXES:
        raise ValueError(f"unknown perturbation axis {name!r}; choose from {', '.join(AXES)}")
    return AXES[name]


def parse_axes(text: str | Sequence[str]) -> list[str]:
    """'camera,init' or ['camera', 'init'] -> validated names, in order, without repeats; 'all' = every axis."""
    names = [t.strip() for t in (text.split(",") if isinstance(text, str) else text) if t.strip()]
    if names == ["all"]:
        return list(AXES)
    for n in names:
        check_axis(n)
    if not names:
        raise ValueError("no perturbation axis given")
    return list(dict.fromkeys(names))


def parse_levels(text: str | Sequence[int]) -> list[int]:
    """'1-5', '0,3,5' or [1, 3] -> validated levels (0 = unperturbed ... 5), in order, without repeats."""
    if isinstance(text, str):
        out: list[int] = []
        for part in filter(None, (p.strip() for p in text.split(","))):
            lo, _, hi = part.partition("-")
            try:
                a, b = int(lo), int(hi or lo)
            except ValueError:
                raise ValueError(f"bad level spec {part!r} in {text!r}; use e.g. '1-5' or '0,3,5'") from None
            if a > b:
                raise ValueError(f"bad level range {part!r}: {a} > {b}")
            out.extend(range(a, b + 1))
    else:
        out = [int(x) for x in text]
    if not out:
        raise ValueError("no perturbation level given")
    try:
        return list(dict.fromkeys(base.check_level(x) for x in out))
    except ValueError as e:
        raise ValueError(f"bad levels {text!r}: {e}") from None


def axis_object(name: str, mode: str | None = None) -> Any:
    """The object with sample / identity (/ resolve) for `name` in `mode` (None = the axis's default)."""
    module = check_axis(name)
    if name in MODES:
        return module.axis(mode or MODES[name][0])
    if mode is not None:
        raise ValueError(f"axis {name!r} has no modes (only {', '.join(MODES)} do)")
    return module


def env_requirements(axes: Sequence[str], modes: dict[str, str] | None = None) -> dict[str, Any]:
    """What the env must be built with so that every axis in `axes` works:
    {"edits": SceneEdits kwargs, "render": RenderConfig kwargs, "image_transform": fn or None}.
    Axes that need nothing leave the defaults, so a grid of camera / init / language cells runs on the
    plain scene bundle."""
    modes = modes or {}
    edits: dict[str, Any] = {}
    render: dict[str, Any] = {}
    transform = None
    for name in parse_axes(axes):
        if name == "background":
            edits["background_pool"] = True          # the texture pool compiled into the scene once
        elif name == "layout" and modes.get("layout", layout.MODES[0]) != "shift":
            edits["distractors"] = max(layout.COUNT)  # parked off the table; a level moves COUNT[level] in
        elif name == "light":
            render["shadows"] = True                 # light_castshadow is only read by a shadow renderer
        elif name == "noise":
            transform = noise.apply                  # per-world corruption of the rendered agentview
    for name, mode in modes.items():
        axis_object(name, mode)                      # validates the names and modes
    return {"edits": edits, "render": render, "image_transform": transform}


@functools.lru_cache(maxsize=8)
def _stored_states(scene: base.SceneInfo) -> np.ndarray:
    """[T, E, 1 + nq + nv] the tasks' stored init states in the scene model's layout (distractors parked)."""
    states = [init_states(scene.suite, t, scene.mj_model) for t in scene.task_ids]
    n = min(len(s) for s in states)
    return np.stack([s[:n] for s in states]).astype(np.float32)


def init_index(scene: base.SceneInfo, episodes: Any) -> np.ndarray:
    """The stored init state an episode starts from: episode e runs init state e mod (number stored), so
    episode indices past 50 repeat the start states with new perturbations."""
    return np.asarray(episodes, np.int64) % _stored_states(scene).shape[1]


def cell(axis: str, key: jax.Array, level: int, scene: base.SceneInfo, tasks: Any, episodes: Any,
         mode: str | None = None, init_states: Any = None) -> Perturbation:
    """The perturbation (leading axis = worlds) for worlds running `tasks[i]` (positions in the
    env's tasks, as BatchedEnv.reset takes them), episode `episodes[i]`, at `level` of `axis`.
    `init_states` [N, 1 + nq + nv] are the worlds' start states; by default the stored ones of
    `init_index(scene, episodes)` (what the env loads for those init indices)."""
    obj = axis_object(axis, mode)
    level = base.check_level(level)
    tasks = np.asarray(tasks, np.int64).reshape(-1)
    episodes = np.broadcast_to(np.asarray(episodes, np.int64), tasks.shape)
    if tasks.size and (tasks.min() < 0 or tasks.max() >= len(scene.task_ids)):
        raise ValueError(f"task positions {sorted(set(tasks.tolist()))} out of range for the env's "
                         f"{len(scene.task_ids)} tasks")
    if episodes.size and episodes.min() < 0:
        raise ValueError("episode indices must be >= 0")
    suite_ids = np.asarray(scene.task_ids, np.int64)[tasks]
    pert = base.batch(obj, key, level, scene, jnp.asarray(suite_ids), jnp.asarray(episodes))
    if hasattr(obj, "resolve"):
        if init_states is None:
            init_states = _stored_states(scene)[tasks, init_index(scene, episodes)]
        flat = jnp.asarray(init_states, jnp.float32)
        if flat.shape != (len(tasks), 1 + scene.mj_model.nq + scene.mj_model.nv):
            raise ValueError(f"init_states must be [{len(tasks)}, {1 + scene.mj_model.nq + scene.mj_model.nv}], "
                             f"got {flat.shape}")
        if level == 0 and hasattr(obj, "resolved_identity"):
            return obj.resolved_identity(pert, scene)      # known without resolving (layout: nothing moves)
        pert = jax.vmap(lambda p, t, s: obj.resolve(p, scene, t, s))(pert, jnp.asarray(tasks, jnp.int32), flat)
    return pert


def combine(perturbations: Sequence[Perturbation]) -> Perturbation:
    """One perturbation applying several axes' cells to the same worlds: their model fields and other
    parts side by side, their `qpos_delta`s summed (init moves the arm, layout the objects). Two cells
    setting the same part otherwise (e.g. two camera cells) are an error."""
    out = Perturbation()
    for p in perturbations:
        changes: dict[str, Any] = {}
        for k, v in p.parts().items():
            have = getattr(out, k)
            if k == "model":
                clash = set(have) & set(v)
                if clash:
                    raise ValueError(f"two cells set the model field(s) {sorted(clash)}")
                changes[k] = {**have, **v}
            elif have is None:
                changes[k] = v
            elif k == "qpos_delta":
                changes[k] = have + v
            else:
                raise ValueError(f"two cells set {k!r}")
        out = dataclasses.replace(out, **changes)
    return out


def instructions(perturbation: Perturbation | None, scene: base.SceneInfo, tasks: Any) -> list[str]:
    """Each world's instruction: the language axis's rewrite where the perturbation carries one, else
    the task's own instruction."""
    tasks = np.asarray(tasks, np.int64).reshape(-1)
    if perturbation is not None and perturbation.instruction is not None:
        return language.texts(scene, tasks, np.asarray(perturbation.instruction).reshape(-1))
    return [scene.instructions[int(t)] for t in tasks]


def describe(perturbation: Perturbation | None) -> list[dict]:
    """Per-world, JSON-ready summary of what a cell drew (for episode records): noise kind / severity,
    instruction index, layout moves; other axes are summarised by their model fields' names."""
    if perturbation is None or not perturbation.parts():
        return []
    n = len(jax.tree.leaves(perturbation)[0])
    out: list[dict] = [{} for _ in range(n)]
    if perturbation.image is not None:
        kind, sev = np.asarray(perturbation.image["kind"]), np.asarray(perturbation.image["severity"])
        for w in range(n):
            out[w]["noise"] = {"corruption": noise.CORRUPTIONS[int(kind[w])], "severity": int(sev[w])}
    if perturbation.instruction is not None:
        for w, i in enumerate(np.asarray(perturbation.instruction).tolist()):
            out[w]["instruction_index"] = int(i)
    if perturbation.layout is not None and "shifted" in perturbation.layout:
        sh, pl = np.asarray(perturbation.layout["shifted"]), np.asarray(perturbation.layout["placed"])
        for w in range(n):
            out[w]["layout"] = {"shifted": int(sh[w].sum()), "distractors": int(pl[w].sum())}
    if perturbation.nullspace_target is not None:
        for w, q in enumerate(np.asarray(perturbation.nullspace_target)):
            out[w]["init_target"] = np.round(q.astype(np.float64), 5).tolist()
    return out
