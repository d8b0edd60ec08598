"""Sensor-noise axis: image corruptions of the agentview camera, in JAX inside the rollout.

LIBERO-Plus ("Sensor Noise", envs/env_wrapper.py) corrupts the agentview image with one of five
ImageNet-C style corruptions at one of 10 severities. The severity tables below are the reference's:
  1 motion blur   ImageMagick-style: a one-sided Gaussian line kernel of 2*radius+1 taps, (radius, sigma)
                  from (5, 2) to (35, 20), at an angle drawn uniformly in [-45, 45] deg (symmetric, so that
                  robosuite's upside-down image rows do not change the distribution);
  2 Gaussian blur sigma 1 .. 10 px (truncated at 4 sigma, edge pixels repeated, as scipy/skimage do);
  3 zoom blur     the mean of the image and its centre zooms by factors 1 .. 1.10 (severity 1) up to
                  1 .. 1.55 (severity 10);
  4 fog           a plasma fractal (diamond-square, 256 px map) added with strength 0.5 .. 5 and the image
                  rescaled so its maximum stays (ImageNet-C's fog);
  5 glass blur    Gaussian blur, local pixel shuffles of up to +-max_delta px, Gaussian blur again.
Differences from the reference, on purpose: the random draws (blur angle, fog fractal, glass shuffle) come
from the episode's key, so a world's corruption is the same in every frame and the same for the same key
(the reference draws anew every frame: a world with `redraw` 1, as the reference protocol sets, folds the
frame's step count into its seed, so each frame gets its own draw, still reproducible); the glass shuffle moves every pixel by its own random offset at
once (the reference swaps pixel pairs one after another); results are rounded, not truncated, to uint8.
Strength is defined at the reference's 256 px agentview render, whatever the render size: the tables are
its pixels at 256 px, so an image of another size is resampled to 256 px wide (bilinear), corrupted
there, and resampled back (area), as the reference's corrupted 256 px image resized for a policy would
be. At 256 px nothing is resampled.

Levels: each corruption's 10 severities spread over the 5 levels, level L -> severity 2L-1 or 2L; the
corruption is drawn uniformly per world. `apply(images, params)` is the `BatchedEnv(image_transform=)`.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mjx_tasks.sim.perturbation import Perturbation
from perturbations.base import SceneInfo, check_level

NAME = "noise"
CORRUPTIONS = ("none", "motion_blur", "gaussian_blur", "zoom_blur", "fog", "glass_blur")
SEVERITIES = 10
_HI = jax.lax.Precision.HIGHEST  # blur matrices: full float32 on GPUs too (no TF32)

MOTION = np.array([(5, 2), (8, 3), (10, 4), (12, 5), (15, 6), (18, 8), (20, 10), (25, 12), (30, 15), (35, 20)],
                  np.float32)
GAUSS_SIGMA = np.arange(1, 11, dtype=np.float32)
ZOOM = np.array([(1.11, 0.01), (1.16, 0.01), (1.21, 0.02), (1.26, 0.02), (1.31, 0.03),
                 (1.36, 0.01), (1.41, 0.01), (1.46, 0.02), (1.51, 0.02), (1.56, 0.03)])  # (end, step) of the factors
FOG = np.array([(0.5, 3.0), (1.0, 2.8), (1.5, 2.5), (2.0, 2.2), (2.5, 2.0), (3.0, 1.8), (3.5, 1.6), (4.0, 1.5),
                (4.5, 1.4), (5.0, 1.3)], np.float32)                                  # (strength, wibble decay)
GLASS = np.array([(0.5, 1, 3), (0.7, 1, 3), (0.9, 2, 3), (1.0, 2, 2), (1.1, 3, 2), (1.3, 3, 2), (1.5, 4, 2),
                  (1.8, 4, 2), (2.2, 5, 1), (2.5, 5, 1)], np.float32)                 # (sigma, max_delta, iterations)
FOG_MAP = 256
REFERENCE_SIZE = 256   # px: the render width the severity tables are defined at (LIBERO-Plus's agentview)


def _zoom_table() -> tuple[np.ndarray, np.ndarray]:
    """Zoom factors per severity, padded to one length: (factors [10, n], valid mask [10, n])."""
    rows = [np.arange(1.0, end, step) for end, step in ZOOM]
    n = max(len(r) for r in rows)
    factors = np.ones((len(rows), n), np.float32)
    mask = np.zeros((len(rows), n), np.float32)
    for i, r in enumerate(rows):
        factors[i, :len(r)], mask[i, :len(r)] = r, 1.0
    return factors, mask


ZOOM_FACTORS, ZOOM_MASK = _zoom_table()


# -- corruptions on float images in [0, 1], [H, W, C] ----------------------------------------------

def gaussian_radius(sigma: float) -> int:
    """Kernel half-width for `sigma` (scipy/skimage: truncate at 4 sigma)."""
    return int(4.0 * float(sigma) + 0.5)


def _blur_matrix(n: int, sigma: jax.Array, max_radius: int) -> jax.Array:
    """[n, n] operator of a 1-D Gaussian blur with repeated edge pixels; sigma may be traced."""
    k = jnp.arange(-max_radius, max_radius + 1, dtype=jnp.float32)
    radius = jnp.floor(4.0 * sigma + 0.5)
    w = jnp.where(jnp.abs(k) <= radius, jnp.exp(-0.5 * (k / sigma) ** 2), 0.0)
    w = w / w.sum()
    rows = jnp.arange(n)[:, None]
    cols = jnp.clip(rows + k.astype(jnp.int32)[None, :], 0, n - 1)
    return jnp.zeros((n, n), jnp.float32).at[jnp.broadcast_to(rows, cols.shape), cols].add(
        jnp.broadcast_to(w, cols.shape))


def gaussian_blur(x: jax.Array, sigma, max_sigma: float = 10.0) -> jax.Array:
    """Separable Gaussian blur of [H, W, C]; `max_sigma` (static) bounds a traced `sigma`."""
    sigma = jnp.asarray(sigma, jnp.float32)
    r = gaussian_radius(max_sigma)
    bh, bw = _blur_matrix(x.shape[0], sigma, r), _blur_matrix(x.shape[1], sigma, r)
    x = jnp.einsum("ij,jwc->iwc", bh, x, precision=_HI)
    return jnp.einsum("kw,hwc->hkc", bw, x, precision=_HI)


def _sample_clamped(x: jax.Array, rows: jax.Array, cols: jax.Array) -> jax.Array:
    h, w = x.shape[:2]
    return x[jnp.clip(rows, 0, h - 1), jnp.clip(cols, 0, w - 1)]


def motion_blur(x: jax.Array, radius, sigma, angle_deg) -> jax.Array:
    """Mean of the image shifted by 0 .. 2*radius px along `angle_deg` (0 = +x, 90 = down), weighted by a
    one-sided Gaussian of `sigma` px; edges repeat."""
    taps = 2 * int(MOTION[:, 0].max()) + 1
    i = jnp.arange(taps, dtype=jnp.float32)
    n = 2.0 * jnp.ceil(jnp.asarray(radius, jnp.float32)) + 1.0
    w = jnp.where(i < n, jnp.exp(-0.5 * (i / sigma) ** 2), 0.0)
    w = w / w.sum()
    a = jnp.deg2rad(angle_deg)
    dx, dy = jnp.round(i * jnp.cos(a)).astype(jnp.int32), jnp.round(i * jnp.sin(a)).astype(jnp.int32)
    hh, ww = jnp.arange(x.shape[0])[:, None], jnp.arange(x.shape[1])[None, :]

    def tap(acc, t):
        return acc + w[t] * _sample_clamped(x, hh + dy[t], ww + dx[t]), None

    out, _ = jax.lax.scan(tap, jnp.zeros_like(x), jnp.arange(taps))
    return out


def _bilinear(x: jax.Array, rows: jax.Array, cols: jax.Array) -> jax.Array:
    r0, c0 = jnp.floor(rows), jnp.floor(cols)
    fr, fc = (rows - r0)[..., None], (cols - c0)[..., None]
    r0, c0 = r0.astype(jnp.int32), c0.astype(jnp.int32)
    top = _sample_clamped(x, r0, c0) * (1 - fc) + _sample_clamped(x, r0, c0 + 1) * fc
    bottom = _sample_clamped(x, r0 + 1, c0) * (1 - fc) + _sample_clamped(x, r0 + 1, c0 + 1) * fc
    return top * (1 - fr) + bottom * fr


def zoom(x: jax.Array, factor) -> jax.Array:
    """The image magnified by `factor` about its centre, cropped to its own size (bilinear)."""
    h, w = x.shape[:2]
    rows = (jnp.arange(h, dtype=jnp.float32)[:, None] - (h - 1) / 2) / factor + (h - 1) / 2
    cols = (jnp.arange(w, dtype=jnp.float32)[None, :] - (w - 1) / 2) / factor + (w - 1) / 2
    return _bilinear(x, jnp.broadcast_to(rows, (h, w)), jnp.broadcast_to(cols, (h, w)))


def zoom_blur(x: jax.Array, severity) -> jax.Array:
    """(image + sum of its zooms by the severity's factors) / (count + 1)."""
    factors, mask = jnp.asarray(ZOOM_FACTORS)[severity - 1], jnp.asarray(ZOOM_MASK)[severity - 1]

    def add(acc, fm):
        f, valid = fm
        return acc + valid * zoom(x, f), None

    total, _ = jax.lax.scan(add, x, (factors, mask))
    return total / (mask.sum() + 1.0)


def plasma(key: jax.Array, size: int, decay) -> jax.Array:
    """[size, size] diamond-square fractal on a torus, normalised to [0, 1]; `size` a power of two.
    The noise added at each subdivision is uniform with amplitude wibble**2, wibble starting at 100 and
    divided by `decay` per level (ImageNet-C's fog; a smaller decay keeps more fine detail)."""
    if size & (size - 1):
        raise ValueError(f"plasma map size must be a power of two, got {size}")
    a = jnp.zeros((size, size), jnp.float32)
    wibble, step = jnp.float32(100.0), size
    while step >= 2:
        half = step // 2
        key, kc, kt, kl = jax.random.split(key, 4)
        noise = lambda k, shape: wibble ** 2 * jax.random.uniform(k, shape, minval=-1.0, maxval=1.0)  # noqa: E731
        g = a[0::step, 0::step]                                   # corners
        sq = g + jnp.roll(g, -1, 0)
        sq = sq + jnp.roll(sq, -1, 1)
        a = a.at[half::step, half::step].set(sq / 4 + noise(kc, g.shape))
        c = a[half::step, half::step]                             # square centres
        top = c + jnp.roll(c, 1, 0) + g + jnp.roll(g, -1, 1)      # midpoints of the horizontal edges
        a = a.at[0::step, half::step].set(top / 4 + noise(kt, g.shape))
        left = c + jnp.roll(c, 1, 1) + g + jnp.roll(g, -1, 0)     # midpoints of the vertical edges
        a = a.at[half::step, 0::step].set(left / 4 + noise(kl, g.shape))
        step, wibble = half, wibble / decay
    a = a - a.min()
    return a / a.max()


def fog(x: jax.Array, strength, decay, key: jax.Array) -> jax.Array:
    h, w = x.shape[:2]
    size = max(FOG_MAP, 1 << int(np.ceil(np.log2(max(h, w)))))
    m = x.max()
    haze = plasma(key, size, decay)[:h, :w, None]
    return (x + strength * haze) * m / (m + strength)


def glass_blur(x: jax.Array, sigma, max_delta, iterations, key: jax.Array) -> jax.Array:
    """Blur, move every pixel to a random neighbour within +-max_delta px (`iterations` times), blur."""
    max_sigma = float(GLASS[:, 0].max())
    x = gaussian_blur(x, sigma, max_sigma)
    h, w = x.shape[:2]
    hh, ww = jnp.arange(h)[:, None], jnp.arange(w)[None, :]
    span = 2.0 * max_delta + 1.0
    for it, k in enumerate(jax.random.split(key, int(GLASS[:, 2].max()))):
        d = jnp.floor(jax.random.uniform(k, (2, h, w)) * span - max_delta).astype(jnp.int32)
        x = jnp.where(it < iterations, _sample_clamped(x, hh + d[0], ww + d[1]), x)
    return gaussian_blur(x, sigma, max_sigma)


# -- one image, picked by (kind, severity) ---------------------------------------------------------

def reference_shape(h: int, w: int) -> tuple[int, int]:
    """(H, W) of an h x w image resampled to the tables' REFERENCE_SIZE width."""
    return max(1, round(h * REFERENCE_SIZE / w)), REFERENCE_SIZE


def corrupt(image: jax.Array, kind, severity, seed) -> jax.Array:
    """uint8 [H, W, 3] -> uint8: corruption `kind` (index into CORRUPTIONS; 0 = none, bit-exact) at
    `severity` 1..10 as on a 256 px wide render (other sizes are resampled there and back), random
    draws from `seed` (uint32)."""
    kind = jnp.asarray(kind, jnp.int32)
    x = image.astype(jnp.float32) / 255.0
    h, w = image.shape[:2]
    ref = reference_shape(h, w)
    if (h, w) != ref:
        x = jax.image.resize(x, ref + image.shape[2:], "linear", antialias=False)
    y = _corrupt_float(x, kind, severity, seed)
    if (h, w) != ref:
        y = jax.image.resize(y, image.shape, "linear", antialias=True)   # area-like when shrinking
    out = jnp.round(jnp.clip(y, 0.0, 1.0) * 255.0).astype(jnp.uint8)
    return jnp.where(kind == 0, image, out)


def _corrupt_float(x: jax.Array, kind: jax.Array, severity, seed) -> jax.Array:
    """The corruption on a float image in [0, 1] at the tables' own pixels."""
    sev = jnp.clip(jnp.asarray(severity, jnp.int32), 1, SEVERITIES)
    key = jax.random.PRNGKey(jnp.asarray(seed, jnp.uint32))
    k_angle, k_fog, k_glass = jax.random.split(key, 3)
    i = sev - 1
    mo, fo, gl = jnp.asarray(MOTION)[i], jnp.asarray(FOG)[i], jnp.asarray(GLASS)[i]
    branches = [
        lambda x: x,
        lambda x: motion_blur(x, mo[0], mo[1], jax.random.uniform(k_angle, (), minval=-45.0, maxval=45.0)),
        lambda x: gaussian_blur(x, jnp.asarray(GAUSS_SIGMA)[i]),
        lambda x: zoom_blur(x, sev),
        lambda x: fog(x, fo[0], fo[1], k_fog),
        lambda x: glass_blur(x, gl[0], gl[1], gl[2], k_glass),
    ]
    return jax.lax.switch(jnp.clip(kind, 0, len(branches) - 1), branches, x)


def apply(images: jax.Array, params: dict) -> jax.Array:
    """The BatchedEnv image transform: uint8 [N, H, W, 3] with per-world params {"kind", "severity", "seed"}
    (each [N]; optional "redraw" with the env's "frame": a new draw every frame) -> uint8 [N, H, W, 3]."""
    images = jnp.asarray(images)
    if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != jnp.uint8:
        raise ValueError(f"images must be uint8 [N, H, W, 3], got {images.dtype} {images.shape}")
    missing = {"kind", "severity", "seed"} - set(params)
    if missing:
        raise ValueError(f"noise params lack {sorted(missing)}")
    kind = jnp.asarray(params["kind"])
    seed = jnp.asarray(params["seed"], jnp.uint32)
    if "redraw" in params and "frame" in params:   # BatchedEnv adds the frame: the worlds' step counts
        step = (jnp.asarray(params["frame"]) + 1).astype(jnp.uint32) * jnp.asarray(params["redraw"]).astype(jnp.uint32)
        seed = seed + step * jnp.uint32(0x9E3779B9)   # a distinct stream per frame; redraw 0 keeps the seed
    # A clean cell (every kind 0) skips the corruptions: under vmap all five are computed for every world.
    return jax.lax.cond(jnp.any(kind != 0),
                        lambda x: jax.vmap(corrupt)(x, kind, params["severity"], seed),
                        lambda x: x, images)


# -- the axis --------------------------------------------------------------------------------------

def identity(scene: SceneInfo | None = None) -> Perturbation:
    return Perturbation(image={"kind": jnp.zeros((), jnp.int32), "severity": jnp.zeros((), jnp.int32),
                               "seed": jnp.zeros((), jnp.uint32), "redraw": jnp.zeros((), jnp.int32)})


def sample(key: jax.Array, level: int, scene: SceneInfo | None = None) -> Perturbation:
    level = check_level(level)
    if level == 0:
        return identity(scene)
    kk, ks, kr = jax.random.split(key, 3)
    kind = jax.random.randint(kk, (), 1, len(CORRUPTIONS), dtype=jnp.int32)
    severity = 2 * level - 1 + jax.random.bernoulli(ks).astype(jnp.int32)
    return Perturbation(image={"kind": kind, "severity": severity, "seed": jax.random.bits(kr, (), jnp.uint32),
                               "redraw": jnp.zeros((), jnp.int32)})
