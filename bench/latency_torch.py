"""The V+L prefix in HF transformers (eager and torch.compile) and in JAX, in one run, for the ratio.

Prefix = 2 uint8 images -> [-1, 1] -> SiglipVisionModel (So400m shape at l, 256 px, no pooling
head) -> Linear-GELU-Linear projector -> Qwen2Model prefill over 512 vision + 48 text tokens with
use_cache=True (the KV cache the heads read); bf16, batch 1, random weights built from configs
(no downloads). The shapes come from effvla_jax.scales, so `--scale tiny` runs on a CPU.

  python bench/latency_torch.py                       # GPU: l/l/l, bf16, 100 runs
  python bench/latency_torch.py --scale tiny --dtype fp32 --runs 3 --warmup 1 --out /tmp/t.jsonl

Records (impl "torch", "torch.compile", and "jax" with substrate "prefix") are appended to
bench/results/latency.jsonl unless --out says otherwise. torch and transformers are dev-only
dependencies; this script is never imported by the package.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

# JAX runs after torch in this process: do not let it grab 75% of the GPU up front.
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import torch  # noqa: E402
from torch import nn  # noqa: E402
from transformers import Qwen2Config, Qwen2Model, SiglipVisionConfig, SiglipVisionModel  # noqa: E402

from effvla_jax import latency, scales  # noqa: E402

DEFAULT_OUT = os.path.join(ROOT, "bench", "results", "latency.jsonl")
TORCH_DTYPES = {"bfloat16": torch.bfloat16, "float32": torch.float32, "float16": torch.float16}


def hf_configs(cfg) -> tuple[SiglipVisionConfig, Qwen2Config]:
    v, lm = cfg.vision, cfg.language
    if lm.head_dim * lm.num_heads != lm.hidden_size:
        raise ValueError("Qwen2Config derives head_dim = hidden / heads; this scale does not")
    vc = SiglipVisionConfig(hidden_size=v.hidden_size, intermediate_size=v.intermediate_size,
                            num_hidden_layers=v.num_layers, num_attention_heads=v.num_heads,
                            image_size=v.image_size, patch_size=v.patch_size, num_channels=v.num_channels,
                            layer_norm_eps=v.layer_norm_eps, hidden_act="gelu_pytorch_tanh",
                            vision_use_head=False)
    lc = Qwen2Config(vocab_size=lm.vocab_size, hidden_size=lm.hidden_size,
                     intermediate_size=lm.intermediate_size, num_hidden_layers=lm.num_layers,
                     num_attention_heads=lm.num_heads, num_key_value_heads=lm.num_kv_heads,
                     rope_theta=lm.rope_theta, rms_norm_eps=lm.rms_eps,
                     tie_word_embeddings=lm.tie_embeddings, max_position_embeddings=32768,
                     use_sliding_window=False)
    return vc, lc


class Prefix(nn.Module):
    """Vision tower per image + projector + Qwen2 prefill (mirrors policy.build_prefix + LM)."""

    def __init__(self, cfg, attn: str):
        super().__init__()
        vc, lc = hf_configs(cfg)
        vc._attn_implementation = attn
        lc._attn_implementation = attn
        self.vision = SiglipVisionModel(vc)
        E, Ev = cfg.language.hidden_size, cfg.vision.hidden_size
        self.projector = nn.Sequential(nn.Linear(Ev, E), nn.GELU(approximate="tanh"), nn.Linear(E, E))
        self.lm = Qwen2Model(lc)

    def forward(self, images: torch.Tensor, input_ids: torch.Tensor, attention_mask: torch.Tensor):
        B, N, H, W, C = images.shape
        dtype = self.projector[0].weight.dtype
        x = images.reshape(B * N, H, W, C).permute(0, 3, 1, 2).to(torch.float32) * (2.0 / 255.0) - 1.0
        feats = self.vision(pixel_values=x.to(dtype)).last_hidden_state
        vis = self.projector(feats).reshape(B, -1, self.lm.config.hidden_size)
        embeds = torch.cat([vis, self.lm.embed_tokens(input_ids)], dim=1)
        out = self.lm(inputs_embeds=embeds, attention_mask=attention_mask, use_cache=True)
        cache = out["cache"] if "cache" in out else out["past_key_values"]   # renamed in transformers 5.2x
        return out.last_hidden_state, cache


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_torch(fn, device: torch.device, runs: int, warmup: int) -> tuple[list[float], float]:
    t0 = time.perf_counter()
    fn()
    _sync(device)
    first = time.perf_counter() - t0
    for _ in range(warmup):
        fn()
    _sync(device)
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append((time.perf_counter() - t0) * 1e3)
    return times, first


def profile_torch(cfg, dtype: str, runs: int, warmup: int, compile_: bool, attn: str,
                  device: torch.device, seed: int = 0) -> list[dict]:
    torch.manual_seed(seed)
    with torch.device(device):  # random init on the GPU itself: a 3.5B model initialised on the host takes minutes
        model = Prefix(cfg, attn).to(dtype=TORCH_DTYPES[dtype]).eval()
    n_params = sum(p.numel() for p in model.parameters())
    g = torch.Generator().manual_seed(seed)
    v, T = cfg.vision, cfg.max_text_tokens
    images = torch.randint(0, 256, (1, cfg.num_images, v.image_size, v.image_size, v.num_channels),
                           generator=g, dtype=torch.uint8).to(device)
    ids = torch.randint(0, min(cfg.language.vocab_size, 151643), (1, T), generator=g).to(device)
    mask = torch.ones(1, cfg.num_vision_tokens + T, dtype=torch.long, device=device)
    variants = [("torch", model)]
    if compile_:
        variants.append(("torch.compile", torch.compile(model)))
    out = []
    for impl, m in variants:
        with torch.inference_mode():
            times, first = time_torch(lambda: m(images, ids, mask), device, runs, warmup)
        out.append({"substrate": "prefix", "scale": cfg.scale, "dtype": dtype, "impl": impl,
                    "mean_ms": statistics.fmean(times),
                    "std_ms": statistics.pstdev(times) if len(times) > 1 else 0.0,
                    "min_ms": min(times), "median_ms": statistics.median(times), "params": n_params,
                    "runs": runs, "warmup": warmup, "compile_s": first, "attn_impl": attn, "batch": 1,
                    "prefix_tokens": cfg.num_vision_tokens + T, "torch": torch.__version__,
                    "transformers": __import__("transformers").__version__})
    del model, variants
    if device.type == "cuda":
        torch.cuda.empty_cache()
    return out


def main(argv: list[str] | None = None) -> list[dict]:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scale", default="l/l/l")
    ap.add_argument("--dtype", default="bf16", choices=sorted(latency.DTYPE_NAMES))
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--attn", default="sdpa", choices=("sdpa", "eager"), help="HF attention implementation")
    ap.add_argument("--no-compile", action="store_true", help="skip the torch.compile variant")
    ap.add_argument("--no-jax", action="store_true", help="skip the JAX prefix")
    ap.add_argument("--jax-attn-impl", default="auto", choices=("auto", "xla", "cudnn"))
    ap.add_argument("--out", default=DEFAULT_OUT)
    args = ap.parse_args(argv)
    dtype = latency._dtype_name(args.dtype)
    cfg = scales.make_config("effvla", args.scale, proprio_dim=0)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    command = "python bench/latency_torch.py " + " ".join(argv)
    results = profile_torch(cfg, dtype, args.runs, args.warmup, not args.no_compile, args.attn, device)
    if not args.no_jax:
        results.append(latency.profile_prefix(cfg, dtype, args.runs, args.warmup,
                                              attn_impl=args.jax_attn_impl))
    records = [latency.record(r, command) for r in results]
    if device.type == "cuda":                            # the torch records name torch's device
        for r in records:
            if r["impl"] != "jax":
                r["device"] = torch.cuda.get_device_name(device)
    print(latency.format_table(records))
    by = {r["impl"]: r["mean_ms"] for r in records}
    for ref in ("torch", "torch.compile"):
        if "jax" in by and ref in by:
            print(f"JAX / {ref}: {by['jax'] / by[ref]:.3f}")
    if args.out:
        latency.append_jsonl(args.out, records)
    return records


if __name__ == "__main__":
    main()
