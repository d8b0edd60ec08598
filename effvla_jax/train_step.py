"""The behaviour-cloning train step: loss -> grads (trainable subtrees only) -> accumulation -> AdamW.

Pure JAX, no simulator imports. Pieces:
- `stage_mask(stage)`: optimiser mask as a prefix of the param tree. Stage A trains the action head
  and the projector with the vision tower V and language backbone L frozen; stage B trains all.
  (FAST decodes through the LM itself, so its stage A trains only the projector and proprio encoder.)
- `augment(images, key, cfg)`: random resized crop + colour jitter, per image, in JAX, uint8 in/out.
- `make_train_step(...)`: jitted (params, opt_state, batch, step, total_steps) -> (params, opt_state, metrics);
  the batch [accum * micro, ...] is split into `accum` micro-batches scanned with summed fp32 grads.
  The per-step RNG is fold_in(seed key, step), so a resumed run draws the same noise / crops.
- `shardings(...)`: the batch split over a 1-D 'data' mesh of all devices (every process's, in a
  multi-process run), params replicated, or (fsdp) each large leaf split along its first divisible axis;
  XLA inserts the collectives. `put_batch`: each process's rows of the global batch onto that mesh.
Masters stay in cfg.param_dtype (fp32); policy.loss casts to cfg.compute_dtype (bf16) on entry.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from effvla_jax import optim, policy

__all__ = ["AugmentConfig", "stage_mask", "augment", "make_train_step", "make_mesh", "shardings",
           "batch_sharding", "put_batch", "split_trainable", "step_key", "step_flops"]

TOP = ("vision", "projector", "language", "head")


def stage_mask(stage: str) -> dict[str, bool]:
    """Optimiser mask (prefix of the param tree) for stage 'A' (V, L frozen) or 'B' (all trainable)."""
    if stage == "A":
        return {"vision": False, "projector": True, "language": False, "head": True}
    if stage == "B":
        return {k: True for k in TOP}
    raise ValueError(f"stage must be 'A' or 'B', got {stage!r}")


def split_trainable(params: dict, mask: dict[str, bool]) -> tuple[dict, dict]:
    """(trainable top-level subtrees, frozen ones): grads are taken w.r.t. the first only."""
    if set(mask) != set(params):
        raise ValueError(f"mask keys {sorted(mask)} != param keys {sorted(params)}")
    return ({k: v for k, v in params.items() if mask[k]}, {k: v for k, v in params.items() if not mask[k]})


# ----------------------------------------------------------------------------- augmentation

@dataclass(frozen=True)
class AugmentConfig:
    """Per-image augmentation as LIBERO-trained policies (OpenVLA-OFT) use it."""
    enabled: bool = True
    crop_scale: tuple[float, float] = (0.9, 1.0)   # area fraction of the random square crop
    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2
    hue: float = 0.05                               # fraction of a full turn


def _crop_resize(img: jax.Array, key: jax.Array, lo: float, hi: float, out: int) -> jax.Array:
    """One image [H, W, 3] float -> a random square crop of area fraction in [lo, hi], resized."""
    H, W = img.shape[:2]
    ks, kx, ky = jax.random.split(key, 3)
    side = jnp.sqrt(jax.random.uniform(ks, (), minval=lo, maxval=hi))
    ch, cw = side * H, side * W
    y0 = jax.random.uniform(ky, ()) * (H - ch)
    x0 = jax.random.uniform(kx, ()) * (W - cw)
    # scale_and_translate maps output pixel o to input o / scale - translation / scale.
    scale = jnp.stack([out / ch, out / cw])
    trans = -jnp.stack([y0, x0]) * scale
    return jax.image.scale_and_translate(img, (out, out, img.shape[2]), (0, 1), scale, trans,
                                         method="linear", antialias=True)


def _jitter(img: jax.Array, key: jax.Array, cfg: AugmentConfig) -> jax.Array:
    """Colour jitter of one image in [0, 1]: brightness, contrast, saturation, hue (YIQ rotation)."""
    kb, kc, ks, kh = jax.random.split(key, 4)
    u = lambda k, a: jax.random.uniform(k, (), minval=1 - a, maxval=1 + a)  # noqa: E731
    img = img * u(kb, cfg.brightness)
    gray = jnp.mean(img @ jnp.array([0.299, 0.587, 0.114]))
    img = (img - gray) * u(kc, cfg.contrast) + gray
    lum = (img @ jnp.array([0.299, 0.587, 0.114]))[..., None]
    img = (img - lum) * u(ks, cfg.saturation) + lum
    # Hue: rotate the chroma (I, Q) plane of YIQ; a cheap linear stand-in for an HSV hue shift.
    th = jax.random.uniform(kh, (), minval=-cfg.hue, maxval=cfg.hue) * 2 * jnp.pi
    to_yiq = jnp.array([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])
    c, s = jnp.cos(th), jnp.sin(th)
    rot = jnp.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    rot = rot.at[1, 1].set(c).at[1, 2].set(-s).at[2, 1].set(s).at[2, 2].set(c)
    m = jnp.linalg.inv(to_yiq) @ rot @ to_yiq
    return jnp.clip(img @ m.T, 0.0, 1.0)


def augment(images: jax.Array, key: jax.Array, cfg: AugmentConfig, out_size: int) -> jax.Array:
    """uint8 [B, N, H, W, 3] -> uint8 [B, N, out, out, 3]; every image gets its own crop and jitter.
    With cfg.enabled False (or at eval) only the resize to out_size happens."""
    B, N, H, W, C = images.shape
    x = images.reshape(B * N, H, W, C).astype(jnp.float32) / 255.0
    if cfg.enabled:
        k1, k2 = jax.random.split(key)
        lo, hi = cfg.crop_scale
        x = jax.vmap(lambda im, k: _crop_resize(im, k, lo, hi, out_size))(x, jax.random.split(k1, B * N))
        x = jax.vmap(lambda im, k: _jitter(im, k, cfg))(x, jax.random.split(k2, B * N))
    elif (H, W) != (out_size, out_size):
        x = jax.image.resize(x, (B * N, out_size, out_size, C), "linear", antialias=True)
    x = jnp.round(jnp.clip(x, 0.0, 1.0) * 255.0).astype(jnp.uint8)
    return x.reshape(B, N, out_size, out_size, C)


# ----------------------------------------------------------------------------- sharding

def make_mesh(devices: list | None = None) -> Mesh:
    devs = np.asarray(jax.devices() if devices is None else devices)
    return Mesh(devs.reshape(-1), ("data",))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """A batch leaf's sharding: its leading (example) axis split over the 'data' axis."""
    return NamedSharding(mesh, P("data"))


def put_batch(local: Any, shardings: Any, global_batch: int) -> Any:
    """The global batch on the mesh from this process's rows of it (all rows for a single process)."""
    if jax.process_count() == 1:
        return jax.device_put(local, shardings)
    return jax.tree.map(lambda x, sh: jax.make_array_from_process_local_data(
        sh, np.asarray(x), (global_batch,) + np.shape(x)[1:]), local, shardings)


def _fsdp_spec(x: Any, n: int, min_size: int) -> P:
    shape = np.shape(x)
    if n > 1 and int(np.prod(shape)) >= min_size:
        for ax, d in enumerate(shape):
            if d % n == 0:
                return P(*([None] * ax), "data")
    return P()


def shardings(mesh: Mesh, params: Any, opt_state: Any, batch: Any, fsdp: bool = False,
              fsdp_min_size: int = 1 << 18) -> tuple[Any, Any, Any]:
    """(param, opt-state, batch) shardings: batch split on its leading axis; params replicated or
    (fsdp) split along their first axis divisible by the device count when they hold at least
    `fsdp_min_size` elements (small leaves stay replicated); moments follow their params."""
    n = mesh.devices.size
    ps = lambda x: NamedSharding(mesh, _fsdp_spec(x, n, fsdp_min_size) if fsdp else P())  # noqa: E731
    p_sh = jax.tree.map(ps, params)
    o_sh = optim.OptState(NamedSharding(mesh, P()), jax.tree.map(ps, opt_state.mu), jax.tree.map(ps, opt_state.nu))
    b_sh = jax.tree.map(lambda x: batch_sharding(mesh), batch)
    return p_sh, o_sh, b_sh


# ----------------------------------------------------------------------------- the step

def step_key(seed: int, step: jax.Array) -> jax.Array:
    return jax.random.fold_in(jax.random.PRNGKey(seed), step)


def make_loss_fn(cfg: policy.PolicyConfig, aug: AugmentConfig) -> Callable:
    """(trainable, frozen, micro-batch, key) -> (loss, metrics); images augmented to the model's size."""
    size = cfg.vision.image_size

    def fn(train_p: dict, frozen_p: dict, batch: dict, key: jax.Array):
        ka, kl = jax.random.split(key)
        b = dict(batch)
        b["images"] = augment(batch["images"], ka, aug, size)
        return policy.loss({**train_p, **frozen_p}, cfg, b, kl)

    return fn


def make_train_step(cfg: policy.PolicyConfig, opt_cfg: optim.AdamWConfig, mask: dict[str, bool],
                    accum: int = 1, aug: AugmentConfig = AugmentConfig(), seed: int = 0,
                    shard: tuple[Any, Any, Any] | None = None, donate: bool = True,
                    from_table: bool = False, members: int = 1) -> Callable:
    """jit(params, opt_state, batch, step, total_steps) -> (params, opt_state, metrics); with
    `from_table`, jit(params, opt_state, table, idx, step, total_steps): the batch is gathered on the
    device as rows `idx` [B] of `table` (train_data.frame_table, replicated on every device), so the host
    sends B indices per step instead of the batch. `members` > 1: that many models of one config updated
    side by side on the same batch and RNG stream (params, optimiser state and metrics with a leading member
    axis; one device, no shardings): what `train.py bench --members` times against one model at a time.

    batch leaves have leading size accum * micro; `step` (int32) picks the RNG stream; `total_steps`
    (int32) is the LR schedule's length, an argument rather than opt_cfg's constant so that fixing it
    after calibration (train.py --minutes) reuses the compiled step. Metrics are
    micro-batch means of the loss's metrics plus 'grad_norm' and 'lr'. Frozen subtrees come back
    as the very same arrays (optim's mask), so stage A leaves V and L bit-identical.
    """
    if accum < 1:
        raise ValueError(f"accum must be >= 1, got {accum}")
    loss_fn = make_loss_fn(cfg, aug)
    decay = None  # decay_mask_ndim would need params; weight decay default is 0 (see train.py)

    def run(params, opt_state, batch, step, total_steps):
        train_p, frozen_p = split_trainable(params, mask)
        key = step_key(seed, step)
        B = jax.tree.leaves(batch)[0].shape[0]
        if B % accum:
            raise ValueError(f"batch {B} is not divisible by accum {accum}")
        micro = jax.tree.map(lambda x: x.reshape((accum, B // accum) + x.shape[1:]), batch)
        grad_fn = jax.value_and_grad(loss_fn, has_aux=True)

        def body(acc, xs):
            mb, k = xs
            (_, m), g = grad_fn(train_p, frozen_p, mb, k)
            g = jax.tree.map(lambda a, b: a + b.astype(jnp.float32), acc[0], g)
            m = jax.tree.map(lambda a, b: a + b.astype(jnp.float32), acc[1], m) if acc[1] is not None else m
            return (g, m), None

        zeros = jax.tree.map(lambda p: jnp.zeros(p.shape, jnp.float32), train_p)
        keys = jax.random.split(key, accum)
        if accum == 1:
            (_, m), g = grad_fn(train_p, frozen_p, jax.tree.map(lambda x: x[0], micro), keys[0])
            g = jax.tree.map(lambda x: x.astype(jnp.float32), g)
            m = jax.tree.map(lambda x: x.astype(jnp.float32), m)
        else:
            m0 = jax.eval_shape(lambda: grad_fn(train_p, frozen_p, jax.tree.map(lambda x: x[0], micro),
                                                keys[0])[0][1])
            m0 = jax.tree.map(lambda s: jnp.zeros(s.shape, jnp.float32), m0)
            (g, m), _ = jax.lax.scan(body, (zeros, m0), (micro, keys))
            g = jax.tree.map(lambda x: x / accum, g)
            m = jax.tree.map(lambda x: x / accum, m)
        full_g = {k: (g[k] if mask[k] else jax.tree.map(jnp.zeros_like, params[k])) for k in params}
        new_p, new_s, om = optim.update(opt_cfg, full_g, opt_state, params, mask, decay, total_steps)
        return new_p, new_s, {**m, **om}

    def run_from_table(params, opt_state, table, idx, step, total_steps):
        batch = jax.tree.map(lambda x: jnp.take(x, idx, axis=0), table)
        return run(params, opt_state, batch, step, total_steps)

    if members > 1:
        if shard is not None:
            raise ValueError("make_train_step: members > 1 runs on one device, without shardings")
        step = run_from_table if from_table else run
        data_axes = (None, None) if from_table else (None,)
        return jax.jit(jax.vmap(step, in_axes=(0, 0, *data_axes, None, None)),
                       donate_argnums=(0, 1) if donate else ())
    kw: dict[str, Any] = {}
    if shard is not None:
        p_sh, o_sh, b_sh = shard
        data_sh: tuple[Any, ...] = (b_sh,)
        if from_table:
            data_sh = table_shardings(b_sh), jax.tree.leaves(b_sh)[0]
        kw = dict(in_shardings=(p_sh, o_sh, *data_sh, None, None), out_shardings=(p_sh, o_sh, None))
    return jax.jit(run_from_table if from_table else run, donate_argnums=(0, 1) if donate else (), **kw)


def table_shardings(batch_shardings: Any) -> Any:
    """A frame table's shardings for a batch's: the whole table on every device (rows are gathered by
    each device's slice of the indices)."""
    return jax.tree.map(lambda s: NamedSharding(s.mesh, P()), batch_shardings)


def step_flops(train_step: Callable, *args: Any) -> float | None:
    """XLA's FLOP count of one compiled step (all devices together, as XLA reports it), or None."""
    try:
        cost = train_step.lower(*args).compile().cost_analysis()
        if isinstance(cost, list):
            cost = cost[0] if cost else None
        return float(cost["flops"]) if cost and cost.get("flops") else None
    except Exception:  # noqa: BLE001 - cost analysis is best-effort on some backends
        return None


def analytic_flops(cfg: policy.PolicyConfig, params: dict, mask: dict[str, bool], batch: int) -> float:
    """6 N T for the trainable part + 2 N T for the frozen forward (T = tokens through each module):
    a fallback for MFU when XLA gives no cost analysis (ignores attention's T^2 term)."""
    n = {k: policy.count_params(v) for k, v in params.items()}
    emb = cfg.language.vocab_size * cfg.language.hidden_size       # embedding lookups are not matmuls
    t_vis = cfg.num_vision_tokens
    t_lm = cfg.prefix_len + cfg.chunk
    per = {"vision": t_vis, "projector": t_vis, "language": t_lm, "head": cfg.chunk * max(cfg.head.passes, 1)}
    tot = 0.0
    for k, v in n.items():
        v = v - emb if k == "language" else v
        tot += (6.0 if mask[k] else 2.0) * max(v, 0) * per[k]
    return tot * batch


def replace_total_steps(opt_cfg: optim.AdamWConfig, total: int) -> optim.AdamWConfig:
    return dataclasses.replace(opt_cfg, total_steps=max(int(total), opt_cfg.warmup_steps, 1))
