"""Parity with HF transformers on tiny re-randomised models (committed fixtures, JAX only).

The fixtures come from tools/make_parity_fixtures.py (torch + transformers); with torch
importable, the last tests regenerate fresh models and cross-check them live.
"""

import dataclasses
import importlib.util
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from effvla_jax import language as L
from effvla_jax import vision as V
from effvla_jax.weights import load_checkpoint, read_config

FIX = os.path.join(os.path.dirname(__file__), "..", "fixtures", "parity")
TOOL = os.path.join(os.path.dirname(__file__), "..", "..", "tools", "make_parity_fixtures.py")
ATOL = 1e-4  # fp32

LM_FWD = jax.jit(L.forward_all, static_argnums=1)
LM_LOGITS = jax.jit(L.logits, static_argnums=1)
VIS = jax.jit(V.apply, static_argnums=1)
NAF = jax.jit(V.apply_naflex, static_argnums=(1, 3))


def _maxerr(a, b, valid=None):
    d = np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))
    if valid is not None:
        d = np.where(valid, d, 0.0)
    return float(d.max())


def check_qwen(d: str, dtype=jnp.float32, scan: bool = False) -> dict:
    """Max abs errors of our Qwen2 against the stored HF outputs (valid positions only)."""
    cfg = dataclasses.replace(L.config_from_hf(read_config(d)), scan_layers=scan)
    params = jax.tree.map(lambda x: jnp.asarray(x, dtype), L.params_from_hf(load_checkpoint(d), cfg))
    io = np.load(os.path.join(d, "io.npz"))
    valid = io["attention_mask"]
    mask = L.attention_mask(np.ones_like(valid), valid, causal=True)
    emb = L.embed(params, cfg, io["input_ids"])
    hidden, kvs, outs = LM_FWD(params, cfg, emb, io["position_ids"], mask)
    lg = LM_LOGITS(params, cfg, hidden)
    v3, v4 = valid[..., None], valid[..., None, None]
    ref_arg = np.argmax(io["logits"], -1)
    return {
        "embeds": _maxerr(emb, io["embeds"]),
        "layers": max(_maxerr(o, r, v3) for o, r in zip(outs, io["layer_outputs"], strict=True)),
        "keys": max(_maxerr(kv[0], r, v4) for kv, r in zip(kvs, io["keys"], strict=True)),
        "values": max(_maxerr(kv[1], r, v4) for kv, r in zip(kvs, io["values"], strict=True)),
        "hidden": _maxerr(hidden, io["last_hidden"], v3),
        "logits": _maxerr(lg, io["logits"], v3),
        "logits_scale": float(np.abs(io["logits"]).max()),
        "argmax_agree": float((np.argmax(np.asarray(lg), -1) == ref_arg)[valid].mean()),
    }


def _prefixed(flat):
    return {"vision_model." + k.removeprefix("vision_model."): v for k, v in flat.items()}


def _unprefixed(flat):
    return {k.removeprefix("vision_model."): v for k, v in flat.items()}


def check_siglip(d: str, prefix: bool = False, dtype=jnp.float32) -> dict:
    cfg = V.config_from_hf(read_config(d))
    flat = (_prefixed if prefix else _unprefixed)(dict(load_checkpoint(d)))
    params = jax.tree.map(lambda x: jnp.asarray(x, dtype), V.params_from_hf(flat, cfg))
    io = np.load(os.path.join(d, "io.npz"))
    x, pooled = VIS(params, cfg, io["pixel_values"])
    return {"last_hidden": _maxerr(x, io["last_hidden"]), "pooled": _maxerr(pooled, io["pooled"]),
            "scale": float(np.abs(io["last_hidden"]).max())}


def check_siglip2(d: str, prefix: bool = False, dtype=jnp.float32) -> dict:
    cfg = V.config_from_hf(read_config(d))
    flat = (_prefixed if prefix else _unprefixed)(dict(load_checkpoint(d)))
    params = jax.tree.map(lambda x: jnp.asarray(x, dtype), V.params_from_hf(flat, cfg))
    io = np.load(os.path.join(d, "io.npz"))
    shapes = tuple((int(h), int(w)) for h, w in io["spatial_shapes"])
    # our patchify of the raw images reproduces the processor's patches
    patch_err = 0.0
    for i, (h, w) in enumerate(shapes):
        p = V.patchify(io[f"image{i}"][None], cfg.patch_size)[0]
        patch_err = max(patch_err, _maxerr(p, io["patches"][i, :h * w]))
    x, pooled = NAF(params, cfg, io["patches"], shapes, io["patch_mask"])
    pm = io["patch_mask"][..., None]
    return {"last_hidden": _maxerr(x, io["last_hidden"], pm),
            "padded_slots": _maxerr(x, io["last_hidden"]),  # HF fills pads with position 0: we match too
            "pooled": _maxerr(pooled, io["pooled"]), "patchify": patch_err,
            "scale": float(np.abs(io["last_hidden"]).max())}


def check_resize(path: str) -> float:
    r = np.load(path)
    err = 0.0
    for k in r.files:
        if k.startswith("in_"):
            g, h, w = map(int, k[3:].split("_"))
            rh, rw = V.resize_matrices(g, h, w)
            err = max(err, _maxerr(np.einsum("hg,cgj,wj->chw", rh, r[k], rw), r["out" + k[2:]]))
    return err


# ----------------------------------------------------------------------------- committed fixtures

@pytest.mark.parametrize("name", ["qwen2_tied", "qwen2_untied"])
def test_qwen2_matches_transformers(name):
    e = check_qwen(os.path.join(FIX, name))
    assert e["embeds"] == 0.0, e
    for k in ("layers", "keys", "values", "hidden", "logits"):
        assert e[k] < ATOL, (k, e)
    assert e["argmax_agree"] == 1.0, e
    assert e["logits_scale"] > 1.0, e  # the fixture's logits are not degenerate


def test_qwen2_scan_layers_matches_transformers():
    e = check_qwen(os.path.join(FIX, "qwen2_tied"), scan=True)
    assert max(e[k] for k in ("layers", "keys", "values", "logits")) < ATOL, e


@pytest.mark.parametrize("prefix", [False, True])
def test_siglip_fixed_resolution_matches_transformers(prefix):
    e = check_siglip(os.path.join(FIX, "siglip"), prefix=prefix)
    assert e["last_hidden"] < ATOL and e["pooled"] < ATOL, e


@pytest.mark.parametrize("prefix", [False, True])
def test_siglip_image_size_not_a_multiple_of_patch_size_matches_transformers(prefix):
    """30 px at patch 4 (so400m-patch14-384's layout in small): transformers' stride-4 conv gives a
    7x7 grid and drops the last 2 pixel rows / columns; a loader that refused the config, padded a
    partial patch or cropped the wrong side fails here."""
    d = os.path.join(FIX, "siglip_crop")
    cfg = V.config_from_hf(read_config(d))
    assert cfg.image_size % cfg.patch_size == 2 and cfg.grid_size == 7
    # HF's own position table has 49 rows: the floor grid, not a ceil / padded one
    assert load_checkpoint(d)["embeddings.position_embedding.weight"].shape == (49, cfg.hidden_size)
    e = check_siglip(d, prefix=prefix)
    assert e["last_hidden"] < ATOL and e["pooled"] < ATOL, e
    assert e["scale"] > 1.0, e  # not a degenerate reference

    io = np.load(os.path.join(d, "io.npz"))
    px, keep = io["pixel_values"], 28
    # image 2 is image 0 with only the leftover strip redrawn (large): transformers ignores it ...
    diff = np.any(px[0] != px[2], axis=-1)
    assert diff[keep:].all() and diff[:, keep:].all() and not diff[:keep, :keep].any()
    np.testing.assert_array_equal(io["last_hidden"][0], io["last_hidden"][2])
    # ... and so do we, while the last kept pixel row does count
    params = V.params_from_hf(_unprefixed(dict(load_checkpoint(d))), cfg)
    x, pooled = VIS(params, cfg, px)
    assert x.shape == (3, 49, cfg.hidden_size)
    np.testing.assert_array_equal(x[0], x[2])
    np.testing.assert_array_equal(pooled[0], pooled[2])
    edge = px[:1].copy()
    edge[:, keep - 1] += 1.0
    assert _maxerr(VIS(params, cfg, edge)[0][0], x[0]) > 1e-3


@pytest.mark.parametrize("prefix", [False, True])
def test_siglip2_naflex_matches_transformers(prefix):
    e = check_siglip2(os.path.join(FIX, "siglip2"), prefix=prefix)
    assert e["patchify"] == 0.0, e
    assert e["last_hidden"] < ATOL and e["padded_slots"] < ATOL and e["pooled"] < ATOL, e


def test_position_resize_matches_torch_interpolate():
    assert check_resize(os.path.join(FIX, "resize.npz")) < 1e-5


def test_bf16_params_stay_close_to_transformers_fp32():
    e = check_qwen(os.path.join(FIX, "qwen2_tied"), dtype=jnp.bfloat16)
    assert np.isfinite(list(e.values())).all(), e
    assert e["logits"] < 0.1 * e["logits_scale"], e
    assert e["argmax_agree"] >= 0.8, e
    s = check_siglip2(os.path.join(FIX, "siglip2"), dtype=jnp.bfloat16)
    assert np.isfinite(list(s.values())).all() and s["last_hidden"] < 0.1 * s["scale"], s


def test_fixture_layout():
    meta = json.load(open(os.path.join(FIX, "meta.json")))
    assert meta["transformers"] and meta["torch"]
    assert "lm_head.weight" not in load_checkpoint(os.path.join(FIX, "qwen2_tied"))
    assert "lm_head.weight" in load_checkpoint(os.path.join(FIX, "qwen2_untied"))
    # every parameter was re-randomised: no zero biases, no unit norm gains
    for name in ("qwen2_tied", "siglip2", "siglip_crop"):
        for k, v in load_checkpoint(os.path.join(FIX, name)).items():
            v = np.asarray(v, np.float32)
            assert not np.all(v == 0) and not np.all(v == 1), k
    total = sum(os.path.getsize(os.path.join(r, f)) for r, _, fs in os.walk(FIX) for f in fs)
    assert total < 3 * 2**20, total


# ----------------------------------------------------------------------------- live, with torch

def _tool():
    spec = importlib.util.spec_from_file_location("make_parity_fixtures", TOOL)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_live_regenerated_models_match(tmp_path):
    pytest.importorskip("torch")
    pytest.importorskip("transformers")
    tool = _tool()
    tool.generate(str(tmp_path), seed=1)  # fresh weights and inputs, not the committed ones
    for name in tool.QWEN_VARIANTS:
        e = check_qwen(str(tmp_path / name))
        assert max(e[k] for k in ("layers", "keys", "values", "hidden", "logits")) < ATOL, (name, e)
        assert e["argmax_agree"] == 1.0, (name, e)
    e = check_siglip(str(tmp_path / "siglip"))
    assert e["last_hidden"] < ATOL and e["pooled"] < ATOL, e
    e = check_siglip2(str(tmp_path / "siglip2"))
    assert e["last_hidden"] < ATOL and e["pooled"] < ATOL and e["patchify"] == 0.0, e
    e = check_siglip(str(tmp_path / "siglip_crop"))
    assert e["last_hidden"] < ATOL and e["pooled"] < ATOL, e
    assert check_resize(str(tmp_path / "resize.npz")) < 1e-5


def test_live_resize_against_torch_interpolate():
    torch = pytest.importorskip("torch")
    g = torch.Generator().manual_seed(0)
    for n_in in (1, 3, 16, 27):
        for h, w in ((1, 1), (2, 5), (n_in, n_in), (16, 9), (40, 3)):
            x = torch.randn(1, 2, n_in, n_in, generator=g)
            ref = torch.nn.functional.interpolate(x, size=(h, w), mode="bilinear", align_corners=False,
                                                  antialias=True)[0].numpy()
            rh, rw = V.resize_matrices(n_in, h, w)
            got = np.einsum("hg,cgj,wj->chw", rh, x[0].numpy(), rw)
            assert _maxerr(got, ref) < 1e-5, (n_in, h, w)
