"""vector_pack: a layer's 1-D weights in one array and back, exactly; clear errors; pass-through."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from effvla_jax import vector_pack


def _layer():
    r = np.random.default_rng(0)
    f = lambda *s: jnp.asarray(r.normal(size=s), jnp.float32)  # noqa: E731
    return {"input_layernorm": {"weight": f(8)}, "mlp": {"down_proj": {"kernel": f(16, 8)}},
            "self_attn": {"qkv_proj": {"kernel": f(8, 24), "bias": f(24)}, "o_proj": {"kernel": f(8, 8)}},
            "post_attention_layernorm": {"weight": f(8)}}


def test_pack_unpack_round_trip_exactly():
    layer = _layer()
    packed = vector_pack.pack(layer)
    assert isinstance(packed, vector_pack.VectorPack)
    assert len(jax.tree.leaves(packed)) == 4 and packed.flat.shape == (8 + 24 + 8,)   # 3 matrices + 1 vector
    back = vector_pack.unpack(packed)
    assert jax.tree.structure(back) == jax.tree.structure(layer)
    for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(layer)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # Through jit (the recipe is static tree structure) and idempotent.
    out = jax.jit(lambda p: vector_pack.unpack(p)["self_attn"]["qkv_proj"]["bias"])(packed)
    np.testing.assert_array_equal(np.asarray(out), np.asarray(layer["self_attn"]["qkv_proj"]["bias"]))
    assert vector_pack.pack(packed) is packed and vector_pack.unpack(layer) is layer


def test_mixed_vector_dtypes_fail_clearly():
    layer = _layer()
    layer["input_layernorm"]["weight"] = layer["input_layernorm"]["weight"].astype(jnp.bfloat16)
    with pytest.raises(ValueError, match="mixed dtypes"):
        vector_pack.pack(layer)
