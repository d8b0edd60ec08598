"""AdamW (decoupled weight decay) + linear warmup / cosine decay + global-norm clipping.

Masks are pytrees of Python bools (True = trainable), either matching `params` or a prefix of it
(`{'vision': False, 'language': False, 'head': True, 'projector': True}` freezes whole subtrees,
as stage A does). They decide array shapes, so they must be static: close over them rather than
passing them through `jax.jit` as traced arguments. Frozen leaves hold zero-size moments and are
returned as the very same arrays.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["AdamWConfig", "OptState", "learning_rate", "init", "update", "decay_mask_ndim"]


@dataclass(frozen=True)
class AdamWConfig:
    lr: float
    b1: float = 0.9
    b2: float = 0.95
    eps: float = 1e-8
    weight_decay: float = 0.0
    clip_norm: float | None = 1.0
    warmup_steps: int = 0
    total_steps: int = 1
    min_lr_ratio: float = 0.0

    def __post_init__(self) -> None:
        if not (self.lr >= 0 and 0 <= self.b1 < 1 and 0 <= self.b2 < 1 and self.eps > 0):
            raise ValueError(f"AdamWConfig: need lr >= 0, 0 <= b1, b2 < 1, eps > 0; got {self}")
        if not 0 <= self.warmup_steps <= self.total_steps or self.total_steps < 1:
            raise ValueError(f"AdamWConfig: need 0 <= warmup_steps <= total_steps, total_steps >= 1; "
                             f"got {self.warmup_steps}, {self.total_steps}")
        if self.clip_norm is not None and self.clip_norm <= 0:
            raise ValueError(f"AdamWConfig: clip_norm must be > 0 or None, got {self.clip_norm}")
        if not 0 <= self.min_lr_ratio <= 1 or self.weight_decay < 0:
            raise ValueError(f"AdamWConfig: need 0 <= min_lr_ratio <= 1, weight_decay >= 0; got {self}")


class OptState(NamedTuple):
    step: jax.Array  # int32, number of updates applied so far
    mu: Any          # first moments, fp32; zero-size arrays at frozen leaves
    nu: Any          # second moments, likewise


def learning_rate(cfg: AdamWConfig, step: jax.Array | int, total_steps: jax.Array | int | None = None) -> jax.Array:
    """LR of the update taken when `step` updates are already done (0-based, = state.step).
    Linear warmup lr * (step + 1) / warmup_steps, so no update is wasted at lr 0 and the peak is
    reached at step warmup_steps - 1; then a cosine from lr at step warmup_steps down to
    `min_lr_ratio * lr` at step total_steps, flat after. With the defaults (total_steps=1) the
    first update gets the full lr. `total_steps` (may be traced) overrides cfg.total_steps, so a
    compiled step serves any schedule length (train.py fixes it only after timing a few steps)."""
    s = jnp.asarray(step, jnp.float32)
    warm = (s + 1) / max(cfg.warmup_steps, 1)
    if total_steps is None:
        span = max(cfg.total_steps - cfg.warmup_steps, 1)
    else:
        span = jnp.maximum(jnp.asarray(total_steps, jnp.int32) - cfg.warmup_steps, 1).astype(jnp.float32)
    frac = jnp.clip((s - cfg.warmup_steps) / span, 0.0, 1.0)
    cos = cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + jnp.cos(jnp.pi * frac))
    return cfg.lr * jnp.where(s < cfg.warmup_steps, warm, cos)


def _full_mask(mask: Any, params: Any) -> Any:
    """Broadcast a (prefix) bool mask to one bool per param leaf; None = all True."""
    if mask is None:
        return jax.tree.map(lambda _: True, params)

    def spread(m: Any, sub: Any) -> Any:
        if not isinstance(m, (bool, np.bool_)):
            raise TypeError(f"optimizer masks must hold Python bools (static), got {type(m).__name__}")
        return jax.tree.map(lambda _: bool(m), sub)

    try:
        return jax.tree.map(spread, mask, params)
    except ValueError as e:
        raise ValueError(f"mask structure is not a prefix of the params structure: {e}") from None


def decay_mask_ndim(params: Any, min_ndim: int = 2) -> Any:
    """A decay mask that exempts norms and biases (leaves with fewer than `min_ndim` dims)."""
    return jax.tree.map(lambda p: jnp.ndim(p) >= min_ndim, params)


def init(params: Any, mask: Any = None) -> OptState:
    train = _full_mask(mask, params)
    zeros = lambda p, t: jnp.zeros(jnp.shape(p) if t else (0,), jnp.float32)
    mu = jax.tree.map(zeros, params, train)
    return OptState(jnp.zeros((), jnp.int32), mu, jax.tree.map(jnp.copy, mu))


def update(cfg: AdamWConfig, grads: Any, state: OptState, params: Any, mask: Any = None,
           decay_mask: Any = None, total_steps: jax.Array | int | None = None) -> tuple[Any, OptState, dict]:
    """One AdamW step. Returns (new params, new state, {'grad_norm' (pre-clip, trainable leaves
    only), 'lr'}). `decay_mask` (True = decay) is combined with `mask`; default: decay all.
    `total_steps`: the schedule's length where it is not cfg's (see learning_rate)."""
    train = _full_mask(mask, params)
    decay = _full_mask(decay_mask, params)
    leaves_p, treedef = jax.tree.flatten(params)
    leaves_g = treedef.flatten_up_to(grads)
    leaves_t, leaves_d = treedef.flatten_up_to(train), treedef.flatten_up_to(decay)
    leaves_m, leaves_v = treedef.flatten_up_to(state.mu), treedef.flatten_up_to(state.nu)

    sq = [jnp.sum(jnp.square(g.astype(jnp.float32))) for g, t in zip(leaves_g, leaves_t) if t]
    gnorm = jnp.sqrt(sum(sq)) if sq else jnp.zeros((), jnp.float32)
    # optax-style clipping: scale = clip / max(norm, clip), no epsilon.
    scale = 1.0 if cfg.clip_norm is None else cfg.clip_norm / jnp.maximum(gnorm, cfg.clip_norm)
    lr = learning_rate(cfg, state.step, total_steps)
    step = state.step + 1
    t = step.astype(jnp.float32)
    c1, c2 = 1 - cfg.b1 ** t, 1 - cfg.b2 ** t  # bias corrections

    new_p, new_m, new_v = [], [], []
    for p, g, tr, dc, m, v in zip(leaves_p, leaves_g, leaves_t, leaves_d, leaves_m, leaves_v):
        if not tr:  # frozen: untouched, bit for bit
            new_p.append(p), new_m.append(m), new_v.append(v)
            continue
        g = g.astype(jnp.float32) * scale
        m = cfg.b1 * m + (1 - cfg.b1) * g
        v = cfg.b2 * v + (1 - cfg.b2) * jnp.square(g)
        delta = (m / c1) / (jnp.sqrt(v / c2) + cfg.eps)
        p32 = p.astype(jnp.float32)
        if dc and cfg.weight_decay:
            delta = delta + cfg.weight_decay * p32  # decoupled: scaled by lr, not by Adam
        new_p.append((p32 - lr * delta).astype(p.dtype))
        new_m.append(m), new_v.append(v)
    unflat = treedef.unflatten
    return (unflat(new_p), OptState(step, unflat(new_m), unflat(new_v)),
            {"grad_norm": gnorm, "lr": lr})
