"""Qwen2.5 decoder: shapes, GQA head order, RoPE, KV-cache continuation, masks, loading errors."""

import dataclasses
import os
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from effvla_jax import language as L
from effvla_jax.weights import CheckpointError, load_checkpoint, read_config

FIX = os.path.join(os.path.dirname(__file__), "..", "fixtures", "parity")

CFG = L.LanguageConfig(vocab_size=61, hidden_size=32, intermediate_size=40, num_layers=2, num_heads=4,
                       num_kv_heads=2, head_dim=8, rope_theta=1e4, tie_embeddings=True)


def _randomised(cfg, seed=0):
    """Random init with non-trivial biases and norm gains (HF-style init hides bugs)."""
    p = jax.jit(L.init, static_argnums=1)(jax.random.key(seed), cfg)
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda x: jnp.asarray(x + 0.2 * rng.standard_normal(x.shape, np.float32)), p)


# jitted once per shape: eager op-by-op dispatch is far slower on a busy CPU
FWD = jax.jit(L.forward, static_argnums=1)
LAYER = jax.jit(L.decoder_layer, static_argnums=1)


RNG = np.random.default_rng(0)


def _normal(*shape):
    return RNG.standard_normal(shape).astype(np.float32)


def _ids(*shape):
    return RNG.integers(0, CFG.vocab_size, shape).astype(np.int32)


def _causal(valid):
    return L.attention_mask(jnp.ones_like(valid), valid, causal=True)


@pytest.fixture(scope="module")
def params():
    return _randomised(CFG)


def test_shapes_and_jit(params):
    B, T = 2, 7
    ids = _ids(B, T)
    pos = jnp.broadcast_to(jnp.arange(T), (B, T))
    mask = _causal(jnp.ones((B, T), bool))
    run = lambda p, e: FWD(p, CFG, e, pos, mask)  # noqa: E731
    emb = L.embed(params, CFG, ids)
    assert emb.shape == (B, T, CFG.hidden_size)
    h, kv = run(params, emb)
    assert h.shape == (B, T, CFG.hidden_size)
    assert len(kv) == CFG.num_layers
    for k, v in kv:
        assert k.shape == v.shape == (B, T, CFG.num_kv_heads, CFG.head_dim)
    lg = L.logits(params, CFG, h)
    assert lg.shape == (B, T, CFG.vocab_size) and lg.dtype == jnp.float32
    # tied: logits are the embedding matrix applied to the hidden state
    np.testing.assert_allclose(lg, np.einsum("bte,ve->btv", h, params["embed_tokens"]["weight"]),
                               rtol=1e-5, atol=1e-5)
    assert "lm_head" not in params
    untied = dataclasses.replace(CFG, tie_embeddings=False)
    pu = jax.jit(L.init, static_argnums=1)(jax.random.key(0), untied)
    assert pu["lm_head"]["weight"].shape == (CFG.vocab_size, CFG.hidden_size)
    assert not np.allclose(L.logits(pu, untied, h), L.logits(pu, CFG, h))


def test_scan_layers_matches_loop(params):
    B, T = 2, 6
    emb = _normal(B, T, CFG.hidden_size)
    pos = jnp.broadcast_to(jnp.arange(T), (B, T))
    mask = _causal(jnp.ones((B, T), bool))
    h1, kv1 = FWD(params, CFG, emb, pos, mask)
    h2, kv2 = FWD(params, dataclasses.replace(CFG, scan_layers=True), emb, pos, mask)
    h3, kv3 = FWD(L.stack_layers(params), CFG, emb, pos, mask)  # pre-stacked layers scan too
    for h, kv in ((h2, kv2), (h3, kv3)):
        np.testing.assert_allclose(h1, h, atol=1e-5)
        for a, b in zip(jax.tree.leaves(kv1), jax.tree.leaves(kv), strict=True):
            np.testing.assert_allclose(a, b, atol=1e-5)


def _ref_attention(q, k, v, mask, head_to_kv):
    """Per-head numpy reference; head_to_kv maps query head -> kv head."""
    q, k, v, mask = map(np.asarray, (q, k, v, mask))
    B, T, H, D = q.shape
    out = np.zeros_like(q)
    for h in range(H):
        kh = head_to_kv(h)
        s = np.einsum("btd,bsd->bts", q[:, :, h], k[:, :, kh]) / np.sqrt(D)
        s = np.where(mask, s, -np.inf)
        p = np.exp(s - s.max(-1, keepdims=True))
        p /= p.sum(-1, keepdims=True)
        out[:, :, h] = np.einsum("bts,bsd->btd", p, v[:, :, kh])
    return out


def test_gqa_repeats_kv_heads_not_tiles():
    B, T, S, H, K, D = 2, 3, 5, 6, 2, 4
    q = _normal(B, T, H, D)
    k = _normal(B, S, K, D)
    v = _normal(B, S, K, D)
    mask = jnp.ones((B, T, S), bool).at[0, :, -1].set(False)
    got = np.asarray(L.attention_core(q, k, v, mask))
    R = H // K
    repeat = _ref_attention(q, k, v, mask, lambda h: h // R)   # HF repeat_kv
    tile = _ref_attention(q, k, v, mask, lambda h: h % K)      # the wrong order
    np.testing.assert_allclose(got, repeat, atol=1e-5)
    assert np.abs(got - tile).max() > 1e-2


def test_rope_frequencies_and_relative_positions():
    D, theta = 8, 1e6
    # fp32 angles: beyond a few thousand positions one ulp of inv_freq already moves cos by 1e-5
    pos = jnp.array([[0, 1, 5, 300]])
    cos, sin = L.rope_cos_sin(pos, D, theta)
    inv = 1.0 / theta ** (np.arange(0, D, 2) / D)
    ang = np.asarray(pos)[..., None] * inv
    np.testing.assert_allclose(cos, np.cos(np.concatenate([ang, ang], -1)), atol=1e-5)
    np.testing.assert_allclose(sin, np.sin(np.concatenate([ang, ang], -1)), atol=1e-5)
    # rotate-half: the i-th and (i + D/2)-th coordinates form one rotated pair
    x = jax.random.normal(jax.random.key(0), (1, 4, 1, D))
    y = np.asarray(L.apply_rope(x, cos, sin))[0, :, 0]
    x = np.asarray(x)[0, :, 0]
    a = ang[0]
    c0, s0 = np.cos(a[:, 0]), np.sin(a[:, 0])
    np.testing.assert_allclose(y[:, 0], x[:, 0] * c0 - x[:, D // 2] * s0, atol=1e-4)
    np.testing.assert_allclose(y[:, D // 2], x[:, D // 2] * c0 + x[:, 0] * s0, atol=1e-4)
    # q.k after RoPE depends only on the position difference
    q = jax.random.normal(jax.random.key(1), (1, 3, 1, D))
    k = jax.random.normal(jax.random.key(2), (1, 3, 1, D))

    def scores(p):
        c, s = L.rope_cos_sin(p, D, 1e4)
        return np.einsum("td,sd->ts", L.apply_rope(q, c, s)[0, :, 0], L.apply_rope(k, c, s)[0, :, 0])

    np.testing.assert_allclose(scores(jnp.array([[0, 2, 7]])), scores(jnp.array([[40, 42, 47]])), atol=1e-4)
    assert not np.allclose(scores(jnp.array([[0, 2, 7]])), scores(jnp.array([[0, 3, 7]])), atol=1e-3)


@pytest.mark.parametrize("scan", [False, True])
def test_prefix_cache_then_continuation_equals_full(params, scan):
    cfg = dataclasses.replace(CFG, scan_layers=scan)
    B, T, P = 2, 10, 7
    ids = _ids(B, T)
    valid = jnp.ones((B, T), bool).at[1, :2].set(False)             # row 1 left padded
    pos = jnp.clip(jnp.cumsum(valid, -1) - 1, 0)
    emb = L.embed(params, cfg, ids)
    full, kv_full = FWD(params, cfg, emb, pos, _causal(valid))
    h1, cache = FWD(params, cfg, emb[:, :P], pos[:, :P], _causal(valid[:, :P]))
    m2 = L.attention_mask(valid[:, P:], valid, causal=True, q_offset=P)
    h2, kv2 = FWD(params, cfg, emb[:, P:], pos[:, P:], m2, cache=cache)
    v = np.asarray(valid)[..., None]
    np.testing.assert_allclose(np.where(v[:, :P], h1, 0), np.where(v[:, :P], full[:, :P], 0), atol=1e-5)
    np.testing.assert_allclose(h2, full[:, P:], atol=1e-5)
    vk = v[..., None]  # pad rows attend to nothing; their (unused) keys may differ
    for (kf, vf), (kc, vc) in zip(kv_full, L.extend_cache(cache, kv2)):
        np.testing.assert_allclose(np.where(vk, kc, 0), np.where(vk, kf, 0), atol=1e-5)
        np.testing.assert_allclose(np.where(vk, vc, 0), np.where(vk, vf, 0), atol=1e-5)
    if scan:
        return
    # one token at a time, growing the cache, gives the same last hidden states
    cache = L.extend_cache(cache, tuple((kk[:, :1], vv[:, :1]) for kk, vv in kv2))
    for t in range(P + 1, T):
        m = L.attention_mask(valid[:, t:t + 1], valid[:, :t + 1], causal=True, q_offset=t)
        h, new = FWD(params, cfg, emb[:, t:t + 1], pos[:, t:t + 1], m, cache=cache)
        np.testing.assert_allclose(h[:, 0], full[:, t], atol=1e-5)
        cache = L.extend_cache(cache, new)


def test_padding_and_causality(params):
    T = 8
    ids = _ids(1, T)
    pos = jnp.arange(T)[None]
    ref, _ = FWD(params, CFG, L.embed(params, CFG, ids), pos, _causal(jnp.ones((1, T), bool)))
    # left and right padded copies of the same sequence, pad tokens random
    pad = 3
    left = np.concatenate([np.full((1, pad), 5), ids], 1)
    right = np.concatenate([ids, np.full((1, pad), 9)], 1)
    batch = np.concatenate([left, right])
    valid = np.ones((2, T + pad), bool)
    valid[0, :pad] = False
    valid[1, T:] = False
    posb = np.clip(np.cumsum(valid, -1) - 1, 0, None)
    out, _ = FWD(params, CFG, L.embed(params, CFG, batch), posb, _causal(jnp.asarray(valid)))
    np.testing.assert_allclose(out[0, pad:], ref[0], atol=1e-5)
    np.testing.assert_allclose(out[1, :T], ref[0], atol=1e-5)
    # different pad token values change nothing at valid positions
    batch2 = batch.copy()
    batch2[0, :pad] = 11
    batch2[1, T:] = 12
    out2, _ = FWD(params, CFG, L.embed(params, CFG, batch2), posb, _causal(jnp.asarray(valid)))
    vm = valid[..., None]
    np.testing.assert_allclose(np.where(vm, out2, 0), np.where(vm, out, 0), atol=1e-6)
    assert np.isfinite(np.asarray(out2)).all()   # fully masked pad rows stay finite
    # causality: changing the last token leaves earlier outputs alone, changes the last one
    ids3 = ids.copy()
    ids3[0, -1] = (ids3[0, -1] + 1) % CFG.vocab_size
    out3, _ = FWD(params, CFG, L.embed(params, CFG, ids3), pos, _causal(jnp.ones((1, T), bool)))
    np.testing.assert_allclose(out3[0, :-1], ref[0, :-1], atol=1e-6)
    assert np.abs(out3[0, -1] - ref[0, -1]).max() > 1e-3
    # without the causal mask the earlier outputs do change
    full = L.attention_mask(jnp.ones((1, T), bool), jnp.ones((1, T), bool), causal=False)
    o4, _ = FWD(params, CFG, L.embed(params, CFG, ids3), pos, full)
    o5, _ = FWD(params, CFG, L.embed(params, CFG, ids), pos, full)
    assert np.abs(o4[0, 0] - o5[0, 0]).max() > 1e-4


def test_kv_prefix_is_read_by_the_layer(params):
    """decoder_layer attends over concat(prefix, own): perturbing the prefix changes the output."""
    layer = params["layers"][0]
    B, P, T = 1, 4, 3
    x = jax.random.normal(jax.random.key(0), (B, T, CFG.hidden_size))
    pk = jax.random.normal(jax.random.key(1), (B, P, CFG.num_kv_heads, CFG.head_dim))
    pv = jax.random.normal(jax.random.key(2), (B, P, CFG.num_kv_heads, CFG.head_dim))
    pos = jnp.arange(P, P + T)[None]
    mask = jnp.ones((B, T, P + T), bool)
    y, (k, v) = LAYER(layer, CFG, x, pos, mask, (pk, pv))
    assert y.shape == x.shape and k.shape == (B, T, CFG.num_kv_heads, CFG.head_dim)
    y2, (k2, _) = LAYER(layer, CFG, x, pos, mask, (pk, pv.at[:, 1].add(1.0)))
    assert np.abs(y2 - y).max() > 1e-4
    np.testing.assert_array_equal(k2, k)  # own keys do not depend on the prefix
    # masking the prefix out equals running without it
    m = mask.at[:, :, :P].set(False)
    y3, _ = LAYER(layer, CFG, x, pos, m, (pk, pv))
    y4, _ = LAYER(layer, CFG, x, pos, mask[:, :, P:], None)
    np.testing.assert_allclose(y3, y4, atol=1e-5)


def test_bf16_runs_close_to_fp32(params):
    B, T = 2, 6
    ids = _ids(B, T)
    pos = jnp.broadcast_to(jnp.arange(T), (B, T))
    mask = _causal(jnp.ones((B, T), bool))
    p16 = jax.tree.map(lambda x: x.astype(jnp.bfloat16), params)
    h32, _ = FWD(params, CFG, L.embed(params, CFG, ids), pos, mask)
    h16, kv16 = FWD(p16, CFG, L.embed(p16, CFG, ids), pos, mask)
    assert h16.dtype == jnp.bfloat16 and kv16[0][0].dtype == jnp.bfloat16
    lg32, lg16 = L.logits(params, CFG, h32), L.logits(p16, CFG, h16)
    assert lg16.dtype == jnp.float32 and np.isfinite(np.asarray(lg16)).all()
    err = np.abs(lg16 - lg32).max() / np.abs(lg32).max()
    assert err < 0.05, err


def test_bad_config_and_inputs_raise_clearly(params):
    with pytest.raises(ValueError, match="num_kv_heads"):
        dataclasses.replace(CFG, num_kv_heads=3)
    with pytest.raises(ValueError, match="head_dim must be even"):
        dataclasses.replace(CFG, head_dim=7)
    with pytest.raises(ValueError, match="attn_impl"):
        dataclasses.replace(CFG, attn_impl="flash")
    with pytest.raises(ValueError, match="num_layers"):
        dataclasses.replace(CFG, num_layers=0)
    emb = jnp.zeros((1, 4, CFG.hidden_size))
    pos = jnp.arange(4)[None]
    with pytest.raises(ValueError, match="mask must be"):
        L.forward(params, CFG, emb, pos, jnp.ones((1, 4, 5), bool))
    with pytest.raises(ValueError, match="positions must be"):
        L.forward(params, CFG, emb, pos[:, :3], jnp.ones((1, 4, 4), bool))
    with pytest.raises(ValueError, match="embeds must be"):
        L.forward(params, CFG, jnp.zeros((1, 4, 3)), pos, jnp.ones((1, 4, 4), bool))
    with pytest.raises(ValueError, match="have 1 layers, config says 2"):
        L.forward({**params, "layers": params["layers"][:1]}, CFG, emb, pos, jnp.ones((1, 4, 4), bool))
    with pytest.raises(TypeError, match="integers"):
        L.embed(params, CFG, jnp.zeros((1, 2)))
    if jax.default_backend() != "gpu":
        with pytest.raises(RuntimeError, match="GPU"):
            L.forward(params, dataclasses.replace(CFG, attn_impl="cudnn"), emb, pos,
                      jnp.ones((1, 4, 4), bool))


def test_config_from_hf_variants():
    hub = {"vocab_size": 10, "hidden_size": 8, "intermediate_size": 12, "num_hidden_layers": 1,
           "num_attention_heads": 2, "num_key_value_heads": 1, "rope_theta": 1e6, "rms_norm_eps": 1e-6,
           "tie_word_embeddings": True, "torch_dtype": "bfloat16"}
    c = L.config_from_hf(hub)
    assert (c.head_dim, c.num_kv_heads, c.rope_theta, c.tie_embeddings) == (4, 1, 1e6, True)
    v5 = {k: v for k, v in hub.items() if k not in ("rope_theta", "torch_dtype")}
    v5.update(rope_parameters={"rope_theta": 5e5, "rope_type": "default"}, dtype="bfloat16")
    assert L.config_from_hf(v5).rope_theta == 5e5
    assert L.config_from_hf({"text_config": hub}) == c
    with pytest.raises(ValueError, match="num_hidden_layers"):
        L.config_from_hf({k: v for k, v in hub.items() if k != "num_hidden_layers"})
    with pytest.raises(ValueError, match="sliding"):
        L.config_from_hf({**hub, "use_sliding_window": True})
    with pytest.raises(ValueError, match="rope scaling"):
        L.config_from_hf({**hub, "rope_scaling": {"rope_type": "yarn", "factor": 4.0}})
    cfg = L.config_from_hf(read_config(os.path.join(FIX, "qwen2_tied")))  # transformers-5 file
    assert cfg.rope_theta == 1e6 and cfg.tie_embeddings and cfg.num_layers == 3


def test_bad_checkpoints_name_the_key():
    d = os.path.join(FIX, "qwen2_untied")
    cfg = L.config_from_hf(read_config(d))
    flat = dict(load_checkpoint(d))
    L.params_from_hf(flat, cfg)  # loads as is
    key = "model.layers.1.self_attn.k_proj.bias"
    with pytest.raises(CheckpointError, match="layers.1.self_attn.k_proj.bias"):
        L.params_from_hf({k: v for k, v in flat.items() if k != key}, cfg)
    bad = {**flat, "model.layers.0.mlp.up_proj.weight": np.zeros((3, 3), np.float32)}
    with pytest.raises(CheckpointError, match="layers.0.mlp.up_proj.weight"):
        L.params_from_hf(bad, cfg)
    with pytest.raises(CheckpointError, match="lm_head.weight"):
        L.params_from_hf({k: v for k, v in flat.items() if k != "lm_head.weight"}, cfg)
    # tied: lm_head may be absent (falls back to the embedding)
    tied = dataclasses.replace(cfg, tie_embeddings=True)
    assert "lm_head" not in L.params_from_hf({k: v for k, v in flat.items() if k != "lm_head.weight"}, tied)
    # a config that disagrees with the checkpoint fails on the first mismatching tensor
    with pytest.raises(CheckpointError, match="embed_tokens.weight"):
        L.params_from_hf(flat, dataclasses.replace(cfg, vocab_size=cfg.vocab_size + 1))


# ----------------------------------------------------------------------------- HF loader gaps

def _strictly(fn, *args, **kw):
    """fn(*args, **kw) with any warning an error: a strict load must load without a word."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return fn(*args, **kw)


def _np_rms(x, w, eps):
    return x / np.sqrt((x * x).mean(-1, keepdims=True) + eps) * w


def test_hidden_act_is_read_and_used(params):
    hub = {"vocab_size": 10, "hidden_size": 8, "intermediate_size": 12, "num_hidden_layers": 1,
           "num_attention_heads": 2}
    assert L.config_from_hf(hub).hidden_act == "silu"  # Qwen2's default
    assert L.config_from_hf({**hub, "hidden_act": "relu"}).hidden_act == "relu"
    assert L.config_from_hf({"text_config": {**hub, "hidden_act": "gelu"}}).hidden_act == "gelu"
    for name in ("qwen2_tied", "qwen2_untied"):
        assert L.config_from_hf(read_config(os.path.join(FIX, name))).hidden_act == "silu"
    with pytest.raises(ValueError, match="unsupported activation 'xielu'; supported: silu, swish"):
        L.config_from_hf({**hub, "hidden_act": "xielu"})
    with pytest.raises(ValueError, match="LanguageConfig.hidden_act.*'tanh'"):
        dataclasses.replace(CFG, hidden_act="tanh")
    # one layer with its attention output zeroed is x + down(act(gate(n)) * up(n)), n = RMSNorm(x)
    layer = params["layers"][0]
    a = layer["self_attn"]
    layer = {**layer, "self_attn": {**a, "o_proj": {"kernel": jnp.zeros_like(a["o_proj"]["kernel"])}}}
    B, T = 1, 5
    x = _normal(B, T, CFG.hidden_size)
    pos = np.broadcast_to(np.arange(T), (B, T))
    mask = _causal(jnp.ones((B, T), bool))
    relu = dataclasses.replace(CFG, hidden_act="relu")
    got, _ = LAYER(layer, relu, x, pos, mask)
    m = layer["mlp"]
    n = _np_rms(x, np.asarray(layer["post_attention_layernorm"]["weight"]), CFG.rms_eps)
    gate, up = n @ np.asarray(m["gate_proj"]["kernel"]), n @ np.asarray(m["up_proj"]["kernel"])
    ref = x + (np.maximum(gate, 0.0) * up) @ np.asarray(m["down_proj"]["kernel"])
    np.testing.assert_allclose(got, ref, atol=1e-5)
    silu, _ = LAYER(layer, CFG, x, pos, mask)
    assert np.abs(np.asarray(silu) - np.asarray(got)).max() > 1e-3


def test_unexpected_tensors_are_an_error_naming_them(tmp_path):
    d = os.path.join(FIX, "qwen2_tied")  # 3 layers
    cfg = L.config_from_hf(read_config(d))
    flat = dict(load_checkpoint(d))
    _strictly(L.params_from_hf, flat, cfg)
    shallow = dataclasses.replace(cfg, num_layers=2)
    with pytest.raises(CheckpointError, match=r"12 unexpected tensor\(s\).*"
                                              r"'model.layers.2.input_layernorm.weight'.*strict=False"):
        L.params_from_hf(flat, shallow)
    with pytest.warns(UserWarning, match="12 unexpected.*model.layers.2"):
        loose = L.params_from_hf(flat, shallow, strict=False)
    assert len(loose["layers"]) == 2
    # from disk: load_hf names the file, and strict=False goes through
    from effvla_jax.weights import save_safetensors
    save_safetensors(tmp_path / "model.safetensors", {**flat, "score.weight": np.ones((2, 64), np.float32)})
    (tmp_path / "config.json").write_text(open(os.path.join(d, "config.json")).read())
    with pytest.raises(CheckpointError, match=r"model.safetensors: 1 unexpected tensor\(s\).*'score.weight'"):
        L.load_hf(str(tmp_path))
    with pytest.warns(UserWarning, match="'score.weight'"):
        L.load_hf(str(tmp_path), strict=False)


def test_known_extra_parts_of_hf_checkpoints_are_skipped():
    d = os.path.join(FIX, "qwen2_untied")
    cfg = L.config_from_hf(read_config(d))
    flat = dict(load_checkpoint(d))
    _strictly(L.params_from_hf, flat, cfg)
    _strictly(L.load_hf, d)
    # tied config, checkpoint with a stored lm_head: HF ties it, so it is skipped
    tied = dataclasses.replace(cfg, tie_embeddings=True)
    assert "lm_head" not in _strictly(L.params_from_hf, flat, tied)
    # RoPE frequency buffers of older transformers are recomputed, not loaded
    inv = np.ones((cfg.head_dim // 2,), np.float32)
    _strictly(L.params_from_hf, {**flat, "model.layers.0.self_attn.rotary_emb.inv_freq": inv}, cfg)
    # a VLM: the LM under model.language_model., the rest is the VLM's other parts
    vlm = {("model.language_model." + k.removeprefix("model.") if k.startswith("model.") else k): v
           for k, v in flat.items()}
    vlm["model.visual.patch_embed.proj.weight"] = np.ones((4, 4), np.float32)
    got = _strictly(L.params_from_hf, vlm, cfg)
    jax.tree.map(np.testing.assert_array_equal, got, L.params_from_hf(flat, cfg))
    # ... but inside the LM the check holds
    vlm["model.language_model.layers.2.mlp.up_proj.weight"] = np.ones((4, 4), np.float32)
    with pytest.raises(CheckpointError, match="'model.language_model.layers.2.mlp.up_proj.weight'"):
        L.params_from_hf(vlm, cfg)


def test_activation_table_matches_transformers_formulas():
    """effvla_jax.nn.ACTIVATIONS against numpy forms of transformers' ACT2FN definitions."""
    import math

    from effvla_jax import nn
    x = np.linspace(-6, 6, 241).astype(np.float32)
    erf = np.vectorize(math.erf)
    tanh_form = 0.5 * x * (1 + np.tanh(math.sqrt(2 / math.pi) * (x + 0.044715 * x ** 3)))
    ref = {"silu": x / (1 + np.exp(-x)), "swish": x / (1 + np.exp(-x)),
           "gelu": 0.5 * x * (1 + erf(x / math.sqrt(2))), "gelu_pytorch_tanh": tanh_form,
           "gelu_new": tanh_form, "gelu_fast": tanh_form, "quick_gelu": x / (1 + np.exp(-1.702 * x)),
           "relu": np.maximum(x, 0)}
    assert set(nn.ACTIVATIONS) == set(ref)
    for name, want in ref.items():
        np.testing.assert_allclose(nn.activation(name)(jnp.asarray(x)), want, atol=2e-6, err_msg=name)
    # the exact and the tanh GELU are different functions (a swapped name would give other numbers)
    assert np.abs(nn.activation("gelu")(x) - nn.activation("gelu_new")(x)).max() > 1e-4
    with pytest.raises(ValueError, match="unsupported activation 'gelu_10'"):
        nn.activation("gelu_10")
