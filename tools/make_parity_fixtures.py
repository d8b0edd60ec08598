"""Build tiny random HF models and their reference outputs for the JAX parity tests.

Needs torch + transformers (the `dev` extra); the effvla_jax package never imports them.

    python tools/make_parity_fixtures.py [--out tests/fixtures/parity] [--seed 0]

Writes one directory per model (config.json + model.safetensors via save_pretrained, plus
io.npz with inputs and expected outputs; siglip_crop is a SigLIP whose image size is not a
multiple of its patch size) and resize.npz (torch's antialiased bilinear resize on
a few up/down-scaling cases), and meta.json with the library versions. Every parameter is
re-randomised after construction: HF init zeroes biases and sets norm gains to 1, which would
hide bugs such as a dropped bias or an ignored norm weight.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np
import torch
import torch.nn.functional as F
import transformers
from transformers import (Qwen2Config, Qwen2ForCausalLM, Siglip2VisionConfig, Siglip2VisionModel,
                          SiglipVisionConfig, SiglipVisionModel)
from transformers.models.siglip2.image_processing_pil_siglip2 import convert_image_to_patches

QWEN_VARIANTS = {
    # hidden 64, 4 heads over 2 kv heads, real theta, tied embeddings
    "qwen2_tied": dict(vocab_size=128, hidden_size=64, intermediate_size=96, num_hidden_layers=3,
                       num_attention_heads=4, num_key_value_heads=2, rope_theta=1e6,
                       tie_word_embeddings=True),
    # 6 heads over 2 kv heads (3 per group), low theta so every frequency rotates, untied head
    "qwen2_untied": dict(vocab_size=96, hidden_size=48, intermediate_size=80, num_hidden_layers=2,
                         num_attention_heads=6, num_key_value_heads=2, rope_theta=1e4,
                         tie_word_embeddings=False),
}
SIGLIP_CFG = dict(hidden_size=64, intermediate_size=128, num_hidden_layers=2, num_attention_heads=4,
                  image_size=32, patch_size=8, num_channels=3, layer_norm_eps=1e-6,
                  hidden_act="gelu_pytorch_tanh", vision_use_head=True)
# image 30 at patch 4: a 7x7 grid with 2 leftover pixel rows / columns, the layout of
# siglip-so400m-patch14-384 (384 = 27 * 14 + 6) in small
SIGLIP_CROP_CFG = dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=4,
                       image_size=30, patch_size=4, num_channels=3, layer_norm_eps=1e-6,
                       hidden_act="gelu_pytorch_tanh", vision_use_head=True)
SIGLIP2_CFG = dict(hidden_size=64, intermediate_size=128, num_hidden_layers=2, num_attention_heads=4,
                   patch_size=4, num_channels=3, num_patches=16, layer_norm_eps=1e-6,
                   hidden_act="gelu_pytorch_tanh", vision_use_head=True)
# naflex batch: upscale, mixed, downscale of the 4x4 position grid; 32 slots, all padded
NAFLEX_SHAPES = ((5, 6), (3, 7), (2, 3))
NAFLEX_SLOTS = 32
RESIZE_CASES = ((5, 2, 3), (5, 5, 5), (5, 7, 9), (5, 1, 1), (4, 3, 8), (6, 16, 2), (16, 5, 11))


def rerandomise(model: torch.nn.Module, gen: torch.Generator) -> None:
    """Overwrite every parameter: weights/biases ~ N(0, s), s in [0.05, 0.3]; norm gains ~ N(1, 0.3)."""
    with torch.no_grad():
        for name, p in model.named_parameters():
            std = float(0.05 + 0.25 * torch.rand((), generator=gen))
            if "norm" in name and name.endswith("weight"):
                p.copy_(1.0 + 0.3 * torch.randn(p.shape, generator=gen))
            else:
                p.copy_(std * torch.randn(p.shape, generator=gen))


def layer_output_hooks(layers) -> tuple[list, list]:
    outs, handles = [], []
    for layer in layers:
        handles.append(layer.register_forward_hook(
            lambda m, i, o: outs.append((o[0] if isinstance(o, tuple) else o).detach().clone())))
    return outs, handles


def make_qwen(out: str, name: str, kw: dict, gen: torch.Generator) -> None:
    cfg = Qwen2Config(max_position_embeddings=256, rms_norm_eps=1e-6, use_sliding_window=False, **kw)
    cfg._attn_implementation = "eager"
    model = Qwen2ForCausalLM(cfg).eval()
    rerandomise(model, gen)
    if cfg.tie_word_embeddings:
        assert model.lm_head.weight.data_ptr() == model.model.embed_tokens.weight.data_ptr()
    d = os.path.join(out, name)
    model.save_pretrained(d, safe_serialization=True)

    B, T = 3, 12
    ids = torch.randint(0, cfg.vocab_size, (B, T), generator=gen)
    mask = torch.ones(B, T, dtype=torch.long)
    mask[1, :4] = 0    # left padded
    mask[2, -3:] = 0   # right padded
    positions = (mask.cumsum(-1) - 1).clamp(min=0)
    outs, handles = layer_output_hooks(model.model.layers)
    with torch.no_grad():
        res = model(input_ids=ids, attention_mask=mask, position_ids=positions, use_cache=True,
                    output_hidden_states=True)
    for h in handles:
        h.remove()
    cache = res.past_key_values
    keys = np.stack([cache.layers[i].keys.transpose(1, 2).numpy() for i in range(len(outs))])
    values = np.stack([cache.layers[i].values.transpose(1, 2).numpy() for i in range(len(outs))])
    np.savez_compressed(
        os.path.join(d, "io.npz"), input_ids=ids.numpy().astype(np.int32),
        attention_mask=mask.numpy().astype(bool), position_ids=positions.numpy().astype(np.int32),
        embeds=res.hidden_states[0].numpy(), layer_outputs=np.stack([o.numpy() for o in outs]),
        last_hidden=res.hidden_states[-1].numpy(), logits=res.logits.float().numpy(),
        keys=keys, values=values)


def _tower(model: torch.nn.Module) -> torch.nn.Module:
    # transformers 5 dropped the `vision_model` wrapper (and the key prefix) of the vision models
    return getattr(model, "vision_model", model)


def make_siglip(out: str, gen: torch.Generator, name: str = "siglip", kw: dict = SIGLIP_CFG) -> None:
    cfg = SiglipVisionConfig(**kw)
    cfg._attn_implementation = "eager"
    model = SiglipVisionModel(cfg).eval()
    rerandomise(model, gen)
    d = os.path.join(out, name)
    model.save_pretrained(d, safe_serialization=True)
    S, P = cfg.image_size, cfg.patch_size
    pixels = 2 * torch.rand(2, 3, S, S, generator=gen) - 1
    if S % P:
        # a third image: the first with its leftover strip (beyond the last whole patch) redrawn
        # large, so the fixture itself shows transformers ignores those pixels
        keep = S // P * P
        extra = pixels[:1].clone()
        extra[..., keep:, :] = 5 * torch.randn(extra[..., keep:, :].shape, generator=gen)
        extra[..., :, keep:] = 5 * torch.randn(extra[..., :, keep:].shape, generator=gen)
        pixels = torch.cat([pixels, extra])
    outs, handles = layer_output_hooks(_tower(model).encoder.layers)
    with torch.no_grad():
        res = model(pixel_values=pixels)
    for h in handles:
        h.remove()
    np.savez_compressed(
        os.path.join(d, "io.npz"), pixel_values=pixels.permute(0, 2, 3, 1).numpy(),
        layer_outputs=np.stack([o.numpy() for o in outs]),
        last_hidden=res.last_hidden_state.numpy(), pooled=res.pooler_output.numpy())


def make_siglip2(out: str, gen: torch.Generator) -> None:
    cfg = Siglip2VisionConfig(**SIGLIP2_CFG)
    cfg._attn_implementation = "eager"
    model = Siglip2VisionModel(cfg).eval()
    rerandomise(model, gen)
    d = os.path.join(out, "siglip2")
    model.save_pretrained(d, safe_serialization=True)
    P, C, N = cfg.patch_size, cfg.num_channels, NAFLEX_SLOTS
    images, patches, masks = {}, [], []
    for i, (h, w) in enumerate(NAFLEX_SHAPES):
        img = (2 * torch.rand(C, h * P, w * P, generator=gen) - 1).numpy()
        images[f"image{i}"] = img.transpose(1, 2, 0)  # our layout [H, W, C]
        p = convert_image_to_patches(img, P)  # the processor's own patch order
        patches.append(np.pad(p, ((0, N - p.shape[0]), (0, 0))))
        masks.append(np.arange(N) < p.shape[0])
    pv = torch.from_numpy(np.stack(patches)).float()
    pm = torch.from_numpy(np.stack(masks)).long()
    ss = torch.tensor(NAFLEX_SHAPES, dtype=torch.long)
    outs, handles = layer_output_hooks(_tower(model).encoder.layers)
    with torch.no_grad():
        res = model(pixel_values=pv, pixel_attention_mask=pm, spatial_shapes=ss)
    for h in handles:
        h.remove()
    np.savez_compressed(
        os.path.join(d, "io.npz"), patches=pv.numpy(), patch_mask=pm.numpy().astype(bool),
        spatial_shapes=ss.numpy().astype(np.int32), layer_outputs=np.stack([o.numpy() for o in outs]),
        last_hidden=res.last_hidden_state.numpy(), pooled=res.pooler_output.numpy(), **images)


def make_resize(out: str, gen: torch.Generator) -> None:
    """torch's own F.interpolate(bilinear, align_corners=False, antialias=True) on square grids."""
    arrays = {}
    for g, h, w in RESIZE_CASES:
        x = torch.randn(1, 3, g, g, generator=gen)
        y = F.interpolate(x, size=(h, w), mode="bilinear", align_corners=False, antialias=True)
        arrays[f"in_{g}_{h}_{w}"] = x[0].numpy()
        arrays[f"out_{g}_{h}_{w}"] = y[0].numpy()
    np.savez_compressed(os.path.join(out, "resize.npz"), **arrays)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    default = os.path.join(os.path.dirname(__file__), "..", "tests", "fixtures", "parity")
    ap.add_argument("--out", default=default)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    generate(args.out, args.seed)
    print(f"wrote parity fixtures to {os.path.abspath(args.out)}")


def generate(out: str, seed: int = 0) -> None:
    os.makedirs(out, exist_ok=True)
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    for name, kw in QWEN_VARIANTS.items():
        make_qwen(out, name, kw, gen)
    make_siglip(out, gen)
    make_siglip2(out, gen)
    make_resize(out, gen)
    # last, so the generator stream of the fixtures above is unchanged
    make_siglip(out, gen, "siglip_crop", SIGLIP_CROP_CFG)
    meta = {"torch": torch.__version__, "transformers": transformers.__version__,
            "numpy": np.__version__, "python": sys.version.split()[0], "seed": seed,
            "models": [*QWEN_VARIANTS, "siglip", "siglip2", "siglip_crop"], "attn_implementation": "eager"}
    with open(os.path.join(out, "meta.json"), "w") as f:
        json.dump(meta, f, indent=2)
        f.write("\n")


if __name__ == "__main__":
    main()
