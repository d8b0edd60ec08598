"""Action heads on a frozen tiny backbone: KV-share layer routing, r4 feedback, flow-matching math,
the cached FAST decoder against a cache-free one, and overfitting one batch per loss (L1, flow, NTP)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats

from effvla_jax import fast_tokenizer, language, optim, policy, scales
from effvla_jax.heads import fast, flow, kvshare
from effvla_jax.heads import mlp as mlp_head
from effvla_jax.heads.common import HeadConfig, mlp2
from tests.model.helpers import np_params  # noqa: E402

B, P = 2, 12


# Test-only cheaper XLA CPU codegen: compile time, not run time, dominates these tests.
jit = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0,
                                                   "xla_llvm_disable_expensive_passes": True})


def KEY(i):
    """RBG keys: XLA's CPU compile of threefry draws costs ~0.4 s each, RngBitGenerator far less."""
    return jax.random.key(i, impl="unsafe_rbg")


@functools.lru_cache(maxsize=None)
def _backbone(lm, key=0):
    """Random LM params, a right-padded prefix of P random embeddings, and its per-layer KV cache."""
    params = np_params(jax.eval_shape(lambda k: language.init(k, lm), KEY(0)), key)
    embeds = jnp.asarray(np.random.default_rng(key + 100).standard_normal((B, P, lm.hidden_size)), jnp.float32)
    valid = jnp.arange(P)[None] < jnp.array([[P], [P - 3]])
    positions = jnp.maximum(jnp.cumsum(valid, 1) - 1, 0)
    mask = language.attention_mask(valid, valid, causal=True)
    _, kv = jit(lambda p: language.forward(p, lm, embeds, positions, mask))(params)
    return params, embeds, positions, valid, kv


def _tiny(sub):
    return scales.make_config(sub, "tiny")




@functools.lru_cache(maxsize=None)
def _head(sub, key=1):
    cfg = _tiny(sub)
    mod = {"kvshare": kvshare, "flow": flow}[cfg.head.kind]
    shapes = jax.eval_shape(lambda k: mod.init(k, cfg), KEY(0))
    return np_params(shapes, key)


# ----------------------------------------------------------------------------- KV-share routing

def test_kvshare_head_layer_j_reads_backbone_layer_L_minus_D_plus_j():
    cfg = _tiny("oft_tf")
    lm, D = cfg.language, cfg.head.depth
    L = lm.num_layers
    assert 1 <= D < L                                     # otherwise the test proves nothing
    head = _head("oft_tf")
    _, _, _, valid, kv = _backbone(lm)
    proprio = jnp.ones((B, cfg.proprio_dim))
    run = jit(lambda kv: kvshare.apply(head, cfg.head, lm, kv, valid, proprio, return_layers=True))
    base_pred, base = run(kv)
    for layer in range(L):
        k, v = kv[layer]
        bumped = list(kv)
        bumped[layer] = (k + 0.5 * jax.random.normal(KEY(layer), k.shape), v + 0.5)
        pred, outs = run(tuple(bumped))
        changed = [bool(jnp.max(jnp.abs(o - b)) > 1e-6) for o, b in zip(outs, base)]
        j = layer - (L - D)
        if j < 0:                                         # layers no head layer reads
            assert not any(changed), (layer, changed)
            np.testing.assert_array_equal(np.asarray(pred), np.asarray(base_pred))
        else:                                             # first changed head layer is exactly j
            assert changed == [False] * j + [True] * (D - j), (layer, changed)


def test_kvshare_ignores_padded_prefix_keys():
    cfg = _tiny("oft_tf")
    lm = cfg.language
    head = {k: v for k, v in _head("oft_tf").items() if k != "state_encoder"}   # no proprio token
    _, _, _, valid, kv = _backbone(lm)
    pad = ~valid[:, :, None, None]
    garbage = tuple((jnp.where(pad, 1e3, k), jnp.where(pad, -1e3, v)) for k, v in kv)
    run = jit(lambda kv: kvshare.apply(head, cfg.head, lm, kv, valid))
    a, b = run(kv), run(garbage)
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6)


def test_r4_feeds_pass_outputs_back():
    cfg = _tiny("oft_tf_r4")
    lm = cfg.language
    assert cfg.head.passes == 4
    head = _head("oft_tf_r4")
    _, _, _, valid, kv = _backbone(lm)
    proprio = jnp.full((B, cfg.proprio_dim), 0.3)
    pos = kvshare.head_positions(valid.sum(1), 1 + cfg.chunk)
    mask = kvshare.kvshare_mask(valid, 1, cfg.chunk)

    @jit
    def run(h):
        pred, outs = kvshare.apply(h, cfg.head, lm, kv, valid, proprio, return_layers=True)
        # Re-run the stack by hand from pass 2's action-token outputs (pass i+1 input = pass i output).
        cond = kvshare.cond_tokens(h, proprio, jnp.float32)
        x = jnp.concatenate([cond, outs[-1][1][:, 1:]], 1)
        x3, _ = kvshare.run_stack(h["layers"], lm, x, pos, mask, kvshare.select_kv(kv, cfg.head.depth))
        dec = mlp2(h["action_decoder"], outs[-1][3][:, 1:])
        grad = jax.grad(lambda q: kvshare.apply(dict(h, action_queries=q), cfg.head, lm, kv, valid,
                                                proprio).sum())(h["action_queries"])
        return pred, outs, x3, dec, grad

    pred, outs, x3, dec, g = run(head)
    assert outs[-1].shape[0] == 4
    np.testing.assert_allclose(np.asarray(x3), np.asarray(outs[-1][2]), atol=1e-5)
    np.testing.assert_allclose(np.asarray(pred), np.asarray(dec), atol=1e-5)   # read out after pass 4
    assert float(jnp.abs(outs[-1][3] - outs[-1][2]).max()) > 1e-4            # passes differ
    # The queries enter pass 1 only and the prediction is read after pass 4, so a non-zero
    # gradient w.r.t. the queries has flowed back through all four passes.
    assert float(jnp.abs(g).sum()) > 0 and bool(jnp.all(jnp.isfinite(g)))


# ----------------------------------------------------------------------------- flow matching

def _flow_setup(sub):
    cfg = _tiny(sub)
    lm = cfg.language
    _, _, _, valid, kv = _backbone(lm)
    return cfg, lm, _head(sub, 3), valid, kv


def test_flow_time_distribution():
    hc = HeadConfig(kind="flow", depth=1)
    t = np.asarray(flow.sample_time(KEY(0), hc, 20000))
    s = (1.0 - t) / hc.noise_s                             # should be Beta(1.5, 1)
    assert s.min() >= 0 and s.max() <= 1
    assert scipy.stats.kstest(s, scipy.stats.beta(1.5, 1.0).cdf).pvalue > 1e-3
    assert scipy.stats.kstest(s, scipy.stats.beta(1.5, 1.3).cdf).pvalue < 1e-6   # the test has power


def test_flow_conventions_with_oracle_velocity(monkeypatch):
    """With the exact velocity of a point target the loss is 0 and 4 Euler steps land on it."""
    cfg, lm, head, valid, kv = _flow_setup("pi0")
    target = jax.random.uniform(KEY(4), (B, cfg.chunk, cfg.action_dim), minval=-1, maxval=1)
    oracle = lambda p, h, l, kvs, x_t, t, *a: (target - x_t) / (1.0 - t[:, None, None])
    monkeypatch.setattr(flow, "velocity", oracle)
    val, m = jit(lambda h: flow.flow_loss(h, cfg.head, lm, kv, valid, target, KEY(5)))(head)
    assert float(val) < 1e-6
    out = jit(lambda h: flow.sample(h, cfg.head, lm, kv, valid, KEY(6), cfg.action_dim))(head)
    np.testing.assert_allclose(np.asarray(out), np.asarray(target), atol=1e-5)
    # Step schedule: Euler from t = 0 with dt = 1/4 (v = t integrates to 0.25 * (0 + .25 + .5 + .75)).
    monkeypatch.setattr(flow, "velocity", lambda p, h, l, kvs, x_t, t, *a: jnp.broadcast_to(
        t[:, None, None], x_t.shape))
    zero = jnp.zeros((B, cfg.chunk, cfg.action_dim))
    out = jit(lambda h: flow.sample(h, cfg.head, lm, kv, valid, KEY(6), cfg.action_dim, noise=zero))(head)
    np.testing.assert_allclose(np.asarray(out), 0.375, atol=1e-6)


@pytest.mark.parametrize("sub", ["pi0", "pi0_vlminit"])
def test_flow_time_changes_velocity(sub):
    """The time must reach the blocks: DiT via adaLN + the action encoder, plain via the encoder."""
    cfg, lm, head, valid, kv = _flow_setup(sub)
    C, kv_sel, cond, pos, mask = flow._setup(head, lm, kv, valid, jnp.zeros((B, cfg.proprio_dim)))
    x = jnp.zeros((B, cfg.chunk, cfg.action_dim))
    vel = jit(lambda h, t: flow.velocity(h, cfg.head, lm, kv_sel, x, t, cond, pos, mask))
    v0, v1 = vel(head, jnp.zeros(B)), vel(head, jnp.full(B, 0.5))
    assert float(jnp.abs(v0 - v1).max()) > 1e-4
    if sub == "pi0":                                     # adaLN alone also carries the time
        enc = head["action_encoder"]
        frozen = dict(head, action_encoder=dict(enc, layer2=dict(enc["layer2"], kernel=enc["layer2"][
            "kernel"].at[lm.hidden_size:].set(0.0))))    # drop the encoder's time half
        assert float(jnp.abs(vel(frozen, jnp.zeros(B)) - vel(frozen, jnp.full(B, 0.5))).max()) > 1e-4


def test_dit_starts_as_identity():
    """adaLN-zero: the time MLP's last projection starts at 0, so every DiT block is the identity."""
    cfg, lm, head, valid, kv = _flow_setup("pi0")
    tm = flow.init_time_mlp(KEY(0), cfg.head, lm.hidden_size)
    feats = flow.timestep_features(jnp.array([0.0, 700.0]), cfg.head.time_freq_dim)
    mod = flow.dense(tm["linear_2"], jax.nn.silu(flow.dense(tm["linear_1"], feats)))
    assert mod.shape == (B, 6 * lm.hidden_size) and not np.any(np.asarray(mod))
    x = jnp.asarray(np.random.default_rng(0).standard_normal((B, cfg.chunk, lm.hidden_size)), jnp.float32)
    pos = kvshare.head_positions(valid.sum(1), cfg.chunk)
    mask = kvshare.kvshare_mask(valid, 0, cfg.chunk)
    layer = jit(lambda l, m: flow.dit_layer(l, lm, x, pos, mask, kv[-1], m))
    np.testing.assert_array_equal(np.asarray(layer(head["layers"][0], mod)), np.asarray(x))
    assert float(jnp.abs(layer(head["layers"][0], mod + 0.1) - x).max()) > 1e-3


# ----------------------------------------------------------------------------- FAST decoding

def _naive_greedy(lm_params, lm, embeds, positions, valid, offset, V, eos, M):
    """Cache-free reference: re-run the whole [prefix, generated] sequence for every new token."""
    rows = lm_params["embed_tokens"]["weight"]
    allowed = jnp.concatenate([rows[offset:offset + V], rows[eos:eos + 1]])
    n = valid.sum(1)

    @jit
    def next_sub(gen, i):                                  # gen [B, M] LM ids, i tokens generated
        e = jnp.concatenate([embeds, language.embed(lm_params, lm, gen)], 1)
        pos = jnp.concatenate([positions, n[:, None] + jnp.arange(M)[None]], 1)
        ok = jnp.concatenate([valid, jnp.broadcast_to(jnp.arange(M)[None] < i, (B, M))], 1)
        h, _ = language.forward(lm_params, lm, e, pos, language.attention_mask(ok, ok, causal=True))
        last = jnp.where(i == 0, n - 1, P + i - 1)
        return jnp.argmax(h[jnp.arange(B), last] @ allowed.T, -1)

    gen = jnp.zeros((B, M), jnp.int32)
    out = np.full((B, M), -1)
    for i in range(M):
        sub = np.asarray(next_sub(gen, i))
        out[:, i] = sub
        gen = gen.at[:, i].set(jnp.where(sub == V, eos, sub + offset))
    return out


def test_fast_cached_decode_matches_cache_free_decode():
    cfg = _tiny("fast")
    lm = cfg.language
    offset, V, eos = cfg.fast_ids()
    params, embeds, positions, valid, _ = _backbone(lm, key=8)
    # Make EOS win for some hidden states so rows stop at different steps.
    w = params["embed_tokens"]["weight"]
    params = dict(params, embed_tokens={"weight": w.at[eos].set(8.0 * w[offset + 3])})
    M = 10
    ids, ok, steps = jit(fast.greedy_decode, static_argnums=(1, 5, 6, 7, 8))(
        params, lm, embeds, positions, valid, offset, V, eos, M)
    ref = _naive_greedy(params, lm, embeds, positions, valid, offset, V, eos, M)
    lengths = []
    for b in range(B):
        n = int(ok[b].sum())
        np.testing.assert_array_equal(np.asarray(ids[b, :n]), ref[b, :n])
        assert (ref[b, :n] != V).all()
        if n < M:
            assert ref[b, n] == V                          # the cached decoder stopped at EOS too
        lengths.append(n)
    assert min(lengths) < M                                # the EOS path was exercised
    assert int(steps) <= M


def test_fast_frozen_tokenizer_hash():
    fc = fast_tokenizer.FastConfig(vocab_size=128, max_tokens=16)
    tok = fast.synthetic_tokenizer(fc)
    a, b = fast.FrozenTokenizer(tok), fast.FrozenTokenizer(fast_tokenizer.fit(fast.synthetic_chunks(fc), fc))
    assert a == b and hash(a) == hash(b)
    other = fast.FrozenTokenizer(fast_tokenizer.fit(fast.synthetic_chunks(fc, seed=1)[:50], fc))
    assert other != a


def test_fast_id_range_checks():
    cfg = _tiny("fast")
    with pytest.raises(ValueError, match="outside the FAST range"):
        fast.check_ids(cfg.language, 10, 100, 50)
    with pytest.raises(ValueError, match="do not fit"):
        fast.check_ids(cfg.language, cfg.language.vocab_size - 10, 100, 0)


# ----------------------------------------------------------------------------- overfitting

def _fit(loss_fn, params, steps, lr):
    ocfg = optim.AdamWConfig(lr=lr, clip_norm=1.0, total_steps=steps)

    @jit
    def step(p, s, k):
        (val, _), g = jax.value_and_grad(loss_fn, has_aux=True)(p, k)
        p, s, _ = optim.update(ocfg, g, s, p)
        return p, s, val

    state = optim.init(params)
    first = None
    for i in range(steps):
        params, state, val = step(params, state, KEY(i))
        first = float(val) if first is None else first
    return first, float(val), params


def _targets(cfg, key=9):
    return jnp.asarray(fast.synthetic_chunks(cfg.fast if cfg.fast else fast_tokenizer.FastConfig(),
                                             B, seed=key))


def test_overfit_l1_kvshare():
    cfg = _tiny("effvla")
    lm = cfg.language
    lm_params, _, _, valid, kv = _backbone(lm)
    head = policy.vlm_init(lm_params, _head("effvla"), cfg.head.depth)
    assert all(bool(jnp.all(a == b)) for a, b in zip(jax.tree.leaves(head["layers"]),
                                                      jax.tree.leaves(lm_params["layers"][-cfg.head.depth:])))
    acts = _targets(cfg)
    proprio = jnp.zeros((B, cfg.proprio_dim))

    def loss_fn(h, k):
        v = mlp_head.l1_loss(kvshare.apply(h, cfg.head, lm, kv, valid, proprio), acts)
        return v, {}

    first, last, _ = _fit(loss_fn, head, 150, 3e-3)
    assert last < 0.1 * first and last < 0.03, (first, last)


def test_overfit_flow():
    cfg, lm, head, valid, kv = _flow_setup("pi0")
    acts = _targets(cfg)
    proprio = jnp.zeros((B, cfg.proprio_dim))
    loss_fn = lambda h, k: flow.flow_loss(h, cfg.head, lm, kv, valid, acts, k, proprio)
    first, last, head = _fit(loss_fn, head, 300, 3e-3)
    assert last < 0.2 * first, (first, last)
    out = jit(lambda h: flow.sample(h, cfg.head, lm, kv, valid, KEY(0), cfg.action_dim, proprio))(head)
    err = float(jnp.mean(jnp.abs(out - acts)))
    assert err < 0.5 * float(jnp.mean(jnp.abs(acts))), err   # sampling lands near the memorised chunks


def test_overfit_ntp_fast():
    cfg = _tiny("fast")
    lm = cfg.language
    tok = fast.synthetic_tokenizer(cfg.fast)
    offset, V, eos = cfg.fast_ids()
    lm_params, embeds, positions, valid, _ = _backbone(lm)
    acts = _targets(cfg)
    ids, fmask = fast_tokenizer.encode_batch(tok, np.asarray(acts))
    loss_fn = lambda p, k: fast.ntp_loss(p, lm, embeds, positions, valid, ids, fmask, offset, eos)
    first, last, lm_params = _fit(loss_fn, lm_params, 150, 3e-3)
    assert last < 0.05 * first, (first, last)
    out, ok, _ = jit(lambda p: fast.greedy_decode(p, lm, embeds, positions, valid, offset, V, eos,
                                                  cfg.fast.max_tokens))(lm_params)
    np.testing.assert_array_equal(np.asarray(ok), fmask)
    np.testing.assert_array_equal(np.asarray(out)[fmask], ids[fmask])
    chunk = fast_tokenizer.decode_jax(fast_tokenizer.tables(tok), cfg.fast, out, ok)
    assert float(jnp.abs(chunk - acts).max()) <= fast_tokenizer.quantisation_bound(cfg.fast) + 1e-5
