"""Module scales against the paper and the real checkpoints: parameter counts by jax.eval_shape
(no allocation), the head depth table, OFT MLP sizes, and config errors."""

import functools

import jax
import jax.numpy as jnp
import pytest

from effvla_jax import latency, policy, scales


@functools.lru_cache(maxsize=None)
def _shapes(sub, scale):
    cfg = scales.make_config(sub, scale)
    return cfg, jax.eval_shape(lambda k: policy.create(k, cfg), jax.random.PRNGKey(0))


def _n(tree):
    return policy.count_params(tree)


def _rel(a, b):
    return abs(a - b) / b


def _qwen_layer(lm):
    E, H, K, D, F = lm.hidden_size, lm.num_heads, lm.num_kv_heads, lm.head_dim, lm.intermediate_size
    return E * H * D + H * D + 2 * (E * K * D + K * D) + H * D * E + 3 * E * F + 2 * E


def test_effvla_lll_total_and_head_against_paper():
    cfg, shapes = _shapes("effvla", "l/l/l")
    total, head = _n(shapes), _n(shapes["head"])
    assert _rel(total, 3.75e9) < 0.05, total                      # paper: ~3.75B
    layers = _n(shapes["head"]["layers"])
    assert layers == 4 * _qwen_layer(cfg.language)                 # 4 copies of a Qwen2.5-3B layer
    # The paper's "~0.35B" head: 4 Qwen2.5-3B layers are 0.308B (+ queries, proprio encoder, decoder
    # = 0.313B), 10.6% under it; the paper's figure is evidently rounded up.
    assert _rel(head, 0.35e9) < 0.12, head
    assert _rel(layers, 0.308e9) < 0.01


def test_vision_and_language_scales_match_the_checkpoints():
    # SigLIP2 towers without the MAP head (paper: 86M / 307M / 400M / ~1B).
    want_v = {"s": 86e6, "m": 307e6, "l": 400e6, "g": 1.0e9}
    tol_v = {"s": 0.03, "m": 0.03, "l": 0.05, "g": 0.15}
    # Qwen2.5 0.5B / 1.5B / 3B / 7B: 0.494B / 1.544B / 3.086B / 7.616B (model cards).
    want_l = {"s": 0.494e9, "m": 1.544e9, "l": 3.086e9, "g": 7.616e9}
    for size in scales.SIZES:
        v = jax.eval_shape(lambda k: policy.vision.init(k, scales.VISION[size]), jax.random.PRNGKey(0))
        lm = jax.eval_shape(lambda k: policy.language.init(k, scales.LANGUAGE[size]), jax.random.PRNGKey(0))
        assert _rel(_n(v), want_v[size]) < tol_v[size], (size, _n(v))
        assert _rel(_n(lm), want_l[size]) < 0.005, (size, _n(lm))
    assert scales.VISION["l"].image_size == 256 and scales.VISION["l"].patch_size == 16
    assert scales.LANGUAGE["g"].tie_embeddings is False and scales.LANGUAGE["l"].tie_embeddings


def test_head_depth_table():
    # Paper Table tab:depth-width (A = l) and the A sweep at L = l.
    for L, d_eff, d_pi0 in (("s", 24, 24), ("m", 10, 10), ("l", 4, 6)):
        assert scales.make_config("effvla", f"l/{L}/l").head.depth == d_eff
        assert scales.make_config("pi0", f"l/{L}/l").head.depth == d_pi0
        assert scales.make_config("pi0_vlminit", f"l/{L}/l").head.depth == d_pi0
    assert [scales.make_config("effvla", f"l/l/{a}").head.depth for a in "smlg"] == [1, 3, 4, 8]
    cfg, shapes = _shapes("effvla", "l/l/g")
    assert _rel(_n(shapes["head"]), 0.65e9) < 0.05                 # paper: ~0.65B at A = g
    # Never deeper than the backbone (KV-share reads layer L-D+j).
    for L in scales.SIZES:
        for A in scales.SIZES:
            cfg = scales.make_config("oft_tf", f"l/{L}/{A}")
            assert 1 <= cfg.head.depth <= cfg.language.num_layers
    # The head budget at A = l is comparable across L (the paper's D ~ h_L^-2 coupling).
    sizes = [_n(_shapes("effvla", f"l/{L}/l")[1]["head"]["layers"]) for L in "sml"]
    assert max(sizes) / min(sizes) < 1.6, sizes


def test_oft_mlp_head_sizes():
    for a, want in (("s", 10e6), ("m", 30e6), ("l", 80e6)):
        cfg, shapes = _shapes("oft", f"l/l/{a}")
        head = {k: v for k, v in shapes["head"].items() if k != "state_encoder"}
        n = _n(head)
        assert _rel(n, want) < 0.05, (a, n)
        assert n == policy.mlp_head.param_count(cfg.head, cfg.language.hidden_size, cfg.chunk, cfg.action_dim)
    with pytest.raises(ValueError, match="no OFT at A = g"):
        scales.make_config("oft", "l/l/g")


def test_substrates_at_lll_share_the_backbone():
    base = None
    for sub in policy.SUBSTRATES:
        cfg, shapes = _shapes(sub, "l/l/l")
        backbone = _n({k: shapes[k] for k in ("vision", "projector", "language")})
        base = backbone if base is None else base
        assert backbone == base
        assert cfg.num_vision_tokens == 512 and cfg.prefix_len in (560, 561)
    # Random control = same architecture as VLM-init.
    assert _n(_shapes("oft_tf", "l/l/l")[1]) == _n(_shapes("effvla", "l/l/l")[1])
    assert _n(_shapes("oft_tf_r4", "l/l/l")[1]) == _n(_shapes("effvla", "l/l/l")[1])


def test_ours_scales():
    _, tiny = _shapes("effvla", "tiny")
    assert _n(tiny) < 1e6
    cfg, sim = _shapes("effvla", "sim")
    # The reduced LIBERO vocabulary (effvla_jax/vocab.py) keeps the LM at its layers' size.
    assert 20e6 <= _n(sim["vision"]) <= 40e6 and 15e6 <= _n(sim["language"]) <= 30e6
    assert cfg.language.vocab_size == len(cfg.token_map) + 1 < 1000
    full = scales.make_config("effvla", "sim", token_map=None)
    assert full.language.vocab_size == 151936                      # the real tokenizer's ids fit
    f = scales.make_config("fast", "l/l/l")
    offset, V, eos = f.fast_ids()
    assert offset + V == 151643 and eos == 151645                  # below Qwen's special tokens


def test_scale_strings():
    assert scales.parse_scale("l/m/s") == ("l", "m", "s")
    assert scales.parse_scale("tiny") == ("tiny",) * 3
    assert scales.make_config("effvla", "s/l/l").scale == "s/l/l"
    for bad in ("l/l", "x/l/l", "l/l/l/l", ""):
        with pytest.raises(ValueError, match="scale"):
            scales.make_config("effvla", bad)
    with pytest.raises(ValueError, match="substrate"):
        scales.make_config("rt2", "l/l/l")
    cells = scales.paper_cells()
    assert len(cells) == 15 and len(set(cells)) == 15
    assert {s for s, _ in cells[:8]} == set(policy.SUBSTRATES)
    for sub, scale in cells:
        scales.make_config(sub, scale)
    c = scales.make_config("effvla", "l/l/l", attn_impl="cudnn", compute_dtype="bfloat16")
    assert c.language.attn_impl == c.vision.attn_impl == "cudnn" and c.compute_dtype == "bfloat16"


@pytest.mark.parametrize("sub", policy.SUBSTRATES)
def test_act_and_loss_trace_at_real_size(sub):
    """Shape-check the whole program at l/l/l in bf16 (abstract evaluation, nothing allocated)."""
    cfg = latency.prepare(scales.make_config(sub, "l/l/l"), "bf16", attn_impl="xla")
    params = jax.eval_shape(lambda k: policy.create(k, cfg), jax.random.PRNGKey(0))
    assert {x.dtype for x in jax.tree.leaves(params)} == {jnp.dtype(jnp.bfloat16)}
    obs = policy.inputs_spec(cfg, 1)
    chunk, _ = jax.eval_shape(lambda p, o, k: policy.act(p, cfg, o, k), params, obs, jax.random.PRNGKey(0))
    assert (chunk.shape, chunk.dtype) == ((1, 8, 7), jnp.float32)
    batch = dict(obs, actions=jax.ShapeDtypeStruct((1, 8, 7), jnp.float32))
    val, _ = jax.eval_shape(lambda p, b, k: policy.loss(p, cfg, b, k), params, batch, jax.random.PRNGKey(0))
    assert val.shape == () and val.dtype == jnp.float32
