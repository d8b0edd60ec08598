"""eval.py across processes (jax.distributed on localhost, one CPU device each): two processes give the
table of one; a run resumed with another process count skips the finished cells, whichever process count
wrote them. The policy is the scripted expert (no random draws), so a cell's episodes do not depend on the
batch it ran in (here they run in different batches: 4 worlds per batch, 2 episodes per cell)."""
from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import eval as eval_cli  # noqa: E402
from mjx_tasks.eval import grid  # noqa: E402
from effvla_jax import multihost  # noqa: E402
from multiprocess_launch import launch, run_processes  # noqa: E402

GRID = ["--suites", "libero_spatial", "--tasks", "0,1", "--axes", "none,init", "--levels", "1,2", "--episodes", "1",
        "--max-steps", "8", "--max-worlds", "4", "--policy", "expert", "--quiet"]
CELLS = ["libero_spatial/none/0", "libero_spatial/init/1", "libero_spatial/init/2"]
# Fields that legitimately differ between runs: timing, the batches a cell ran in, who ran it, the commit.
VARYING = ("wall_s", "env_steps_per_s", "compile_s", "batches", "batch_worlds", "process", "processes",
           "git_commit", "date")


def _eval(runs: Path, name: str, n: int, *extra: str) -> list[str]:
    return launch("eval.py", GRID + ["--runs-dir", str(runs), "--name", name, *extra], n)


def _records(run_dir: Path) -> dict[str, dict]:
    return {k: {f: v for f, v in r.items() if f not in VARYING}
            for k, r in grid.ResultStore(run_dir).finished().items()}


def _summary(run_dir: Path) -> dict:
    return json.loads((run_dir / "summary.json").read_text())


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> Path:
    """The one-process run of the grid (runs/one), the reference of every test here."""
    root = tmp_path_factory.mktemp("runs")
    _eval(root, "one", 1)
    return root


def test_two_processes_give_the_table_of_one(runs):
    one = runs / "one"
    assert set(_records(one)) == set(CELLS)
    eef = {k: tuple(map(tuple, (e["final_eef_pos"] for e in r["episode_results"]))) for k, r in _records(one).items()}
    assert len(set(eef.values())) == 3           # the cells differ (init perturbations): the check has teeth

    outs = _eval(runs, "two", 2)
    two = runs / "two"
    assert _records(two) == _records(one)
    assert (two / "tables.md").read_text() == (one / "tables.md").read_text()
    # Each process wrote its own file, each cell once; the split is contiguous (process 0 the first cell).
    by_file = {p.name: [json.loads(x)["cell"] for x in p.read_text().splitlines()]
               for p in grid.ResultStore(two).record_files()}
    assert by_file == {"cells.jsonl": CELLS[:1], "cells.p1.jsonl": CELLS[1:]}
    s = _summary(two)
    assert s["episodes"] == 6 and s["cells"] == 3 and s["processes"] == 2 and s["env_steps"] == 48
    assert [p["env_steps"] for p in s["per_process"]] == [16, 32]
    assert "over 2 processes" in outs[0] and "process 1 of 2" in outs[1]
    assert "results in" not in outs[1]            # only process 0 writes tables and the summary line

    # The same command with one process finds every cell done (both files read): nothing runs.
    _eval(runs, "two", 1)
    s = _summary(two)
    assert s["cells_skipped"] == 3 and s["batches_run"] == 0 and s["episodes"] == 6
    assert (two / "tables.md").read_text() == (one / "tables.md").read_text()


def test_resume_with_another_process_count_skips_finished_cells(runs):
    part = runs / "part"
    _eval(runs, "part", 1, "--time-budget", "1")        # one batch (cells 0 and 1), then it stops
    assert set(_records(part)) == set(CELLS[:2]) and _summary(part)["stopped_early"]
    first = (part / "cells.jsonl").read_text()

    _eval(runs, "part", 2)           # one cell left: its middle episode is past half, process 1 runs it
    s = _summary(part)
    assert s["cells_skipped"] == 2 and s["batches_run"] == 1 and s["env_steps"] == 16
    assert [p["batches_run"] for p in s["per_process"]] == [0, 1]
    assert _records(part) == _records(runs / "one")
    assert (part / "cells.jsonl").read_text() == first
    assert [json.loads(x)["cell"] for x in (part / "cells.p1.jsonl").read_text().splitlines()] == CELLS[2:]
    assert (part / "tables.md").read_text() == (runs / "one" / "tables.md").read_text()


def test_share_is_contiguous_balanced_and_covers_each_unfinished_cell_once():
    cells = grid.make_cells(["libero_spatial"], ["camera", "noise"], [1, 2, 3, 4, 5], 70)
    for n in (1, 2, 3, 4, 8):
        for done in (set(), {c.id for c in cells[:4]}, {c.id for c in cells[::3]}):
            parts = [grid.share(cells, done, n, i) for i in range(n)]
            flat = [i for p in parts for i in p]
            assert flat == [i for i, c in enumerate(cells) if c.id not in done]    # in order, each once
            sizes = [len(p) for p in parts]
            assert max(sizes) - min(sizes) <= 1
    batches = grid.plan_share(cells, [3, 4, 7], _one_scene, 100)
    assert sorted({j.cell for b in batches for j in b.jobs}) == [3, 4, 7]      # indices into the whole grid
    assert sum(len(b.jobs) for b in batches) == 3 * 70


def _one_scene(suite: str, task: int) -> str:
    return "one scene"


def test_record_files_of_every_process_are_read(tmp_path):
    """finished() reads cells.jsonl and every cells.pI.jsonl; the first write of a cell wins."""
    for proc, cells in ((0, ["a"]), (1, ["b", "a"]), (12, ["c"])):
        store = grid.ResultStore(tmp_path, process=proc)
        for c in cells:
            store.append({"cell": c, "by": proc})
    (tmp_path / "cells.pX.jsonl").write_text('{"cell": "x"}\n')      # not a process file
    store = grid.ResultStore(tmp_path)
    assert [p.name for p in store.record_files()] == ["cells.jsonl", "cells.p1.jsonl", "cells.p12.jsonl"]
    assert {k: r["by"] for k, r in store.finished().items()} == {"a": 0, "b": 1, "c": 12}
    shutil.rmtree(tmp_path)
    grid.ResultStore(tmp_path, process=1).open({"result_config": {}})
    assert not (tmp_path / "config.json").exists()                   # process 0 writes the config


@pytest.mark.parametrize("argv, match", [
    (["--process-id", "1"], "--process-id needs --num-processes"),
    (["--num-processes", "2", "--process-id", "2"], "--process-id 2 is out of range for --num-processes 2"),
    (["--num-processes", "2", "--process-id", "-1"], "--process-id -1 is out of range"),
    (["--num-processes", "0", "--process-id", "0"], "--num-processes must be >= 1"),
    (["--num-processes", "2"], "--num-processes 2 needs --process-id"),
    (["--num-processes", "2", "--process-id", "0"], "needs --coordinator HOST:PORT"),
    (["--coordinator", "nohost", "--num-processes", "2", "--process-id", "0"], "use HOST:PORT"),
    (["--coordinator", "auto", "--num-processes", "2", "--process-id", "0"], "drop --num-processes"),
])
@pytest.mark.parametrize("script", ["eval.py", "train.py"])
def test_bad_process_flags_are_one_line(script, argv, match, monkeypatch, tmp_path):
    import train

    monkeypatch.delenv("JAX_COORDINATOR_ADDRESS", raising=False)
    fn = eval_cli.main if script == "eval.py" else train.main
    extra = ["--runs-dir", str(tmp_path)] if script == "eval.py" else ["--data", "x", "--out", str(tmp_path / "t")]
    with pytest.raises(SystemExit) as e:
        fn(argv + extra)
    msg = str(e.value.code)
    assert "\n" not in msg and msg.startswith(script + ":") and match in msg, msg


def test_processes_given_different_grids_stop_at_once(tmp_path):
    """A process started with another grid is named, on every process, before any scene is built."""
    argv = GRID + ["--runs-dir", str(tmp_path), "--name", "mixed"]
    results = run_processes("eval.py", [argv, argv + ["--seed", "5"]], timeout=300)
    for rc, out in results:
        assert rc == 1 and "eval.py: process(es) [1] were given other grid flags than process 0" in out, out[-2000:]
    assert not (tmp_path / "mixed" / "cells.jsonl").exists()


def test_resolve_maps_flags_and_environment():
    env = {"JAX_COORDINATOR_ADDRESS": "10.0.0.1:1234"}
    assert multihost.resolve(None, None, None, {}) is None                      # the usual single process
    assert multihost.resolve(None, 1, 0, {}) is None
    assert multihost.resolve("h:1", 2, 1, {}) == multihost.Spec("h:1", 2, 1)
    assert multihost.resolve(None, 2, 1, env) == multihost.Spec(None, 2, 1)     # JAX reads the address
    assert multihost.resolve(None, None, None, env) == multihost.Spec(None, None, None)
    assert multihost.resolve("h:1", None, None, {}) == multihost.Spec("h:1", None, None)  # count, id: the cluster's
    assert multihost.resolve("auto", None, None, {}) == multihost.Spec(None, None, None)
