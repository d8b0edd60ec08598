"""SigLIP (fixed resolution, HF `SiglipVisionModel`) and SigLIP2 naflex (`Siglip2VisionModel`).

Params mirror HF's names below `vision_model.`:
  embeddings.patch_embedding {'kernel' [P*P*C, E], 'bias'}   (Conv2d or Linear; rows in patchify order)
  embeddings.position_embedding {'weight' [num_patches, E]}
  encoder.layers[i].{layer_norm1, self_attn.{q,k,v,out}_proj, layer_norm2, mlp.{fc1, fc2}}
  post_layernorm {'weight', 'bias'}
  head {'probe' [1, 1, E], 'attention': {'in_proj_kernel' [E, 3E], 'in_proj_bias', 'out_proj'},
        'layernorm', 'mlp'}                                  (MAP: multihead attention pooling)
Linear kernels are [in, out] (HF weight transposed). Both variants share one encoder.

Axis legend: B batch, N patches (tokens), E hidden, H heads, D head dim, C channels, P patch size,
  h/w patch-grid rows/cols of one image, g/j source position-grid rows/cols.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from effvla_jax import nn, vector_pack
from effvla_jax.language import ATTN_IMPLS, attention_core, concat_linears
from effvla_jax.weights import check_unexpected, load_checkpoint, matched_prefix, read_config, take

Params = dict[str, Any]


@dataclass(frozen=True)
class VisionConfig:
    hidden_size: int
    intermediate_size: int
    num_layers: int
    num_heads: int
    patch_size: int = 16
    image_size: int = 256
    num_channels: int = 3
    layer_norm_eps: float = 1e-6
    naflex: bool = False        # True: Siglip2 (Linear patch embed, resized position grid)
    num_patches: int = 256      # naflex: size of the learned position table (a square grid)
    use_head: bool = True
    attn_impl: str = "xla"
    hidden_act: str = "gelu_pytorch_tanh"   # HF config name of the MLP activation (effvla_jax.nn)

    def __post_init__(self) -> None:
        for name in ("hidden_size", "intermediate_size", "num_layers", "num_heads", "patch_size",
                     "image_size", "num_channels", "num_patches"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v <= 0:
                raise ValueError(f"VisionConfig.{name} must be a positive int, got {v!r}")
        if self.hidden_size % self.num_heads:
            raise ValueError(f"VisionConfig: hidden_size ({self.hidden_size}) must be divisible by "
                             f"num_heads ({self.num_heads})")
        if self.naflex:
            if math.isqrt(self.num_patches) ** 2 != self.num_patches:
                raise ValueError(f"VisionConfig: naflex num_patches must be a square, got {self.num_patches}")
        elif self.image_size < self.patch_size:
            # A remainder is fine (cropped, as HF's stride-P conv drops it); no whole patch is not.
            raise ValueError(f"VisionConfig: image_size ({self.image_size}) is smaller than "
                             f"patch_size ({self.patch_size})")
        nn.check_activation(self.hidden_act, "VisionConfig.hidden_act")
        if self.attn_impl not in ATTN_IMPLS:
            raise ValueError(f"VisionConfig.attn_impl must be one of {ATTN_IMPLS}, got {self.attn_impl!r}")

    @property
    def grid_size(self) -> int:
        """Patches per side at fixed resolution: floor(image/patch), the leftover pixels dropped."""
        return self.image_size // self.patch_size

    @property
    def position_table_size(self) -> int:
        """Rows of the learned position table: num_patches (naflex) or grid_size^2."""
        if self.naflex:
            return self.num_patches
        return self.grid_size ** 2

    @property
    def patch_dim(self) -> int:
        return self.patch_size * self.patch_size * self.num_channels


# ----------------------------------------------------------------------------- init

def _ln(n: int, dtype) -> Params:
    return {"weight": jnp.ones((n,), dtype), "bias": jnp.zeros((n,), dtype)}


def _init_layer(key: jax.Array, cfg: VisionConfig, dtype) -> Params:
    E, F = cfg.hidden_size, cfg.intermediate_size
    ks = jax.random.split(key, 6)
    return {
        "layer_norm1": _ln(E, dtype),
        "self_attn": {n: nn.dense_init(k, E, E, dtype, std=0.02) for n, k in
                      zip(("q_proj", "k_proj", "v_proj", "out_proj"), ks[:4])},
        "layer_norm2": _ln(E, dtype),
        "mlp": {"fc1": nn.dense_init(ks[4], E, F, dtype, std=0.02), "fc2": nn.dense_init(ks[5], F, E, dtype, std=0.02)},
    }


def init(key: jax.Array, cfg: VisionConfig, dtype=jnp.float32) -> Params:
    """Random params in the HF layout (see module docstring)."""
    E = cfg.hidden_size
    k_patch, k_pos, k_layers, k_head = jax.random.split(key, 4)
    params: Params = {
        "embeddings": {
            "patch_embedding": nn.dense_init(k_patch, cfg.patch_dim, E, dtype, std=0.02),
            "position_embedding": {"weight": (0.02 * jax.random.normal(
                k_pos, (cfg.position_table_size, E), jnp.float32)).astype(dtype)},
        },
        "encoder": {"layers": [_init_layer(k, cfg, dtype)
                               for k in jax.random.split(k_layers, cfg.num_layers)]},
        "post_layernorm": _ln(E, dtype),
    }
    if cfg.use_head:
        kh = jax.random.split(k_head, 5)
        params["head"] = {
            "probe": (0.02 * jax.random.normal(kh[0], (1, 1, E), jnp.float32)).astype(dtype),
            "attention": {
                "in_proj_kernel": (0.02 * jax.random.normal(kh[1], (E, 3 * E), jnp.float32)).astype(dtype),
                "in_proj_bias": jnp.zeros((3 * E,), dtype),
                "out_proj": nn.dense_init(kh[2], E, E, dtype, std=0.02),
            },
            "layernorm": _ln(E, dtype),
            "mlp": {"fc1": nn.dense_init(kh[3], E, cfg.intermediate_size, dtype, std=0.02),
                    "fc2": nn.dense_init(kh[4], cfg.intermediate_size, E, dtype, std=0.02)},
        }
    return params


# ----------------------------------------------------------------------------- blocks

def _mlp(p: Params, cfg: VisionConfig, x: jax.Array) -> jax.Array:
    return nn.dense(p["fc2"], nn.activation(cfg.hidden_act)(nn.dense(p["fc1"], x)))


def _encoder_layer(layer: Params, cfg: VisionConfig, x: jax.Array, mask: jax.Array) -> jax.Array:
    B, N, E = x.shape
    H = cfg.num_heads
    D = E // H
    layer = vector_pack.unpack(layer)  # no-op unless policy.pack_vectors packed it
    a = layer["self_attn"]
    h = nn.layer_norm(layer["layer_norm1"], x, cfg.layer_norm_eps)
    if "qkv_proj" in a:  # fused (fuse_projections)
        q, k, v = (t.reshape(B, N, H, D) for t in jnp.split(nn.dense(a["qkv_proj"], h), 3, axis=-1))
    else:
        q = nn.dense(a["q_proj"], h).reshape(B, N, H, D)
        k = nn.dense(a["k_proj"], h).reshape(B, N, H, D)
        v = nn.dense(a["v_proj"], h).reshape(B, N, H, D)
    o = attention_core(q, k, v, mask, cfg.attn_impl).reshape(B, N, E)
    x = x + nn.dense(a["out_proj"], o)
    h = nn.layer_norm(layer["layer_norm2"], x, cfg.layer_norm_eps)
    return x + _mlp(layer["mlp"], cfg, h)


def _map_head(p: Params, cfg: VisionConfig, x: jax.Array, key_valid: jax.Array) -> jax.Array:
    """Multihead attention pooling: one learned probe attends over the tokens -> [B, E]."""
    B, N, E = x.shape
    H = cfg.num_heads
    D = E // H
    a = p["attention"]
    wq, wk, wv = jnp.split(a["in_proj_kernel"], 3, axis=1)
    bq, bk, bv = jnp.split(a["in_proj_bias"], 3)
    probe = jnp.broadcast_to(p["probe"].astype(x.dtype), (B, 1, E))
    q = (probe @ wq + bq).reshape(B, 1, H, D)
    k = (x @ wk + bk).reshape(B, N, H, D)
    v = (x @ wv + bv).reshape(B, N, H, D)
    o = attention_core(q, k, v, key_valid[:, None, :], cfg.attn_impl).reshape(B, 1, E)
    h = nn.dense(a["out_proj"], o)
    h = h + _mlp(p["mlp"], cfg, nn.layer_norm(p["layernorm"], h, cfg.layer_norm_eps))
    return h[:, 0]


def _encode(params: Params, cfg: VisionConfig, x: jax.Array, key_valid: jax.Array
            ) -> tuple[jax.Array, jax.Array | None]:
    # Padding masks keys only (as HF's _prepare_4d_attention_mask): padded queries still compute.
    mask = jnp.broadcast_to(key_valid[:, None, :], (x.shape[0], x.shape[1], x.shape[1]))
    layers = params["encoder"]["layers"]
    stacked = isinstance(layers, dict)  # stack_layers: unrolled over static slices
    n = jax.tree.leaves(layers)[0].shape[0] if stacked else len(layers)
    if n != cfg.num_layers:
        raise ValueError(f"vision: params have {n} layers, config says {cfg.num_layers}")
    for i in range(n):
        x = _encoder_layer(jax.tree.map(lambda w: w[i], layers) if stacked else layers[i], cfg, x, mask)
    x = nn.layer_norm(params["post_layernorm"], x, cfg.layer_norm_eps)
    pooled = _map_head(params["head"], cfg, x, key_valid) if cfg.use_head else None
    return x, pooled


def stack_layers(params: Params) -> Params:
    """Copy of params with the encoder layers stacked into one dict of [num_layers, ...] arrays (one
    argument per weight kind instead of per layer: less per-call dispatch work)."""
    layers = params["encoder"]["layers"]
    if isinstance(layers, dict):
        return params
    return {**params, "encoder": {**params["encoder"], "layers": jax.tree.map(lambda *xs: jnp.stack(xs), *layers)}}


def fuse_projections(params: Params) -> Params:
    """Copy of vision params with each layer's q/k/v projections concatenated into one 'qkv_proj'
    (same math, one GEMM); for inference, the checkpoint layout stays unfused."""
    def fuse(layer: Params) -> Params:
        a = layer["self_attn"]
        if "qkv_proj" in a:
            return layer
        qkv = concat_linears([a["q_proj"], a["k_proj"], a["v_proj"]])
        return {**layer, "self_attn": {"qkv_proj": qkv, "out_proj": a["out_proj"]}}

    enc = params["encoder"]
    if isinstance(enc["layers"], dict):
        raise ValueError("vision.fuse_projections: fuse before stack_layers")
    return {**params, "encoder": {**enc, "layers": [fuse(layer) for layer in enc["layers"]]}}


# ----------------------------------------------------------------------------- fixed resolution

def patchify(images: jax.Array, patch_size: int) -> jax.Array:
    """[B, H, W, C] -> [B, (H/P)*(W/P), P*P*C]; patches row-major, each flattened (py, px, c)
    exactly as Siglip2's image processor does."""
    if images.ndim != 4:
        raise ValueError(f"patchify: expected [B, H, W, C], got shape {images.shape}")
    B, Hh, Ww, C = images.shape
    P = patch_size
    if Hh % P or Ww % P:
        raise ValueError(f"patchify: image {Hh}x{Ww} is not a multiple of patch size {P}")
    x = images.reshape(B, Hh // P, P, Ww // P, P, C).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(B, (Hh // P) * (Ww // P), P * P * C)


def crop_to_patches(images: jax.Array, patch_size: int) -> jax.Array:
    """[B, H, W, C] -> [B, floor(H/P)*P, floor(W/P)*P, C]: the right and bottom pixels that fill
    no whole patch dropped, as HF's Conv2d(stride=kernel=P, no padding) ignores them."""
    P = patch_size
    return images[:, :images.shape[1] // P * P, :images.shape[2] // P * P]


def apply(params: Params, cfg: VisionConfig, pixel_values: jax.Array
          ) -> tuple[jax.Array, jax.Array | None]:
    """Fixed-resolution SigLIP: pixel_values [B, S, S, C] in [-1, 1] ->
    (last_hidden [B, N, E] after post_layernorm, pooled [B, E] or None), N = (S // P)^2; an image
    size that is not a multiple of the patch size loses its last S % P rows and columns."""
    if cfg.naflex:
        raise ValueError("vision.apply: config is naflex; use apply_naflex (or patchify first)")
    S, C = cfg.image_size, cfg.num_channels
    if pixel_values.ndim != 4 or pixel_values.shape[1:] != (S, S, C):
        raise ValueError(f"vision.apply: expected pixel_values [B, {S}, {S}, {C}], got {pixel_values.shape}")
    if not jnp.issubdtype(pixel_values.dtype, jnp.floating):
        raise TypeError(f"vision.apply: pixel_values must be floats in [-1, 1], got {pixel_values.dtype} "
                        "(normalise uint8 images as x / 127.5 - 1 first)")
    emb = params["embeddings"]
    dtype = emb["patch_embedding"]["kernel"].dtype
    pixels = crop_to_patches(pixel_values.astype(dtype), cfg.patch_size)
    patches = patchify(pixels, cfg.patch_size)
    x = nn.dense(emb["patch_embedding"], patches) + emb["position_embedding"]["weight"][None]
    return _encode(params, cfg, x, jnp.ones(x.shape[:2], bool))


# ----------------------------------------------------------------------------- naflex

def _aa_bilinear_matrix(n_in: int, n_out: int) -> np.ndarray:
    """[n_out, n_in] weights of torch's bilinear, align_corners=False, antialias=True resize.

    The separable triangle filter of torch's _upsample_bilinear2d_aa (PIL's scheme): on
    downscaling the filter widens by the scale factor; on upscaling this equals plain bilinear
    with edge clamping.
    """
    scale = n_in / n_out
    support = scale if scale >= 1.0 else 1.0
    invscale = 1.0 / scale if scale >= 1.0 else 1.0
    w = np.zeros((n_out, n_in), np.float64)
    for i in range(n_out):
        center = scale * (i + 0.5)
        lo = max(int(center - support + 0.5), 0)
        hi = min(int(center + support + 0.5), n_in)
        j = np.arange(lo, hi)
        tri = np.clip(1.0 - np.abs((j - center + 0.5) * invscale), 0.0, None)
        total = tri.sum()
        w[i, lo:hi] = tri / total if total > 0 else 0.0
    return w.astype(np.float32)


@functools.lru_cache(maxsize=256)
def resize_matrices(n_in: int, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Row / column resampling matrices from an n_in x n_in grid to h x w."""
    return _aa_bilinear_matrix(n_in, h), _aa_bilinear_matrix(n_in, w)


def resize_positions(table: jax.Array, spatial_shapes: tuple[tuple[int, int], ...], max_len: int
                     ) -> jax.Array:
    """Position table [G*G, E] -> [B, max_len, E]: per image, the G x G grid resized to (h, w),
    flattened row-major; padding rows repeat the first position (as HF fills them)."""
    n, E = table.shape
    g = math.isqrt(n)
    grid = table.reshape(g, g, E).astype(jnp.float32)  # HF resizes in fp32 on CPU
    out = []
    for (h, w) in spatial_shapes:
        rh, rw = resize_matrices(g, h, w)
        r = jnp.einsum("hg,gje,wj->hwe", rh, grid, rw).reshape(h * w, E)
        pad = jnp.broadcast_to(r[:1], (max_len - h * w, E))
        out.append(jnp.concatenate([r, pad], axis=0))
    return jnp.stack(out).astype(table.dtype)


def _check_spatial(spatial_shapes, B: int, N: int) -> tuple[tuple[int, int], ...]:
    try:
        ss = tuple((int(h), int(w)) for h, w in spatial_shapes)
    except (TypeError, ValueError):
        raise ValueError("apply_naflex: spatial_shapes must be a static tuple of (h, w) pairs, "
                         f"got {spatial_shapes!r}") from None
    if len(ss) != B:
        raise ValueError(f"apply_naflex: {len(ss)} spatial_shapes for a batch of {B}")
    for h, w in ss:
        if h <= 0 or w <= 0 or h * w > N:
            raise ValueError(f"apply_naflex: spatial shape {(h, w)} needs {h * w} patches, only {N} slots")
    return ss


def apply_naflex(params: Params, cfg: VisionConfig, patches: jax.Array,
                 spatial_shapes: tuple[tuple[int, int], ...], patch_mask: jax.Array
                 ) -> tuple[jax.Array, jax.Array | None]:
    """Siglip2 naflex: patches [B, N, C*P*P] (HF Siglip2 pixel_values layout, (py, px, c) per
    patch), spatial_shapes static (h, w) per image, patch_mask [B, N] bool (True = real patch).
    Returns (last_hidden [B, N, E] after post_layernorm, pooled [B, E] or None)."""
    if not cfg.naflex:
        raise ValueError("vision.apply_naflex: config is not naflex; use apply")
    if not jnp.issubdtype(patches.dtype, jnp.floating):
        raise TypeError(f"apply_naflex: patches must be floats in [-1, 1], got {patches.dtype}")
    if patches.ndim != 3 or patches.shape[-1] != cfg.patch_dim:
        raise ValueError(f"apply_naflex: patches must be [B, N, {cfg.patch_dim}], got {patches.shape}")
    B, N, _ = patches.shape
    if patch_mask.shape != (B, N):
        raise ValueError(f"apply_naflex: patch_mask must be [B, N] = {(B, N)}, got {patch_mask.shape}")
    ss = _check_spatial(spatial_shapes, B, N)
    emb = params["embeddings"]
    dtype = emb["patch_embedding"]["kernel"].dtype
    x = nn.dense(emb["patch_embedding"], patches.astype(dtype))
    x = x + resize_positions(emb["position_embedding"]["weight"], ss, N)
    return _encode(params, cfg, x, jnp.asarray(patch_mask, bool))


# ----------------------------------------------------------------------------- HF loading

def config_from_hf(config: dict) -> VisionConfig:
    """VisionConfig from a Siglip/Siglip2 (vision) config.json dict; a full SigLIP config's
    `vision_config` is used if present. naflex is inferred from model_type / num_patches."""
    c = config.get("vision_config", config)
    model_type = str(c.get("model_type", config.get("model_type", "")))
    naflex = "siglip2" in model_type or ("num_patches" in c and "image_size" not in c)
    try:
        return VisionConfig(
            hidden_size=int(c["hidden_size"]),
            intermediate_size=int(c["intermediate_size"]),
            num_layers=int(c["num_hidden_layers"]),
            num_heads=int(c["num_attention_heads"]),
            patch_size=int(c.get("patch_size", 16)),
            image_size=int(c.get("image_size", 256)),
            num_channels=int(c.get("num_channels", 3)),
            layer_norm_eps=float(c.get("layer_norm_eps", 1e-6)),
            naflex=naflex,
            num_patches=int(c.get("num_patches", 256)),
            use_head=bool(c.get("vision_use_head", True)),
            hidden_act=str(c.get("hidden_act", "gelu_pytorch_tanh")),
        )
    except KeyError as e:
        raise ValueError(f"vision.config_from_hf: config lacks {e.args[0]!r}") from None


_PREFIXES = ("vision_model.", "", "model.vision_model.", "vision_tower.vision_model.")
# The tower inside a VLM checkpoint: the rest of the file is the VLM's other parts, not ours to check.
_VLM_PREFIXES = ("model.vision_model.", "vision_tower.vision_model.")
# A full SiglipModel checkpoint also holds the text tower and the contrastive logit scale / bias.
_SIGLIP_TEXT_SIDE = ("text_model.*", "logit_scale", "logit_bias")


def params_from_hf(flat: dict[str, np.ndarray], cfg: VisionConfig, *, strict: bool = True) -> Params:
    """Param tree from a flat HF state dict; keys with or without the 'vision_model.' prefix.
    CheckpointError names any missing or mis-shaped key, and (with `strict`) any tensor of the
    vision tower the config does not use, e.g. layers beyond num_layers; `strict=False` warns
    instead. A SiglipModel's text side, and the MAP head when use_head is False, are skipped."""

    E, F, C, P = cfg.hidden_size, cfg.intermediate_size, cfg.num_channels, cfg.patch_size
    used: set[str] = set()

    def t(key: str, shape: tuple[int, ...], transpose: bool = False) -> np.ndarray:
        return take(flat, key, shape, transpose=transpose, prefixes=_PREFIXES, used=used)

    def lin(name: str, n_in: int, n_out: int) -> Params:
        return {"kernel": t(name + ".weight", (n_in, n_out), transpose=True),
                "bias": t(name + ".bias", (n_out,))}

    def ln(name: str) -> Params:
        return {"weight": t(name + ".weight", (E,)), "bias": t(name + ".bias", (E,))}

    if cfg.naflex:
        patch = lin("embeddings.patch_embedding", cfg.patch_dim, E)
    else:
        # Conv2d [E, C, P, P] -> [P, P, C, E] rows in patchify's (py, px, c) order.
        w = t("embeddings.patch_embedding.weight", (E, C, P, P))
        patch = {"kernel": np.ascontiguousarray(np.transpose(w, (2, 3, 1, 0)).reshape(P * P * C, E)),
                 "bias": t("embeddings.patch_embedding.bias", (E,))}
    layers = []
    for i in range(cfg.num_layers):
        pre = f"encoder.layers.{i}."
        layers.append({
            "layer_norm1": ln(pre + "layer_norm1"),
            "self_attn": {n: lin(pre + "self_attn." + n, E, E)
                          for n in ("q_proj", "k_proj", "v_proj", "out_proj")},
            "layer_norm2": ln(pre + "layer_norm2"),
            "mlp": {"fc1": lin(pre + "mlp.fc1", E, F), "fc2": lin(pre + "mlp.fc2", F, E)},
        })
    params: Params = {
        "embeddings": {
            "patch_embedding": patch,
            "position_embedding": {"weight": t("embeddings.position_embedding.weight",
                                               (cfg.position_table_size, E))},
        },
        "encoder": {"layers": layers},
        "post_layernorm": ln("post_layernorm"),
    }
    if cfg.use_head:
        params["head"] = {
            "probe": t("head.probe", (1, 1, E)),
            "attention": {
                "in_proj_kernel": t("head.attention.in_proj_weight", (E, 3 * E), transpose=True),
                "in_proj_bias": t("head.attention.in_proj_bias", (3 * E,)),
                "out_proj": lin("head.attention.out_proj", E, E),
            },
            "layernorm": ln("head.layernorm"),
            "mlp": {"fc1": lin("head.mlp.fc1", E, F), "fc2": lin("head.mlp.fc2", F, E)},
        }
    prefix = matched_prefix(flat, "embeddings.patch_embedding.weight", _PREFIXES) or ""
    skip = _SIGLIP_TEXT_SIDE + (() if cfg.use_head else (prefix + "head.*",))
    check_unexpected(flat, used, scope=prefix if prefix in _VLM_PREFIXES else "", skip=skip,
                     strict=strict, what="vision checkpoint")
    return params


def load_hf(path: str, *, strict: bool = True) -> tuple[VisionConfig, Params]:
    """Config + params from an HF SigLIP / SigLIP2 vision checkpoint directory (`strict`: see
    params_from_hf)."""

    cfg = config_from_hf(read_config(path))
    return cfg, params_from_hf(load_checkpoint(path), cfg, strict=strict)
