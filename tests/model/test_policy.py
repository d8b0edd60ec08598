"""The policy API over all 8 substrates at tiny scale: shapes, finiteness, no retrace, padding,
VLM-init, mixed precision, and clear errors for bad configs / observations."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from effvla_jax import policy, scales
from effvla_jax.heads import fast
from tests.model.helpers import np_params  # noqa: E402

B = 2


# Test-only cheaper XLA CPU codegen: compile time, not run time, dominates these tests.
jit = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0,
                                                   "xla_llvm_disable_expensive_passes": True})


def KEY(i):
    """RBG keys: XLA's CPU compile of threefry draws costs ~0.4 s each, RngBitGenerator far less."""
    return jax.random.key(i, impl="unsafe_rbg")




def _cfg(sub, **kw):
    cfg = scales.make_config(sub, "tiny", **kw)
    if sub == "fast":
        cfg = policy.with_fast_tokenizer(cfg, fast.synthetic_tokenizer(cfg.fast))
    return cfg


@functools.lru_cache(maxsize=None)
def _setup(sub):
    cfg = _cfg(sub)
    params = np_params(jax.eval_shape(lambda k: policy.create(k, cfg), KEY(0)))
    if cfg.head.vlm_init:
        params["head"] = policy.vlm_init(params["language"], params["head"], cfg.head.depth)
    # act and loss on the same batch in one program: XLA shares the prefix (one compile, not two).
    fn = jit(lambda p, b, k: (policy.act(p, cfg, b, k), policy.loss(p, cfg, b, k)))
    return cfg, params, fn


def _batch(cfg, seed):
    obs = policy.fake_obs(cfg, B, KEY(seed))
    acts = fast.synthetic_chunks(cfg.fast or cfg, B, seed=seed) if cfg.fast else \
        np.random.default_rng(seed).uniform(-1, 1, (B, cfg.chunk, cfg.action_dim))
    return obs, dict(obs, actions=jnp.asarray(acts, jnp.float32))


@pytest.mark.parametrize("sub", policy.SUBSTRATES)
def test_substrate_act_and_loss(sub):
    cfg, params, fn = _setup(sub)
    _, batch = _batch(cfg, 1)
    _, batch2 = _batch(cfg, 2)
    before = policy.TRACE_COUNTS["act"]
    (chunk, aux), (val, metrics) = fn(params, batch, KEY(0))
    (chunk2, _), _ = fn(params, batch2, KEY(1))
    assert policy.TRACE_COUNTS["act"] == before + 1          # the second call reused the trace
    assert chunk.shape == (B, cfg.chunk, cfg.action_dim) and chunk.dtype == jnp.float32
    assert bool(jnp.all(jnp.isfinite(chunk))) and bool(jnp.all(jnp.isfinite(chunk2)))
    assert val.shape == () and float(val) > 0 and np.isfinite(float(val))
    assert float(metrics["loss"]) == float(val)
    if sub != "fast":                                         # other observations, other actions
        assert float(jnp.abs(chunk - chunk2).max()) > 1e-6
    if sub == "fast":
        assert aux["fast_ids"].shape == (B, cfg.fast.max_tokens)
        offset, V, _ = cfg.fast_ids()
        assert bool(jnp.all((aux["fast_ids"] >= 0) & (aux["fast_ids"] < V)))


@pytest.mark.parametrize("sub", ["oft", "effvla", "fast"])
def test_padded_text_slots_are_ignored(sub):
    cfg, params, fn = _setup(sub)
    obs, batch = _batch(cfg, 1)
    junk = jnp.where(obs["token_mask"], obs["tokens"], (obs["tokens"] * 7 + 3) % 200)
    assert bool(jnp.any(junk != obs["tokens"]))
    (a, _), (l, _) = fn(params, batch, KEY(0))
    (b, _), (lb, _) = fn(params, dict(batch, tokens=junk), KEY(0))
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5)
    np.testing.assert_allclose(float(l), float(lb), rtol=1e-5)


def test_create_random_init_copies_last_lm_layers():
    cfg = _cfg("effvla")
    params = jit(policy.create, static_argnums=1)(KEY(3), cfg)
    assert set(params) == {"vision", "projector", "language", "head"}
    D, L = cfg.head.depth, cfg.language.num_layers
    lm_layers = params["language"]["layers"]
    for j in range(D):
        src = jax.tree_util.tree_leaves_with_path(lm_layers[L - D + j])
        dst = jax.tree_util.tree_leaves(params["head"]["layers"][j])
        for (path, a), b in zip(src, dst, strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=jax.tree_util.keystr(path))
    # The random control draws the same architecture with different weights.
    ctl = jax.eval_shape(lambda k: policy.create(k, _cfg("oft_tf")), KEY(0))
    assert jax.tree.structure(ctl) == jax.tree.structure(params)
    # Real init recipe: unit norms, zero biases.
    assert bool(jnp.all(params["head"]["layers"][0]["input_layernorm"]["weight"] == 1))
    assert policy.count_params(params) == policy.count_params(ctl)


def test_vlm_init_checks_shapes_and_depth():
    cfg, params, _ = _setup("effvla")
    head = policy.vlm_init(params["language"], params["head"], cfg.head.depth)
    assert head["layers"][0] is not params["language"]["layers"][-cfg.head.depth]
    with pytest.raises(ValueError, match="depth"):
        policy.vlm_init(params["language"], params["head"], cfg.language.num_layers + 1)
    with pytest.raises(ValueError, match="head has"):
        policy.vlm_init(params["language"], params["head"], cfg.head.depth + 1)
    bad = jax.tree.map(lambda x: x, params["head"])
    bad["layers"][0]["mlp"]["up_proj"]["kernel"] = jnp.zeros((3, 3))
    with pytest.raises(ValueError, match=r"up_proj.*kernel"):
        policy.vlm_init(params["language"], bad, cfg.head.depth)


def test_param_dtype_and_bf16_compute():
    cfg = _cfg("effvla", param_dtype="bfloat16", compute_dtype="bfloat16")
    shapes = jax.eval_shape(lambda k: policy.create(k, cfg), KEY(0))
    assert {x.dtype for x in jax.tree.leaves(shapes)} == {jnp.dtype(jnp.bfloat16)}
    base_cfg, params, fn = _setup("effvla")
    _, batch = _batch(base_cfg, 1)
    (a32, _), _ = fn(params, batch, KEY(0))
    mixed = dataclasses.replace(base_cfg, compute_dtype="bfloat16")   # fp32 masters, bf16 compute
    a16, _ = jit(policy.act, static_argnums=1)(params, mixed, batch, KEY(0))
    assert a16.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(a16)))
    err = float(jnp.abs(a16 - a32).max())
    assert 0 < err < 0.1 * float(jnp.abs(a32).max()) + 1e-2, err


def test_bad_observations_fail_clearly():
    cfg, params, _ = _setup("oft_tf")
    obs, batch = _batch(cfg, 1)
    with pytest.raises(KeyError, match="proprio"):
        policy.act(params, cfg, {k: v for k, v in obs.items() if k != "proprio"}, KEY(0))
    with pytest.raises(ValueError, match="images"):
        policy.act(params, cfg, dict(obs, images=obs["images"][:, :1]), KEY(0))
    with pytest.raises(TypeError, match="uint8"):
        policy.act(params, cfg, dict(obs, images=obs["images"].astype(jnp.float32)), KEY(0))
    with pytest.raises(ValueError, match="token_mask"):
        policy.act(params, cfg, dict(obs, token_mask=obs["token_mask"][:, 1:]), KEY(0))
    with pytest.raises(ValueError, match="actions"):
        policy.loss(params, cfg, dict(batch, actions=batch["actions"][:, :3]), KEY(0))
    with pytest.raises(KeyError, match="actions"):
        policy.loss(params, cfg, obs, KEY(0))


def test_bad_configs_fail_clearly():
    cfg = scales.make_config("effvla", "tiny")
    with pytest.raises(ValueError, match="vlm_init"):
        dataclasses.replace(cfg, head=dataclasses.replace(cfg.head, vlm_init=False))
    with pytest.raises(ValueError, match="passes"):
        dataclasses.replace(cfg, substrate="effvla_r4")
    with pytest.raises(ValueError, match="substrate"):
        dataclasses.replace(cfg, substrate="rt2")
    with pytest.raises(ValueError, match="kvshare"):
        dataclasses.replace(cfg, substrate="oft")
    with pytest.raises(ValueError, match="dtype"):
        dataclasses.replace(cfg, compute_dtype="float8")
    with pytest.raises(ValueError, match="attn_impl"):
        dataclasses.replace(cfg.head, attn_impl="flash")
    with pytest.raises(ValueError, match="depth 99 exceeds"):
        scales.make_config("oft_tf", "tiny", head=dataclasses.replace(cfg.head, vlm_init=False, depth=99))
    untokenised = scales.make_config("fast", "tiny")
    fast_cfg, params, _ = _setup("fast")
    obs, _ = _batch(fast_cfg, 1)
    with pytest.raises(ValueError, match="fitted tokenizer"):
        policy.act(params, untokenised, obs, KEY(0))


def test_inputs_spec_matches_fake_obs():
    for sub in ("oft", "fast"):
        cfg = _cfg(sub)
        spec = policy.inputs_spec(cfg, B)
        obs = policy.fake_obs(cfg, B, KEY(0))
        assert set(spec) == set(obs)
        for k in spec:
            assert (obs[k].shape, obs[k].dtype) == (spec[k].shape, spec[k].dtype), k
        assert bool(jnp.all(obs["token_mask"].sum(1) >= 1))
    no_proprio = _cfg("oft", proprio_dim=0)
    assert "proprio" not in policy.inputs_spec(no_proprio, 1)
    assert no_proprio.prefix_len == no_proprio.num_vision_tokens + no_proprio.max_text_tokens


@pytest.mark.parametrize("sub", ["effvla", "pi0"])
def test_fused_projections_give_the_same_chunk(sub):
    cfg, params, fn = _setup(sub)
    fused = policy.fuse_projections(params)
    lm0, v0 = fused["language"]["layers"][0], fused["vision"]["encoder"]["layers"][0]
    assert set(lm0["self_attn"]) == {"qkv_proj", "o_proj"} and set(lm0["mlp"]) == {"gate_up_proj", "down_proj"}
    assert set(v0["self_attn"]) == {"qkv_proj", "out_proj"}
    if sub == "effvla":                                      # the Qwen-layer head is fused too
        assert "qkv_proj" in fused["head"]["layers"][0]["self_attn"]
    assert policy.count_params(fused) == policy.count_params(params)
    _, batch = _batch(cfg, 3)
    (a, _), (la, _) = fn(params, batch, KEY(0))
    (b, _), (lb, _) = fn(fused, batch, KEY(0))
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=2e-5)
    np.testing.assert_allclose(float(la), float(lb), rtol=2e-5)
    assert policy.fuse_projections(fused)["language"]["layers"][0] == fused["language"]["layers"][0]  # idempotent
    packed = policy.stack_layers(fused)                      # one array per weight kind: few call arguments
    assert isinstance(packed["language"]["layers"], dict) and isinstance(packed["vision"]["encoder"]["layers"], dict)
    assert len(jax.tree.leaves(packed["language"]["layers"])) == len(jax.tree.leaves(lm0))   # not x depth
    assert len(jax.tree.leaves(packed["vision"]["encoder"]["layers"])) == len(jax.tree.leaves(v0))
    assert policy.count_params(packed) == policy.count_params(params)
    (c, _), (lc, _) = fn(packed, batch, KEY(0))
    np.testing.assert_allclose(np.asarray(a), np.asarray(c), atol=2e-5)
    np.testing.assert_allclose(float(la), float(lc), rtol=2e-5)
    vec = policy.pack_vectors(fused)                         # norm scales and biases: one array per layer
    assert len(jax.tree.leaves(vec["language"]["layers"][0])) == 5
    assert len(jax.tree.leaves(vec["vision"]["encoder"]["layers"][0])) == 5
    assert policy.count_params(vec) == policy.count_params(params)
    (d, _), (ld, _) = fn(vec, batch, KEY(0))
    np.testing.assert_allclose(np.asarray(a), np.asarray(d), atol=2e-5)
    np.testing.assert_allclose(float(la), float(ld), rtol=2e-5)
