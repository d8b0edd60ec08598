"""OFT-TF / EffVLA head: D Qwen2.5 decoder blocks reading the backbone KV cache (KV-share), L1 loss.

Head layer j attends over concat(backbone K/V of layer L-D+j, its own K/V) (GQA as the backbone).
Head tokens are [proprio token (optional), C learned action queries]; their position ids continue
after each example's valid prefix. The proprio token is causal and cannot see the actions; action
tokens see every head token. A two-layer MLP maps the final action-token states to actions.

r4 (passes > 1): the stack runs `passes` times; the action-token outputs of pass i replace the
action queries as the input of pass i+1 (the proprio token is re-embedded each pass), as in the
authors' `num_repeat_passes`; no new parameters, no stop-gradient (backprop through all passes).
EffVLA = the same with the layers copied from the LM (`policy.vlm_init`).

Params: {'layers': [Qwen2 layer] * D, 'action_queries': [C, E], 'action_decoder': mlp2,
optional 'state_encoder': mlp2}.

Axis legend: B batch, P backbone prefix tokens, T head tokens, C chunk steps, E hidden,
K kv heads, D head dim, A action dim.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from effvla_jax import language
from effvla_jax.heads.common import (HeadConfig, Params, PolicyLike, Prefix, backbone_kv, check_kv,
                                     head_lm_cfg, head_positions, head_proprio, kvshare_mask, l1_loss, mlp2,
                                     mlp2_init)

KV = tuple[jax.Array, jax.Array]

PROPRIO_IN_PREFIX = False   # the proprio token is a head token, before the action queries


def init(key: jax.Array, cfg: PolicyLike, dtype: Any = jnp.float32) -> Params:
    """Random head (the OFT-TF control); VLM-init replaces 'layers' afterwards."""
    hcfg, lm_cfg = cfg.head, cfg.language
    if hcfg.kind != "kvshare":
        raise ValueError(f"heads.kvshare.init: HeadConfig.kind is {hcfg.kind!r}, expected 'kvshare'")
    if hcfg.depth > lm_cfg.num_layers:
        raise ValueError(f"heads.kvshare: depth {hcfg.depth} exceeds the backbone's "
                         f"{lm_cfg.num_layers} layers (layer L-D+j must exist)")
    E = lm_cfg.hidden_size
    k_layers, k_q, k_dec, k_state = jax.random.split(key, 4)
    params: Params = {
        "layers": [language.init_layer(k, lm_cfg, dtype) for k in jax.random.split(k_layers, hcfg.depth)],
        "action_queries": (0.02 * jax.random.normal(k_q, (cfg.chunk, E), jnp.float32)).astype(dtype),
        "action_decoder": mlp2_init(k_dec, E, hcfg.decoder_hidden, cfg.action_dim, dtype),
    }
    if cfg.proprio_dim:
        params["state_encoder"] = mlp2_init(k_state, cfg.proprio_dim, hcfg.decoder_hidden, E, dtype)
    return params


def act(p: Params, cfg: PolicyLike, prefix: Prefix, obs: dict, key: jax.Array) -> tuple[jax.Array, dict]:
    kv = backbone_kv(p["language"], cfg.language, prefix)
    return apply(p["head"], cfg.head, cfg.language, kv, prefix.valid, head_proprio(cfg, obs)), {}


def loss(p: Params, cfg: PolicyLike, prefix: Prefix, batch: dict, key: jax.Array) -> tuple[jax.Array, dict]:
    kv = backbone_kv(p["language"], cfg.language, prefix)
    pred = apply(p["head"], cfg.head, cfg.language, kv, prefix.valid, head_proprio(cfg, batch))
    val = l1_loss(pred, batch["actions"])
    return val, {"l1": val}


def select_kv(kv: tuple[KV, ...], depth: int) -> tuple[KV, ...]:
    """The backbone caches head layers 0..D-1 read: layers L-D .. L-1."""
    if depth > len(kv):
        raise ValueError(f"heads.kvshare: depth {depth} > {len(kv)} backbone layers")
    return tuple(kv[len(kv) - depth:])


def run_stack(layers: list[Params], lm_cfg: language.LanguageConfig, x: jax.Array,
              positions: jax.Array, mask: jax.Array, kv_sel: tuple[KV, ...]
              ) -> tuple[jax.Array, tuple[jax.Array, ...]]:
    """x [B, T, E] through the head layers; layer j reads kv_sel[j]. Returns (x, per-layer outputs)."""
    if len(kv_sel) != len(layers):
        raise ValueError(f"heads.kvshare.run_stack: {len(layers)} layers but {len(kv_sel)} caches")
    outs = []
    for layer, kv in zip(layers, kv_sel):
        x, _ = language.decoder_layer(layer, lm_cfg, x, positions, mask, kv_prefix=kv)
        outs.append(x)
    return x, tuple(outs)


def cond_tokens(params: Params, proprio: jax.Array | None, dtype) -> jax.Array | None:
    """Proprio token [B, 1, E] or None."""
    if proprio is None or "state_encoder" not in params:
        return None
    return mlp2(params["state_encoder"], proprio.astype(dtype))[:, None, :]


def apply(params: Params, hcfg: HeadConfig, lm_cfg: language.LanguageConfig, kv: tuple[KV, ...],
          prefix_valid: jax.Array, proprio: jax.Array | None = None, return_layers: bool = False):
    """Predict the action chunk [B, C, A] from the backbone cache (all passes).

    kv: per-layer backbone (k, v) [B, P, K, D] (RoPE'd); prefix_valid [B, P] bool; proprio [B, Pd].
    With return_layers, also returns per-layer outputs stacked over passes, [passes, B, T, E] each.
    """
    check_kv(kv, lm_cfg.num_layers, "heads.kvshare.apply")
    lm_cfg = head_lm_cfg(hcfg, lm_cfg)
    B = prefix_valid.shape[0]
    q = params["action_queries"]
    C = q.shape[0]
    dtype = q.dtype
    kv_sel = select_kv(kv, len(params["layers"]))
    cond = cond_tokens(params, proprio, dtype)
    n_cond = 0 if cond is None else 1
    n_valid = jnp.sum(prefix_valid.astype(jnp.int32), axis=1)
    positions = head_positions(n_valid, n_cond + C)
    mask = kvshare_mask(prefix_valid, n_cond, C)

    def one_pass(actions_in, _):
        x = actions_in if cond is None else jnp.concatenate([cond, actions_in], axis=1)
        x, outs = run_stack(params["layers"], lm_cfg, x, positions, mask, kv_sel)
        return x[:, n_cond:], outs                        # pass i's outputs feed pass i+1

    actions_in = jnp.broadcast_to(q[None], (B, C, q.shape[1]))
    if hcfg.passes == 1:
        actions_out, outs = one_pass(actions_in, None)
        per_pass = tuple(o[None] for o in outs)
    else:                                                 # one compiled body; grads flow through all passes
        actions_out, per_pass = jax.lax.scan(one_pass, actions_in, None, length=hcfg.passes)
    pred = mlp2(params["action_decoder"], actions_out).astype(jnp.float32)
    if return_layers:
        return pred, per_pass                             # per layer: [passes, B, T, E]
    return pred
