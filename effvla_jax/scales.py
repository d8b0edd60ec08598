"""Module scales of the paper (V, L, A in s/m/l/g) plus our `tiny` (tests) and `sim` (training here).

V: SigLIP2 vision towers at patch 16, 256 px (256 patches per image), fixed resolution, used
   without the MAP pooling head (the policy reads patch tokens):
   s = base (768 wide, 12 layers, ~86M), m = large (1024, 24, ~303M), l = So400m (1152, 27, mlp
   4304, ~413M), g = giant-opt (1536, 40, mlp 6144, ~1.1B).
L: Qwen2.5 0.5B / 1.5B / 3B / 7B with their real shapes (vocab 151936, 7B: 152064 and untied).
A: transformer heads are Qwen2.5 blocks of width h_L, so size = depth. The paper fixes depth
   24 / 10 / 4 at A = l for L = s / m / l (pi0: 24 / 10 / 6, Table tab:depth-width) and
   A = s / m / l / g = 1 / 3 / 4 blocks / ~0.65B at L = l. Other (L, A) cells are ours: the A = l
   depth times 1/4, 3/4, 1, 2 for A = s, m, l, g, rounded half up, at least 1, at most the LM
   depth (KV-share needs backbone layer L-D+j); L = g at A = l uses 2 blocks (~0.47B, the L = m
   budget), pi0 3. pi0-vlminit has pi0's depth (the paper contrasts block type and init only).
   OFT's MLP-ResNet is 10 / 30 / 80M at A = s / m / l (width, residual blocks) = (1536, 3),
   (2048, 6), (3072, 8); the paper has no OFT at A = g.
tiny: a ~0.2M-parameter model for CPU tests (32 px images, 1-layer ViT, 3-layer LM, vocab 512;
      XLA's CPU compile time, not size, is what tests pay for).
sim:  trains on one GPU in minutes: V = 12 x 384 ViT at 128 px / patch 16 (64 tokens per image,
      ~21M), L = 6 x 512 Qwen2-style decoder read through the real Qwen2.5 tokenizer but with the
      reduced vocabulary of LIBERO's instructions (effvla_jax/vocab.py: 412 ids instead of 151,936,
      which would be 78M of its ~96M parameters; FAST's action ids follow the text ids), 2-block
      KV-share head (pi0: 3). `make_config(..., token_map=None)` keeps the full vocabulary.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from effvla_jax import vocab
from effvla_jax.fast_tokenizer import FastConfig
from effvla_jax.heads.common import HeadConfig
from effvla_jax.language import LanguageConfig
from effvla_jax.policy import HEAD_KIND, SUBSTRATES, VLM_INIT, PolicyConfig
from effvla_jax.vision import VisionConfig

SIZES = ("s", "m", "l", "g")
OURS = ("tiny", "sim")

VISION: dict[str, VisionConfig] = {
    "s": VisionConfig(hidden_size=768, intermediate_size=3072, num_layers=12, num_heads=12, use_head=False),
    "m": VisionConfig(hidden_size=1024, intermediate_size=4096, num_layers=24, num_heads=16, use_head=False),
    "l": VisionConfig(hidden_size=1152, intermediate_size=4304, num_layers=27, num_heads=16, use_head=False),
    "g": VisionConfig(hidden_size=1536, intermediate_size=6144, num_layers=40, num_heads=16, use_head=False),
    "tiny": VisionConfig(hidden_size=32, intermediate_size=64, num_layers=1, num_heads=2, patch_size=8,
                         image_size=32, use_head=False),
    "sim": VisionConfig(hidden_size=384, intermediate_size=1536, num_layers=12, num_heads=6, patch_size=16,
                        image_size=128, use_head=False),
}

_QWEN_VOCAB = 151936
LANGUAGE: dict[str, LanguageConfig] = {
    "s": LanguageConfig(vocab_size=_QWEN_VOCAB, hidden_size=896, intermediate_size=4864, num_layers=24,
                        num_heads=14, num_kv_heads=2, head_dim=64),
    "m": LanguageConfig(vocab_size=_QWEN_VOCAB, hidden_size=1536, intermediate_size=8960, num_layers=28,
                        num_heads=12, num_kv_heads=2, head_dim=128),
    "l": LanguageConfig(vocab_size=_QWEN_VOCAB, hidden_size=2048, intermediate_size=11008, num_layers=36,
                        num_heads=16, num_kv_heads=2, head_dim=128),
    "g": LanguageConfig(vocab_size=152064, hidden_size=3584, intermediate_size=18944, num_layers=28,
                        num_heads=28, num_kv_heads=4, head_dim=128, tie_embeddings=False),
    "tiny": LanguageConfig(vocab_size=512, hidden_size=64, intermediate_size=128, num_layers=3,
                           num_heads=4, num_kv_heads=2, head_dim=16),
    "sim": LanguageConfig(vocab_size=_QWEN_VOCAB, hidden_size=512, intermediate_size=1536, num_layers=6,
                          num_heads=8, num_kv_heads=2, head_dim=64),
}

# Transformer-head depth at A = l per L (paper Table tab:depth-width; L = g is ours).
_KV_DEPTH_AT_L = {"s": 24, "m": 10, "l": 4, "g": 2}
_PI0_DEPTH_AT_L = {"s": 24, "m": 10, "l": 6, "g": 3}
_A_FACTOR = {"s": 0.25, "m": 0.75, "l": 1.0, "g": 2.0}
_OURS_DEPTH = {("tiny", "kvshare"): 2, ("tiny", "flow"): 2, ("sim", "kvshare"): 2, ("sim", "flow"): 3}
# OFT MLP-ResNet (width, residual blocks): 10 / 30 / 80M at h_L = 2048.
MLP_SIZES = {"s": (1536, 3), "m": (2048, 6), "l": (3072, 8), "tiny": (64, 2), "sim": (512, 2)}
_DECODER_HIDDEN = {"tiny": 32, "sim": 256}     # state encoder / action decoder; paper sizes: 1024

# FAST: token ids just below Qwen2.5's first special token (151643 <|endoftext|>), EOS = <|im_end|>.
_QWEN_FIRST_SPECIAL = 151643
_QWEN_IM_END = 151645
_FAST = {"tiny": dict(vocab_size=256, max_tokens=32)}


def _fast_kwargs(A: str, L: str) -> dict:
    return _FAST.get(A if A in OURS else L, {})


def _fast_vocab(A: str, L: str) -> int:
    return _fast_kwargs(A, L).get("vocab_size", FastConfig.vocab_size)


def head_depth(kind: str, L: str, A: str, lm_layers: int) -> int:
    """Transformer-head depth for a (L, A) cell; see the module docstring."""
    if A in OURS or L in OURS:
        if A not in OURS:
            raise ValueError(f"scales: head size {A!r} needs a paper-size L, got L={L!r}")
        return min(_OURS_DEPTH[(A, kind)], lm_layers)
    at_l = (_PI0_DEPTH_AT_L if kind == "flow" else _KV_DEPTH_AT_L)[L]
    if L == "l" and kind == "kvshare":
        d = {"s": 1, "m": 3, "l": 4, "g": 8}[A]                     # the paper's A sweep
    else:
        d = max(1, int(at_l * _A_FACTOR[A] + 0.5))
    return min(d, lm_layers)


def parse_scale(scale: str) -> tuple[str, str, str]:
    """'l/l/l' -> ('l', 'l', 'l'); 'tiny' -> ('tiny', 'tiny', 'tiny')."""
    parts = scale.split("/")
    if len(parts) == 1:
        parts = parts * 3
    if len(parts) != 3:
        raise ValueError(f"scale must be 'V/L/A' (e.g. 'l/l/l') or one of {OURS}, got {scale!r}")
    for name, p in zip("VLA", parts):
        if p not in SIZES + OURS:
            raise ValueError(f"scale {scale!r}: {name} = {p!r} is not one of {SIZES + OURS}")
    return parts[0], parts[1], parts[2]


def head_config(substrate: str, L: str, A: str, lm: LanguageConfig) -> HeadConfig:
    kind = HEAD_KIND[substrate]
    dec = _DECODER_HIDDEN.get(A, 1024)
    if kind == "mlp":
        if A not in MLP_SIZES:
            raise ValueError(f"scales: the OFT MLP head has sizes {sorted(MLP_SIZES)}, not {A!r} "
                             "(the paper has no OFT at A = g)")
        w, n = MLP_SIZES[A]
        return HeadConfig(kind="mlp", mlp_hidden=w, mlp_blocks=n, decoder_hidden=dec)
    if kind == "fast":
        return HeadConfig(kind="fast", decoder_hidden=dec)
    depth = head_depth(kind, L, A, lm.num_layers)
    if kind == "kvshare":
        return HeadConfig(kind="kvshare", depth=depth, passes=4 if substrate.endswith("_r4") else 1,
                          vlm_init=substrate in VLM_INIT, decoder_hidden=dec)
    return HeadConfig(kind="flow", depth=depth, passes=4, vlm_init=substrate in VLM_INIT,
                      block="dit" if substrate == "pi0" else "plain", decoder_hidden=dec)


def make_config(substrate: str, scale: str = "l/l/l", *, attn_impl: str | None = None,
                scan_layers: bool | None = None, image_size: int | None = None,
                **overrides: Any) -> PolicyConfig:
    """PolicyConfig for a substrate at 'V/L/A' (or 'tiny' / 'sim').

    attn_impl / scan_layers go to the vision and language configs, image_size to the vision
    config; other keyword arguments replace PolicyConfig fields (e.g. compute_dtype="bfloat16").
    """
    if substrate not in SUBSTRATES:
        raise ValueError(f"make_config: substrate must be one of {SUBSTRATES}, got {substrate!r}")
    V, L, A = parse_scale(scale)
    vcfg, lcfg = VISION[V], LANGUAGE[L]
    if attn_impl is not None:
        vcfg = dataclasses.replace(vcfg, attn_impl=attn_impl)
        lcfg = dataclasses.replace(lcfg, attn_impl=attn_impl)
    if scan_layers is not None:
        lcfg = dataclasses.replace(lcfg, scan_layers=scan_layers)
    if image_size is not None:
        vcfg = dataclasses.replace(vcfg, image_size=image_size)
    token_map = None
    if L == "sim" and "token_map" not in overrides:
        token_map = vocab.sim_ids()
        fast_rows = _fast_vocab(A, L) + 1 if substrate == "fast" else 0      # FAST ids, then its EOS
        lcfg = dataclasses.replace(lcfg, vocab_size=vocab.size(token_map) + fast_rows)
    fields: dict[str, Any] = dict(substrate=substrate, vision=vcfg, language=lcfg,
                                  head=head_config(substrate, L, A, lcfg),
                                  scale=V if V == L == A and V in OURS else f"{V}/{L}/{A}",
                                  token_map=token_map)
    if substrate == "fast":
        chunk = overrides.get("chunk", 8)
        action_dim = overrides.get("action_dim", 7)
        fields["fast"] = FastConfig(chunk=chunk, action_dim=action_dim, **_fast_kwargs(A, L))
        if lcfg.vocab_size >= _QWEN_VOCAB:
            fields["fast_token_end"] = _QWEN_FIRST_SPECIAL
            fields["fast_eos_id"] = _QWEN_IM_END
    fields.update(overrides)
    return PolicyConfig(**fields)


def paper_cells() -> list[tuple[str, str]]:
    """(substrate, scale) cells of the latency table: 8 substrates at l/l/l + the deviation sweeps."""
    cells = [(s, "l/l/l") for s in SUBSTRATES]
    cells += [("effvla", "s/l/l"), ("effvla", "l/s/l"), ("effvla", "l/m/l"), ("effvla", "l/l/s"),
              ("effvla", "l/l/m"), ("pi0", "l/s/l"), ("pi0", "l/m/l")]
    return cells
