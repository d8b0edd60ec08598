"""Language axis: rewrite pools for the 40 evaluation tasks, level semantics, sampling, bad input."""
from __future__ import annotations

import importlib.util
import json
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_tasks.assets import paths
from perturbations import base, language

SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")
P = language.pool_size()


def _words(s: str) -> list[str]:
    return re.findall(r"[a-z0-9]+", s.lower())


def _distance(a: str, b: str) -> float:
    """Word-level edit distance, normalised by the longer sentence."""
    a, b = _words(a), _words(b)
    row = np.arange(len(b) + 1)
    for i, x in enumerate(a, 1):
        prev, row = row, row.copy()
        row[0] = i
        for j, y in enumerate(b, 1):
            row[j] = min(prev[j] + 1, row[j - 1] + 1, prev[j - 1] + (x != y))
    return row[-1] / max(len(a), len(b))


def _scene(suite: str, tasks: tuple[int, ...]) -> base.SceneInfo:
    specs = tuple(json.loads((paths.task_dir(suite) / f"{t:02d}.json").read_text()) for t in tasks)
    return base.SceneInfo(mj_model=None, task_specs=specs, instructions=tuple(s["language"] for s in specs),
                          arm_qpos_adr=np.arange(7), nominal_arm_qpos=np.zeros(7), suite=suite, task_ids=tasks)


def _level(pool: list[str], level: int) -> list[str]:
    return pool[1 + (level - 1) * P:1 + level * P]


@pytest.mark.parametrize("suite", SUITES)
def test_every_task_has_distinct_rewrites_at_every_level(suite):
    for t in range(10):
        pool = language.pool(suite, t)
        assert len(pool) == 1 + 5 * P and P >= 4
        norm = [" ".join(_words(s)) for s in pool]
        assert len(set(norm)) == len(norm), f"{suite} {t}: repeated rewrites"
        assert all(s.strip() for s in pool)
        for level in range(1, 6):
            assert all(language.level_of(1 + (level - 1) * P + j) == level for j in range(P))


def test_originals_are_the_tasks_instructions():
    for suite in SUITES:
        for t in range(10):
            p = paths.task_dir(suite) / f"{t:02d}.json"
            if not p.exists():
                pytest.skip("scene cache not exported")
            assert language.pool(suite, t)[0] == json.loads(p.read_text())["language"]


def test_the_data_file_is_what_the_script_builds():
    spec = importlib.util.spec_from_file_location("build_language", language.DATA.with_name("build_language.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.dumps(mod.build()) == language.DATA.read_text()
    # Scene items named at level 5 exist in the task's exported scene.
    for suite in SUITES:
        for t in range(10):
            objects = json.loads((paths.task_dir(suite) / f"{t:02d}.json").read_text())
            names = " ".join(objects["objects"] + objects["fixtures"])
            for item in mod.SCENE_ITEMS[suite][t]:
                key = {"black_bowl": "akita_black_bowl", "bowl": "akita_black_bowl", "ramekin": "ramekin",
                       "stove": "stove", "frypan": "frypan", "white_mug": "porcelain_mug", "red_mug": "red_coffee_mug",
                       "yellow_white_mug": "white_yellow_mug", "book": "book", "caddy": "caddy"}.get(item, item)
                assert key in names, f"{suite} {t}: {item} is not in the scene ({names})"


def test_rewrites_move_further_from_the_original_with_level():
    table = np.array([[np.mean([_distance(language.pool(s, t)[0], x) for x in _level(language.pool(s, t), lv)])
                       for lv in range(1, 6)] for s in SUITES for t in range(10)])
    means = table.mean(0)
    assert np.all(np.diff(means) > 0.05), means                  # on average, every level is further
    assert np.all(table[:, 0] < table[:, 3]) and np.all(table[:, 1] < table[:, 4]), table
    assert means[0] < 0.3 and means[4] > 0.75, means             # light paraphrase ... mostly new words
    lengths = [np.mean([len(_words(x)) for x in _level(language.pool(s, t), lv)]) for lv in (1, 5)
               for s in SUITES for t in range(10)]
    assert np.mean(lengths[40:]) > 2 * np.mean(lengths[:40])      # level 5 is verbose


def test_rewrites_keep_what_the_task_needs():
    """Every rewrite still names the task's object and destination (the goal predicate is unchanged)."""
    needs = {"libero_object": [("soup",), ("cheese",), ("dressing",), ("bbq", "barbecue"), ("ketchup",),
                               ("tomato",), ("butter",), ("milk",), ("pudding",), ("juice",)]}
    spatial_where = [("ramekin",), ("ramekin",), ("center", "middle", "central"), ("cookie",), ("drawer",),
                     ("ramekin",), ("cookie",), ("stove", "cooktop"), ("plate",), ("cabinet", "cupboard")]
    for t in range(10):
        for x in language.pool("libero_spatial", t):
            w = x.lower()
            assert "bowl" in w and "plate" in w and any(k in w for k in spatial_where[t]), x
        for x in language.pool("libero_object", t):
            w = x.lower()
            assert "basket" in w and any(k in w for k in needs["libero_object"][t]), x
    for x in language.pool("libero_goal", 7):
        assert any(k in x.lower() for k in ("stove", "cooktop", "stovetop")) and "on" in _words(x), x


def test_sample_is_deterministic_and_level_zero_is_the_original():
    scene = _scene("libero_spatial", (0, 3))
    key = jax.random.PRNGKey(7)
    for level in range(1, 6):
        a = language.sample(key, level, scene)
        assert int(a.instruction) == int(language.sample(key, level, scene).instruction)
        assert language.level_of(int(a.instruction)) == level
        drawn = {int(language.sample(jax.random.PRNGKey(k), level, scene).instruction) for k in range(40)}
        assert len(drawn) >= P // 2, drawn                       # keys spread over the pool
    assert set(language.identity(scene).parts()) == {"instruction"} and set(a.parts()) == {"instruction"}
    for t in range(2):
        assert language.text(scene, t, 0) == scene.instructions[t]
        assert language.text(scene, t, int(a.instruction)) != scene.instructions[t]
    # A cell: the same (task, episode) gets the same rewrite whatever the batch order; level 0 = original.
    tasks, eps = jnp.array([0, 1, 0, 1]), jnp.array([0, 0, 5, 5])
    one = base.batch(language, key, 4, scene, tasks, eps).instruction
    two = base.batch(language, key, 4, scene, tasks[::-1], eps[::-1]).instruction
    np.testing.assert_array_equal(np.asarray(one), np.asarray(two)[::-1])
    zero = base.batch(language, key, 0, scene, tasks, eps).instruction
    assert language.texts(scene, tasks, zero) == [scene.instructions[int(t)] for t in tasks]


def test_bad_input_is_rejected():
    scene = _scene("libero_spatial", (0,))
    with pytest.raises(ValueError, match="level"):
        language.sample(jax.random.PRNGKey(0), 6, scene)
    with pytest.raises(ValueError, match="out of range"):
        language.text(scene, 0, 1 + 5 * P)
    with pytest.raises(ValueError, match="task position"):
        language.text(scene, 1, 0)
    with pytest.raises(ValueError, match="no language rewrites"):
        language.pool("libero_90", 0)
    wrong = base.SceneInfo(mj_model=None, task_specs=scene.task_specs, instructions=("something else",),
                           arm_qpos_adr=np.arange(7), nominal_arm_qpos=np.zeros(7), suite="libero_spatial",
                           task_ids=(0,))
    with pytest.raises(ValueError, match="rebuild"):
        language.text(wrong, 0, 3)
