"""The eval engine on the simulator (CPU, 2 worlds, 8 steps): resume == uninterrupted (the resumed cell
is re-run with the same seed and must come out identical), a numpy policy through the host callback,
video and rerun files readable."""
from __future__ import annotations

import json
import shutil
import threading

import numpy as np
import pytest

import eval as eval_cli
from mjx_tasks.eval import engine

GRID = ["--suites", "libero_spatial", "--tasks", "0,1", "--axes", "none,camera", "--levels", "2",
        "--episodes", "1", "--max-steps", "8", "--max-worlds", "2", "--policy", "random", "--seed", "3", "--quiet"]


@pytest.fixture(scope="module")
def runtimes():
    return {}   # scene envs + compiled programs shared by the runs of this module (same policy and config)


def _cells(run_dir):
    """The cell records of a run; a torn line left by a killed run is skipped (as ResultStore.finished does)."""
    out = []
    for line in (run_dir / "cells.jsonl").read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            assert not line.endswith("}")
    return out


def _strip(rec):
    """A cell record without the fields that legitimately differ between runs (timing, the commit others make)."""
    return {k: v for k, v in rec.items() if k not in ("wall_s", "env_steps_per_s", "compile_s", "git_commit", "date")}


def test_resumed_run_equals_uninterrupted_and_same_seed_same_table(tmp_path, runtimes, monkeypatch, capsys):
    full = eval_cli.main(GRID + ["--runs-dir", str(tmp_path), "--name", "full"], runtimes=runtimes)
    a = _cells(tmp_path / "full")
    assert [r["cell"] for r in a] == ["libero_spatial/none/0", "libero_spatial/camera/2"]
    assert full["episodes"] == 4 and full["batches_run"] == 2
    assert all(e["steps"] == 8 for r in a for e in r["episode_results"])
    # random actions moved the arm, differently in the two cells (different batches, different keys)
    eef = [e["final_eef_pos"] for r in a for e in r["episode_results"]]
    assert len({tuple(x) for x in eef}) == 4

    # A run killed after its first cell, mid-way through writing the second line.
    part = tmp_path / "part"
    part.mkdir()
    shutil.copy(tmp_path / "full" / "config.json", part / "config.json")
    lines = (tmp_path / "full" / "cells.jsonl").read_text().splitlines()
    (part / "cells.jsonl").write_text(lines[0] + "\n" + lines[1][:40])
    resumed = eval_cli.main(GRID + ["--runs-dir", str(tmp_path), "--name", "part"], runtimes=runtimes)
    assert resumed["cells_skipped"] == 1 and resumed["batches_run"] == 1
    b = _cells(part)
    # nothing lost, nothing counted twice; the re-run cell (same seed, same batch) is identical
    assert [_strip(r) for r in b] == [_strip(r) for r in a]
    assert (part / "tables.md").read_text() == (tmp_path / "full" / "tables.md").read_text()

    # The same command again: every cell is finished, nothing runs, the table is the same.
    again = eval_cli.main(GRID + ["--runs-dir", str(tmp_path), "--name", "part"], runtimes=runtimes)
    assert again["batches_run"] == 0 and len(_cells(part)) == 2

    # Batch 1 was prepared on the worker thread while batch 0 ran; preparing every batch when it is due
    # gives the same cells.
    eval_cli.main(GRID + ["--runs-dir", str(tmp_path), "--name", "seq", "--no-prefetch"], runtimes=runtimes)
    assert [_strip(r) for r in _cells(tmp_path / "seq")] == [_strip(r) for r in a]

    # A preparation that fails on the worker is reported and redone on the main thread.
    real = engine._prepare

    def fails_on_worker(cfg, b, ctx):
        if threading.current_thread() is not threading.main_thread():
            raise RuntimeError("boom")
        return real(cfg, b, ctx)

    monkeypatch.setattr(engine, "_prepare", fails_on_worker)
    capsys.readouterr()
    eval_cli.main(GRID + ["--runs-dir", str(tmp_path), "--name", "flaky"], runtimes=runtimes)
    assert "preparing batch 1 ahead failed (RuntimeError: boom)" in capsys.readouterr().err
    assert [_strip(r) for r in _cells(tmp_path / "flaky")] == [_strip(r) for r in a]


class TinyNumpyPolicy:
    """A numpy policy: pushes the gripper along +x, 2 actions per call; records what it was given."""
    chunk = 2

    def __init__(self):
        self.calls, self.resets = [], []

    def reset(self, instructions):
        self.resets.append(list(instructions))

    def __call__(self, obs):
        self.calls.append({k: (np.array(v) if k != "instruction" else list(v)) for k, v in obs.items()})
        n = obs["images"].shape[0]
        a = np.zeros((n, self.chunk, 7), np.float32)
        a[..., 0], a[..., 6] = 0.5, -1.0
        return a


POLICY = TinyNumpyPolicy()


def test_numpy_callback_policy_video_and_rerun(tmp_path):
    import cv2
    import rerun.chunk

    rrd = tmp_path / "episodes.rrd"
    out = eval_cli.main(["--suites", "libero_spatial", "--tasks", "0,1", "--axes", "none", "--episodes", "1",
                         "--max-steps", "6", "--max-worlds", "2", "--policy", "test_eval_engine:POLICY",
                         "--obs-format", "rot180-32-eef8", "--video", "1", "--rerun", str(rrd), "--quiet",
                         "--runs-dir", str(tmp_path), "--name", "np"])
    assert out["episodes"] == 2
    probe, calls = POLICY.calls[0], POLICY.calls[1:]
    assert probe["instruction"] == ["probe"] and probe["images"].shape == (1, 2, 32, 32, 3)   # the shape check
    assert len(calls) == 3                                        # 6 steps / chunk 2
    c0 = calls[0]
    assert c0["images"].shape == (2, 2, 32, 32, 3) and c0["images"].dtype == np.uint8
    assert c0["images"].std() > 5                                 # real renders, not blank
    assert c0["proprio"].shape == (2, 8) and c0["proprio"].dtype == np.float32
    assert c0["instruction"][0].startswith("pick up the black bowl")
    assert POLICY.resets == [c0["instruction"]]
    # the actions came back into the simulator: the eef moved along +x between queries
    assert (calls[-1]["proprio"][:, 0] - c0["proprio"][:, 0] > 0.005).all()

    videos = sorted((tmp_path / "np" / "videos").glob("*.mp4"))
    assert len(videos) == 1                                      # one sampled episode of the one cell
    cap = cv2.VideoCapture(str(videos[0]))
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame)
    cap.release()
    assert len(frames) == 6 and frames[0].shape[0] >= 256 and frames[0].std() > 5

    reader = rerun.chunk.RrdReader(str(rrd))
    assert reader.recordings()
    paths = {}
    for ch in reader.store().stream():
        paths[ch.entity_path] = paths.get(ch.entity_path, 0) + ch.num_rows
    cell = "/libero_spatial/none/0/task0_ep0"
    for p in ("camera/agentview", "camera/wrist", "action/dx", "action/gripper", "world/eef_trajectory",
              "world/objects", "events", "instruction"):
        assert f"{cell}/{p}" in paths, sorted(paths)
    assert paths[f"{cell}/camera/agentview"] == 6 and paths[f"{cell}/action/dx"] == 6


def test_union_scenes_run_libero_object_tasks_in_one_batch(tmp_path):
    """--union-scenes: libero_object's tasks (one scene each) plan as one batch of one env."""
    from mjx_tasks.eval import grid

    cells = grid.make_cells(["libero_object"], ["none"], [0], 3, tasks=[0, 1, 2])   # one episode per task
    per_task = engine._batches(engine.EngineConfig(cells=cells), {}, 8)
    union = engine._batches(engine.EngineConfig(cells=cells, union_scenes=True), {}, 8)
    assert len(per_task) == 3 and len(union) == 1 and union[0].scene_tasks == (0, 1, 2)
    # libero_10: nine own scenes; its two unions take six tasks, the other four keep their scenes
    cells10 = grid.make_cells(["libero_10"], ["none"], [0], 10)
    assert len(engine._batches(engine.EngineConfig(cells=cells10), {}, 64)) == 9
    union10 = engine._batches(engine.EngineConfig(cells=cells10, union_scenes=True), {}, 64)
    assert sorted(b.scene_tasks for b in union10) == [(0, 1, 4, 7), (2, 8), (3,), (5,), (6,), (9,)]
    args = ["--suites", "libero_object", "--tasks", "0,1", "--axes", "none", "--episodes", "1", "--max-steps", "4",
            "--max-worlds", "2", "--policy", "random", "--quiet", "--union-scenes", "--runs-dir", str(tmp_path),
            "--name", "union"]
    out = eval_cli.main(args)
    assert out["episodes"] == 2 and out["batches_run"] == 1
    [rec] = _cells(tmp_path / "union")
    assert sorted(e["task"] for e in rec["episode_results"]) == [0, 1]
    assert all(e["steps"] == 4 for e in rec["episode_results"])
