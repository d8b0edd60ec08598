"""Eval engine without the simulator: pooled table arithmetic, grid planning, the results file, bad arguments."""
from __future__ import annotations

import csv
import io
import json
import math

import numpy as np
import pytest

import eval as eval_cli
from mjx_tasks.eval import grid, tables
from mjx_tasks.sim import obs_format


def _rec(suite, axis, level, n, s):
    return {"cell": f"{suite}/{axis}/{level}", "suite": suite, "axis": axis, "level": level, "episodes": n,
            "successes": s}


# Unequal episode counts on purpose: the pooled (episode-weighted) total differs from the mean of rates.
RECORDS = [
    _rec("libero_spatial", "camera", 1, 10, 9), _rec("libero_spatial", "camera", 2, 30, 15),
    _rec("libero_spatial", "noise", 1, 20, 20), _rec("libero_object", "camera", 1, 40, 10),
    _rec("libero_object", "noise", 2, 50, 25), _rec("libero_object", "none", 0, 100, 90),
]


def test_pooled_and_per_axis_arithmetic():
    ts, ta = tables.per_suite(RECORDS), tables.per_axis(RECORDS)
    T = tables.TOTAL
    # per suite x axis, pooled over levels
    assert ts.cells[("libero_spatial", "camera")] == tables.Entry(24, 40)
    assert ts.cells[("libero_object", "noise")] == tables.Entry(25, 50)
    assert ts.cells[("libero_spatial", T)] == tables.Entry(44, 60)
    assert ts.cells[(T, "camera")] == tables.Entry(34, 80)
    # per axis x level, pooled over suites
    assert ta.cells[("camera", "1")] == tables.Entry(19, 50)
    assert ta.cells[("noise", "2")] == tables.Entry(25, 50)
    assert ta.cells[("none", "0")] == tables.Entry(90, 100)
    assert ta.cells[("camera", T)] == tables.Entry(34, 80)
    # both layouts pool to the same grand total: all successes over all episodes
    total = tables.Entry(169, 250)
    assert ts.cells[(T, T)] == ta.cells[(T, T)] == total
    mean_of_axes = np.mean([ta.cells[(a, T)].rate for a in ("camera", "noise", "none")])
    assert mean_of_axes == pytest.approx((34 / 80 + 45 / 70 + 90 / 100) / 3)
    assert abs(total.rate - mean_of_axes) > 0.01          # pooled is not the mean of axis means
    # binomial SE
    e = ts.cells[("libero_spatial", "camera")]
    assert e.se == pytest.approx(math.sqrt(0.6 * 0.4 / 40))
    assert tables.Entry(0, 0).episodes == 0 and math.isnan(tables.Entry(0, 0).rate)
    # axis order: the given order first; rows / columns end with the pooled total
    assert ts.cols == ("camera", "noise", "none", T) and ta.rows == ("camera", "noise", "none", T)
    assert tables.per_suite(RECORDS, ("noise", "camera")).cols[:2] == ("noise", "camera")


def test_markdown_csv_png(tmp_path):
    import cv2

    paths = tables.write(RECORDS, tmp_path)
    md = paths["markdown"].read_text()
    assert "| libero_spatial | 60.0 ± 7.7 (n=40) |" in md
    assert "67.6 ± 3.0 (n=250)" in md  # 169 / 250, SE sqrt(.676 * .324 / 250)
    rows = list(csv.DictReader(io.StringIO(paths["axis_csv"].read_text())))
    tot = [r for r in rows if r["axis"] == tables.TOTAL and r["column"] == tables.TOTAL][0]
    assert (int(tot["successes"]), int(tot["episodes"])) == (169, 250)
    img = cv2.imread(str(paths["axis_png"]))
    assert img is not None and img.shape == (420, 900, 3) and img.std() > 10


def test_cells_jobs_and_plan():
    cells = grid.make_cells(["libero_spatial", "libero_object"], ["camera", "none"], [1, 2], 25)
    assert [c.id for c in cells[:4]] == ["libero_spatial/camera/1", "libero_spatial/camera/2",
                                         "libero_spatial/none/0", "libero_object/camera/1"]
    jobs = cells[0].jobs()
    counts = np.bincount([t for t, _ in jobs], minlength=10)
    assert counts.tolist() == [3] * 5 + [2] * 5               # round-robin over the 10 tasks
    assert sorted(e for t, e in jobs if t == 0) == [0, 1, 2]
    # libero_spatial: one scene; libero_object: one scene per task
    scene_of = lambda suite, task: "one" if suite == "libero_spatial" else f"obj{task}"  # noqa: E731
    batches = grid.plan(cells, scene_of, max_worlds=32)
    sp = [b for b in batches if b.suite == "libero_spatial"]
    assert sum(len(b.jobs) for b in sp) == 75 and [b.num_worlds for b in sp] == [32, 32, 32]
    assert [b.cells for b in sp] == [[0, 1], [1, 2], [2]]   # cells share batches; a cell may span two
    ob = [b for b in batches if b.suite == "libero_object"]
    assert len(ob) == 10 and all(len(b.scene_tasks) == 1 for b in ob)
    assert sum(len(b.jobs) for b in ob) == 75
    assert grid.plan(cells, scene_of, 32) == batches        # a pure function of the grid
    with pytest.raises(ValueError, match="episodes-per-cell"):
        grid.make_cells(["libero_spatial"], ["none"], [0], 0)


def test_result_store_resume_ignores_torn_line_and_refuses_other_config(tmp_path):
    store = grid.ResultStore(tmp_path / "run")
    cfg = {"result_config": {"seed": 0, "policy": "zero"}}
    store.open(cfg)
    store.append({"cell": "a", "successes": 1})
    with store.cells_path.open("a") as f:
        f.write('{"cell": "b", "succ')                      # killed mid-write
    assert set(store.finished()) == {"a"}
    store.append({"cell": "b", "successes": 2})
    store.append({"cell": "a", "successes": 9})              # a duplicate is never counted twice
    fin = store.finished()
    assert fin["a"]["successes"] == 1 and fin["b"]["successes"] == 2
    lines = store.cells_path.read_text().splitlines()
    assert json.loads(lines[-2])["cell"] == "b"
    grid.ResultStore(tmp_path / "run").open(cfg)             # same config: resumes
    with pytest.raises(SystemExit, match="different configuration.*seed"):
        grid.ResultStore(tmp_path / "run").open({"result_config": {"seed": 1, "policy": "zero"}})


def test_result_store_takes_over_a_run_that_finished_no_cell(tmp_path):
    """A run that failed before its first cell does not block its name for another configuration."""
    grid.ResultStore(tmp_path / "run").open({"result_config": {"replan": 0}})
    store = grid.ResultStore(tmp_path / "run")
    store.open({"result_config": {"replan": None}})
    assert json.loads((tmp_path / "run" / "config.json").read_text())["result_config"] == {"replan": None}


def test_obs_format_parsing_and_orientation():
    import jax.numpy as jnp

    f = obs_format.parse("libero")
    assert (f.orientation, f.size, f.proprio, f.proprio_dim) == ("rot180", 224, "eef8", 8)
    assert obs_format.parse("effvla", size=64).size == 64
    assert obs_format.parse("flipud-96-joints9").proprio_dim == 9
    with pytest.raises(ValueError, match="bad --obs-format"):
        obs_format.parse("sideways-128")
    x = jnp.arange(2 * 3 * 4 * 3, dtype=jnp.uint8).reshape(2, 3, 4, 3)
    raw = np.asarray(x)[:, ::-1]                                            # robosuite's raw rows
    np.testing.assert_array_equal(np.asarray(obs_format.orient(x, "flipud")), raw)
    np.testing.assert_array_equal(np.asarray(obs_format.orient(x, "rot180")), raw[:, ::-1, ::-1])
    # robosuite quat2axisangle: 90 deg about z
    q = jnp.asarray([[0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4)], [0, 0, 0, 1.0]])
    np.testing.assert_allclose(np.asarray(obs_format.quat2axisangle(q)), [[0, 0, math.pi / 2], [0, 0, 0]], atol=1e-6)
    obs = {"agentview": jnp.zeros((2, 16, 16, 3), jnp.uint8), "wrist": jnp.full((2, 16, 16, 3), 200, jnp.uint8),
           "eef_pos": jnp.ones((2, 3)), "eef_quat": q, "gripper_qpos": jnp.zeros((2, 2)), "joint_pos": jnp.zeros((2, 7))}
    out = obs_format.apply(obs_format.parse("upright-8-eef8"), obs)
    assert out["images"].shape == (2, 2, 8, 8, 3) and out["images"].dtype == jnp.uint8
    assert int(out["images"][0, 1].min()) == 200 and out["proprio"].shape == (2, 8)


@pytest.mark.parametrize("args, message", [
    (["--axes", "nope"], "unknown perturbation axis 'nope'"),
    (["--axes", "camera", "--levels", "7"], "level must be one of"),
    (["--levels", "2-1", "--axes", "camera"], "bad level range"),
    (["--suites", "libero_nope"], "unknown suite"),
    (["--suite", "libero_spatial", "--tasks", "12"], "out of range"),
    (["--episodes", "0", "--suite", "libero_spatial"], "--episodes must be >= 1"),
    (["--policy", "foo"], "unknown --policy 'foo'"),
    (["--policy", "ckpt:/nonexistent/ckpt"], "does not exist"),
    (["--policy", "zero", "--obs-format", "libero"], "applies to image policies"),
    (["--policy", "no_such_module_xyz:fn"], "cannot import policy module"),
    (["--policy", "effvla:huge"], "scale"),
    (["--modes", "init"], "bad --modes entry"),
    (["--modes", "layout=sideways", "--axes", "layout"], "sideways"),
    (["--axes", "init", "--init-mode", "reference", "--modes", "init=true"], "contradicts"),
])
def test_bad_arguments_give_clear_messages(args, message, tmp_path):
    with pytest.raises(SystemExit, match=message):
        eval_cli.main(args + ["--runs-dir", str(tmp_path)])


def test_init_mode_flag_selects_the_reference_init_axis():
    """`--init-mode reference` (the issue's spelling) is `--modes init=reference`."""
    a = eval_cli.parse_args(["--axes", "init", "--init-mode", "reference"])
    assert eval_cli.resolve_grid(a, gpu=False)["modes"] == {"init": "reference"}
    b = eval_cli.parse_args(["--axes", "init", "--modes", "init=reference"])
    assert eval_cli.resolve_grid(b, gpu=False)["modes"] == {"init": "reference"}
    assert eval_cli.resolve_grid(eval_cli.parse_args(["--axes", "init"]), gpu=False)["modes"] == {}
