"""Qwen2.5 decoder (HF `Qwen2Model` / `Qwen2ForCausalLM`) as pure JAX functions.

Params mirror the HF names under `model.`: {'embed_tokens': {'weight'}, 'layers': [layer, ...],
'norm': {'weight'}} plus an optional top-level 'lm_head': {'weight'} (HF [vocab, hidden] layout,
absent when the embeddings are tied). Linear kernels are stored [in, out] (HF weight transposed).

Axis legend used in the einsums below:
  B batch, T query tokens, S key tokens (prefix + own), H query heads, K kv heads,
  R query heads per kv head (H = K * R), D head dim, E hidden, V vocab.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from effvla_jax import nn, vector_pack
from effvla_jax.weights import (CheckpointError, check_unexpected, load_checkpoint, matched_prefix,
                                read_config, take)

ATTN_IMPLS = ("xla", "cudnn")

Params = dict[str, Any]
KV = tuple[jax.Array, jax.Array]


@dataclass(frozen=True)
class LanguageConfig:
    vocab_size: int
    hidden_size: int
    intermediate_size: int
    num_layers: int
    num_heads: int
    num_kv_heads: int
    head_dim: int
    rope_theta: float = 1e6
    rms_eps: float = 1e-6
    tie_embeddings: bool = True
    # "xla": einsum + fp32 softmax (any backend, the parity reference); "cudnn": fused GPU kernel.
    attn_impl: str = "xla"
    # Run the layer stack as one lax.scan (params stacked inside jit; stored layout stays a list).
    scan_layers: bool = False
    hidden_act: str = "silu"   # HF config name of the gated MLP's activation (effvla_jax.nn)

    def __post_init__(self) -> None:
        for name in ("vocab_size", "hidden_size", "intermediate_size", "num_layers", "num_heads",
                     "num_kv_heads", "head_dim"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v <= 0:
                raise ValueError(f"LanguageConfig.{name} must be a positive int, got {v!r}")
        if self.num_heads % self.num_kv_heads:
            raise ValueError(f"LanguageConfig: num_heads ({self.num_heads}) must be a multiple of "
                             f"num_kv_heads ({self.num_kv_heads})")
        if self.head_dim % 2:
            raise ValueError(f"LanguageConfig: head_dim must be even for RoPE, got {self.head_dim}")
        if self.rope_theta <= 0 or self.rms_eps <= 0:
            raise ValueError("LanguageConfig: rope_theta and rms_eps must be > 0")
        if self.attn_impl not in ATTN_IMPLS:
            raise ValueError(f"LanguageConfig.attn_impl must be one of {ATTN_IMPLS}, "
                             f"got {self.attn_impl!r}")
        nn.check_activation(self.hidden_act, "LanguageConfig.hidden_act")


# ----------------------------------------------------------------------------- init

def init_layer(key: jax.Array, cfg: LanguageConfig, dtype=jnp.float32) -> Params:
    """One decoder layer at random init (HF-style: normal(0.02) kernels, zero bias, unit norms)."""
    E, H, K, D, F = cfg.hidden_size, cfg.num_heads, cfg.num_kv_heads, cfg.head_dim, cfg.intermediate_size
    ks = jax.random.split(key, 7)
    return {
        "self_attn": {
            "q_proj": nn.dense_init(ks[0], E, H * D, dtype, bias=True, std=0.02),
            "k_proj": nn.dense_init(ks[1], E, K * D, dtype, bias=True, std=0.02),
            "v_proj": nn.dense_init(ks[2], E, K * D, dtype, bias=True, std=0.02),
            "o_proj": nn.dense_init(ks[3], H * D, E, dtype, bias=False, std=0.02),
        },
        "mlp": {
            "gate_proj": nn.dense_init(ks[4], E, F, dtype, bias=False, std=0.02),
            "up_proj": nn.dense_init(ks[5], E, F, dtype, bias=False, std=0.02),
            "down_proj": nn.dense_init(ks[6], F, E, dtype, bias=False, std=0.02),
        },
        "input_layernorm": {"weight": jnp.ones((E,), dtype)},
        "post_attention_layernorm": {"weight": jnp.ones((E,), dtype)},
    }


def init(key: jax.Array, cfg: LanguageConfig, dtype=jnp.float32) -> Params:
    """Random Qwen2 params; 'lm_head' only when the embeddings are not tied."""
    k_emb, k_layers, k_head = jax.random.split(key, 3)
    params: Params = {
        "embed_tokens": {"weight": (0.02 * jax.random.normal(
            k_emb, (cfg.vocab_size, cfg.hidden_size), jnp.float32)).astype(dtype)},
        "layers": [init_layer(k, cfg, dtype) for k in jax.random.split(k_layers, cfg.num_layers)],
        "norm": {"weight": jnp.ones((cfg.hidden_size,), dtype)},
    }
    if not cfg.tie_embeddings:
        params["lm_head"] = {"weight": (0.02 * jax.random.normal(
            k_head, (cfg.vocab_size, cfg.hidden_size), jnp.float32)).astype(dtype)}
    return params


# ----------------------------------------------------------------------------- building blocks

def embed(params: Params, cfg: LanguageConfig, ids: jax.Array) -> jax.Array:
    """Token ids [B, T] -> embeddings [B, T, hidden]."""
    ids = jnp.asarray(ids)
    if not jnp.issubdtype(ids.dtype, jnp.integer):
        raise TypeError(f"language.embed: ids must be integers, got {ids.dtype}")
    return jnp.take(params["embed_tokens"]["weight"], ids, axis=0)


def rope_cos_sin(positions: jax.Array, head_dim: int, theta: float) -> tuple[jax.Array, jax.Array]:
    """cos, sin [B, T, head_dim] (fp32) for integer positions [B, T]; rotate-half layout."""
    inv_freq = 1.0 / (theta ** (np.arange(0, head_dim, 2, dtype=np.int64).astype(np.float32) / head_dim))
    freqs = jnp.asarray(positions).astype(jnp.float32)[..., None] * jnp.asarray(inv_freq, jnp.float32)
    emb = jnp.concatenate([freqs, freqs], axis=-1)
    return jnp.cos(emb), jnp.sin(emb)


def _rotate_half(x: jax.Array) -> jax.Array:
    x1, x2 = jnp.split(x, 2, axis=-1)
    return jnp.concatenate([-x2, x1], axis=-1)


def apply_rope(x: jax.Array, cos: jax.Array, sin: jax.Array) -> jax.Array:
    """x [B, T, heads, D]; cos/sin [B, T, D] cast to x's dtype first, as HF does."""
    cos = cos.astype(x.dtype)[:, :, None, :]
    sin = sin.astype(x.dtype)[:, :, None, :]
    return x * cos + _rotate_half(x) * sin


def attention_mask(valid_q: jax.Array, valid_k: jax.Array, causal: bool, q_offset: int | jax.Array = 0
                   ) -> jax.Array:
    """[B, Tq, Tk] bool, True = query may attend to key.

    valid_q [B, Tq], valid_k [B, Tk] bool. With `causal`, query i (absolute index i + q_offset in
    the key sequence) sees keys j <= i + q_offset. Rows of invalid queries are all False; the
    attention core keeps them finite.
    """
    valid_q = jnp.asarray(valid_q, bool)
    valid_k = jnp.asarray(valid_k, bool)
    if valid_q.ndim != 2 or valid_k.ndim != 2 or valid_q.shape[0] != valid_k.shape[0]:
        raise ValueError(f"attention_mask: expected valid_q [B, Tq] and valid_k [B, Tk], got "
                         f"{valid_q.shape} and {valid_k.shape}")
    m = valid_q[:, :, None] & valid_k[:, None, :]
    if causal:
        tq, tk = valid_q.shape[1], valid_k.shape[1]
        qi = jnp.arange(tq)[:, None] + q_offset
        m = m & (jnp.arange(tk)[None, :] <= qi)[None]
    return m


def attention_core(q: jax.Array, k: jax.Array, v: jax.Array, mask: jax.Array, impl: str = "xla"
                   ) -> jax.Array:
    """Scaled dot-product attention with GQA.

    q [B, T, H, D], k/v [B, S, K, D], mask [B, T, S] bool -> [B, T, H, D] in q's dtype.
    Query head h reads kv head h // R (HF repeat_kv order, not tiling).
    """
    B, T, H, D = q.shape
    K = k.shape[2]
    if H % K:
        raise ValueError(f"attention_core: {H} query heads not a multiple of {K} kv heads")
    if mask.shape != (B, T, k.shape[1]):
        raise ValueError(f"attention_core: mask shape {mask.shape} != (B, T, S) = {(B, T, k.shape[1])}")
    if impl == "xla":
        R = H // K
        qg = q.reshape(B, T, K, R, D)
        s = jnp.einsum("btkrd,bskd->bkrts", qg, k, preferred_element_type=jnp.float32)
        s = s * (D ** -0.5)
        # Finite fill (not -inf) so fully masked rows (padding queries) stay NaN-free.
        s = jnp.where(mask[:, None, None], s, jnp.finfo(jnp.float32).min)
        p = jax.nn.softmax(s, axis=-1).astype(v.dtype)
        o = jnp.einsum("bkrts,bskd->btkrd", p, v, preferred_element_type=jnp.float32)
        return o.reshape(B, T, H, D).astype(q.dtype)
    if impl == "cudnn":
        if jax.default_backend() != "gpu":
            raise RuntimeError(f"attn_impl='cudnn' needs a GPU backend, running on "
                               f"{jax.default_backend()!r}: use attn_impl='xla'")
        if q.dtype not in (jnp.bfloat16, jnp.float16):
            raise TypeError(f"attn_impl='cudnn' needs bf16/fp16 activations, got {q.dtype}")
        o = jax.nn.dot_product_attention(q, k.astype(q.dtype), v.astype(q.dtype),
                                         mask=mask[:, None], implementation="cudnn")
        return o.astype(q.dtype)
    raise ValueError(f"attention_core: unknown impl {impl!r}, expected one of {ATTN_IMPLS}")


# ----------------------------------------------------------------------------- layers

def decoder_layer(layer: Params, cfg: LanguageConfig, x: jax.Array, positions: jax.Array,
                  mask: jax.Array, kv_prefix: KV | None = None) -> tuple[jax.Array, KV]:
    """One Qwen2 decoder layer.

    x [B, T, E]; positions [B, T] int (RoPE); mask [B, T, P+T] bool where P is the prefix length.
    kv_prefix (k, v) [B, P, K, D] already RoPE'd: attention reads concat(prefix, own) (KV-share).
    Returns (x_out [B, T, E], (k_own, v_own) [B, T, K, D] with k_own RoPE'd).
    """
    B, T, _ = x.shape
    H, K, D = cfg.num_heads, cfg.num_kv_heads, cfg.head_dim
    layer = vector_pack.unpack(layer)  # no-op unless policy.pack_vectors packed it
    a = layer["self_attn"]
    h = nn.rms_norm(x, layer["input_layernorm"]["weight"], cfg.rms_eps)
    if "qkv_proj" in a:  # fused (fuse_projections): one GEMM instead of three
        q, k, v = jnp.split(nn.dense(a["qkv_proj"], h), [H * D, (H + K) * D], axis=-1)
        q, k, v = q.reshape(B, T, H, D), k.reshape(B, T, K, D), v.reshape(B, T, K, D)
    else:
        q = nn.dense(a["q_proj"], h).reshape(B, T, H, D)
        k = nn.dense(a["k_proj"], h).reshape(B, T, K, D)
        v = nn.dense(a["v_proj"], h).reshape(B, T, K, D)
    cos, sin = rope_cos_sin(positions, D, cfg.rope_theta)
    q = apply_rope(q, cos, sin)
    k = apply_rope(k, cos, sin)
    if kv_prefix is not None:
        pk, pv = kv_prefix
        if pk.shape[0] != B or pk.shape[2:] != (K, D) or pv.shape != pk.shape:
            raise ValueError(f"decoder_layer: kv_prefix shapes {pk.shape}/{pv.shape} do not match "
                             f"[B={B}, P, K={K}, D={D}]")
        k_all = jnp.concatenate([pk.astype(k.dtype), k], axis=1)
        v_all = jnp.concatenate([pv.astype(v.dtype), v], axis=1)
    else:
        k_all, v_all = k, v
    o = attention_core(q, k_all, v_all, mask, cfg.attn_impl)
    x = x + nn.dense(a["o_proj"], o.reshape(B, T, H * D))
    m = layer["mlp"]
    h = nn.rms_norm(x, layer["post_attention_layernorm"]["weight"], cfg.rms_eps)
    if "gate_up_proj" in m:
        gate, up = jnp.split(nn.dense(m["gate_up_proj"], h), 2, axis=-1)
    else:
        gate, up = nn.dense(m["gate_proj"], h), nn.dense(m["up_proj"], h)
    x = x + nn.dense(m["down_proj"], nn.activation(cfg.hidden_act)(gate) * up)
    return x, (k, v)


def _check_inputs(cfg: LanguageConfig, embeds: jax.Array, positions: jax.Array, mask: jax.Array,
                  prefix_len: int) -> None:
    if embeds.ndim != 3 or embeds.shape[-1] != cfg.hidden_size:
        raise ValueError(f"language.forward: embeds must be [B, T, {cfg.hidden_size}], got {embeds.shape}")
    B, T, _ = embeds.shape
    if positions.shape != (B, T):
        raise ValueError(f"language.forward: positions must be [B, T] = {(B, T)}, got {positions.shape}")
    if mask.shape != (B, T, prefix_len + T):
        raise ValueError(f"language.forward: mask must be [B, T, P+T] = {(B, T, prefix_len + T)}, "
                         f"got {mask.shape}")


def forward_all(params: Params, cfg: LanguageConfig, embeds: jax.Array, positions: jax.Array,
                mask: jax.Array, cache: tuple[KV, ...] | None = None
                ) -> tuple[jax.Array, tuple[KV, ...], tuple[jax.Array, ...]]:
    """As `forward`, plus the per-layer outputs (before the final norm), one per layer."""
    positions = jnp.asarray(positions)
    mask = jnp.asarray(mask, bool)
    layers = params["layers"]
    # From stack_layers: one array per weight kind (few arguments per call); scanned with scan_layers,
    # else unrolled over static slices.
    pre_stacked = isinstance(layers, dict)
    n = jax.tree.leaves(layers)[0].shape[0] if pre_stacked else len(layers)
    if n != cfg.num_layers:
        raise ValueError(f"language.forward: params have {n} layers, config says {cfg.num_layers}")
    if cache is not None and len(cache) != n:
        raise ValueError(f"language.forward: cache has {len(cache)} layers, model has {n}")
    _check_inputs(cfg, embeds, positions, mask, 0 if cache is None else cache[0][0].shape[1])
    x = embeds
    if cfg.scan_layers:
        stacked = layers if pre_stacked else jax.tree.map(lambda *xs: jnp.stack(xs), *layers)
        xs = (stacked, None if cache is None else jax.tree.map(lambda *c: jnp.stack(c), *cache))

        def body(x, inp):
            layer, kv = inp
            x, kv_own = decoder_layer(layer, cfg, x, positions, mask, kv)
            return x, (kv_own, x)

        x, ((ks, vs), outs) = jax.lax.scan(body, x, xs)
        kvs = tuple((ks[i], vs[i]) for i in range(n))
        layer_outs = tuple(outs[i] for i in range(n))
    else:
        kv_list, out_list = [], []
        for i in range(n):
            layer = jax.tree.map(lambda w: w[i], layers) if pre_stacked else layers[i]
            x, kv = decoder_layer(layer, cfg, x, positions, mask, None if cache is None else cache[i])
            kv_list.append(kv)
            out_list.append(x)
        kvs, layer_outs = tuple(kv_list), tuple(out_list)
    hidden = nn.rms_norm(x, params["norm"]["weight"], cfg.rms_eps)
    return hidden, kvs, layer_outs


def forward(params: Params, cfg: LanguageConfig, embeds: jax.Array, positions: jax.Array,
            mask: jax.Array, cache: tuple[KV, ...] | None = None) -> tuple[jax.Array, tuple[KV, ...]]:
    """Run the decoder stack.

    embeds [B, T, E]; positions [B, T] int; mask [B, T, P+T] bool (P = cached prefix length, 0 if
    cache is None); cache: per-layer (k, v) [B, P, K, D] from an earlier call.
    Returns (hidden after the final norm [B, T, E], per-layer (k, v) of these T tokens). To
    continue later, concatenate old and new caches along axis 1 (`extend_cache`).
    """
    hidden, kvs, _ = forward_all(params, cfg, embeds, positions, mask, cache)
    return hidden, kvs


def stack_layers(params: Params) -> Params:
    """Copy of params with 'layers' stacked into one dict of [num_layers, ...] arrays: a call then
    hands over one array per weight kind instead of one per layer, and a scan needs no per-call stack."""
    layers = params["layers"]
    if isinstance(layers, dict):
        return params
    return {**params, "layers": jax.tree.map(lambda *xs: jnp.stack(xs), *layers)}


def concat_linears(ps: list[Params]) -> Params:
    """Linear layers on the same input as one (kernels and biases concatenated along the output axis)."""
    out = {"kernel": jnp.concatenate([p["kernel"] for p in ps], axis=-1)}
    if any("bias" in p for p in ps):
        out["bias"] = jnp.concatenate([p["bias"] if "bias" in p else jnp.zeros(
            p["kernel"].shape[:-2] + p["kernel"].shape[-1:], p["kernel"].dtype) for p in ps], -1)
    return out


def fuse_layer(layer: Params) -> Params:
    """One layer with q/k/v and gate/up concatenated along the output axis (same math, fewer and
    wider GEMMs: at batch 1 the k/v projections alone are too narrow to fill the GPU)."""
    a, m = layer["self_attn"], layer["mlp"]
    if "qkv_proj" in a:
        return layer
    attn = {"qkv_proj": concat_linears([a["q_proj"], a["k_proj"], a["v_proj"]]), "o_proj": a["o_proj"]}
    mlp = {"gate_up_proj": concat_linears([m["gate_proj"], m["up_proj"]]), "down_proj": m["down_proj"]}
    return {**layer, "self_attn": attn, "mlp": mlp}


def fuse_projections(params: Params) -> Params:
    """Copy of LM params with every layer fused (`fuse_layer`); for inference, the checkpoint layout
    stays unfused. Works on a list of layers or a stacked dict (stack_layers)."""
    layers = params["layers"]
    fused = fuse_layer(layers) if isinstance(layers, dict) else [fuse_layer(layer) for layer in layers]
    return {**params, "layers": fused}


def extend_cache(cache: tuple[KV, ...] | None, new: tuple[KV, ...]) -> tuple[KV, ...]:
    """Concatenate per-layer caches along the token axis."""
    if cache is None:
        return new
    return tuple((jnp.concatenate([k0, k1], 1), jnp.concatenate([v0, v1], 1))
                 for (k0, v0), (k1, v1) in zip(cache, new, strict=True))


def logits(params: Params, cfg: LanguageConfig, hidden: jax.Array) -> jax.Array:
    """hidden [B, T, E] -> fp32 logits [B, T, V]; tied embeddings unless params carry 'lm_head'."""
    if cfg.tie_embeddings:
        w = params["embed_tokens"]["weight"]
    else:
        if "lm_head" not in params:
            raise KeyError("language.logits: tie_embeddings=False but params have no 'lm_head'")
        w = params["lm_head"]["weight"]
    return jnp.einsum("bte,ve->btv", hidden, w, preferred_element_type=jnp.float32)


# ----------------------------------------------------------------------------- HF loading

def config_from_hf(config: dict) -> LanguageConfig:
    """LanguageConfig from a Qwen2 config.json dict (a VLM's `text_config` is used if present)."""
    c = config.get("text_config", config)
    if c.get("use_sliding_window", False):
        raise ValueError("language.config_from_hf: sliding-window attention is not supported")
    rope_theta = c.get("rope_theta", (c.get("rope_parameters") or {}).get("rope_theta", 1e6))
    rope_scaling = c.get("rope_scaling") or {}
    if rope_scaling and rope_scaling.get("rope_type", rope_scaling.get("type", "default")) != "default":
        raise ValueError(f"language.config_from_hf: rope scaling {rope_scaling} is not supported")
    try:
        heads = int(c["num_attention_heads"])
        return LanguageConfig(
            vocab_size=int(c["vocab_size"]),
            hidden_size=int(c["hidden_size"]),
            intermediate_size=int(c["intermediate_size"]),
            num_layers=int(c["num_hidden_layers"]),
            num_heads=heads,
            num_kv_heads=int(c.get("num_key_value_heads", heads)),
            head_dim=int(c.get("head_dim") or c["hidden_size"] // heads),
            rope_theta=float(rope_theta),
            rms_eps=float(c.get("rms_norm_eps", 1e-6)),
            tie_embeddings=bool(c.get("tie_word_embeddings", config.get("tie_word_embeddings", True))),
            hidden_act=str(c.get("hidden_act", "silu")),
        )
    except KeyError as e:
        raise ValueError(f"language.config_from_hf: config lacks {e.args[0]!r}") from None


_PREFIXES = ("model.", "", "model.language_model.", "language_model.model.", "language_model.")
# The LM inside a VLM checkpoint (prefix -> the part that is the LM's): the rest of the file is the
# VLM's other parts, not ours to check.
_VLM_SCOPES = {"model.language_model.": "model.language_model.", "language_model.model.": "language_model.",
               "language_model.": "language_model."}
# Known to be skipped: RoPE frequency buffers that older transformers saved (we recompute them).
_SKIPPED = ("*rotary_emb.inv_freq",)
_HEADS = ("lm_head.weight", "language_model.lm_head.weight")


def params_from_hf(flat: dict[str, np.ndarray], cfg: LanguageConfig, *, strict: bool = True) -> Params:
    """Param tree from a flat HF state dict (numpy); CheckpointError names any missing/bad key, and
    (with `strict`) any tensor of the LM the config does not use, e.g. layers beyond num_layers;
    `strict=False` warns instead. A tied config skips a stored lm_head, as HF ties it."""

    E, H, K, D, F, V = (cfg.hidden_size, cfg.num_heads, cfg.num_kv_heads, cfg.head_dim,
                        cfg.intermediate_size, cfg.vocab_size)
    used: set[str] = set()

    def t(key: str, shape: tuple[int, ...], transpose: bool = False) -> np.ndarray:
        return take(flat, key, shape, transpose=transpose, prefixes=_PREFIXES, used=used)

    def lin(name: str, n_in: int, n_out: int, bias: bool) -> Params:
        p = {"kernel": t(f"{name}.weight", (n_in, n_out), transpose=True)}
        if bias:
            p["bias"] = t(f"{name}.bias", (n_out,))
        return p

    layers = []
    for i in range(cfg.num_layers):
        pre = f"layers.{i}."
        layers.append({
            "self_attn": {
                "q_proj": lin(pre + "self_attn.q_proj", E, H * D, True),
                "k_proj": lin(pre + "self_attn.k_proj", E, K * D, True),
                "v_proj": lin(pre + "self_attn.v_proj", E, K * D, True),
                "o_proj": lin(pre + "self_attn.o_proj", H * D, E, False),
            },
            "mlp": {
                "gate_proj": lin(pre + "mlp.gate_proj", E, F, False),
                "up_proj": lin(pre + "mlp.up_proj", E, F, False),
                "down_proj": lin(pre + "mlp.down_proj", F, E, False),
            },
            "input_layernorm": {"weight": t(pre + "input_layernorm.weight", (E,))},
            "post_attention_layernorm": {"weight": t(pre + "post_attention_layernorm.weight", (E,))},
        })
    params: Params = {
        "embed_tokens": {"weight": t("embed_tokens.weight", (V, E))},
        "layers": layers,
        "norm": {"weight": t("norm.weight", (E,))},
    }
    if not cfg.tie_embeddings:
        try:
            params["lm_head"] = {"weight": take(flat, "lm_head.weight", (V, E),
                                                prefixes=("", "language_model."), used=used)}
        except CheckpointError as e:
            raise CheckpointError(f"tie_word_embeddings is false but the untied head failed: {e}") from None
    prefix = matched_prefix(flat, "embed_tokens.weight", _PREFIXES) or ""
    skip = _SKIPPED + (_HEADS if cfg.tie_embeddings else ())
    check_unexpected(flat, used, scope=_VLM_SCOPES.get(prefix, ""), skip=skip, strict=strict,
                     what="language checkpoint")
    return params


def load_hf(path: str, *, strict: bool = True) -> tuple[LanguageConfig, Params]:
    """Config + params from an HF Qwen2 checkpoint directory (`strict`: see params_from_hf)."""

    cfg = config_from_hf(read_config(path))
    return cfg, params_from_hf(load_checkpoint(path), cfg, strict=strict)
