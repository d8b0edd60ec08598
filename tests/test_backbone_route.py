"""Issue 24's VLM-init route, CPU parts: a backbone trained by the `backbone:` part of bench/train_session.sh,
cast to bf16 (train.py cast-ckpt), split into parts that fit a device call (bench/parts.sh) and joined back,
then the start of a VLM-init run (train.py --backbone)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import ml_dtypes
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import train  # noqa: E402
from demo_helpers import write_constructed_demos  # noqa: E402
from effvla_jax import checkpoint, policy, scales, weights  # noqa: E402


def parts(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", str(ROOT / "bench/parts.sh"), *args], capture_output=True, text=True, timeout=60)


def test_parts_roundtrip_and_a_bad_part_is_refused(tmp_path):
    src = tmp_path / "ckpt"
    (src / "sub").mkdir(parents=True)
    blob = np.random.default_rng(0).integers(0, 256, 2_500_000, np.uint8).tobytes()
    (src / "sub" / "params.bin").write_bytes(blob)
    (src / "config.json").write_text("{}")
    r = parts("split", str(src), str(tmp_path / "p"), "1")
    assert r.returncode == 0, r.stderr
    names = sorted(p.name for p in (tmp_path / "p").iterdir())
    assert names == ["ckpt.sha256", "ckpt.tar.part00", "ckpt.tar.part01", "ckpt.tar.part02"]
    assert all((tmp_path / "p" / n).stat().st_size <= 2**20 for n in names)
    r = parts("join", str(tmp_path / "p"), str(tmp_path / "back" / "bb"))
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "back" / "bb" / "sub" / "params.bin").read_bytes() == blob
    part = tmp_path / "p" / "ckpt.tar.part01"
    part.write_bytes(b"x" + part.read_bytes()[1:])                   # one byte changed
    r = parts("join", str(tmp_path / "p"), str(tmp_path / "back" / "bb2"))
    assert r.returncode == 1 and "missing or corrupt" in r.stderr and not (tmp_path / "back" / "bb2").exists()
    part.unlink()
    assert parts("join", str(tmp_path / "p"), str(tmp_path / "back" / "bb3")).returncode == 1
    assert "usage" in parts("split", str(src)).stderr


def test_cast_ckpt_halves_the_params_and_keeps_their_values(tmp_path):
    cfg = scales.make_config("oft", "tiny")
    params = policy.create(jax.random.PRNGKey(1), cfg)
    src = checkpoint.save(tmp_path / "src", params, cfg, {"step": 7, "train": {"data": "d"}})
    out = train.main(["cast-ckpt", "--ckpt", str(src), "--out", str(tmp_path / "bf16")])
    p2, cfg2, meta = checkpoint.load(out)
    assert cfg2.param_dtype == "bfloat16" and meta["step"] == 7 and meta["cast_from"]["param_dtype"] == "float32"
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(p2)):
        assert b.dtype == ml_dtypes.bfloat16
        assert np.array_equal(np.asarray(a).astype(ml_dtypes.bfloat16), b)
    small, big = ((d / "params.safetensors").stat().st_size for d in (out, src))
    assert small < 0.55 * big
    with pytest.raises(SystemExit, match="cast-ckpt: .*does not exist"):
        train.main(["cast-ckpt", "--ckpt", str(tmp_path / "nope"), "--out", str(tmp_path / "x")])


def test_backbone_part_trains_casts_and_splits_then_a_vlm_init_run_starts_from_it(tmp_path):
    write_constructed_demos(tmp_path / "demos", R=40, K=2, n=6)
    results, work = tmp_path / "results", tmp_path / "work"
    env = {**os.environ, "RESULTS": str(results), "WORK": str(work), "SCALE": "tiny", "BATCH": "2",
           "TRAIN_MINUTES": "10", "SESSION_MINUTES": "", "BACKBONE_DATA": str(tmp_path / "demos" / "d"),
           "BACKBONE_FLAGS": "--steps 2 --log-every 1", "EFFVLA_COMMIT": "backbone-test"}
    r = subprocess.run(["bash", "bench/train_session.sh", "backbone:oft:libero_goal"], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
    (rec,) = [json.loads(x) for x in (results / "train.jsonl").read_text().splitlines()]
    assert (rec["substrate"], rec["steps"]) == ("oft", 2)
    assert (results / "train_log_backbone_oft_tiny.jsonl").is_file()
    names = sorted(p.name for p in (work / "backbone_parts").iterdir())
    assert names[0] == "backbone.sha256" and names[1] == "backbone.tar.part00"
    assert parts("join", str(work / "backbone_parts"), str(tmp_path / "joined")).returncode == 0
    src, src_cfg, _ = checkpoint.load(tmp_path / "joined")
    assert src_cfg.param_dtype == "bfloat16" and src_cfg.substrate == "oft"

    out = train.main(["--substrate", "effvla", "--scale", "tiny", "--data", str(tmp_path / "demos" / "d"),
                      "--out", str(tmp_path / "eff"), "--batch", "2", "--steps", "1", "--warmup", "1", "--quiet",
                      "--backbone", str(tmp_path / "joined")])
    assert out["step"] == 1
    _, _, meta = checkpoint.load(tmp_path / "eff" / "final")
    assert meta["backbone"]["substrate"] == "oft" and meta["backbone"]["step"] == 2
    # What that run started from: the backbone's vision / LM (bf16 -> fp32), a VLM-init head = its last LM layers.
    cfg = scales.make_config("effvla", "tiny", compute_dtype="float32")
    p, _ = train.load_backbone(tmp_path / "joined", "joined", cfg, 0)
    flat, flat_src = weights.flatten(p), weights.flatten(src)
    lm = [k for k in flat_src if k.startswith("language.")]
    assert lm and all(np.array_equal(flat[k], np.asarray(flat_src[k], np.float32)) for k in lm)
    L, D = cfg.language.num_layers, cfg.head.depth
    assert np.array_equal(p["head"]["layers"][0]["self_attn"]["q_proj"]["kernel"],
                          np.asarray(src["language"]["layers"][L - D]["self_attn"]["q_proj"]["kernel"], np.float32))
