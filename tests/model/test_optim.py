"""AdamW against a plain-numpy reference, the LR schedule, frozen-subtree masks, jit."""

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest

from effvla_jax import optim


def _params(rng):
    return {
        "head": {"dense": {"kernel": rng.standard_normal((4, 3)).astype(np.float32),
                           "bias": rng.standard_normal((3,)).astype(np.float32)},
                 "layers": [{"w": rng.standard_normal((2, 5)).astype(np.float32)}],
                 "scale": np.float32(0.7)},
        "vision": {"w": rng.standard_normal((3, 3)).astype(ml_dtypes.bfloat16),
                   "b": rng.standard_normal((3,)).astype(np.float32)},
    }


def _reference_adamw(cfg, params, grads_seq, trainable, decay):
    """Textbook AdamW on flat dicts of float64 numpy arrays (the spec, written independently)."""
    p = {k: np.asarray(v, np.float64) for k, v in params.items()}
    m = {k: np.zeros_like(v) for k, v in p.items()}
    v = {k: np.zeros_like(x) for k, x in p.items()}
    norms, lrs = [], []
    for t, grads in enumerate(grads_seq, start=1):
        g = {k: np.asarray(x, np.float64) for k, x in grads.items() if trainable[k]}
        norm = math.sqrt(sum(float(np.sum(x ** 2)) for x in g.values()))
        clip = 1.0 if cfg.clip_norm is None or norm <= cfg.clip_norm else cfg.clip_norm / norm
        done = t - 1  # updates already applied
        if done < cfg.warmup_steps:
            lr = cfg.lr * (done + 1) / cfg.warmup_steps
        else:
            frac = min((done - cfg.warmup_steps) / (cfg.total_steps - cfg.warmup_steps), 1.0)
            lr = cfg.lr * (cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * frac)))
        for k in g:
            gk = g[k] * clip
            m[k] = cfg.b1 * m[k] + (1 - cfg.b1) * gk
            v[k] = cfg.b2 * v[k] + (1 - cfg.b2) * gk * gk
            mhat, vhat = m[k] / (1 - cfg.b1 ** t), v[k] / (1 - cfg.b2 ** t)
            wd = cfg.weight_decay if decay[k] else 0.0
            p[k] = p[k] - lr * (mhat / (np.sqrt(vhat) + cfg.eps) + wd * p[k])
        norms.append(norm)
        lrs.append(lr)
    return p, norms, lrs


def _flat(tree):
    from effvla_jax.weights import flatten
    return flatten(tree)


def test_matches_numpy_reference_with_clipping_and_masks():
    rng = np.random.default_rng(0)
    params = _params(rng)
    cfg = optim.AdamWConfig(lr=3e-2, weight_decay=0.1, clip_norm=1.0, warmup_steps=2, total_steps=5,
                            min_lr_ratio=0.1)
    mask = {"head": True, "vision": False}  # a prefix mask: stage-A style
    decay = optim.decay_mask_ndim(params)  # kernels decay; biases and the scalar do not
    grads_seq = [jax.tree.map(lambda x: (rng.standard_normal(np.shape(x)) * 2).astype(np.float32), params)
                 for _ in range(6)]

    step = jax.jit(functools.partial(optim.update, cfg, mask=mask, decay_mask=decay))
    state = optim.init(params, mask)
    p = params
    norms, lrs = [], []
    for g in grads_seq:
        p, state, metrics = step(g, state, p)
        norms.append(float(metrics["grad_norm"]))
        lrs.append(float(metrics["lr"]))

    flat_p = _flat(params)
    trainable = {k: k.startswith("head.") for k in flat_p}
    decay_flat = {k: bool(v) for k, v in _flat(decay).items()}
    ref, ref_norms, ref_lrs = _reference_adamw(cfg, flat_p, [_flat(g) for g in grads_seq], trainable,
                                               decay_flat)
    assert max(ref_norms) > cfg.clip_norm  # clipping was really exercised
    np.testing.assert_allclose(norms, ref_norms, rtol=1e-5)
    np.testing.assert_allclose(lrs, ref_lrs, rtol=1e-6)
    got = _flat(p)
    for k in flat_p:
        if trainable[k]:
            np.testing.assert_allclose(np.asarray(got[k], np.float64), ref[k], rtol=1e-5, atol=1e-6,
                                       err_msg=k)
            assert not np.allclose(np.asarray(got[k], np.float64), flat_p[k]), k
        else:  # frozen: bit-identical, dtype kept, no moments held
            assert got[k].dtype == flat_p[k].dtype
            assert np.asarray(got[k]).tobytes() == flat_p[k].tobytes(), k
    for k, m in _flat(state.mu).items():
        assert m.size == (flat_p[k].size if trainable[k] else 0), k
        assert m.dtype == jnp.float32
    assert int(state.step) == len(grads_seq)


def test_decay_is_decoupled_and_masked():
    # Zero gradients: Adam's term vanishes, so only decay moves the params: p <- p (1 - lr wd).
    params = {"w": jnp.full((2, 2), 2.0), "b": jnp.full((2,), 2.0)}
    cfg = optim.AdamWConfig(lr=0.1, weight_decay=0.5, clip_norm=None)
    zeros = jax.tree.map(jnp.zeros_like, params)
    p, _, m = optim.update(cfg, zeros, optim.init(params), params, decay_mask={"w": True, "b": False})
    np.testing.assert_allclose(p["w"], 2.0 * (1 - 0.1 * 0.5), rtol=1e-6)
    np.testing.assert_array_equal(p["b"], params["b"])
    assert float(m["grad_norm"]) == 0.0


def test_no_clipping_below_threshold_and_first_step_size():
    # With bias correction the first Adam step is lr * sign(g) (up to eps), whatever |g| is.
    params = {"w": jnp.array([1.0, -1.0, 0.5])}
    g = {"w": jnp.array([1e-3, -2e-3, 5e-4])}
    cfg = optim.AdamWConfig(lr=0.01, clip_norm=1.0)
    p, _, m = optim.update(cfg, g, optim.init(params), params)
    np.testing.assert_allclose(p["w"], params["w"] - 0.01 * jnp.sign(g["w"]), rtol=1e-5)
    np.testing.assert_allclose(m["grad_norm"], np.linalg.norm(np.asarray(g["w"])), rtol=1e-6)


def test_bf16_params_update_in_fp32():
    params = {"w": jnp.ones((3,), jnp.bfloat16)}
    cfg = optim.AdamWConfig(lr=0.25, clip_norm=None)
    p, state, _ = optim.update(cfg, {"w": jnp.ones((3,), jnp.bfloat16)}, optim.init(params), params)
    assert p["w"].dtype == jnp.bfloat16 and state.mu["w"].dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(p["w"], np.float32), 0.75, rtol=1e-2)


def test_schedule_values():
    cfg = optim.AdamWConfig(lr=1.0, warmup_steps=10, total_steps=110, min_lr_ratio=0.1)
    lr = lambda s: float(optim.learning_rate(cfg, s))
    assert lr(0) == pytest.approx(0.1)  # first update: lr / warmup, never a wasted lr-0 step
    assert lr(4) == pytest.approx(0.5)
    assert lr(9) == pytest.approx(1.0) and lr(10) == pytest.approx(1.0)  # peak
    assert lr(60) == pytest.approx(0.55)  # cosine midpoint: (1 + min) / 2
    assert lr(110) == pytest.approx(0.1) and lr(500) == pytest.approx(0.1)  # end, then flat
    warm = [lr(s) for s in range(10)]
    decay = [lr(s) for s in range(10, 111)]
    assert all(a < b for a, b in zip(warm, warm[1:]))
    assert all(a > b for a, b in zip(decay, decay[1:]))
    # Defaults (no schedule): the first update gets the full lr.
    assert float(optim.learning_rate(optim.AdamWConfig(lr=2.0), 0)) == pytest.approx(2.0)
    assert float(optim.learning_rate(optim.AdamWConfig(lr=2.0, total_steps=100), 1)) == pytest.approx(
        2.0 * 0.5 * (1 + math.cos(math.pi / 100)))


def test_bad_config_and_masks():
    with pytest.raises(ValueError, match="warmup_steps"):
        optim.AdamWConfig(lr=1.0, warmup_steps=5, total_steps=2)
    with pytest.raises(ValueError, match="clip_norm"):
        optim.AdamWConfig(lr=1.0, clip_norm=0.0)
    params = {"a": jnp.ones(2), "b": {"c": jnp.ones(2)}}
    with pytest.raises(TypeError, match="Python bools"):
        optim.init(params, {"a": jnp.array(True), "b": True})
    with pytest.raises(ValueError, match="prefix"):
        optim.init(params, {"a": True, "zzz": True})


def test_traced_schedule_length_equals_the_static_one():
    """learning_rate(cfg, s, total) under jit (total traced) == the cfg's own total, bit for bit."""
    base = optim.AdamWConfig(lr=3e-4, warmup_steps=10, total_steps=10, min_lr_ratio=0.1)
    traced = jax.jit(lambda s, t: optim.learning_rate(base, s, t))
    for total in (10, 11, 500, 12066, 10**9):
        cfg = dataclasses.replace(base, total_steps=total)
        for s in (0, 5, 9, 10, 11, 250, 499, 500, 12065, 10**6):
            want = np.float32(optim.learning_rate(cfg, s))
            assert np.float32(traced(jnp.int32(s), jnp.int32(total))) == want, (total, s)
