"""`eval.py --protocol libero-plus` (mjx_tasks/eval/reference_run.py) on a table imported from a constructed
LIBERO-plus checkout: every reference task runs once from init state 0, worlds of all axes of a scene share
one batch structure, each world carries its own axis's reference parameters, the run resumes, and without a
table the CLI says how to import one."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from mjx_tasks.assets import scene as scene_lib
from mjx_tasks.assets.tasks import scene_info_from_cache
from mjx_tasks.eval import reference_run
from perturbations import cells
from perturbations.reference import load_table, names, protocol
from tests.reference_helpers import constructed_table

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
import eval as eval_cli  # noqa: E402


@pytest.fixture(scope="module")
def table_path(tmp_path_factory):
    return constructed_table(tmp_path_factory.mktemp("LIBERO-plus"), tmp_path_factory.mktemp("table"))


def test_without_a_table_the_cli_says_how_to_import(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        eval_cli.main(["--protocol", "libero-plus", "--table", str(tmp_path / "none"), "--runs-dir", str(tmp_path)])
    msg = str(e.value)
    assert "python -m perturbations.reference import" in msg and "\n" not in msg.strip()
    with pytest.raises(SystemExit, match="runs each reference task once"):
        eval_cli.main(["--protocol", "libero-plus", "--episodes", "3", "--runs-dir", str(tmp_path)])


def test_chunks_put_every_axis_of_a_scene_in_one_structure(table_path):
    table = load_table(table_path)
    plan, scene_axes = reference_run.chunks(table, ["libero_spatial"], None, 4)
    assert [len(c.tasks) for c in plan] == [4, 2]                        # 6 tasks, one scene, cut at 4
    assert scene_axes["libero_spatial", plan[0].scene] == ["camera", "init", "noise"]
    assert sorted(t.index for c in plan for t in c.tasks) == list(range(6))
    req = cells.env_requirements(scene_axes["libero_spatial", plan[0].scene], reference_run.MODES)
    info = scene_info_from_cache("libero_spatial", plan[0].task_ids, scene_lib.SceneEdits(**req["edits"]))
    structures = set()
    for c in plan:
        worlds = [protocol.world_perturbation(t, info, table) for t in c.tasks]
        pert = reference_run.chunk_perturbation(worlds, info, scene_axes["libero_spatial", c.scene], 4)
        structures.add(jax.tree.structure(pert))
        for i, w in enumerate(worlds):       # each world: its own axis's tree, the identity of the others
            axis = names.OUR_AXIS[w.task.axis]
            for key, value in jax.tree_util.tree_flatten_with_path(w.perturbation)[0]:
                got = pert
                for k in key:                # a Perturbation's field, then dict keys
                    got = getattr(got, k.name) if isinstance(k, jax.tree_util.GetAttrKey) else got[k.key]
                np.testing.assert_allclose(np.asarray(got)[i], np.asarray(value), err_msg=f"{w.task.name} {key}")
            if axis != "noise":
                assert int(np.asarray(pert.image["kind"])[i]) == 0
            if axis != "init":
                assert not np.any(np.asarray(pert.qpos_delta)[i])
    assert len(structures) == 1                                          # one program per scene


def test_every_task_runs_once_from_init_state_zero_and_the_run_resumes(table_path, tmp_path):
    argv = ["--protocol", "libero-plus", "--table", str(table_path), "--suites", "libero_spatial",
            "--policy", "expert", "--max-steps", "8", "--max-worlds", "4", "--runs-dir", str(tmp_path),
            "--name", "ref", "--quiet"]
    runtimes: dict = {}
    first = eval_cli.main(argv, runtimes=runtimes)
    assert first["tasks"] == first["tasks_planned"] == 6 and first["env_steps"] > 0
    rows = [json.loads(line) for line in (tmp_path / "ref" / "cells.jsonl").read_text().splitlines()]
    tasks = [r for row in rows for r in row["tasks"]]
    assert sorted(r["index"] for r in tasks) == list(range(6))
    assert {r["axis"] for r in tasks} == {"camera", "robot", "noise", "language"}
    assert all(r["steps"] <= 8 and r["source"] == "reference" for r in tasks)
    assert "| total |" in (tmp_path / "ref" / "tables.md").read_text()
    again = eval_cli.main(argv, runtimes=runtimes)                       # everything finished: nothing runs
    assert again["env_steps"] == 0 and again["tasks"] == 6 and again["success_rate"] == first["success_rate"]


def test_tasks_and_max_tasks_select_a_rehearsal(table_path, tmp_path):
    table = load_table(table_path)
    plan, _ = reference_run.chunks(table, ["libero_spatial"], None, 8, per_axis=1)
    got = [t for c in plan for t in c.tasks]
    assert [t.axis for t in got] == ["camera", "robot", "language", "noise"]   # the first of each, plan order
    assert [t.index for t in got] == [0, 3, 5, 4]
    plan, _ = reference_run.chunks(table, ["libero_spatial"], ["camera"], 8, bases=[0], per_axis=2)
    assert [t.index for c in plan for t in c.tasks] == [0, 1]
    assert reference_run.chunks(table, ["libero_spatial"], None, 8, bases=[1])[0] == []
    base = ["--protocol", "libero-plus", "--table", str(table_path), "--suites", "libero_spatial",
            "--runs-dir", str(tmp_path)]
    for extra, msg in ((["--tasks", "1"], "no reference task of libero_spatial matches"),
                       (["--tasks", "12"], "out of range"), (["--max-tasks", "0"], "--max-tasks must be >= 1")):
        with pytest.raises(SystemExit) as e:
            eval_cli.main(base + extra)
        assert msg in str(e.value) and "\n" not in str(e.value).strip()
    with pytest.raises(SystemExit, match="--max-tasks belongs to --protocol libero-plus"):
        eval_cli.main(["--max-tasks", "2", "--runs-dir", str(tmp_path)])
