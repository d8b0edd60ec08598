"""Primitives shared by the vision tower, the language model and the action heads: dense layers, the
two norms, the MLP activations. One definition each, so the parts cannot drift apart numerically.

Dtype rule: a primitive computes in its input's dtype (the compute dtype); parameters are cast to it,
statistics of the norms are taken in fp32. Under the policy the params are already cast, so the casts
are no-ops there; they matter when a module is called alone with fp32 params and bf16 activations,
where promoting to fp32 would silently change the compute dtype of everything after.

HF configs name their MLP activation in `hidden_act`; `ACTIVATIONS` maps the names that Qwen2 and
SigLIP checkpoints use to the formulas of transformers' ACT2FN table, so a checkpoint gets the
function it was trained with or a clear refusal, never a silent substitute.
"""

from __future__ import annotations

import math
from typing import Any, Callable

import jax
import jax.numpy as jnp

__all__ = ["ACTIVATIONS", "activation", "check_activation", "dense_init", "dense", "rms_norm", "layer_norm"]

Activation = Callable[[jax.Array], jax.Array]
Params = dict[str, Any]


def dense_init(key: jax.Array, n_in: int, n_out: int, dtype, *, bias: bool = True,
               std: float | None = None) -> Params:
    """A linear layer {kernel [n_in, n_out], bias [n_out]}: kernel ~ N(0, std^2) drawn in fp32 (the same
    numbers whatever `dtype`), zero bias. std None = 1/sqrt(n_in), which keeps activations O(1)."""
    std = (1.0 / math.sqrt(n_in)) if std is None else std
    p = {"kernel": (std * jax.random.normal(key, (n_in, n_out), jnp.float32)).astype(dtype)}
    if bias:
        p["bias"] = jnp.zeros((n_out,), dtype)
    return p


def dense(p: Params, x: jax.Array) -> jax.Array:
    """x @ kernel (+ bias), in x's dtype."""
    y = x @ p["kernel"].astype(x.dtype)
    if "bias" in p:
        y = y + p["bias"].astype(x.dtype)
    return y


def rms_norm(x: jax.Array, weight: jax.Array, eps: float) -> jax.Array:
    """Qwen2RMSNorm: normalise in fp32, cast back to x's dtype, then scale (HF's order). HF multiplies by
    its weight in the weight's dtype, which is the activations' in any consistent model; the weight is
    cast to x's dtype here so that an fp32 weight never promotes bf16 activations."""
    xf = x.astype(jnp.float32)
    xf = xf * jax.lax.rsqrt(jnp.mean(xf * xf, axis=-1, keepdims=True) + eps)
    return weight.astype(x.dtype) * xf.astype(x.dtype)


def layer_norm(p: Params, x: jax.Array, eps: float) -> jax.Array:
    """LayerNorm with fp32 statistics and affine, output in x's dtype (torch's behaviour for bf16)."""
    xf = x.astype(jnp.float32)
    mu = jnp.mean(xf, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(xf - mu), axis=-1, keepdims=True)
    y = (xf - mu) * jax.lax.rsqrt(var + eps)
    y = y * p["weight"].astype(jnp.float32) + p["bias"].astype(jnp.float32)
    return y.astype(x.dtype)


def _gelu_fast(x: jax.Array) -> jax.Array:
    # HF's FastGELUActivation: the tanh form with sqrt(2/pi) rounded to 10 digits, factored as written.
    return 0.5 * x * (1.0 + jnp.tanh(x * 0.7978845608 * (1.0 + 0.044715 * x * x)))


def _quick_gelu(x: jax.Array) -> jax.Array:
    return x * jax.nn.sigmoid(1.702 * x)


def _gelu_tanh(x: jax.Array) -> jax.Array:
    # gelu_pytorch_tanh and gelu_new: 0.5 x (1 + tanh(sqrt(2/pi) (x + 0.044715 x^3)))
    return jax.nn.gelu(x, approximate=True)


def _gelu_erf(x: jax.Array) -> jax.Array:
    return jax.nn.gelu(x, approximate=False)


ACTIVATIONS: dict[str, Activation] = {
    "silu": jax.nn.silu,
    "swish": jax.nn.silu,
    "gelu": _gelu_erf,
    "gelu_pytorch_tanh": _gelu_tanh,
    "gelu_new": _gelu_tanh,
    "gelu_fast": _gelu_fast,
    "quick_gelu": _quick_gelu,
    "relu": jax.nn.relu,
}


def check_activation(name: str, where: str = "hidden_act") -> str:
    """`name` if it is in ACTIVATIONS, else a one-line ValueError naming it and the supported ones."""
    if not isinstance(name, str) or name not in ACTIVATIONS:
        raise ValueError(f"{where}: unsupported activation {name!r}; supported: {', '.join(ACTIVATIONS)}")
    return name


def activation(name: str) -> Activation:
    """The activation function called `name` in an HF config's `hidden_act`."""
    return ACTIVATIONS[check_activation(name)]
