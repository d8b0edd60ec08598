"""Data parallel over 2 (forced) CPU devices gives the update of one device; FSDP too."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = r"""
import sys, jax, jax.numpy as jnp, numpy as np
from effvla_jax import optim, policy, scales, train_step as TS
assert jax.local_device_count() == 2, jax.devices()
cfg = scales.make_config("effvla", "tiny")
rng = np.random.default_rng(0)
b = {k: np.asarray(v) for k, v in policy.fake_obs(cfg, 4).items()}
b["actions"] = rng.uniform(-1, 1, (4, 8, 7)).astype(np.float32)
p0 = policy.create(jax.random.PRNGKey(0), cfg)
mask = TS.stage_mask("B")
oc = optim.AdamWConfig(lr=1e-3, eps=1e-3, total_steps=2)  # large eps: no sign-of-noise steps at g ~ 0
aug = TS.AugmentConfig(enabled=False)
out = {}
for name, devs, fsdp in (("one", jax.devices()[:1], False), ("dp", jax.devices(), False), ("fsdp", jax.devices(), True)):
    st = optim.init(p0, mask)
    sh = TS.shardings(TS.make_mesh(devs), p0, st, b, fsdp=fsdp, fsdp_min_size=256)
    fn = TS.make_train_step(cfg, oc, mask, aug=aug, shard=sh, donate=False)
    p, s, m = fn(jax.device_put(p0, sh[0]), jax.device_put(st, sh[1]), jax.device_put(b, sh[2]), jnp.int32(0),
                 jnp.int32(oc.total_steps))
    if name == "dp":
        assert len(jax.device_put(b, sh[2])["images"].sharding.device_set) == 2
    if name == "fsdp":
        specs = [x.sharding.spec for x in jax.tree.leaves(p)]
        assert any("data" in str(s_) for s_ in specs), specs
    out[name] = np.concatenate([np.asarray(x).ravel() for x in jax.tree.leaves(p)])
np.savez(sys.argv[1], **out)
"""


def test_data_parallel_equals_single_device(tmp_path):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu",
               PYTHONPATH=str(ROOT))
    f = tmp_path / "out.npz"
    r = subprocess.run([sys.executable, "-c", SCRIPT, str(f)], env=env, capture_output=True, text=True,
                       timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    d = np.load(f)
    np.testing.assert_allclose(d["dp"], d["one"], rtol=0, atol=2e-5)     # one Adam step ~ lr = 1e-3
    np.testing.assert_allclose(d["fsdp"], d["one"], rtol=0, atol=2e-5)
