"""make_train_step(members=K): K models of one config updated side by side on one batch equal K separate
updates (what `train.py bench --members` times, and what a stacked multi-seed run would rest on)."""
from __future__ import annotations

import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import train  # noqa: E402
from effvla_jax import optim, policy, train_bench, train_step as TS  # noqa: E402


@pytest.mark.parametrize("stage", ["B", "A"])
def test_stacked_members_equal_separate_updates(stage: str):
    cfg = train_bench.synthetic_config("effvla", "tiny", "float32")
    mask = TS.stage_mask(stage)
    oc = optim.AdamWConfig(lr=1e-3, warmup_steps=0, total_steps=100)
    batch = jax.device_put(train_bench.synthetic_batch(cfg, 2))
    inits = [policy.create(jax.random.PRNGKey(k), cfg) for k in range(2)]
    one = TS.make_train_step(cfg, oc, mask, donate=False)
    both = TS.make_train_step(cfg, oc, mask, donate=False, members=2)
    stack = lambda trees: jax.tree.map(lambda *xs: jnp.stack(xs), *trees)  # noqa: E731
    p2, s2, m2 = both(stack(inits), stack([optim.init(p, mask) for p in inits]), batch, jnp.int32(3),
                      jnp.int32(100))
    assert m2["loss"].shape == (2,)
    for k, p in enumerate(inits):
        pk, sk, mk = one(p, optim.init(p, mask), batch, jnp.int32(3), jnp.int32(100))
        np.testing.assert_allclose(m2["loss"][k], mk["loss"], rtol=1e-5)
        # Adam's first step moves each weight by about lr; batched GEMMs sum in another order, and where a
        # gradient is near 0 that moves its normalised step: 2% of lr bounds it (a mix-up of members: ~lr)
        for a, b in zip(jax.tree.leaves(pk), jax.tree.leaves(jax.tree.map(lambda x: x[k], p2))):
            np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=0, atol=0.02 * oc.lr)
        if stage == "A":            # frozen V and L stay what each member started from
            for a, b in zip(jax.tree.leaves(p["vision"]), jax.tree.leaves(jax.tree.map(lambda x: x[k], p2["vision"]))):
                np.testing.assert_array_equal(np.asarray(b), np.asarray(a))
    assert not np.allclose(m2["loss"][0], m2["loss"][1])      # two inits, not one model twice
    with pytest.raises(ValueError, match="without shardings"):
        TS.make_train_step(cfg, oc, mask, shard=(None, None, None), members=2)


def test_bench_members_counts_samples_over_every_model():
    recs = train.main(["bench", "--substrate", "oft", "--scale", "tiny", "--batches", "2", "--steps", "1",
                       "--members", "1,2"])
    assert [r["members"] for r in recs] == [1, 2]
    one, two = recs
    assert two["flops_per_step"] == pytest.approx(2 * one["flops_per_step"])
    assert two["params_m"] == one["params_m"] and two["opt_state_gb"] == pytest.approx(2 * one["opt_state_gb"])
    assert two["samples_per_s"] == pytest.approx(4 / (two["step_ms"] / 1e3))
    with pytest.raises(SystemExit, match="--members wants"):
        train.main(["bench", "--scale", "tiny", "--members", "0"])
