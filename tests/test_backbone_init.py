"""train.py --backbone (issue 24, item 2): a policy starts from the trained backbone of another substrate's
checkpoint; VLM-init heads from that backbone's last LM layers, other heads random (tiny scale, CPU)."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

jax.config.update("jax_compilation_cache_dir", str(Path.home() / ".cache" / "effvla_jax_tests"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import train  # noqa: E402
from effvla_jax import backbone_init, checkpoint, policy, scales  # noqa: E402
from demo_helpers import write_constructed_demos as _write  # noqa: E402


def _equal(a, b) -> bool:
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return (jax.tree.structure(a) == jax.tree.structure(b) and len(la) == len(lb)
            and all(np.asarray(x).dtype == np.asarray(y).dtype and np.array_equal(np.asarray(x), np.asarray(y))
                    for x, y in zip(la, lb)))


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("demos")
    _write(root, R=40, K=2, n=6)
    return root / "d"


def _train(demo_dir, out, substrate, stage, steps, *extra):
    return train.main(["--substrate", substrate, "--scale", "tiny", "--stage", stage, "--data", str(demo_dir),
                       "--out", str(out), "--batch", "4", "--steps", str(steps), "--warmup", "1", "--lr", "1e-2",
                       "--log-every", "1", "--quiet", *extra])


@pytest.fixture(scope="module")
def source(demo_dir, tmp_path_factory):
    """A tiny OFT stage-B run (the trained backbone): (run dir, params, cfg)."""
    run = tmp_path_factory.mktemp("oft") / "run"
    _train(demo_dir, run, "oft", "B", 3)
    params, cfg, _ = checkpoint.load(run / "final")
    # The backbone has learned: it is not the random init every substrate gets from seed 0.
    p0 = policy.create(jax.random.PRNGKey(0), cfg)
    assert not _equal(p0["language"], params["language"]) and not _equal(p0["vision"], params["vision"])
    return run, params, cfg


@pytest.mark.parametrize("substrate", policy.SUBSTRATES)
def test_created_policy_holds_the_backbone_and_the_right_head(source, substrate):
    run, sp, scfg = source
    cfg = train.build_config(train.parse_args(["--substrate", substrate, "--scale", "tiny"]))
    if substrate == "fast":
        from effvla_jax.heads import fast as fh
        cfg = policy.with_fast_tokenizer(cfg, fh.synthetic_tokenizer(cfg.fast))
    path = train.backbone_path(str(run), cfg)                     # a run directory: its final/
    assert path == run / "final"
    params, info = train.load_backbone(path, str(run), cfg, seed=0)
    for part in ("vision", "projector", "language"):
        assert _equal(params[part], sp[part]), part
    control = policy.create(jax.random.PRNGKey(0), cfg)         # the random-init run of the same seed
    L, head = cfg.language.num_layers, params["head"]
    assert info["path"] == str(run / "final") and info["substrate"] == "oft" and info["step"] == 3
    assert info["loaded"] == ["vision", "projector", "language"] and info["given"] == str(run)
    if substrate in policy.VLM_INIT:
        D = cfg.head.depth
        assert len(head["layers"]) == D
        for j in range(D):
            assert _equal(head["layers"][j], sp["language"]["layers"][L - D + j]), j
        assert _equal({k: v for k, v in head.items() if k != "layers"},
                      {k: v for k, v in control["head"].items() if k != "layers"})
        assert info["head"].startswith("vlm_init")
    else:
        assert _equal(head, control["head"]) and info["head"].startswith("random")
        if "layers" in head and policy._has_qwen_layers(head):
            D = len(head["layers"])
            assert not any(_equal(head["layers"][j], sp["language"]["layers"][L - D + j]) for j in range(D))
    json.dumps(info)


def test_mismatch_is_refused_in_one_line(source, demo_dir, tmp_path):
    run, sp, scfg = source
    with pytest.raises(SystemExit) as e:                        # another scale: refused before any demos
        train.main(["--substrate", "effvla", "--scale", "sim", "--data", "expert:libero_spatial",
                    "--out", str(tmp_path / "x"), "--backbone", str(run), "--quiet"])
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"train.py: --backbone {run}: vision.hidden_size is 32 in the "
                                              "checkpoint (oft tiny), 384 in the new policy (effvla sim)"), msg
    assert not (tmp_path / "x").exists()
    cfg = scales.make_config("effvla", "tiny")
    p = policy.create(jax.random.PRNGKey(0), cfg)
    bad = {**sp, "language": {**sp["language"], "norm": {"weight": np.zeros(3, np.float32)}}}
    with pytest.raises(backbone_init.BackboneError, match=r"^tensor 'language\.norm\.weight' is \[3\] in the "
                                                          r"checkpoint, \[64\] in the new policy$"):
        backbone_init.apply(p, cfg, bad, scfg)
    with pytest.raises(backbone_init.BackboneError, match="^token_map differs"):
        backbone_init.check_configs(scfg, scales.make_config("effvla", "tiny", token_map=(1, 2, 3)))
    with pytest.raises(SystemExit, match="exclude each other"):
        _train(demo_dir, tmp_path / "y", "effvla", "B", 1, "--backbone", str(run), "--init", str(run / "final"))
    with pytest.raises(SystemExit, match=r"^train.py: --backbone .*nope: .*does not exist"):
        _train(demo_dir, tmp_path / "z", "effvla", "B", 1, "--backbone", str(tmp_path / "nope"))


def test_stage_a_from_the_backbone_keeps_v_and_l_then_stage_b_trains_them(source, demo_dir, tmp_path):
    run, sp, scfg = source
    a = _train(demo_dir, tmp_path / "A", "effvla", "A", 2, "--backbone", str(run))
    pa, cfg, ma = checkpoint.load(a["final"])
    assert _equal(pa["vision"], sp["vision"]) and _equal(pa["language"], sp["language"])   # frozen: bit-identical
    assert not _equal(pa["projector"], sp["projector"])
    D, L = cfg.head.depth, cfg.language.num_layers
    assert not _equal(pa["head"]["layers"][0], sp["language"]["layers"][L - D])           # the head trained
    src = ma["backbone"]
    assert src["path"] == str(run / "final") and src["substrate"] == "oft" and src["head"].startswith("vlm_init")
    assert json.loads((tmp_path / "A" / "args.json").read_text())["backbone_source"] == src
    # Stage B from the same backbone trains V and L; an --init from the stage-A run keeps the provenance.
    b = _train(demo_dir, tmp_path / "B", "effvla", "B", 1, "--backbone", str(run / "final"))
    pb, _, mb = checkpoint.load(b["final"])
    assert not _equal(pb["language"], sp["language"]) and mb["backbone"]["path"] == str(run / "final")
    c = _train(demo_dir, tmp_path / "C", "effvla", "B", 1, "--init", a["final"])
    assert checkpoint.load(c["final"])[2]["backbone"] == src
