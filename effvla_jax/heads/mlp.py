"""OFT head: an MLP-ResNet on the LM hidden states at the action-query positions, L1 loss.

The policy appends `chunk` learned action-query embeddings to the LM input (after the prefix,
bidirectional among themselves, seeing every valid prefix token); the LM's final hidden state at
query c is mapped by the MLP-ResNet (OpenVLA-OFT's layout) to action step c. The head runs the LM itself
(`forward`), so it takes the full param tree.

Params: {'action_queries': [C, E], 'mlp_resnet': {'layer_norm1', 'fc1', 'blocks': [{'norm', 'fc'}],
'layer_norm2', 'fc2'}, optional 'state_encoder'} (LayerNorms {'weight', 'bias'}).

Axis legend: B batch, C chunk steps (one query each), E LM hidden, W MLP width, A action dim.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from effvla_jax import language
from effvla_jax.heads.common import HeadConfig, Params, PolicyLike, Prefix, l1_loss, mlp2_init
from effvla_jax.nn import dense, dense_init, layer_norm

PROPRIO_IN_PREFIX = True    # the proprio token is an LM prefix token (its state_encoder lives here)


def _ln_init(n: int, dtype) -> Params:
    return {"weight": jnp.ones((n,), dtype), "bias": jnp.zeros((n,), dtype)}


LN_EPS = 1e-5   # torch.nn.LayerNorm's default, as the authors' MLP-ResNet uses


def init(key: jax.Array, cfg: PolicyLike, dtype: Any = jnp.float32) -> Params:
    """Random OFT head; the MLP reads LM hidden states, so its input width is the LM hidden size."""
    hcfg, hidden, chunk = cfg.head, cfg.language.hidden_size, cfg.chunk
    if hcfg.kind != "mlp":
        raise ValueError(f"heads.mlp.init: HeadConfig.kind is {hcfg.kind!r}, expected 'mlp'")
    W, n = hcfg.mlp_hidden, hcfg.mlp_blocks
    ks = jax.random.split(key, n + 4)
    params: Params = {
        "action_queries": (0.02 * jax.random.normal(ks[0], (chunk, hidden), jnp.float32)).astype(dtype),
        "mlp_resnet": {
            "layer_norm1": _ln_init(hidden, dtype),
            "fc1": dense_init(ks[1], hidden, W, dtype),
            "blocks": [{"norm": _ln_init(W, dtype), "fc": dense_init(ks[4 + i], W, W, dtype)}
                       for i in range(n)],
            "layer_norm2": _ln_init(W, dtype),
            "fc2": dense_init(ks[2], W, cfg.action_dim, dtype),
        },
    }
    if cfg.proprio_dim:
        params["state_encoder"] = mlp2_init(ks[3], cfg.proprio_dim, hcfg.decoder_hidden, hidden, dtype)
    return params


def query_embeds(params: Params, batch: int) -> jax.Array:
    """The learned action queries broadcast to [B, C, E]."""
    q = params["action_queries"]
    return jnp.broadcast_to(q[None], (batch,) + q.shape)


def apply(params: Params, hidden_at_queries: jax.Array) -> jax.Array:
    """LM hidden states at the queries [B, C, E] -> actions [B, C, A]."""
    p = params["mlp_resnet"]
    x = jax.nn.relu(dense(p["fc1"], layer_norm(p["layer_norm1"], hidden_at_queries, LN_EPS)))
    for blk in p["blocks"]:
        x = x + jax.nn.relu(dense(blk["fc"], layer_norm(blk["norm"], x, LN_EPS)))
    return dense(p["fc2"], layer_norm(p["layer_norm2"], x, LN_EPS))


def forward(p: Params, cfg: PolicyLike, prefix: Prefix) -> jax.Array:
    """LM over [prefix, action queries] -> chunk [B, C, A] fp32; queries see the valid prefix and each other."""
    embeds, positions, valid = prefix
    B, P, _ = embeds.shape
    C = cfg.chunk
    q = query_embeds(p["head"], B).astype(embeds.dtype)
    x = jnp.concatenate([embeds, q], axis=1)
    v = jnp.concatenate([valid, jnp.ones((B, C), bool)], axis=1)
    n_valid = jnp.sum(valid.astype(jnp.int32), axis=1)
    pos = jnp.concatenate([positions, n_valid[:, None] + jnp.arange(C)[None]], axis=1)
    is_q = jnp.arange(P + C) >= P
    mask = language.attention_mask(v, v, causal=True) | (is_q[:, None] & is_q[None, :])[None]
    hidden, _ = language.forward(p["language"], cfg.language, x, pos, mask)
    return apply(p["head"], hidden[:, P:]).astype(jnp.float32)


def act(p: Params, cfg: PolicyLike, prefix: Prefix, obs: dict, key: jax.Array) -> tuple[jax.Array, dict]:
    return forward(p, cfg, prefix), {}


def loss(p: Params, cfg: PolicyLike, prefix: Prefix, batch: dict, key: jax.Array) -> tuple[jax.Array, dict]:
    val = l1_loss(forward(p, cfg, prefix), batch["actions"])
    return val, {"l1": val}


def param_count(hcfg: HeadConfig, hidden: int, chunk: int, action_dim: int) -> int:
    """Closed-form size of the MLP-ResNet + queries (no proprio encoder) — the paper's 10/30/80M."""
    W, n = hcfg.mlp_hidden, hcfg.mlp_blocks
    return (chunk * hidden + 2 * hidden + hidden * W + W + n * (2 * W + W * W + W)
            + 2 * W + W * action_dim + action_dim)
