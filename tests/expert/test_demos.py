"""Demo shards: written and read back identically; bad data fails clearly; a short MJX generation."""
from __future__ import annotations

import json
import math
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))   # tests/: demo_helpers
from demo_helpers import constructed_episode as _episode, write_constructed_demos as _write  # noqa: E402
from mjx_tasks.assets import demo_format  # noqa: E402
from mjx_tasks.expert import demos  # noqa: E402


def test_roundtrip_identical(tmp_path):
    w, eps = _write(tmp_path)
    ds = demo_format.DemoSet(tmp_path / "d")
    assert len(ds.shards) == 3 and ds.counts["libero_spatial/3"] == {"attempted": 4, "kept": 3}
    K, chunk = 2, 4
    assert len(ds) == sum(math.ceil(len(e.actions) / K) for e in eps)
    out = ds.get(np.arange(len(ds)), chunk)
    f = 0
    for e in eps:
        T = len(e.actions)
        for j in range(math.ceil(T / K)):
            s = j * K
            np.testing.assert_array_equal(out["images"][f, 0], e.images["agentview"][j])
            np.testing.assert_array_equal(out["images"][f, 1], e.images["wrist"][j])
            np.testing.assert_array_equal(out["proprio"][f], e.proprio[s])
            rows = np.minimum(np.arange(s, s + chunk), T - 1)     # past the end: last action repeated
            np.testing.assert_array_equal(out["actions"][f], e.actions[rows])
            assert out["task"][f] == e.task
            f += 1
    assert ds.instructions == ["pick up the bowl", "pick up the soup"]
    # Two directories concatenate, task ids offset.
    w2, eps2 = _write(tmp_path / "b", seed=1)
    both = demo_format.DemoSet([tmp_path / "d", tmp_path / "b" / "d"])
    assert len(both) == len(ds) + len(demo_format.DemoSet(tmp_path / "b" / "d"))
    assert both.get(np.array([len(ds)]), 1)["task"][0] == 2 + eps2[0].task


def test_in_memory_writer_reads_as_the_disk_one(tmp_path):
    """ShardWriter(None, ...) (train.py's on-the-fly expert: sources) gives the DemoSet a disk writer
    gives for the same episodes, alone and mixed with a directory."""
    rng = np.random.default_rng(3)
    disk = demo_format.ShardWriter(tmp_path / "d", ("agentview", "wrist"), 16, 2, shard_episodes=2)
    mem = demo_format.ShardWriter(None, ("agentview", "wrist"), 16, 2, shard_episodes=2)
    for w in (disk, mem):
        w.task_index("libero_spatial", 3, "pick up the bowl")
    eps = [_episode(rng, 0, int(rng.integers(3, 12)), 16, 2) for _ in range(5)]
    for w in (disk, mem):
        for e in eps:
            w.add(e, keep=True)
        w.add(_episode(rng, 0, 4, 16, 2), keep=False)
    with pytest.raises(demo_format.DemoError, match="flush"):
        demo_format.DemoSet([mem])
    disk.flush(), mem.flush()
    assert mem.out is None and len(mem.memory) == 3 and [x.name for x in tmp_path.iterdir()] == ["d"]
    a, b = demo_format.DemoSet(tmp_path / "d"), demo_format.DemoSet([mem])
    assert len(a) == len(b) and a.counts == b.counts and a.instructions == b.instructions
    idx = np.arange(len(a))[::-1]
    for k, v in a.get(idx, 8).items():
        np.testing.assert_array_equal(v, b.get(idx, 8)[k])
    both = demo_format.DemoSet([tmp_path / "d", mem])
    assert len(both) == 2 * len(a) and both.get(np.array([len(a)]), 8)["task"][0] == 1   # second task table


def test_missing_shard_fails_clearly(tmp_path):
    _write(tmp_path)
    shutil.rmtree(tmp_path / "d" / "shard_00001")
    with pytest.raises(demo_format.DemoError, match="shard_00001.*missing"):
        demo_format.DemoSet(tmp_path / "d")


def test_wrong_image_shape_fails_clearly(tmp_path):
    _write(tmp_path)
    f = tmp_path / "d" / "shard_00000" / "wrist.npy"
    im = np.load(f)
    np.save(f, im[:, :8])                                      # 16 x 16 -> 8 x 16
    with pytest.raises(demo_format.DemoError, match=r"wrist images are uint8\[.*8, 16, 3\].*index says"):
        demo_format.DemoSet(tmp_path / "d")
    idx = json.loads((tmp_path / "d" / "index.json").read_text())
    idx["format"] = "other"
    (tmp_path / "d" / "index.json").write_text(json.dumps(idx))
    with pytest.raises(demo_format.DemoError, match="format"):
        demo_format.DemoSet(tmp_path / "d")
    with pytest.raises(demo_format.DemoError, match="no index.json"):
        demo_format.DemoSet(tmp_path / "nothing")


def test_writer_rejects_bad_episode(tmp_path):
    w = demo_format.ShardWriter(tmp_path / "d", ("agentview",), 16, 2)
    t = w.task_index("libero_spatial", 0, "x")
    ep = _episode(np.random.default_rng(0), t, 5, 8, 2, cams=("agentview",))   # 8 px, writer says 16
    with pytest.raises(demo_format.DemoError, match="agentview images"):
        w.add(ep, keep=True)


def test_axis_angle_matches_rotation():
    import jax.numpy as jnp

    ang, axis = 0.7, np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    q = np.concatenate([axis * np.sin(ang / 2), [np.cos(ang / 2)]])             # xyzw
    np.testing.assert_allclose(np.asarray(demos.quat_to_axis_angle(jnp.asarray(q))), axis * ang, atol=1e-5)
    np.testing.assert_allclose(np.asarray(demos.quat_to_axis_angle(jnp.array([0.0, 0, 0, 1]))), 0.0)


def test_generate_short_mjx(tmp_path):
    """Two worlds of one libero_spatial task, 6 control steps, images every 3: the shard holds what
    the renderer and the expert produced (failed episodes kept: 6 steps cannot succeed)."""
    w = demo_format.ShardWriter(tmp_path / "g", ("agentview", "wrist"), 32, 3, shard_episodes=8)
    demos.generate("libero_spatial", [0], 2, w, worlds=2, max_steps=6, keep_failed=True, show_progress=False)
    w.flush()
    assert w.counts["libero_spatial/0"] == {"attempted": 2, "kept": 2}
    ds = demo_format.DemoSet(tmp_path / "g")
    assert len(ds) == 4                                       # 2 episodes x ceil(6 / 3) frames
    b = ds.get(np.arange(4), 8)
    assert b["images"].shape == (4, 2, 32, 32, 3) and b["images"].std() > 5   # rendered, not blank
    assert np.isfinite(b["actions"]).all() and np.abs(b["actions"]).max() <= 1.0 + 1e-6
    assert np.abs(b["actions"][:, :, :3]).max() > 1e-3          # the expert moves the arm
    # The stored proprio of the first step is the reset observation's (eef near the nominal pose).
    assert 0.0 < b["proprio"][0, 2] < 1.5
    assert ds.instructions[0] == ds.tasks[0]["instruction"] and ds.tasks[0]["task"] == 0


def test_union_scenes_generate_libero_object_in_one_batch(tmp_path, monkeypatch):
    """--union-scenes: two libero_object tasks of different own scenes share one env (one batch, one
    compilation), and each world's episode is stored under its own task and instruction."""
    assert demos._scene_groups("libero_object", [0, 1]) == [[0], [1]]
    assert demos._scene_groups("libero_object", [0, 1], union_scenes=True) == [[0, 1]]
    assert demos._scene_groups("libero_spatial", [0, 1], union_scenes=True) == [[0, 1]]
    assert demos._scene_groups("libero_10", list(range(10)), union_scenes=True) == [
        [0, 1, 4, 7], [2, 8], [3], [5], [6], [9]]
    built = []
    real = demos.LiberoEnv

    def counting(config, num_worlds):
        built.append((config.tasks, config.union_scene, num_worlds))
        return real(config, num_worlds)

    monkeypatch.setattr(demos, "LiberoEnv", counting)
    w = demo_format.ShardWriter(tmp_path / "u", ("agentview",), 32, 2, shard_episodes=8)
    demos.generate("libero_object", [0, 1], 1, w, worlds=2, max_steps=2, keep_failed=True, show_progress=False,
                   union_scenes=True)
    w.flush()
    assert built == [((0, 1), True, 2)]
    assert w.counts == {"libero_object/0": {"attempted": 1, "kept": 1}, "libero_object/1": {"attempted": 1, "kept": 1}}
    ds = demo_format.DemoSet(tmp_path / "u")
    assert [t["task"] for t in ds.tasks] == [0, 1] and "alphabet soup" in ds.tasks[0]["instruction"]
    b = ds.get(np.arange(len(ds)), 8)
    assert b["images"].std() > 5 and np.isfinite(b["actions"]).all()


def test_demo_frames_are_what_the_eval_adapter_feeds(spatial_reset, spatial_benv):
    """The demo writer's images and proprio of a state equal what the evaluation adapter
    (mjx_tasks.eval.effvla_policy through obs_format 'effvla' at the model's 128 px) builds from it:
    same orientation, size, camera order and proprio layout, bit for bit."""
    import jax.numpy as jnp

    from mjx_tasks.sim import obs_format

    state = spatial_reset
    cams = spatial_benv.render_config.cameras
    stored = np.asarray(jnp.stack([state.obs[c] for c in cams], axis=1))      # as make_block_fn stores them
    fmt = obs_format.parse("effvla", size=128)
    fed = obs_format.apply(fmt, dict(state.obs))
    assert tuple(cams) == fmt.cameras == ("agentview", "wrist")
    np.testing.assert_array_equal(stored, np.asarray(fed["images"]))
    np.testing.assert_array_equal(np.asarray(demos.proprio_vector(state.obs)), np.asarray(fed["proprio"]))
    assert stored.std() > 5                                                  # rendered, not blank
