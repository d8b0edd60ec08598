"""Primitives shared by the vision tower and the language model; for now, the MLP activations.

HF configs name their MLP activation in `hidden_act`; `ACTIVATIONS` maps the names that Qwen2 and
SigLIP checkpoints use to the formulas of transformers' ACT2FN table, so a checkpoint gets the
function it was trained with or a clear refusal, never a silent substitute.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

__all__ = ["ACTIVATIONS", "activation", "check_activation"]

Activation = Callable[[jax.Array], jax.Array]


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
