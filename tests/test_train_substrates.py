"""Every substrate trains: a few train steps on one fixed tiny batch lower its loss (tiny scale, CPU).

The loss is compared at a fixed RNG key (flow-matching noise and time, augmentation off), so the
comparison measures the params, not the draw.
"""
from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from effvla_jax import optim, policy, scales
from effvla_jax import train_data as TD
from effvla_jax import train_step as TS
from effvla_jax.fast_tokenizer import FastConfig
from effvla_jax.heads import fast as fh

jax.config.update("jax_compilation_cache_dir", str(Path.home() / ".cache" / "effvla_jax_tests"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


@pytest.mark.parametrize("substrate", policy.SUBSTRATES)
def test_few_steps_reduce_the_loss(substrate):
    cfg = scales.make_config(substrate, "tiny")
    B = 4
    batch = {k: np.asarray(v) for k, v in policy.fake_obs(cfg, B).items()}
    # Smooth chunks (what demos look like), so FAST's BPE has structure to fit.
    batch["actions"] = fh.synthetic_chunks(FastConfig(chunk=cfg.chunk, action_dim=cfg.action_dim), n=B, seed=1)
    if substrate == "fast":
        cfg = policy.with_fast_tokenizer(cfg, fh.synthetic_tokenizer(cfg.fast))
        batch["fast_tokens"], batch["fast_mask"] = TD.fast_ids_host(cfg, batch["actions"])
    mask = TS.stage_mask("B")
    params = policy.create(jax.random.PRNGKey(0), cfg)
    fn = TS.make_train_step(cfg, optim.AdamWConfig(lr=3e-3, total_steps=6), mask,
                            aug=TS.AugmentConfig(enabled=False), donate=False)
    key = jax.random.PRNGKey(7)
    loss = jax.jit(lambda p: policy.loss(p, cfg, batch, key)[0])
    before = float(loss(params))
    st = optim.init(params, mask)
    for i in range(6):
        params, st, m = fn(params, st, batch, jnp.int32(0), jnp.int32(6))       # same step key: same noise each time
        assert np.isfinite(float(m["loss"])) and float(m["grad_norm"]) > 0
    after = float(loss(params))
    assert after < 0.9 * before, f"{substrate}: loss {before:.4f} -> {after:.4f}"
