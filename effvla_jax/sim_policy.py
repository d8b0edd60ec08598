"""An effvla_jax policy in the simulator's rollout: env observation -> `policy.act` obs -> action chunk.

- images: agentview + wrist through `mjx_tasks.sim.obs_format` (default `effvla`: upright, at the model's
  vision image size), uint8 [B, 2, S, S, 3];
- proprio: the format's layout (eef8 = eef pos, axis-angle, gripper qpos: the model's proprio_dim 8);
- tokens: the world's instruction (the language axis's rewrite where there is one) as Qwen2.5 ChatML
  (`QwenTokenizer.chat_prompt`), through cfg.token_map where the model has a reduced vocabulary
  (effvla_jax/vocab.py), right-padded / cut to cfg.max_text_tokens, tokenised once per batch on
  the host and carried through the rollout as per-world arrays;
- actions: the chunk, clipped to the env's [-1, 1].
The whole model runs inside the jitted rollout, with the simulator.
"""
from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from effvla_jax import policy as policy_lib
from effvla_jax import vocab as vocab_lib
from mjx_tasks.sim import obs_format
from mjx_tasks.sim.policy import PolicySpec


@functools.lru_cache(maxsize=1)
def _tokenizer():
    from effvla_jax.tokenizer import QwenTokenizer

    return QwenTokenizer.load()


def encode_instructions(cfg: policy_lib.PolicyConfig, instructions: list[str]) -> dict[str, np.ndarray]:
    """[N] instructions -> {"tokens": int32 [N, T], "token_mask": bool [N, T]}, T = cfg.max_text_tokens."""
    tok = _tokenizer()
    T, vocab = cfg.max_text_tokens, cfg.language.vocab_size
    ids = np.zeros((len(instructions), T), np.int32)
    mask = np.zeros((len(instructions), T), bool)
    for i, text in enumerate(instructions):
        t = tok.chat_prompt(text)[:T]
        if cfg.token_map is not None:
            # A reduced vocabulary (effvla_jax.vocab, e.g. the sim scale's): Qwen ids -> compact ids.
            t = vocab_lib.compact(cfg.token_map, t).tolist()
        elif vocab < len(tok):
            # Test-sized models (scales.py `tiny`) have a toy vocabulary; fold ids into it.
            t = [x % vocab for x in t]
        ids[i, :len(t)], mask[i, :len(t)] = t, True
    return {"tokens": ids, "token_mask": mask}


def sim_policy(params: Any, cfg: policy_lib.PolicyConfig, fmt: obs_format.ObsFormat | None = None,
               name: str = "effvla", replan: int | None = None) -> PolicySpec:
    """PolicySpec running `policy.act(params, cfg, obs, key)` on the env's observations."""
    fmt = fmt or obs_format.parse("effvla", size=cfg.vision.image_size)
    if fmt.size != cfg.vision.image_size:
        raise ValueError(f"obs format {fmt.name} gives {fmt.size} px images; the model reads "
                         f"{cfg.vision.image_size} px")
    if len(fmt.cameras) != cfg.num_images:
        raise ValueError(f"obs format gives {len(fmt.cameras)} images; the model reads {cfg.num_images}")
    if fmt.proprio_dim != cfg.proprio_dim:
        raise ValueError(f"obs format {fmt.name} gives proprio of {fmt.proprio_dim} dims; the model reads "
                         f"{cfg.proprio_dim}")

    def fn(p, obs, key):
        x = obs_format.apply(fmt, obs)
        x["tokens"], x["token_mask"] = obs["tokens"], obs["token_mask"]
        chunk, _ = policy_lib.act(p, cfg, x, key)
        return jnp.clip(chunk, -1.0, 1.0)

    # The inference layout (fewer, wider GEMMs; same chunk): the checkpoint's stays as it is.
    return PolicySpec(fn, params=policy_lib.fuse_projections(params), chunk=cfg.chunk, needs_images=True, name=name,
                      replan=replan, encode=functools.partial(encode_instructions, cfg))


def random_init(substrate: str, scale: str, seed: int = 0, **overrides: Any
                ) -> tuple[Any, policy_lib.PolicyConfig]:
    """(params, cfg) of a randomly initialised substrate at a scale (timing runs: a model in the loop)."""
    from effvla_jax.scales import make_config

    cfg = make_config(substrate, scale, **overrides)
    return jax.jit(lambda k: policy_lib.create(k, cfg))(jax.random.PRNGKey(seed)), cfg
