"""The VLA policy: SigLIP vision tower + projector + Qwen2.5 backbone + one of 8 action heads.

obs = {'images': uint8 [B, n_img, H, W, 3], 'tokens': int32 [B, T], 'token_mask': bool [B, T],
       'proprio': f32 [B, Pd] (absent when proprio_dim = 0)}
Images -> [-1, 1] -> vision tower per image -> projector -> prefix = [vision tokens of all images,
(proprio token: OFT / FAST only), instruction tokens (ChatML, tokenised outside)] -> Qwen2.5.
Position ids count valid prefix tokens (padding is skipped); attention is causal over the prefix.
The heads (effvla_jax/heads/) then read either the LM hidden states (OFT), its per-layer KV cache
(OFT-TF, EffVLA, pi0, their r4 / vlminit variants), or decode through the LM (FAST). Each head module
has the same init / act / loss (heads/common.py: `Head`); `HEADS` maps HeadConfig.kind to its module.

Mixed precision: parameters are stored in `param_dtype` and cast to `compute_dtype` on entry to
`act` / `loss` (fp32 masters + bf16 compute for training, bf16 throughout for latency); norms,
softmax, losses and the returned actions are fp32.

Axis legend: B batch, N images, P prefix tokens, T text tokens, C chunk steps, A action dim,
E LM hidden, Ev vision hidden.
"""

from __future__ import annotations

import collections
import dataclasses
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from effvla_jax import language, vector_pack, vision
from effvla_jax.heads import fast as fast_head
from effvla_jax.heads import flow, kvshare
from effvla_jax.heads import mlp as mlp_head
from effvla_jax.heads.common import Head, HeadConfig, Prefix, mlp2
from effvla_jax.nn import dense, dense_init
from effvla_jax.language import LanguageConfig
from effvla_jax.vision import VisionConfig

Params = dict[str, Any]

SUBSTRATES = ("fast", "oft", "oft_tf", "oft_tf_r4", "effvla", "effvla_r4", "pi0", "pi0_vlminit")
HEAD_KIND = {"fast": "fast", "oft": "mlp", "oft_tf": "kvshare", "oft_tf_r4": "kvshare",
             "effvla": "kvshare", "effvla_r4": "kvshare", "pi0": "flow", "pi0_vlminit": "flow"}
VLM_INIT = ("effvla", "effvla_r4", "pi0_vlminit")
DTYPES = {"float32": jnp.float32, "fp32": jnp.float32, "bfloat16": jnp.bfloat16, "bf16": jnp.bfloat16,
          "float16": jnp.float16, "fp16": jnp.float16}

# HeadConfig.kind -> head module; create / act / loss call through this table only.
HEADS: dict[str, Head] = {"mlp": mlp_head, "kvshare": kvshare, "flow": flow, "fast": fast_head}

# Python-level trace counters: they only move when jit (re)traces act / loss.
TRACE_COUNTS: collections.Counter = collections.Counter()


def as_dtype(name: str | Any):
    if isinstance(name, str):
        if name not in DTYPES:
            raise ValueError(f"unknown dtype {name!r}; expected one of {sorted(DTYPES)}")
        return DTYPES[name]
    return jnp.dtype(name)


@dataclass(frozen=True)
class PolicyConfig:
    substrate: str
    vision: VisionConfig
    language: LanguageConfig
    head: HeadConfig
    chunk: int = 8
    action_dim: int = 7
    proprio_dim: int = 8            # 0 = no proprio token
    num_images: int = 2
    max_text_tokens: int = 48
    projector: str = "mlp"          # 'mlp' (Linear-GELU-Linear) or 'linear'
    compute_dtype: str = "float32"
    param_dtype: str = "float32"
    scale: str = "custom"           # label only, e.g. "l/l/l"
    fast: Any = None                # fast_tokenizer.FastConfig (FAST substrate)
    fast_tokenizer: fast_head.FrozenTokenizer | None = None
    fast_token_end: int | None = None   # FAST ids occupy [end - V, end); default: LM vocab - 1
    fast_eos_id: int | None = None      # default: LM vocab - 1
    token_map: tuple[int, ...] | None = None   # effvla_jax.vocab: Qwen ids kept (text ids 0..len); None = all

    def __post_init__(self) -> None:
        if self.substrate not in SUBSTRATES:
            raise ValueError(f"PolicyConfig.substrate must be one of {SUBSTRATES}, got {self.substrate!r}")
        h, s = self.head, self.substrate
        if h.kind != HEAD_KIND[s]:
            raise ValueError(f"PolicyConfig: substrate {s!r} needs a {HEAD_KIND[s]!r} head, got {h.kind!r}")
        if h.vlm_init != (s in VLM_INIT):
            raise ValueError(f"PolicyConfig: substrate {s!r} needs head.vlm_init={s in VLM_INIT}")
        if h.kind == "kvshare" and (h.passes > 1) != s.endswith("_r4"):
            raise ValueError(f"PolicyConfig: substrate {s!r} needs head.passes "
                             f"{'> 1' if s.endswith('_r4') else '== 1'}, got {h.passes}")
        if s == "pi0" and h.block != "dit" or s == "pi0_vlminit" and h.block != "plain":
            raise ValueError(f"PolicyConfig: {s!r} uses {'dit' if s == 'pi0' else 'plain'} blocks")
        if h.kind in ("kvshare", "flow") and h.depth > self.language.num_layers:
            raise ValueError(f"PolicyConfig: head depth {h.depth} exceeds the LM's {self.language.num_layers} "
                             "layers (head layer j reads backbone layer L-D+j)")
        for name in ("chunk", "action_dim", "num_images", "max_text_tokens"):
            if getattr(self, name) < 1:
                raise ValueError(f"PolicyConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.proprio_dim < 0:
            raise ValueError(f"PolicyConfig.proprio_dim must be >= 0, got {self.proprio_dim}")
        if self.projector not in ("mlp", "linear"):
            raise ValueError(f"PolicyConfig.projector must be 'mlp' or 'linear', got {self.projector!r}")
        if self.token_map is not None:
            tm = self.token_map
            if not isinstance(tm, tuple) or list(tm) != sorted(set(tm)) or (tm and tm[0] < 0):
                raise ValueError("PolicyConfig.token_map must be a tuple of sorted distinct ids >= 0")
            text_end = self.fast_ids()[0] if s == "fast" else self.language.vocab_size
            if 1 + len(tm) > text_end:
                raise ValueError(f"PolicyConfig: token_map needs {1 + len(tm)} text ids, the LM vocabulary has "
                                 f"{text_end}{' before the FAST ids' if s == 'fast' else ''}")
        as_dtype(self.compute_dtype), as_dtype(self.param_dtype)
        if self.vision.naflex:
            raise ValueError("PolicyConfig: the policy uses the fixed-resolution tower (naflex=False)")
        if s == "fast":
            f = self.fast
            if f is None:
                raise ValueError("PolicyConfig: substrate 'fast' needs a FastConfig in `fast`")
            if (f.chunk, f.action_dim) != (self.chunk, self.action_dim):
                raise ValueError(f"PolicyConfig: FastConfig chunk/action_dim {(f.chunk, f.action_dim)} "
                                 f"!= policy {(self.chunk, self.action_dim)}")
            fast_head.check_ids(self.language, *self.fast_ids())

    # --------------------------------------------------------------- derived sizes
    @property
    def tokens_per_image(self) -> int:
        return (self.vision.image_size // self.vision.patch_size) ** 2

    @property
    def num_vision_tokens(self) -> int:
        return self.num_images * self.tokens_per_image

    @property
    def proprio_in_prefix(self) -> bool:
        """OFT and FAST put the proprio token into the LM prefix; KV-share heads into the head."""
        return bool(self.proprio_dim) and HEADS[self.head.kind].PROPRIO_IN_PREFIX

    @property
    def prefix_len(self) -> int:
        return self.num_vision_tokens + int(self.proprio_in_prefix) + self.max_text_tokens

    def fast_ids(self) -> tuple[int, int, int]:
        """(offset, FAST vocab size, eos id) of the FAST tokens inside the LM vocabulary."""
        V = self.fast.vocab_size
        W = self.language.vocab_size
        end = W - 1 if self.fast_token_end is None else self.fast_token_end
        eos = W - 1 if self.fast_eos_id is None else self.fast_eos_id
        return end - V, V, eos


def with_fast_tokenizer(cfg: PolicyConfig, tok: Any) -> PolicyConfig:
    """Attach a fitted FAST tokenizer (fast_tokenizer.fit) to a FAST config."""
    if cfg.substrate != "fast":
        raise ValueError(f"with_fast_tokenizer: substrate is {cfg.substrate!r}, not 'fast'")
    return dataclasses.replace(cfg, fast_tokenizer=fast_head.FrozenTokenizer(tok))


# ----------------------------------------------------------------------------- params

def vlm_init(language_params: Params, head_params: Params, depth: int) -> Params:
    """Head params whose 'layers' are an exact copy of the last `depth` LM layers."""
    layers = language_params["layers"]
    if not 1 <= depth <= len(layers):
        raise ValueError(f"vlm_init: depth {depth} not in [1, {len(layers)}] (LM layers)")
    src = layers[len(layers) - depth:]
    old = head_params.get("layers")
    if old is not None:
        if len(old) != depth:
            raise ValueError(f"vlm_init: head has {len(old)} layers, asked to copy {depth}")
        for j, (o, s) in enumerate(zip(old, src)):
            po = {jax.tree_util.keystr(k): v for k, v in jax.tree_util.tree_leaves_with_path(o)}
            ps = {jax.tree_util.keystr(k): v for k, v in jax.tree_util.tree_leaves_with_path(s)}
            if po.keys() != ps.keys():
                raise ValueError(f"vlm_init: head layer {j} keys {sorted(po)} != LM layer keys {sorted(ps)}")
            for k in po:
                if tuple(po[k].shape) != tuple(ps[k].shape):
                    raise ValueError(f"vlm_init: head layer {j}{k} has shape {tuple(po[k].shape)}, "
                                     f"LM layer {len(layers) - depth + j}{k} has {tuple(ps[k].shape)}")

    def copy(x):
        return np.array(x, copy=True) if isinstance(x, np.ndarray) else jnp.array(x, copy=True)

    out = dict(head_params)
    out["layers"] = [jax.tree.map(copy, layer) for layer in src]
    return out


def create(key: jax.Array, cfg: PolicyConfig) -> Params:
    """Random params {'vision', 'projector', 'language', 'head'} in cfg.param_dtype.

    VLM-init substrates get head layers copied from the (here random) LM; after loading real
    backbone weights call `vlm_init` again (effvla_jax.backbone_init does both: train.py --backbone).
    """
    dtype = as_dtype(cfg.param_dtype)
    kv, kp1, kp2, kl, kh = jax.random.split(key, 5)
    Ev, E = cfg.vision.hidden_size, cfg.language.hidden_size
    proj = {"fc1": dense_init(kp1, Ev, E, dtype)}
    if cfg.projector == "mlp":
        proj["fc2"] = dense_init(kp2, E, E, dtype)
    params = {
        "vision": vision.init(kv, cfg.vision, dtype),
        "projector": proj,
        "language": language.init(kl, cfg.language, dtype),
        "head": HEADS[cfg.head.kind].init(kh, cfg, dtype),
    }
    if cfg.head.vlm_init:
        params["head"] = vlm_init(params["language"], params["head"], cfg.head.depth)
    return params


def fuse_projections(params: Params) -> Params:
    """Inference layout: q/k/v (and the LM's gate/up) projections concatenated in the vision tower,
    the LM and a Qwen-layer head (OFT-TF / EffVLA families), for fewer, wider GEMMs. `act` gives the
    same chunk (up to rounding) with either layout; training and checkpoints use the unfused one."""
    out = {**params, "vision": vision.fuse_projections(params["vision"]),
           "language": language.fuse_projections(params["language"])}
    head = params.get("head")
    if _has_qwen_layers(head):
        out["head"] = {**head, "layers": [language.fuse_layer(layer) for layer in head["layers"]]}
    return out


def _has_qwen_layers(head: Any) -> bool:
    """A head whose 'layers' are Qwen2 decoder layers (OFT-TF / EffVLA families, pi0-vlminit), unfused
    or fused; pi0's DiT blocks are not."""
    return isinstance(head, dict) and isinstance(head.get("layers"), list) and all(
        isinstance(x, dict) and "self_attn" in x and "mlp" in x
        and ("gate_proj" in x["mlp"] or "gate_up_proj" in x["mlp"]) for x in head["layers"])


def stack_layers(params: Params) -> Params:
    """Inference layout: the vision and LM layers stacked per weight kind (vision.stack_layers,
    language.stack_layers), so a call hands over ~70 arrays instead of ~900 at l/l/l; `act` gives the
    same chunk. Apply after fuse_projections."""
    return {**params, "vision": vision.stack_layers(params["vision"]),
            "language": language.stack_layers(params["language"])}


def pack_vectors(params: Params) -> Params:
    """Inference layout: each vision, LM and Qwen-layer-head layer's 1-D weights in one array
    (vector_pack: 5 arrays per layer instead of 7 / 12 after fuse_projections; ~340 at l/l/l instead of
    ~620); `act` gives the same chunk. Layer lists only (not stack_layers' stacked dicts)."""
    def layers(xs):
        return [vector_pack.pack(x) for x in xs] if isinstance(xs, list) else xs

    out = {**params, "vision": {**params["vision"], "encoder": {
        **params["vision"]["encoder"], "layers": layers(params["vision"]["encoder"]["layers"])}},
        "language": {**params["language"], "layers": layers(params["language"]["layers"])}}
    head = params.get("head")
    if _has_qwen_layers(head):
        out["head"] = {**head, "layers": layers(head["layers"])}
    return out


def count_params(tree: Any) -> int:
    """Number of scalars in a param tree (arrays or ShapeDtypeStructs)."""
    return int(sum(int(np.prod(x.shape)) for x in jax.tree.leaves(tree)))


def cast(tree: Any, dtype) -> Any:
    """Floating leaves to dtype (no-op when already there); integer leaves untouched."""
    return jax.tree.map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree)


# ----------------------------------------------------------------------------- inputs

def inputs_spec(cfg: PolicyConfig, batch: int) -> dict[str, jax.ShapeDtypeStruct]:
    v = cfg.vision
    spec = {
        "images": jax.ShapeDtypeStruct((batch, cfg.num_images, v.image_size, v.image_size,
                                        v.num_channels), jnp.uint8),
        "tokens": jax.ShapeDtypeStruct((batch, cfg.max_text_tokens), jnp.int32),
        "token_mask": jax.ShapeDtypeStruct((batch, cfg.max_text_tokens), jnp.bool_),
    }
    if cfg.proprio_dim:
        spec["proprio"] = jax.ShapeDtypeStruct((batch, cfg.proprio_dim), jnp.float32)
    return spec


def fake_obs(cfg: PolicyConfig, batch: int, key: jax.Array | None = None) -> dict[str, jax.Array]:
    """Random observation matching inputs_spec; each row has a random number (>= 1) of valid tokens.

    Drawn with numpy from the key's bits (no XLA RNG programs to compile for a dummy input).
    """
    key = jax.random.PRNGKey(0) if key is None else key
    bits = jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key
    rng = np.random.default_rng(np.asarray(bits).astype(np.uint32).ravel().tolist())
    spec = inputs_spec(cfg, batch)
    T = cfg.max_text_tokens
    hi = cfg.fast_ids()[0] if cfg.substrate == "fast" else cfg.language.vocab_size  # text stays off FAST ids
    n = rng.integers(1, T + 1, (batch,))
    obs = {
        "images": jnp.asarray(rng.integers(0, 256, spec["images"].shape, np.uint8)),
        "tokens": jnp.asarray(rng.integers(0, hi, (batch, T)), jnp.int32),
        "token_mask": jnp.asarray(np.arange(T)[None] < n[:, None]),
    }
    if cfg.proprio_dim:
        obs["proprio"] = jnp.asarray(rng.uniform(-1.0, 1.0, (batch, cfg.proprio_dim)), jnp.float32)
    return obs


def _check_obs(cfg: PolicyConfig, obs: dict) -> int:
    if not isinstance(obs, dict):
        raise TypeError(f"policy: obs must be a dict, got {type(obs).__name__}")
    need = ["images", "tokens", "token_mask"] + (["proprio"] if cfg.proprio_dim else [])
    missing = [k for k in need if k not in obs]
    if missing:
        raise KeyError(f"policy: obs lacks {missing} (has {sorted(obs)})")
    im = obs["images"]
    v = cfg.vision
    if im.ndim != 5 or tuple(im.shape[1:]) != (cfg.num_images, v.image_size, v.image_size, v.num_channels):
        raise ValueError(f"policy: obs['images'] must be [B, {cfg.num_images}, {v.image_size}, "
                         f"{v.image_size}, {v.num_channels}], got {tuple(im.shape)}")
    if im.dtype != jnp.uint8:
        raise TypeError(f"policy: obs['images'] must be uint8, got {im.dtype}")
    B = im.shape[0]
    tok, tm = obs["tokens"], obs["token_mask"]
    if tok.ndim != 2 or tok.shape[0] != B or tm.shape != tok.shape:
        raise ValueError(f"policy: obs['tokens'] and ['token_mask'] must both be [B={B}, T], "
                         f"got {tuple(tok.shape)} and {tuple(tm.shape)}")
    if not jnp.issubdtype(tok.dtype, jnp.integer):
        raise TypeError(f"policy: obs['tokens'] must be integer, got {tok.dtype}")
    if cfg.proprio_dim and tuple(obs["proprio"].shape) != (B, cfg.proprio_dim):
        raise ValueError(f"policy: obs['proprio'] must be [B={B}, {cfg.proprio_dim}], "
                         f"got {tuple(obs['proprio'].shape)}")
    return B


def encode_images(p: Params, cfg: PolicyConfig, images: jax.Array, dtype) -> jax.Array:
    """uint8 [B, N, H, W, 3] -> projected vision tokens [B, N * tokens_per_image, E]."""
    B, N = images.shape[:2]
    x = images.reshape((B * N,) + images.shape[2:]).astype(jnp.float32) * (2.0 / 255.0) - 1.0
    feats, _ = vision.apply(p["vision"], cfg.vision, x.astype(dtype))
    feats = feats.reshape(B, N * feats.shape[1], feats.shape[2])
    pr = p["projector"]
    h = dense(pr["fc1"], feats)
    if "fc2" in pr:
        h = dense(pr["fc2"], jax.nn.gelu(h, approximate=True))
    return h


def build_prefix(p: Params, cfg: PolicyConfig, obs: dict, dtype) -> Prefix:
    """Prefix(embeds [B, P, E], positions [B, P] int32, valid [B, P] bool) of the LM prefix (a NamedTuple,
    so it unpacks as the triple)."""
    vis = encode_images(p, cfg, obs["images"], dtype)
    B = vis.shape[0]
    parts = [vis]
    valid = [jnp.ones(vis.shape[:2], bool)]
    if cfg.proprio_in_prefix:
        parts.append(mlp2(p["head"]["state_encoder"], obs["proprio"].astype(dtype))[:, None])
        valid.append(jnp.ones((B, 1), bool))
    tokens = jnp.clip(obs["tokens"].astype(jnp.int32), 0, cfg.language.vocab_size - 1)
    parts.append(language.embed(p["language"], cfg.language, tokens).astype(dtype))
    valid.append(obs["token_mask"].astype(bool))
    embeds = jnp.concatenate(parts, axis=1)
    valid = jnp.concatenate(valid, axis=1)
    positions = jnp.maximum(jnp.cumsum(valid.astype(jnp.int32), axis=1) - 1, 0)
    return Prefix(embeds, positions, valid)


# ----------------------------------------------------------------------------- act / loss

def act(params: Params, cfg: PolicyConfig, obs: dict, key: jax.Array) -> tuple[jax.Array, dict]:
    """Action chunk [B, chunk, action_dim] (fp32, normalised units) and aux outputs (FAST: its ids)."""
    TRACE_COUNTS["act"] += 1
    _check_obs(cfg, obs)
    dtype = as_dtype(cfg.compute_dtype)
    p = cast(params, dtype)
    return HEADS[cfg.head.kind].act(p, cfg, build_prefix(p, cfg, obs, dtype), obs, key)


def loss(params: Params, cfg: PolicyConfig, batch: dict, key: jax.Array) -> tuple[jax.Array, dict]:
    """Training loss (scalar fp32) and metrics; batch = obs + {'actions': [B, chunk, action_dim]}.

    FAST also accepts pre-tokenised 'fast_tokens' [B, M] int32 + 'fast_mask' [B, M] bool; without
    them the actions are FAST-encoded on the host (pure_callback) with cfg.fast_tokenizer.
    """
    TRACE_COUNTS["loss"] += 1
    B = _check_obs(cfg, batch)
    if "actions" not in batch:
        raise KeyError("policy.loss: batch lacks 'actions' [B, chunk, action_dim]")
    actions = batch["actions"]
    if tuple(actions.shape) != (B, cfg.chunk, cfg.action_dim):
        raise ValueError(f"policy.loss: actions must be [B={B}, {cfg.chunk}, {cfg.action_dim}], "
                         f"got {tuple(actions.shape)}")
    dtype = as_dtype(cfg.compute_dtype)
    p = cast(params, dtype)
    val, metrics = HEADS[cfg.head.kind].loss(p, cfg, build_prefix(p, cfg, batch, dtype), batch, key)
    return val, {"loss": val, **metrics}
