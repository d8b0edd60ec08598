"""pi0 head: transformer blocks reading the backbone KV cache, trained by rectified flow.

Convention (authors' `Pi0_KVShareHead`): t = 0 is pure noise, t = 1 the data;
  x_t = t * actions + (1 - t) * noise,   velocity target u = actions - noise.
Training draws the noise level 1 - t = noise_s * Beta(1.5, 1) (mass near 1: noisy samples, as in
pi0); inference integrates `passes` (= 4) Euler steps from t = 0 to 1 with the same parameters.

Blocks: 'dit' (pi0) = pre-RMSNorm attention + GELU MLP with adaLN-zero modulation
(shift/scale/gate for both sub-blocks, from one shared time MLP whose last projection starts at
zero so every block starts as the identity) and per-head q/k RMSNorm as in the authors' DiT;
'plain' (pi0-vlminit) = Qwen2 decoder layers (copied from the LM), where the flow time enters
only through the action encoder. Either way head layer j reads backbone layer L-D+j (KV-share).
The head interface (heads/common.py) wraps `sample` (act) and `flow_loss` (loss) over the backbone cache.

Params: {'layers': [...], 'action_encoder': {'layer1', 'layer2', 'layer3'}, 'pos_embed' [C, E],
'action_decoder': mlp2, optional 'state_encoder': mlp2, 'time_mlp': {'linear_1', 'linear_2'} (dit)}.

Axis legend: B batch, P prefix tokens, T head tokens, C chunk steps, E hidden, H heads,
K kv heads, D head dim, A action dim, F time features.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from effvla_jax import language
from effvla_jax.heads.common import (HeadConfig, Params, PolicyLike, Prefix, backbone_kv, check_kv, head_lm_cfg,
                                     head_positions, head_proprio, kvshare_mask, mlp2, mlp2_init,
                                     timestep_features)
from effvla_jax.heads.kvshare import cond_tokens, select_kv
from effvla_jax.nn import dense, dense_init, rms_norm

KV = tuple[jax.Array, jax.Array]

PROPRIO_IN_PREFIX = False   # the proprio token is a head token, before the action tokens


# ----------------------------------------------------------------------------- init

def init_dit_layer(key: jax.Array, hcfg: HeadConfig, lm_cfg: language.LanguageConfig, dtype) -> Params:
    E, H, K, D = lm_cfg.hidden_size, lm_cfg.num_heads, lm_cfg.num_kv_heads, lm_cfg.head_dim
    F = hcfg.dit_mlp_ratio * E
    ks = jax.random.split(key, 6)
    return {
        "self_attn": {
            "q_proj": dense_init(ks[0], E, H * D, dtype, std=0.02),
            "k_proj": dense_init(ks[1], E, K * D, dtype, std=0.02),
            "v_proj": dense_init(ks[2], E, K * D, dtype, std=0.02),
            "o_proj": dense_init(ks[3], H * D, E, dtype, bias=False, std=0.02),
            "q_norm": {"weight": jnp.ones((D,), dtype)},
            "k_norm": {"weight": jnp.ones((D,), dtype)},
        },
        "mlp": {"fc1": dense_init(ks[4], E, F, dtype, std=0.02),
                "fc2": dense_init(ks[5], F, E, dtype, std=0.02)},
        "input_layernorm": {"weight": jnp.ones((E,), dtype)},
        "post_attention_layernorm": {"weight": jnp.ones((E,), dtype)},
    }


def init(key: jax.Array, cfg: PolicyLike, dtype: Any = jnp.float32) -> Params:
    hcfg, lm_cfg = cfg.head, cfg.language
    chunk, action_dim, proprio_dim = cfg.chunk, cfg.action_dim, cfg.proprio_dim
    if hcfg.kind != "flow":
        raise ValueError(f"heads.flow.init: HeadConfig.kind is {hcfg.kind!r}, expected 'flow'")
    if hcfg.depth > lm_cfg.num_layers:
        raise ValueError(f"heads.flow: depth {hcfg.depth} exceeds the backbone's {lm_cfg.num_layers} layers")
    E = lm_cfg.hidden_size
    ks = jax.random.split(key, 8)
    layer_keys = jax.random.split(ks[0], hcfg.depth)
    if hcfg.block == "dit":
        layers = [init_dit_layer(k, hcfg, lm_cfg, dtype) for k in layer_keys]
    else:
        layers = [language.init_layer(k, lm_cfg, dtype) for k in layer_keys]
    params: Params = {
        "layers": layers,
        "action_encoder": {"layer1": dense_init(ks[1], action_dim, E, dtype),
                           "layer2": dense_init(ks[2], 2 * E, E, dtype),
                           "layer3": dense_init(ks[3], E, E, dtype)},
        "pos_embed": (0.02 * jax.random.normal(ks[4], (chunk, E), jnp.float32)).astype(dtype),
        "action_decoder": mlp2_init(ks[5], E, hcfg.decoder_hidden, action_dim, dtype),
    }
    if proprio_dim:
        params["state_encoder"] = mlp2_init(ks[6], proprio_dim, hcfg.decoder_hidden, E, dtype)
    if hcfg.block == "dit":
        params["time_mlp"] = init_time_mlp(ks[7], hcfg, E, dtype)
    return params


def init_time_mlp(key: jax.Array, hcfg: HeadConfig, hidden: int, dtype=jnp.float32) -> Params:
    """The DiT time MLP (features -> E -> 6E), shared by all blocks."""
    return {
        "linear_1": dense_init(key, hcfg.time_freq_dim, hidden, dtype, bias=False),
        # adaLN-zero: modulation starts at 0 -> gates 0 -> every block starts as the identity.
        "linear_2": {"kernel": jnp.zeros((hidden, 6 * hidden), dtype)},
    }


# ----------------------------------------------------------------------------- blocks

def dit_layer(layer: Params, lm_cfg: language.LanguageConfig, x: jax.Array, positions: jax.Array,
              mask: jax.Array, kv_prefix: KV, mod: jax.Array) -> jax.Array:
    """One adaLN-zero DiT block; x [B, T, E], mod [B, 6E] (shift/scale/gate x attn/mlp)."""
    B, T, _ = x.shape
    H, K, D = lm_cfg.num_heads, lm_cfg.num_kv_heads, lm_cfg.head_dim
    sh_a, sc_a, g_a, sh_m, sc_m, g_m = (m[:, None, :].astype(x.dtype) for m in jnp.split(mod, 6, axis=-1))
    a = layer["self_attn"]
    h = rms_norm(x, layer["input_layernorm"]["weight"], lm_cfg.rms_eps) * (1 + sc_a) + sh_a
    q = rms_norm(dense(a["q_proj"], h).reshape(B, T, H, D), a["q_norm"]["weight"], lm_cfg.rms_eps)
    k = rms_norm(dense(a["k_proj"], h).reshape(B, T, K, D), a["k_norm"]["weight"], lm_cfg.rms_eps)
    v = dense(a["v_proj"], h).reshape(B, T, K, D)
    cos, sin = language.rope_cos_sin(positions, D, lm_cfg.rope_theta)
    q, k = language.apply_rope(q, cos, sin), language.apply_rope(k, cos, sin)
    pk, pv = kv_prefix
    k = jnp.concatenate([pk.astype(k.dtype), k], axis=1)
    v = jnp.concatenate([pv.astype(v.dtype), v], axis=1)
    o = language.attention_core(q, k, v, mask, lm_cfg.attn_impl)
    x = x + g_a * dense(a["o_proj"], o.reshape(B, T, H * D))
    m = layer["mlp"]
    h = rms_norm(x, layer["post_attention_layernorm"]["weight"], lm_cfg.rms_eps) * (1 + sc_m) + sh_m
    return x + g_m * dense(m["fc2"], jax.nn.gelu(dense(m["fc1"], h), approximate=False))


def encode_actions(params: Params, hcfg: HeadConfig, x_t: jax.Array, t: jax.Array) -> jax.Array:
    """Noisy actions [B, C, A] and times [B] -> action tokens [B, C, E] (time enters here always)."""
    p = params["action_encoder"]
    dtype = params["pos_embed"].dtype
    a = dense(p["layer1"], x_t.astype(dtype))
    E = a.shape[-1]
    tau = timestep_features(t * hcfg.time_scale, E).astype(dtype)
    h = jnp.concatenate([a, jnp.broadcast_to(tau[:, None, :], a.shape)], axis=-1)
    h = dense(p["layer3"], jax.nn.swish(dense(p["layer2"], h)))
    return h + params["pos_embed"][None]


def velocity(params: Params, hcfg: HeadConfig, lm_cfg: language.LanguageConfig, kv_sel: tuple[KV, ...],
             x_t: jax.Array, t: jax.Array, cond: jax.Array | None, positions: jax.Array,
             mask: jax.Array) -> jax.Array:
    """Predicted velocity [B, C, A] (fp32) at noisy actions x_t [B, C, A], times t [B]."""
    lm_cfg = head_lm_cfg(hcfg, lm_cfg)
    x = encode_actions(params, hcfg, x_t, t)
    n_cond = 0
    if cond is not None:
        x = jnp.concatenate([cond, x], axis=1)
        n_cond = cond.shape[1]
    if hcfg.block == "dit":
        tm = params["time_mlp"]
        feats = timestep_features(t * hcfg.time_scale, hcfg.time_freq_dim).astype(x.dtype)
        mod = dense(tm["linear_2"], jax.nn.silu(dense(tm["linear_1"], feats)))
        for layer, kv in zip(params["layers"], kv_sel):
            x = dit_layer(layer, lm_cfg, x, positions, mask, kv, mod)
    else:
        for layer, kv in zip(params["layers"], kv_sel):
            x, _ = language.decoder_layer(layer, lm_cfg, x, positions, mask, kv_prefix=kv)
    return mlp2(params["action_decoder"], x[:, n_cond:]).astype(jnp.float32)


def _setup(params: Params, lm_cfg: language.LanguageConfig, kv: tuple[KV, ...], prefix_valid: jax.Array,
           proprio: jax.Array | None):
    check_kv(kv, lm_cfg.num_layers, "heads.flow")
    C = params["pos_embed"].shape[0]
    kv_sel = select_kv(kv, len(params["layers"]))
    cond = cond_tokens(params, proprio, params["pos_embed"].dtype)
    n_cond = 0 if cond is None else 1
    n_valid = jnp.sum(prefix_valid.astype(jnp.int32), axis=1)
    return C, kv_sel, cond, head_positions(n_valid, n_cond + C), kvshare_mask(prefix_valid, n_cond, C)


# ----------------------------------------------------------------------------- loss / sampling

def sample_time(key: jax.Array, hcfg: HeadConfig, batch: int) -> jax.Array:
    """t [B] with noise level 1 - t = noise_s * Beta(alpha, beta)."""
    if hcfg.beta_beta == 1.0:
        # Beta(a, 1) has CDF x^a: exact inverse-CDF sampling, no rejection loop to compile.
        u = jax.random.uniform(key, (batch,), jnp.float32)
        b = u ** (1.0 / hcfg.beta_alpha)
    else:
        b = jax.random.beta(key, hcfg.beta_alpha, hcfg.beta_beta, (batch,), jnp.float32)
    return 1.0 - hcfg.noise_s * b


def flow_loss(params: Params, hcfg: HeadConfig, lm_cfg: language.LanguageConfig, kv: tuple[KV, ...],
              prefix_valid: jax.Array, actions: jax.Array, key: jax.Array,
              proprio: jax.Array | None = None) -> tuple[jax.Array, dict]:
    """Rectified-flow MSE between the predicted and the target velocity (head params, backbone cache)."""
    C, kv_sel, cond, positions, mask = _setup(params, lm_cfg, kv, prefix_valid, proprio)
    if actions.shape[1] != C:
        raise ValueError(f"heads.flow.flow_loss: actions have {actions.shape[1]} steps, head predicts {C}")
    k_t, k_n = jax.random.split(key)
    B = actions.shape[0]
    a = actions.astype(jnp.float32)
    t = sample_time(k_t, hcfg, B)
    noise = jax.random.normal(k_n, a.shape, jnp.float32)
    x_t = t[:, None, None] * a + (1.0 - t[:, None, None]) * noise
    v = velocity(params, hcfg, lm_cfg, kv_sel, x_t, t, cond, positions, mask)
    mse = jnp.mean(jnp.square(v - (a - noise)))
    return mse, {"flow_mse": mse, "t_mean": jnp.mean(t)}


def sample(params: Params, hcfg: HeadConfig, lm_cfg: language.LanguageConfig, kv: tuple[KV, ...],
           prefix_valid: jax.Array, key: jax.Array, action_dim: int,
           proprio: jax.Array | None = None, noise: jax.Array | None = None) -> jax.Array:
    """`passes` Euler steps from noise (t = 0) to actions (t = 1): [B, C, A] fp32."""
    C, kv_sel, cond, positions, mask = _setup(params, lm_cfg, kv, prefix_valid, proprio)
    B = prefix_valid.shape[0]
    x = jax.random.normal(key, (B, C, action_dim), jnp.float32) if noise is None else noise
    dt = 1.0 / hcfg.passes

    def step(i, x):
        t = jnp.full((B,), i * dt, jnp.float32)
        return x + dt * velocity(params, hcfg, lm_cfg, kv_sel, x, t, cond, positions, mask)

    # A loop, not unrolled: one compiled body (compile time), same arithmetic.
    return jax.lax.fori_loop(0, hcfg.passes, step, x)


# ----------------------------------------------------------------------------- the head interface

def act(p: Params, cfg: PolicyLike, prefix: Prefix, obs: dict, key: jax.Array) -> tuple[jax.Array, dict]:
    kv = backbone_kv(p["language"], cfg.language, prefix)
    return sample(p["head"], cfg.head, cfg.language, kv, prefix.valid, key, cfg.action_dim,
                  head_proprio(cfg, obs)), {}


def loss(p: Params, cfg: PolicyLike, prefix: Prefix, batch: dict, key: jax.Array) -> tuple[jax.Array, dict]:
    kv = backbone_kv(p["language"], cfg.language, prefix)
    return flow_loss(p["head"], cfg.head, cfg.language, kv, prefix.valid, batch["actions"], key,
                     head_proprio(cfg, batch))
