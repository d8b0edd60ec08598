"""One head interface: every head module has the same init / act / loss, policy.py picks one from a table,
and the numbers are those of the string-dispatch code it replaced (fixture recorded from that code).

Record the fixture again (only when a numeric change is intended):
    python -m tests.model.test_head_interface --record
"""
from __future__ import annotations

import functools
import inspect
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from effvla_jax import fast_tokenizer, policy, scales
from effvla_jax.heads import fast
from tests.model.helpers import np_params  # noqa: E402

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "head_interface.npz"
B = 2

# Test-only cheaper XLA CPU codegen (compile time dominates); the fixture was recorded with the same options.
jit = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0,
                                                   "xla_llvm_disable_expensive_passes": True})


def KEY(i):
    return jax.random.key(i, impl="unsafe_rbg")


def _cfg(sub: str) -> policy.PolicyConfig:
    cfg = scales.make_config(sub, "tiny")
    if sub == "fast":
        cfg = policy.with_fast_tokenizer(cfg, fast.synthetic_tokenizer(cfg.fast))
    return cfg


def _leaves(tree) -> list[tuple[str, jax.Array]]:
    return [(jax.tree_util.keystr(k), v) for k, v in jax.tree_util.tree_leaves_with_path(tree)]


def _compute(sub: str) -> dict[str, np.ndarray]:
    """Everything the fixture pins for one substrate: param layout, init values (per-leaf sums),
    act outputs, loss, metrics and per-leaf gradient norms on fixed params and inputs."""
    cfg = _cfg(sub)
    out: dict[str, np.ndarray] = {}
    shapes = jax.eval_shape(lambda k: policy.create(k, cfg), KEY(0))
    out["layout"] = np.array([f"{k} {tuple(v.shape)} {v.dtype}" for k, v in _leaves(shapes)])
    created = jit(policy.create, static_argnums=1)(KEY(3), cfg)
    out["init_sums"] = np.array([[np.sum(np.asarray(v, np.float64)), np.sum(np.abs(np.asarray(v, np.float64)))]
                                 for _, v in _leaves(created)])

    params = np_params(shapes)
    if cfg.head.vlm_init:
        params["head"] = policy.vlm_init(params["language"], params["head"], cfg.head.depth)
    obs = policy.fake_obs(cfg, B, KEY(1))
    acts = fast.synthetic_chunks(cfg.fast, B, seed=1) if cfg.fast else \
        np.random.default_rng(1).uniform(-1, 1, (B, cfg.chunk, cfg.action_dim))
    batch = dict(obs, actions=jnp.asarray(acts, jnp.float32))

    def run(p, b, k):
        (val, metrics), grads = jax.value_and_grad(lambda q: policy.loss(q, cfg, b, k), has_aux=True)(p)
        gnorms = jnp.stack([jnp.sqrt(jnp.sum(jnp.square(g.astype(jnp.float32)))) for g in jax.tree.leaves(grads)])
        return policy.act(p, cfg, b, k), val, metrics, gnorms

    (chunk, aux), val, metrics, gnorms = jit(run)(params, batch, KEY(2))
    out["chunk"] = np.asarray(chunk)
    out["loss"] = np.asarray(val)
    out["grad_norms"] = np.asarray(gnorms)
    out.update({f"aux/{k}": np.asarray(v) for k, v in aux.items()})
    out.update({f"metrics/{k}": np.asarray(v) for k, v in metrics.items()})
    if sub == "fast":                            # the pre-tokenised branch of the FAST loss too
        ids = np.zeros((B, cfg.fast.max_tokens), np.int32)
        mask = np.zeros(ids.shape, bool)
        for b in range(B):
            t = np.asarray(fast_tokenizer.encode(cfg.fast_tokenizer.tok, acts[b]), np.int32)[:cfg.fast.max_tokens]
            ids[b, :len(t)], mask[b, :len(t)] = t, True
        pre = dict(batch, fast_tokens=jnp.asarray(ids), fast_mask=jnp.asarray(mask))
        out["loss_pretokenised"] = np.asarray(jit(lambda p, b: policy.loss(p, cfg, b, KEY(2))[0])(params, pre))
    return out


def _record() -> None:
    arrays = {f"{sub}/{k}": v for sub in policy.SUBSTRATES for k, v in _compute(sub).items()}
    FIXTURE.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(FIXTURE, **arrays)
    print(f"wrote {len(arrays)} arrays to {FIXTURE}")


@functools.lru_cache(maxsize=1)
def _fixture() -> dict[str, np.ndarray]:
    with np.load(FIXTURE) as f:
        return {k: f[k] for k in f.files}


@pytest.mark.parametrize("sub", policy.SUBSTRATES)
def test_numbers_match_the_string_dispatch_code(sub):
    want = {k.split("/", 1)[1]: v for k, v in _fixture().items() if k.startswith(sub + "/")}
    got = _compute(sub)
    assert sorted(got) == sorted(want)
    np.testing.assert_array_equal(got["layout"], want["layout"])
    for k in sorted(set(got) - {"layout"}):
        # Same program on CPU gives the same bits; 1e-6 leaves room for XLA reordering across versions.
        np.testing.assert_allclose(got[k], want[k], rtol=1e-6, atol=1e-6, err_msg=f"{sub}/{k}")


SIGNATURES = {"init": ["key", "cfg", "dtype"], "act": ["p", "cfg", "prefix", "obs", "key"],
              "loss": ["p", "cfg", "prefix", "batch", "key"]}


def test_every_head_module_has_the_same_interface():
    from effvla_jax.heads.common import HEAD_KINDS
    assert tuple(policy.HEADS) == HEAD_KINDS
    for kind, mod in policy.HEADS.items():
        assert inspect.ismodule(mod) and mod.__name__ == f"effvla_jax.heads.{kind}"
        for name, params in SIGNATURES.items():
            assert list(inspect.signature(getattr(mod, name)).parameters) == params, (kind, name)
        assert isinstance(mod.PROPRIO_IN_PREFIX, bool), kind


def test_policy_dispatches_through_the_table_only():
    for fn in (policy.create, policy.act, policy.loss):
        src = inspect.getsource(fn)
        assert "HEADS[cfg.head.kind]" in src and src.count("HEADS[") == 1, fn.__name__
        assert ".kind ==" not in src and "substrate ==" not in src, fn.__name__
    heads_src = [Path(inspect.getfile(m)).read_text() for m in policy.HEADS.values()]
    assert not any("effvla_jax.policy" in s or "import policy" in s for s in heads_src)   # heads never import it


def test_build_prefix_is_a_named_tuple():
    cfg = _cfg("oft")
    shapes = jax.eval_shape(lambda k: policy.create(k, cfg), KEY(0))
    spec = policy.inputs_spec(cfg, B)
    pre = jax.eval_shape(lambda p, o: policy.build_prefix(p, cfg, o, jnp.float32), shapes, spec)
    embeds, positions, valid = pre                            # still unpacks as the old triple
    assert pre.embeds is embeds and pre.valid is valid
    assert embeds.shape == (B, cfg.prefix_len, cfg.language.hidden_size)
    assert positions.dtype == jnp.int32 and valid.dtype == jnp.bool_


if __name__ == "__main__":
    if "--record" in sys.argv:
        _record()
    else:
        print(__doc__)
