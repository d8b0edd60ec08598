"""A train.py checkpoint is what `eval.py --policy ckpt:PATH` loads and runs (tiny scale, CPU, no env)."""
from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_compilation_cache_dir", str(Path.home() / ".cache" / "effvla_jax_tests"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import train  # noqa: E402
from effvla_jax import checkpoint, train_data  # noqa: E402
from mjx_tasks.eval import cli_support  # noqa: E402
from demo_helpers import write_constructed_demos as _write  # noqa: E402


def test_checkpoint_runs_through_eval_policy_factory(tmp_path):
    _write(tmp_path, R=32, K=2, n=4)
    res = train.main(["--substrate", "oft_tf", "--scale", "tiny", "--data", str(tmp_path / "d"),
                      "--out", str(tmp_path / "run"), "--batch", "2", "--steps", "2", "--quiet"])
    final = Path(res["final"])
    assert checkpoint.is_checkpoint(final)
    params, cfg, meta = checkpoint.load(final)
    factory, fmt = cli_support.policy_factory(f"ckpt:{final}", None, None, 0)
    spec = factory(None)
    assert spec.chunk == cfg.chunk and fmt.size == cfg.vision.image_size
    N, S = 2, fmt.size
    rng = np.random.default_rng(0)
    obs = {"agentview": jnp.asarray(rng.integers(0, 256, (N, S, S, 3), np.uint8)),
           "wrist": jnp.asarray(rng.integers(0, 256, (N, S, S, 3), np.uint8)),
           "eef_pos": jnp.zeros((N, 3)), "eef_quat": jnp.tile(jnp.array([0.0, 0, 0, 1]), (N, 1)),
           "gripper_qpos": jnp.zeros((N, 2)), "joint_pos": jnp.zeros((N, 7))}
    enc = spec.encode(["pick up the bowl", "pick up the soup"])
    obs.update({k: jnp.asarray(v) for k, v in enc.items()})
    # The tokens eval builds are the ones training used.
    tok, mask = train_data.encode_instructions(cfg, ["pick up the bowl", "pick up the soup"])
    assert np.array_equal(enc["tokens"], tok) and np.array_equal(enc["token_mask"], mask)
    actions = spec.fn(spec.params, obs, jax.random.PRNGKey(0))
    assert actions.shape == (N, cfg.chunk, 7) and bool(jnp.all(jnp.isfinite(actions)))
    assert meta["obs"]["action_norm"]["kind"] == "none"      # eval sends the output as is
