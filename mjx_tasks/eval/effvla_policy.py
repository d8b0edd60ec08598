"""An effvla_jax policy in the simulator's rollout: env observation -> `policy.act` obs -> action chunk.

- images: agentview + wrist through `mjx_tasks.sim.obs_format` (default `effvla`: upright, at the model's
  vision image size), uint8 [B, 2, S, S, 3];
- proprio: the format's layout (eef8 = eef pos, axis-angle, gripper qpos: the model's proprio_dim 8);
- tokens: the world's instruction (the language axis's rewrite where there is one) encoded by
  effvla_jax.prompt.encode_instructions (Qwen2.5 ChatML, `QwenTokenizer.chat_prompt`, through cfg.token_map
  where the model has a reduced vocabulary, effvla_jax/vocab.py; right-padded / cut to cfg.max_text_tokens),
  tokenised once per batch on the host and carried through the rollout as per-world arrays;
- actions: the chunk, clipped to the env's [-1, 1].
The whole model runs inside the jitted rollout, with the simulator.
"""
from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp

from effvla_jax import policy as policy_lib
from effvla_jax.prompt import encode_instructions
from effvla_jax.scales import make_config
from mjx_tasks.sim import obs_format
from mjx_tasks.sim.policy import PolicySpec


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
    cfg = make_config(substrate, scale, **overrides)
    return jax.jit(lambda k: policy_lib.create(k, cfg))(jax.random.PRNGKey(seed)), cfg
