"""LIBERO-Plus language: the instruction rewritten, the task (goal predicate, scene) unchanged.

The reference (sylvestf/LIBERO-plus, bddl_files/<suite>/*_language_<k>.bddl) ships 50 LLM-written
rewrites per task: paraphrases, polite and verbose forms, added context. Ours are written as data in
the repo (perturbations/data/language.json, built by perturbations/data/build_language.py from
hand-written task structures and templates), POOL per task and level:
  1 light paraphrase, 2 polite / framed request, 3 restructured (goal first, reordered clauses,
  synonyms), 4 verbose step-by-step with descriptive nouns, 5 verbose plus irrelevant context.
A world's rewrite is an index into its task's pool: 0 is the original, 1 + (level - 1) * POOL + j the
j-th rewrite of `level`. `sample` returns Perturbation(instruction=index); the env ignores it, and the
policy reads `text(scene, task, index)` (host side, before tokenizing).
"""
from __future__ import annotations

import functools
import json
from pathlib import Path
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from mjx_tasks.sim.perturbation import Perturbation
from perturbations.base import LEVELS, SceneInfo, check_level

NAME = "language"
DATA = Path(__file__).with_name("data") / "language.json"


@functools.lru_cache(maxsize=1)
def _data() -> dict:
    if not DATA.exists():
        raise FileNotFoundError(f"{DATA} is missing; run `python perturbations/data/build_language.py`")
    return json.loads(DATA.read_text())


def pool_size() -> int:
    """Rewrites per task and level."""
    return int(_data()["pool"])


def pool(suite: str, task_id: int) -> list[str]:
    """The task's whole pool (index 0 = the original), `task_id` its index in the suite."""
    suites = _data()["suites"]
    if suite not in suites:
        raise ValueError(f"no language rewrites for suite {suite!r}; there are for {sorted(suites)}")
    tasks = suites[suite]
    if not 0 <= task_id < len(tasks):
        raise ValueError(f"task {task_id} out of range for {suite} (0..{len(tasks) - 1})")
    t = tasks[task_id]
    return [t["original"]] + [s for level in LEVELS[1:] for s in t["levels"][str(level)]]


def level_of(index: int) -> int:
    """The level of a pool index (0 for the original)."""
    index = int(index)
    if index < 0 or index > (len(LEVELS) - 1) * pool_size():
        raise ValueError(f"instruction index {index} out of range 0..{(len(LEVELS) - 1) * pool_size()}")
    return 0 if index == 0 else 1 + (index - 1) // pool_size()


def text(scene: SceneInfo, task: int, index: int) -> str:
    """World instruction: `task` is the position in the scene's tasks (as the env's State.task)."""
    task = int(task)
    if not 0 <= task < len(scene.task_ids):
        raise ValueError(f"task position {task} out of range for this scene's {len(scene.task_ids)} tasks")
    entries = pool(scene.suite, scene.task_ids[task])
    if entries[0] != scene.instructions[task]:
        raise ValueError(f"{scene.suite} task {scene.task_ids[task]}: the rewrite pool is for {entries[0]!r}, the "
                         f"env's instruction is {scene.instructions[task]!r}; rebuild perturbations/data/language.json")
    level_of(index)  # range check
    return entries[int(index)]


def texts(scene: SceneInfo, tasks, indices) -> list[str]:
    """`text` for a batch of worlds (host arrays or lists)."""
    return [text(scene, t, i) for t, i in zip(np.asarray(tasks).tolist(), np.asarray(indices).tolist())]


class Language:
    NAME: ClassVar[str] = NAME

    def sample(self, key: jax.Array, level: int, scene: SceneInfo) -> Perturbation:
        """One world: a uniformly chosen rewrite of the level (the same choice for every task)."""
        level = check_level(level)
        if level == 0:
            return self.identity(scene)
        j = jax.random.randint(key, (), 0, pool_size())
        return Perturbation(instruction=jnp.int32(1 + (level - 1) * pool_size()) + j.astype(jnp.int32))

    def identity(self, scene: SceneInfo) -> Perturbation:
        return Perturbation(instruction=jnp.int32(0))


_DEFAULT = Language()
sample = _DEFAULT.sample
identity = _DEFAULT.identity
