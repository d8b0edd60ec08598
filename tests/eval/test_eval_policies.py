"""Policies of the eval engine on a constructed env observation (no simulator): an effvla_jax model from a
checkpoint and at random init, and a numpy policy through the host callback, all inside jit."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from effvla_jax import checkpoint
from mjx_tasks.eval import cli_support, effvla_policy, external_policy
from mjx_tasks.sim import obs_format


def _env_obs(n: int, size: int) -> dict:
    rng = np.random.default_rng(0)
    q = rng.normal(size=(n, 4)).astype(np.float32)
    return {"agentview": jnp.asarray(rng.integers(0, 256, (n, size, size, 3), np.uint8)),
            "wrist": jnp.asarray(rng.integers(0, 256, (n, size, size, 3), np.uint8)),
            "eef_pos": jnp.asarray(rng.normal(size=(n, 3)), jnp.float32),
            "eef_quat": jnp.asarray(q / np.linalg.norm(q, axis=1, keepdims=True)),
            "gripper_qpos": jnp.zeros((n, 2)), "joint_pos": jnp.zeros((n, 7))}


def test_checkpoint_and_random_init_policies(tmp_path):
    params, cfg = effvla_policy.random_init("effvla", "tiny", seed=1)
    ckpt = tmp_path / "ckpt"
    checkpoint.save(ckpt, params, cfg, {"note": "test"})
    factory, fmt = cli_support.policy_factory(f"ckpt:{ckpt}", None, None, 0)
    spec = factory(None)
    assert fmt.size == cfg.vision.image_size and spec.needs_images and spec.chunk == cfg.chunk
    texts = ["pick up the black bowl and place it on the plate", "open the top drawer"]
    extra = {k: jnp.asarray(v) for k, v in spec.encode(texts).items()}
    assert extra["tokens"].shape == (2, cfg.max_text_tokens) and extra["token_mask"].sum(1).min() > 5
    assert int(extra["tokens"].max()) < cfg.language.vocab_size
    obs = {**_env_obs(2, cfg.vision.image_size), **extra}
    act = jax.jit(lambda p, o, k: spec.fn(p, o, k))
    a = np.asarray(act(spec.params, obs, jax.random.PRNGKey(0)))
    assert a.shape == (2, cfg.chunk, 7) and np.isfinite(a).all() and np.abs(a).max() <= 1.0
    # the checkpointed model is the model: same actions as the in-memory params
    direct = effvla_policy.sim_policy(params, cfg)
    np.testing.assert_allclose(a, np.asarray(act(direct.params, obs, jax.random.PRNGKey(0))), atol=1e-6)
    # the instruction reaches the model
    other = {**obs, **{k: jnp.asarray(v) for k, v in spec.encode(texts[::-1]).items()}}
    assert not np.allclose(a, np.asarray(act(spec.params, other, jax.random.PRNGKey(0))))
    with pytest.raises(ValueError, match="px"):
        effvla_policy.sim_policy(params, cfg, obs_format.parse("libero"))


class _Numpy:
    chunk = 3

    def __init__(self):
        self.seen = []

    def __call__(self, obs):
        self.seen.append(obs)
        n = obs["images"].shape[0]
        return np.tile(obs["proprio"][:, :1, None] * 0 + np.arange(7, dtype=np.float32) / 10, (1, self.chunk, 1)) \
            + np.arange(n, dtype=np.float32)[:, None, None]


def test_numpy_policy_through_the_host_callback():
    pol = _Numpy()
    fmt = obs_format.parse("rot180-16-eef8")
    spec = external_policy.external_policy(pol, fmt, name="np")
    extra = {k: jnp.asarray(v) for k, v in spec.encode(["a", "b"]).items()}
    env = _env_obs(2, 16)
    obs = {**env, **extra}
    a = np.asarray(jax.jit(lambda o: spec.fn(None, o, jax.random.PRNGKey(0)))(obs))
    assert a.shape == (2, 3, 7)
    np.testing.assert_allclose(a[1, 2], 1.0 + np.arange(7) / 10, rtol=1e-6)
    seen = pol.seen[-1]
    assert seen["instruction"] == ["a", "b"]
    np.testing.assert_array_equal(seen["images"][:, 0], np.asarray(env["agentview"])[:, :, ::-1])  # rot180 of raw
    np.testing.assert_allclose(seen["proprio"][:, :3], np.asarray(env["eef_pos"]))
    # A wrong shape is caught by the probe call when the spec is built, before anything compiles ...
    with pytest.raises(ValueError, match=r"returned actions of shape \(2, 5, 7\), expected \(1, 1, 7\)"):
        external_policy.external_policy(lambda o: np.zeros((2, 5, 7)), fmt, name="bad")
    # ... and one that is right for one world only, at the first batched call.
    bad = external_policy.external_policy(lambda o: np.zeros((1, 1, 7)), fmt, name="bad")
    with pytest.raises(Exception, match="expected"):
        jax.jit(lambda o: bad.fn(None, o, jax.random.PRNGKey(0)))(obs).block_until_ready()
    with pytest.raises(ValueError, match="package.module:callable"):
        external_policy.load("nocolon")
