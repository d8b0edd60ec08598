"""Bad command-line input ends in one line naming the bad value, before any simulator or compile."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import eval as eval_cli  # noqa: E402
import train  # noqa: E402
from mjx_tasks.eval import cli_support  # noqa: E402


def _one_line(fn, argv, match):
    with pytest.raises(SystemExit) as e:
        fn(argv)
    msg = str(e.value.code)
    assert "\n" not in msg and msg.split(":")[0] in ("train.py", "train.py demos", "eval.py"), msg
    assert match in msg, msg


@pytest.mark.parametrize("argv, match", [
    (["--data", "/nonexistent/demos"], "/nonexistent/demos: no such demo directory"),
    (["--data", ","], "names no demo directory"),
    (["--data", "expert:libero_nope"], "unknown suite 'libero_nope'"),
    (["--data", "expert:libero_spatial:12"], "task index 12 out of range"),
    (["--data", "x", "--scale", "q/q/q"], "--scale 'q/q/q'"),
    (["--data", "x", "--steps", "0"], "--steps must be >= 1, got 0"),
    (["--data", "x", "--minutes", "0"], "--minutes must be > 0"),
    (["--data", "x", "--batch", "6", "--accum", "4"], "--batch 6 must be a positive multiple of --accum 4"),
    (["--data", "expert:libero_spatial", "--demo-episodes", "51"], "50 fixed init states"),
    (["demos", "--suites", "nope", "--out", "unused"], "unknown suite 'nope'"),
    (["demos", "--suites", "", "--out", "unused"], "names no suite"),
    (["demos", "--suites", "libero_spatial", "--episodes", "0", "--out", "unused"], "--episodes must be in 1..50"),
    (["demos", "--suites", "libero_spatial", "--tasks", "3-x", "--out", "unused"], "bad task list '3-x'"),
])
def test_train_bad_input(argv, match, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    _one_line(train.main, argv, match)
    assert not (tmp_path / "unused").exists()


@pytest.mark.parametrize("argv, match", [
    (["--grid", "libero", "--replan", "0"], "--replan must be >= 1"),
    (["--grid", "libero", "--suites", "libero_spatial", "--replan", "2"], "the expert policy's chunk is 1"),
    (["--grid", "libero", "--suites", ""], "--suites is empty"),
    (["--grid", "libero", "--suite", " "], "--suite is empty"),
    (["--grid", "libero", "--suites", "libero_spatial", "--max-worlds", "0"], "--max-worlds must be >= 1, got 0"),
    (["--suites", "libero_spatial", "--axes", "camera", "--levels", "1-9"], "bad levels '1-9'"),
])
def test_eval_bad_input(argv, match, tmp_path):
    _one_line(eval_cli.main, argv + ["--runs-dir", str(tmp_path / "runs")], match)
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").rglob("cells.jsonl"))


def test_ckpt_policy_accepts_a_run_directory(tmp_path, capsys):
    import jax

    from effvla_jax import checkpoint, policy, scales

    cfg = scales.make_config("effvla", "tiny")
    params = policy.create(jax.random.PRNGKey(0), cfg)
    run = tmp_path / "run"
    checkpoint.save(run / "ckpt" / "step_0000005", params, cfg, {"step": 5})
    (run / "ckpt" / "LATEST").write_text("step_0000005")
    assert checkpoint.resolve(str(run)) == run / "ckpt" / "step_0000005"
    assert "no final/ yet" in capsys.readouterr().err
    checkpoint.save(run / "final", params, cfg, {"step": 9})
    assert checkpoint.resolve(str(run)) == run / "final"
    assert checkpoint.resolve(str(run / "final")) == run / "final"
    factory, fmt = cli_support.policy_factory(f"ckpt:{run}", None, None, 0)
    assert factory(None).chunk == cfg.chunk and fmt.size == cfg.vision.image_size
    (tmp_path / "empty").mkdir()
    _one_line(eval_cli.main, ["--policy", f"ckpt:{tmp_path / 'empty'}", "--grid", "libero", "--suites",
                              "libero_spatial", "--runs-dir", str(tmp_path / "runs")], "neither a checkpoint")


def test_ctrl_c_says_what_was_saved(tmp_path, monkeypatch):
    from mjx_tasks.eval import engine

    def interrupted(cfg, factory, store, extra, runtimes):
        store.append({"cell": "libero_spatial/none/0", "successes": 1})
        raise KeyboardInterrupt
    monkeypatch.setattr(engine, "run", interrupted)
    argv = ["--grid", "libero", "--suites", "libero_spatial", "--tasks", "0", "--episodes", "1",
                        "--runs-dir", str(tmp_path), "--name", "r"]
    with pytest.raises(SystemExit) as e:
        eval_cli.main(argv)
    assert str(e.value.code).strip() == (f"eval.py: interrupted; 1 cell(s) saved in {tmp_path / 'r'}; "
                                         "run the same command to resume")


def test_grid_libero_shrinks_on_cpu_like_the_default_grid():
    for argv in ([], ["--grid", "libero"]):
        g = eval_cli.resolve_grid(eval_cli.parse_args(argv), gpu=False)
        assert g["smoke"] and g["suites"] == ["libero_spatial"] and g["max_steps"] is None   # full episodes
    g = eval_cli.resolve_grid(eval_cli.parse_args(["--grid", "libero"]), gpu=True)
    assert not g["smoke"] and len(g["suites"]) == 4 and g["max_steps"] is None


def test_shards_are_readable_beyond_their_owner(tmp_path):
    import numpy as np

    from mjx_tasks.assets import demo_format

    old = __import__("os").umask(0o022)
    try:
        w = demo_format.ShardWriter(tmp_path / "d", ("agentview",), 8, 1)
        t = w.task_index("libero_spatial", 0, "x")
        w.add(demo_format.Episode(t, 0, True, np.zeros((2, 8), np.float32), np.zeros((2, 7), np.float32),
                                  {"agentview": np.zeros((2, 8, 8, 3), np.uint8)}), keep=True)
        w.flush()
    finally:
        __import__("os").umask(old)
    assert (tmp_path / "d" / "shard_00000").stat().st_mode & 0o777 == 0o755


def test_warp_module_messages_only_when_verbose(monkeypatch):
    import warp

    import mjx_tasks

    assert warp.config.log_level == warp.LOG_WARNING            # set on import of mjx_tasks
    monkeypatch.setattr(warp.config, "log_level", warp.config.log_level)
    mjx_tasks.set_warp_logging(True)
    assert warp.config.log_level == warp.LOG_INFO
    assert eval_cli.parse_args(["--verbose"]).verbose and not eval_cli.parse_args([]).verbose


def test_summary_line_says_what_happened():
    assert cli_support.run_line({"env_steps": 0, "cells_skipped": 4, "rollout_s": 0.0, "compile_s": 0.0}, 4) == \
        "all 4 cell(s) were already done by an earlier run of this command; nothing ran"
    line = cli_support.run_line({"env_steps": 32, "cells_skipped": 0, "rollout_s": 16.0, "compile_s": 3.25}, 2)
    assert line == "32 env steps in 16.0 s of rollouts (2/s) + 3.2 s compile"


def test_default_run_name_names_the_grid():
    def name(argv, gpu=True):
        return eval_cli.default_run_name(eval_cli.resolve_grid(eval_cli.parse_args(argv), gpu), "expert", 0)
    assert name([]) == "plus-spatial_object_goal_10-all-expert-s0"
    assert name(["--grid", "libero"]) == "libero-spatial_object_goal_10-expert-s0"
    assert name(["--suites", "libero_goal", "--axes", "camera,noise", "--levels", "1,3"]) == \
        "plus-goal-camera_noise-L13-expert-s0"
    assert name(["--suite", "libero_10", "--tasks", "0,2", "--episodes", "5"]) == "libero-10-t0_2-expert-s0"
    assert name([], gpu=False) == "smoke-spatial-t0_1-expert-s0"
    assert name(["--suites", "libero_spatial"]) != name(["--suites", "libero_goal"])
