"""train.py at tiny scale: stage-A masks, resume == uninterrupted, checkpoints, bad data, augmentation."""
from __future__ import annotations

import dataclasses
import json
import shutil
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

# Identical train-step programs recur across runs (resume test): reuse their compilation.
jax.config.update("jax_compilation_cache_dir", str(Path.home() / ".cache" / "effvla_jax_tests"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import train  # noqa: E402
from effvla_jax import checkpoint, optim, policy, scales  # noqa: E402
from effvla_jax import train_data as TD  # noqa: E402
from effvla_jax import train_feed, train_run  # noqa: E402
from effvla_jax import train_step as TS  # noqa: E402
from effvla_jax.weights import CheckpointError  # noqa: E402
from demo_helpers import write_constructed_demos as _write  # noqa: E402


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("demos")
    _write(root, R=40, K=2, n=6)              # 40 px frames: the tiny model (32 px) resizes them
    return root / "d"


def _leaves_equal(a, b) -> bool:
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb))


def _tiny_batch(cfg, B=4, R=40):
    rng = np.random.default_rng(0)
    b = {k: np.asarray(v) for k, v in policy.fake_obs(cfg, B).items()}
    b["images"] = rng.integers(0, 256, (B, cfg.num_images, R, R, 3), np.uint8)
    b["actions"] = rng.uniform(-1, 1, (B, cfg.chunk, cfg.action_dim)).astype(np.float32)
    return b


def test_stage_a_leaves_v_and_l_bit_identical():
    cfg = scales.make_config("effvla", "tiny")
    p0 = policy.create(jax.random.PRNGKey(0), cfg)
    mask = TS.stage_mask("A")
    st = optim.init(p0, mask)
    fn = TS.make_train_step(cfg, optim.AdamWConfig(lr=1e-2, total_steps=4), mask, donate=False)
    p, s = p0, st
    for i in range(3):
        p, s, m = fn(p, s, _tiny_batch(cfg), jnp.int32(i), jnp.int32(4))
    assert _leaves_equal(p0["vision"], p["vision"]) and _leaves_equal(p0["language"], p["language"])
    assert not _leaves_equal(p0["head"], p["head"]) and not _leaves_equal(p0["projector"], p["projector"])
    assert int(s.step) == 3 and float(m["grad_norm"]) > 0
    with pytest.raises(ValueError, match="stage"):
        TS.stage_mask("C")


def test_accumulation_matches_one_big_batch():
    """accum=2 over a batch == accum=1 on the same batch (mean of micro-batch grads), no augmentation."""
    cfg = scales.make_config("oft_tf", "tiny")
    p0 = policy.create(jax.random.PRNGKey(1), cfg)
    mask = TS.stage_mask("B")
    oc = optim.AdamWConfig(lr=1e-3, total_steps=2)
    aug = TS.AugmentConfig(enabled=False)
    b = _tiny_batch(cfg, R=32)
    outs = []
    for acc in (1, 2):
        fn = TS.make_train_step(cfg, oc, mask, accum=acc, aug=aug, donate=False)
        outs.append(fn(p0, optim.init(p0, mask), b, jnp.int32(0), jnp.int32(2)))
    for x, y in zip(jax.tree.leaves(outs[0][0]), jax.tree.leaves(outs[1][0])):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=0, atol=2e-5)  # Adam step ~ lr = 1e-3
    np.testing.assert_allclose(float(outs[0][2]["grad_norm"]), float(outs[1][2]["grad_norm"]), rtol=1e-4)


def test_augment_shapes_and_determinism():
    imgs = jnp.asarray(np.random.default_rng(0).integers(0, 256, (2, 2, 40, 40, 3), np.uint8))
    cfg = TS.AugmentConfig()
    a1 = TS.augment(imgs, jax.random.PRNGKey(0), cfg, 32)
    a2 = TS.augment(imgs, jax.random.PRNGKey(0), cfg, 32)
    a3 = TS.augment(imgs, jax.random.PRNGKey(1), cfg, 32)
    assert a1.shape == (2, 2, 32, 32, 3) and a1.dtype == jnp.uint8
    assert np.array_equal(a1, a2) and not np.array_equal(a1, a3)
    plain = TS.augment(imgs, jax.random.PRNGKey(0), TS.AugmentConfig(enabled=False), 32)
    # Without augmentation it is a plain resize: a constant image stays constant.
    const = jnp.full((1, 1, 40, 40, 3), 77, jnp.uint8)
    assert np.all(np.asarray(TS.augment(const, jax.random.PRNGKey(0), TS.AugmentConfig(enabled=False), 32)) == 77)
    assert plain.shape == (2, 2, 32, 32, 3)
    # Colour jitter keeps a grey image grey-ish and moves its level by at most ~20-25 %.
    aj = np.asarray(TS.augment(const, jax.random.PRNGKey(3), cfg, 32)).astype(float)
    assert abs(aj.mean() - 77) < 0.3 * 77 and aj.std() < 8


def test_batch_order_is_a_permutation_per_epoch():
    n, B = 10, 4
    seen = np.concatenate([TD.batch_frames(n, B, s, seed=3) for s in range(5)])   # 20 = 2 epochs
    assert sorted(seen[:10].tolist()) == list(range(10)) and sorted(seen[10:].tolist()) == list(range(10))
    assert np.array_equal(TD.batch_frames(n, B, 2, 3), TD.batch_frames(n, B, 2, 3))


def test_action_norm_roundtrip():
    a = np.random.default_rng(0).normal(0, 0.3, (1000, 7)).astype(np.float32)
    a[:, 6] = np.sign(a[:, 6])
    assert np.array_equal(TD.ActionNorm.fit(a).normalize(a), np.clip(a, -1, 1))   # default: env actions
    norm = TD.ActionNorm.fit(a, "q99")
    x = norm.normalize(a)
    assert x.min() >= -1 and x.max() <= 1 and np.array_equal(x[:, 6], a[:, 6])
    inside = np.all((a >= np.array(norm.low)) & (a <= np.array(norm.high)), axis=1)
    np.testing.assert_allclose(norm.unnormalize(x)[inside], a[inside], atol=1e-5)
    assert TD.ActionNorm.from_meta(json.loads(json.dumps(norm.to_meta()))) == norm


def test_checkpoint_roundtrip_and_errors(tmp_path):
    from effvla_jax.heads import fast as fh

    cfg = scales.make_config("fast", "tiny", compute_dtype="bfloat16")
    cfg = policy.with_fast_tokenizer(cfg, fh.synthetic_tokenizer(cfg.fast))
    p = policy.create(jax.random.PRNGKey(2), cfg)
    path = checkpoint.save(tmp_path / "c", p, cfg, {"step": 7})
    checkpoint.save(tmp_path / "c", p, cfg, {"step": 8})           # replaces atomically
    assert sorted(x.name for x in tmp_path.iterdir()) == ["c"]     # no temp dirs left behind
    p2, cfg2, meta = checkpoint.load(path)
    assert cfg2 == cfg and meta == {"step": 8} and _leaves_equal(p, p2)
    # A tensor of the wrong shape is named.
    from effvla_jax import weights
    flat = dict(weights.load_safetensors(path / "params.safetensors"))
    k = next(x for x in flat if x.startswith("head."))
    flat[k] = np.zeros((3,), flat[k].dtype)
    weights.save_safetensors(path / "params.safetensors", flat)
    with pytest.raises(CheckpointError, match=k.replace(".", r"\.")):
        checkpoint.load(path)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        checkpoint.load(tmp_path / "nope")


def _run(demo_dir, out, *extra):
    return train.main(["--substrate", "effvla", "--scale", "tiny", "--stage", "B", "--data", str(demo_dir),
                       "--out", str(out), "--batch", "4", "--steps", "4", "--ckpt-every", "2", "--log-every", "1",
                       "--warmup", "1", "--lr", "1e-3", "--quiet", *extra])


def test_resume_matches_uninterrupted(demo_dir, tmp_path):
    full = _run(demo_dir, tmp_path / "full")
    assert full["step"] == 4
    killed = _run(demo_dir, tmp_path / "killed", "--stop-at", "3")     # dies after step 3, ckpt at step 2
    assert killed == {"stopped_at": 3}
    assert (tmp_path / "killed" / "ckpt" / "LATEST").read_text() == "step_0000002"
    resumed = _run(demo_dir, tmp_path / "killed", "--resume")
    assert resumed["step"] == 4
    pa, cfa, ma = checkpoint.load(tmp_path / "full" / "final")
    pb, cfb, mb = checkpoint.load(tmp_path / "killed" / "final")
    assert cfa == cfb and _leaves_equal(pa, pb)
    oa = checkpoint.load_extra(tmp_path / "full" / "ckpt" / "step_0000004", "opt_state", optim.init(pa))
    ob = checkpoint.load_extra(tmp_path / "killed" / "ckpt" / "step_0000004", "opt_state", optim.init(pb))
    assert _leaves_equal(oa, ob)
    la = [json.loads(x) for x in (tmp_path / "full" / "log.jsonl").read_text().splitlines()]
    lb = [json.loads(x) for x in (tmp_path / "killed" / "log.jsonl").read_text().splitlines()]
    assert [r["loss"] for r in la] == [r["loss"] for r in lb if r["step"] != 3][:2] + [r["loss"] for r in lb][-2:]
    assert all({"loss", "grad_norm", "lr", "step_time_s", "host_batch_s", "samples_per_s", "mfu"} <= r.keys()
               for r in la)
    assert all(0 <= r["host_batch_s"] <= r["step_time_s"] for r in la)   # a part of the step's wall time
    # The checkpoint records what an evaluator needs.
    assert ma["obs"]["action_norm"]["kind"] == "none" and ma["obs"]["image_size"] == 32 and ma["step"] == 4
    # A second run into the same directory without --resume is refused.
    with pytest.raises(SystemExit, match="already holds a run"):
        _run(demo_dir, tmp_path / "full")


def test_bad_data_fails_clearly(demo_dir, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(demo_dir, broken)
    shutil.rmtree(broken / "shard_00002")
    with pytest.raises(SystemExit, match="train.py: .*shard_00002.*missing"):
        _run(broken, tmp_path / "r1")
    shutil.rmtree(broken)
    shutil.copytree(demo_dir, broken)
    f = broken / "shard_00000" / "agentview.npy"
    np.save(f, np.load(f)[..., :1])                                  # 1 channel instead of 3
    with pytest.raises(SystemExit, match="train.py: .*agentview images"):
        _run(broken, tmp_path / "r2")
    with pytest.raises(SystemExit, match="--data"):
        train.main(["--scale", "tiny", "--out", str(tmp_path / "r3")])


def test_minutes_budget_fixes_the_schedule_exactly(demo_dir, tmp_path):
    """--minutes calibrates inside warm-up, then fixes total_steps (capped by --steps): the run equals
    one that had that total from the start."""
    common = ["--warmup", "10", "--steps", "12", "--ckpt-every", "100"]
    a = _run(demo_dir, tmp_path / "plain", *common)
    b = _run(demo_dir, tmp_path / "budget", *common, "--minutes", "30")
    assert a["step"] == b["step"] == 12
    pa, _, _ = checkpoint.load(tmp_path / "plain" / "final")
    pb, _, mb = checkpoint.load(tmp_path / "budget" / "final")
    assert _leaves_equal(pa, pb) and mb["total_steps"] == 12


def test_session_pause_and_resume_equals_one_run(demo_dir, tmp_path):
    a = _run(demo_dir, tmp_path / "one")
    p = _run(demo_dir, tmp_path / "two", "--session-minutes", "0.0001")     # pauses at its first check
    assert "paused_at" in p and p["paused_at"] < 4
    b = _run(demo_dir, tmp_path / "two", "--resume")
    assert a["step"] == b["step"] == 4
    pa, _, _ = checkpoint.load(tmp_path / "one" / "final")
    pb, _, mb = checkpoint.load(tmp_path / "two" / "final")
    assert _leaves_equal(pa, pb) and mb["train_seconds"] > 0


def test_cli_stage_a_then_stage_b_from_init(demo_dir, tmp_path):
    a = train.main(["--substrate", "effvla", "--scale", "tiny", "--stage", "A", "--data", str(demo_dir),
                    "--out", str(tmp_path / "A"), "--batch", "2", "--steps", "2", "--quiet"])
    pa, cfg, ma = checkpoint.load(a["final"])
    p0 = policy.create(jax.random.PRNGKey(0), cfg)                  # the run's init (seed 0)
    assert _leaves_equal(p0["vision"], pa["vision"]) and _leaves_equal(p0["language"], pa["language"])
    assert not _leaves_equal(p0["head"], pa["head"]) and ma["train"]["stage"] == "A"
    b = train.main(["--substrate", "effvla", "--scale", "tiny", "--stage", "B", "--data", str(demo_dir),
                    "--out", str(tmp_path / "B"), "--batch", "2", "--steps", "1", "--quiet", "--init", a["final"]])
    pb, _, mb = checkpoint.load(b["final"])
    assert not _leaves_equal(pa["language"], pb["language"]) and mb["train"]["init"] == a["final"]
    with pytest.raises(SystemExit, match="not 'oft'"):
        train.main(["--substrate", "oft", "--scale", "tiny", "--data", str(demo_dir), "--out", str(tmp_path / "C"),
                    "--init", a["final"]])


def test_step_compiles_once_for_any_schedule_length():
    """train.py fixes total_steps after timing a few steps: that must not recompile the step (it cost a
    second compilation of the whole model on the GPU), and the later steps follow the new schedule."""
    cfg = scales.make_config("oft", "tiny")
    p = policy.create(jax.random.PRNGKey(0), cfg)
    mask = TS.stage_mask("B")
    oc = optim.AdamWConfig(lr=1e-2, warmup_steps=1, total_steps=10**9)
    fn = TS.make_train_step(cfg, oc, mask, donate=False)
    s = optim.init(p, mask)
    b = _tiny_batch(cfg)
    lrs = []
    for i, total in enumerate((10**9, 10**9, 3, 3)):
        p, s, m = fn(p, s, b, jnp.int32(i), jnp.int32(total))
        lrs.append(float(m["lr"]))
    assert fn._cache_size() == 1
    short = dataclasses.replace(oc, total_steps=3)
    assert lrs[2] == pytest.approx(float(optim.learning_rate(short, 2))) and lrs[3] == 0.0
    assert lrs[1] == pytest.approx(float(optim.learning_rate(oc, 1)))


def test_data_on_device_equals_batches_from_the_host(demo_dir, tmp_path):
    """--data-on-device gathers each batch from the frame table inside the step: same data, same run."""
    on = _run(demo_dir, tmp_path / "on", "--data-on-device", "on")
    off = _run(demo_dir, tmp_path / "off", "--data-on-device", "off")
    assert on["step"] == off["step"] == 4
    pa, _, ma = checkpoint.load(tmp_path / "on" / "final")
    pb, _, mb = checkpoint.load(tmp_path / "off" / "final")
    assert ma["data_on_device"] is True and mb["data_on_device"] is False
    for x, y in zip(jax.tree.leaves(pa), jax.tree.leaves(pb)):
        np.testing.assert_allclose(np.asarray(x, np.float32), np.asarray(y, np.float32), rtol=1e-5, atol=1e-6)
    la = [json.loads(x) for x in (tmp_path / "on" / "log.jsonl").read_text().splitlines()]
    lb = [json.loads(x) for x in (tmp_path / "off" / "log.jsonl").read_text().splitlines()]
    np.testing.assert_allclose([r["loss"] for r in la], [r["loss"] for r in lb], rtol=1e-5)
    assert all(0 <= r["dispatch_s"] <= r["step_time_s"] for r in la + lb)


def test_frame_table_rows_are_the_batches(demo_dir):
    from mjx_tasks.assets.demo_format import DemoSet
    data = DemoSet([demo_dir])
    cfg = scales.make_config("effvla", "tiny")
    batcher = TD.Batcher(data, cfg, TD.ActionNorm(), 4, seed=5, prefetch=0)
    table = TD.frame_table(batcher, rows_per_slice=7)            # slices that do not divide the frame count
    assert all(len(v) == len(data) for v in table.values())
    assert batcher.row_bytes() * len(data) == sum(v.nbytes for v in table.values())
    for step in (0, 3, 11):
        b = batcher.make(step)
        idx = TD.batch_frames(len(data), 4, step, 5)
        assert sorted(b) == sorted(table)
        for k in b:
            assert np.array_equal(table[k][idx], b[k]), k


def test_data_on_device_auto_falls_back_when_the_table_does_not_fit(demo_dir, monkeypatch, capsys):
    from mjx_tasks.assets.demo_format import DemoSet
    cfg = scales.make_config("effvla", "tiny")
    batcher = TD.Batcher(DemoSet([demo_dir]), cfg, TD.ActionNorm(), 4, seed=0, prefetch=0)
    mesh = TS.make_mesh()
    sh = jax.tree.map(lambda _: TS.batch_sharding(mesh), batcher.make(0))

    class Small:
        def memory_stats(self):
            return {"bytes_limit": 1000}

    assert train_feed.device_table("off", batcher, sh) is None
    monkeypatch.setattr(train_feed.jax, "local_devices", lambda: [Small()])
    assert train_feed.device_table("auto", batcher, sh) is None
    assert "data from the host" in capsys.readouterr().err
    table = train_feed.device_table("on", batcher, sh)                  # `on` skips the memory test
    assert int(table["actions"].shape[0]) == len(batcher.data)


def test_minutes_budget_on_a_run_shorter_than_its_calibration(demo_dir, tmp_path):
    """--steps 2 with --minutes: no calibration steps beyond the last (it used to train 3)."""
    out = _run(demo_dir, tmp_path / "short", "--steps", "2", "--minutes", "30")
    assert out["step"] == 2
    assert [json.loads(x)["step"] for x in (tmp_path / "short" / "log.jsonl").read_text().splitlines()] == [1, 2]


def test_calibration_window_stays_inside_warm_up(demo_dir, tmp_path):
    assert train_run.calibration_window(500) == (20, 120)        # 100 steps after the first 20
    assert train_run.calibration_window(10) == (2, 10)
    assert train_run.calibration_window(2) == (1, 2)
    for w in range(2, 700, 7):
        first, last = train_run.calibration_window(w)
        assert 1 <= first < last <= w
    # the measured steps are logged like any other (log-every 1: every step once)
    _run(demo_dir, tmp_path / "b", "--warmup", "10", "--steps", "12", "--minutes", "30")
    steps = [json.loads(x)["step"] for x in (tmp_path / "b" / "log.jsonl").read_text().splitlines()]
    assert steps == list(range(1, 13))
