"""Pieces shared by the action heads: the head config, the head interface (`Head`, `Prefix`, the backbone KV
pass), the small MLPs, time features, masks (dense layers and norms are effvla_jax.nn's).

Every head module (mlp, kvshare, flow, fast) exposes the same `Head` interface, so the policy picks one
from a table instead of branching on the kind:
  init(key, cfg, dtype) -> head params;
  act(p, cfg, prefix, obs, key) -> (chunk [B, C, A] fp32, aux);
  loss(p, cfg, prefix, batch, key) -> (scalar fp32, metrics without 'loss', which the policy adds);
  PROPRIO_IN_PREFIX: whether the proprio token joins the LM prefix (OFT, FAST) or the head's tokens.
`cfg` is the whole PolicyConfig (typed as `PolicyLike`: heads never import the policy), `p` the whole
param tree already cast to the compute dtype: OFT and FAST run the LM themselves, the KV-share and flow
heads read its per-layer cache (`backbone_kv`).

Param layout follows the authors' torch heads (starVLA `EffVLA_VLMInitHead` / `Pi0_KVShareHead`):
`state_encoder` and `action_decoder` are two-layer ReLU MLPs {'layer1', 'layer2'} of
{'kernel' [in, out], 'bias'}; kernels are stored [in, out] as everywhere in effvla_jax.

Axis legend: B batch, T head tokens, C chunk steps, A action dim, E hidden, F frequency features.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol

import jax
import jax.numpy as jnp

from effvla_jax import language
from effvla_jax.nn import dense, dense_init

Params = dict[str, Any]

HEAD_KINDS = ("mlp", "kvshare", "flow", "fast")
BLOCKS = ("plain", "dit")


@dataclass(frozen=True)
class HeadConfig:
    """Action-head hyper-parameters; which fields matter depends on `kind`.

    kind: 'mlp' (OFT MLP-ResNet), 'kvshare' (OFT-TF / EffVLA), 'flow' (pi0), 'fast' (no head params
    beyond the proprio encoder: the LM itself decodes).
    """

    kind: str
    depth: int = 0                 # transformer blocks (kvshare, flow)
    passes: int = 1                # kvshare: stack repeats (r4 = 4); flow: Euler steps
    vlm_init: bool = False         # head layers start as a copy of the last `depth` LM layers
    block: str = "plain"           # 'plain' = Qwen2 decoder layer, 'dit' = adaLN-zero DiT block
    mlp_hidden: int = 0            # OFT MLP-ResNet width
    mlp_blocks: int = 0            # OFT MLP-ResNet residual blocks
    decoder_hidden: int = 1024     # state encoder / action decoder hidden width (authors' default)
    dit_mlp_ratio: int = 4         # DiT feed-forward width = ratio * hidden (GELU MLP)
    time_freq_dim: int = 256       # sinusoidal features of the flow time fed to the DiT time MLP
    time_scale: float = 1000.0     # t in [0, 1] is scaled to "timestep buckets" before sin/cos
    beta_alpha: float = 1.5        # flow: noise level ~ noise_s * Beta(alpha, beta)
    beta_beta: float = 1.0
    noise_s: float = 0.999
    # Attention kernel of the head's own layers (and of FAST's one-token decode steps):
    # None = the LM's `attn_impl`; e.g. 'xla' keeps cuDNN for the long prefix only.
    attn_impl: str | None = None

    def __post_init__(self) -> None:
        if self.attn_impl is not None and self.attn_impl not in ("xla", "cudnn"):
            raise ValueError(f"HeadConfig.attn_impl must be None, 'xla' or 'cudnn', got {self.attn_impl!r}")
        if self.kind not in HEAD_KINDS:
            raise ValueError(f"HeadConfig.kind must be one of {HEAD_KINDS}, got {self.kind!r}")
        if self.block not in BLOCKS:
            raise ValueError(f"HeadConfig.block must be one of {BLOCKS}, got {self.block!r}")
        if self.kind in ("kvshare", "flow") and self.depth < 1:
            raise ValueError(f"HeadConfig: a {self.kind} head needs depth >= 1, got {self.depth}")
        if self.kind == "mlp" and (self.mlp_hidden < 1 or self.mlp_blocks < 0):
            raise ValueError(f"HeadConfig: an mlp head needs mlp_hidden >= 1 and mlp_blocks >= 0, "
                             f"got {self.mlp_hidden}, {self.mlp_blocks}")
        if self.passes < 1:
            raise ValueError(f"HeadConfig.passes must be >= 1, got {self.passes}")
        if self.block == "dit" and self.vlm_init:
            raise ValueError("HeadConfig: DiT blocks have adaLN parameters a copied LM layer cannot "
                             "fill; vlm_init needs block='plain'")
        if self.kind == "kvshare" and self.block != "plain":
            raise ValueError("HeadConfig: kvshare heads use plain Qwen2 blocks")
        if not (0.0 < self.noise_s <= 1.0) or self.beta_alpha <= 0 or self.beta_beta <= 0:
            raise ValueError("HeadConfig: need 0 < noise_s <= 1 and positive Beta parameters")


# ----------------------------------------------------------------------------- the head interface

class PolicyLike(Protocol):
    """The PolicyConfig fields the heads read (the policy's config satisfies it structurally)."""

    @property
    def head(self) -> HeadConfig: ...
    @property
    def language(self) -> Any: ...          # language.LanguageConfig
    @property
    def chunk(self) -> int: ...
    @property
    def action_dim(self) -> int: ...
    @property
    def proprio_dim(self) -> int: ...
    @property
    def fast(self) -> Any: ...              # fast_tokenizer.FastConfig or None
    @property
    def fast_tokenizer(self) -> Any: ...    # heads.fast.FrozenTokenizer or None

    def fast_ids(self) -> tuple[int, int, int]: ...


class Prefix(NamedTuple):
    """The LM prefix (policy.build_prefix): a tuple, so it still unpacks as (embeds, positions, valid)."""

    embeds: jax.Array       # [B, P, E] compute dtype
    positions: jax.Array    # [B, P] int32, counting valid tokens only
    valid: jax.Array        # [B, P] bool


class Head(Protocol):
    """What each head module provides (modules satisfy a Protocol structurally)."""

    PROPRIO_IN_PREFIX: bool

    def init(self, key: jax.Array, cfg: PolicyLike, dtype: Any) -> Params: ...

    def act(self, p: Params, cfg: PolicyLike, prefix: Prefix, obs: dict, key: jax.Array
            ) -> tuple[jax.Array, dict]: ...

    def loss(self, p: Params, cfg: PolicyLike, prefix: Prefix, batch: dict, key: jax.Array
             ) -> tuple[jax.Array, dict]: ...


def backbone_kv(lm_params: Params, lm_cfg: Any, prefix: Prefix) -> tuple:
    """Per-layer (k, v) [B, P, K, D] of the LM over the prefix (causal, padding masked)."""
    mask = language.attention_mask(prefix.valid, prefix.valid, causal=True)
    _, kv = language.forward(lm_params, lm_cfg, prefix.embeds, prefix.positions, mask)
    return kv


def head_proprio(cfg: PolicyLike, obs: dict) -> jax.Array | None:
    """The proprio input of a head that embeds it itself (KV-share, flow); None without proprio."""
    return obs["proprio"] if cfg.proprio_dim else None


def l1_loss(pred: jax.Array, actions: jax.Array) -> jax.Array:
    if pred.shape != actions.shape:
        raise ValueError(f"l1_loss: prediction {pred.shape} vs target {actions.shape}")
    return jnp.mean(jnp.abs(pred.astype(jnp.float32) - actions.astype(jnp.float32)))


# ----------------------------------------------------------------------------- small MLPs

def mlp2_init(key: jax.Array, n_in: int, n_hidden: int, n_out: int, dtype) -> Params:
    k1, k2 = jax.random.split(key)
    return {"layer1": dense_init(k1, n_in, n_hidden, dtype), "layer2": dense_init(k2, n_hidden, n_out, dtype)}


def mlp2(p: Params, x: jax.Array) -> jax.Array:
    """Linear -> ReLU -> Linear (the authors' state encoder / action decoder)."""
    return dense(p["layer2"], jax.nn.relu(dense(p["layer1"], x)))


# ----------------------------------------------------------------------------- time features

def timestep_features(t: jax.Array, dim: int, max_period: float = 10000.0) -> jax.Array:
    """Sinusoidal features [B, dim] of (already scaled) times t [B]; cos half then sin half."""
    half = dim // 2
    freqs = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)
    args = t.astype(jnp.float32)[:, None] * freqs[None]
    emb = jnp.concatenate([jnp.cos(args), jnp.sin(args)], axis=-1)
    if dim % 2:
        emb = jnp.concatenate([emb, jnp.zeros_like(emb[:, :1])], axis=-1)
    return emb


# ----------------------------------------------------------------------------- masks / positions

def head_self_mask(n_prefix_tokens: int, n_action: int, batch: int) -> jax.Array:
    """[B, T, T] visibility among head tokens (authors' rule).

    The leading conditioning tokens (proprio) are causal among themselves and cannot see the action
    tokens; action tokens see every head token (bidirectional, parallel decoding).
    """
    T = n_prefix_tokens + n_action
    qi = jnp.arange(T)[:, None]
    kj = jnp.arange(T)[None, :]
    cond_rows = (kj <= qi) & (kj < n_prefix_tokens)
    m = jnp.where(qi < n_prefix_tokens, cond_rows, True)
    return jnp.broadcast_to(m[None], (batch, T, T))


def kvshare_mask(prefix_valid: jax.Array, n_cond: int, n_action: int) -> jax.Array:
    """[B, T, P + T] mask for head tokens reading the backbone cache: valid prefix keys + own rule."""
    B, P = prefix_valid.shape
    T = n_cond + n_action
    pre = jnp.broadcast_to(prefix_valid[:, None, :].astype(bool), (B, T, P))
    return jnp.concatenate([pre, head_self_mask(n_cond, n_action, B)], axis=-1)


def head_positions(n_valid: jax.Array, n_tokens: int) -> jax.Array:
    """Position ids [B, T] continuing right after each example's valid prefix."""
    return n_valid.astype(jnp.int32)[:, None] + jnp.arange(n_tokens, dtype=jnp.int32)[None, :]


def check_kv(kv: tuple, lm_layers: int, where: str) -> None:
    if len(kv) != lm_layers:
        raise ValueError(f"{where}: backbone cache has {len(kv)} layers, the language config says "
                         f"{lm_layers}")


def head_lm_cfg(hcfg: HeadConfig, lm_cfg: Any) -> Any:
    """The LanguageConfig the head's layers run with (its own attention kernel if set)."""
    if hcfg.attn_impl is None or hcfg.attn_impl == lm_cfg.attn_impl:
        return lm_cfg
    return dataclasses.replace(lm_cfg, attn_impl=hcfg.attn_impl, scan_layers=False)
