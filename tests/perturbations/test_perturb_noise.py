"""Sensor-noise axis: the corruptions against OpenCV and across severities, and in the env: agentview only."""
from __future__ import annotations

from types import SimpleNamespace

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_tasks.sim.perturbation import Perturbation
from perturbations import base, noise

KIND = {name: i for i, name in enumerate(noise.CORRUPTIONS)}
RANDOM = ("motion_blur", "fog", "glass_blur")   # the corruptions that draw from the seed


def _synthetic(seed: int, size: int = 128) -> np.ndarray:
    """A test image with detail at every scale: gratings of several frequencies, flat patches, grain
    (the gratings' frequencies in cycles per 128 px, whatever the size)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size] / 128
    img = np.zeros((size, size, 3))
    for f in (2, 5, 11, 23, 40):
        for c in range(3):
            phase = 2 * np.pi * f * (xx * rng.uniform(0.5, 1) + yy * rng.uniform(-1, 1)) + rng.uniform(0, 6)
            img[..., c] += np.sin(phase)
    for _ in range(12):
        y0, x0 = rng.integers(0, size - 20, 2)
        h, w = rng.integers(5, 30, 2)
        img[y0:y0 + h, x0:x0 + w] = rng.uniform(-3, 3, 3)
    img += rng.normal(0, 0.2, img.shape)
    return ((img - img.min()) / np.ptp(img) * 255).astype(np.uint8)


def _hf_energy(img: np.ndarray) -> float:
    """Mean squared Laplacian of the grey image (high-frequency energy)."""
    x = img.astype(np.float64).mean(-1)
    lap = 4 * x[1:-1, 1:-1] - x[:-2, 1:-1] - x[2:, 1:-1] - x[1:-1, :-2] - x[1:-1, 2:]
    return float((lap ** 2).mean())


_apply = jax.jit(noise.apply)


@pytest.fixture(scope="module")
def every_severity():
    """Each corruption at severities 1..10 of the same image with seed 11, then the identity and three
    corruptions with another seed: one batch, one compiled call (and its image rotated by 180 degrees)."""
    img = _synthetic(0, size=256)   # the tables' own render size: no resampling
    kinds = np.repeat(np.arange(1, len(noise.CORRUPTIONS)), noise.SEVERITIES)
    sevs = np.tile(np.arange(1, noise.SEVERITIES + 1), len(noise.CORRUPTIONS) - 1)
    seeds = np.full(len(kinds), 11)
    extra = [(0, 0, 0)] + [(KIND[k], 5, 12) for k in RANDOM]
    kinds, sevs, seeds = (np.concatenate([a, [e[i] for e in extra]]) for i, a in enumerate((kinds, sevs, seeds)))
    params = {"kind": jnp.asarray(kinds, jnp.int32), "severity": jnp.asarray(sevs, jnp.int32),
              "seed": jnp.asarray(seeds, jnp.uint32)}
    run = lambda x: np.asarray(_apply(jnp.broadcast_to(jnp.asarray(x), (len(kinds),) + x.shape), params))  # noqa: E731
    out, flipped = run(img), run(img[::-1, ::-1])
    main = seeds == 11
    pick = lambda arr, k: arr[main & (kinds == KIND[k])]  # noqa: E731
    return SimpleNamespace(img=img, out={k: pick(out, k) for k in noise.CORRUPTIONS[1:]},
                           flipped={k: pick(flipped, k) for k in noise.CORRUPTIONS[1:]},
                           identity=out[~main][0], other_seed=dict(zip(RANDOM, out[~main][1:])),
                           again=lambda: run(img), all_out=out)


@pytest.mark.parametrize("sigma", [1.0, 2.5, 7.0, 10.0])
def test_gaussian_blur_matches_opencv(sigma):
    img = _synthetic(1).astype(np.float32) / 255.0
    k = 2 * noise.gaussian_radius(sigma) + 1          # scipy / skimage truncate at 4 sigma, edges repeat
    ref = cv2.GaussianBlur(img, (k, k), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REPLICATE)
    ours = np.asarray(noise.gaussian_blur(jnp.asarray(img), sigma))
    np.testing.assert_allclose(ours, ref, atol=2e-5)


def test_gaussian_blur_severities_match_opencv(every_severity):
    img = every_severity.img.astype(np.float32) / 255.0
    for sev, ours in enumerate(every_severity.out["gaussian_blur"], start=1):
        sigma = float(noise.GAUSS_SIGMA[sev - 1])
        k = 2 * noise.gaussian_radius(sigma) + 1
        ref = cv2.GaussianBlur(img, (k, k), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REPLICATE)
        ref = np.round(np.clip(ref, 0, 1) * 255)
        assert np.abs(ours.astype(int) - ref).max() <= 1, sev


@pytest.mark.parametrize("kind", ["motion_blur", "gaussian_blur", "zoom_blur", "glass_blur"])
def test_high_frequency_energy_falls_with_severity(every_severity, kind):
    hf = np.array([_hf_energy(x) for x in every_severity.out[kind]])
    floor = 2.0   # uint8 rounding alone leaves ~0.6 here
    # Never rises from one severity to the next (5% slack; 30% for zoom: the reference's zoom table
    # alternates factor steps of 0.01 / 0.02 / 0.03, so odd and even severities blur unevenly), and falls
    # from level to level (two severities each; zoom saturates at levels 4-5) until it hits the floor.
    slack = 1.3 if kind == "zoom_blur" else 1.05
    assert np.all(hf[1:] <= hf[:-1] * slack + 0.1), hf.round(1)
    levels = hf.reshape(5, 2).mean(1)
    assert all(b < a * (slack - 0.2) or a < floor for a, b in zip(levels[:-1], levels[1:])), levels.round(1)
    assert hf[0] < _hf_energy(every_severity.img) and hf[-1] < 0.1 * _hf_energy(every_severity.img)


def test_fog_contrast_falls_with_severity(every_severity):
    """Fog adds the same haze to an image and to its 180-degree rotation (same maximum), so their difference
    is the image's own contrast left through the fog: it must fall at every severity."""
    diff = every_severity.out["fog"].astype(float) - every_severity.flipped["fog"]
    contrast = diff.reshape(noise.SEVERITIES, -1).std(1)
    own = (every_severity.img.astype(float) - every_severity.img[::-1, ::-1]).std()
    assert np.all(np.diff(contrast) < 0) and contrast[0] < own, contrast.round(2)
    expected = own * (1 / (1 + noise.FOG[:, 0]))          # x -> (x + s haze) m / (m + s), m = 1 here
    assert every_severity.img.max() == 255
    np.testing.assert_allclose(contrast, expected, rtol=0.05)


def _area_half(img: np.ndarray) -> np.ndarray:
    return cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2), interpolation=cv2.INTER_AREA)


@pytest.mark.parametrize("kind", ["gaussian_blur", "motion_blur", "fog", "glass_blur"])
def test_strength_is_defined_at_256_px(kind):
    """Corrupting a 128 px render equals corrupting the 256 px render and downscaling it (what the
    reference's 256 px agentview then a policy's resize gives), up to the corruption's own randomness;
    unscaled pixel parameters would blur the 128 px image twice as hard."""
    big = _synthetic(3, size=256)
    big[:16, :16] = 255             # a flat white patch keeps the image maximum (fog's scale) through the resize
    small = _area_half(big)
    params = lambda n: {"kind": jnp.full(n, KIND[kind], jnp.int32), "severity": jnp.full(n, 6, jnp.int32),  # noqa: E731
                        "seed": jnp.full(n, 7, jnp.uint32)}
    ref = _area_half(np.asarray(noise.apply(jnp.asarray(big)[None], params(1)))[0]).astype(float)
    ours = np.asarray(noise.apply(jnp.asarray(small)[None], params(1)))[0].astype(float)
    err = np.abs(ours - ref).mean()
    # The old behaviour: the table's pixels applied to the 128 px image as they are.
    if kind == "gaussian_blur":
        x = small.astype(np.float32) / 255
        k = 2 * noise.gaussian_radius(6.0) + 1
        unscaled = np.round(np.clip(cv2.GaussianBlur(x, (k, k), 6.0, borderType=cv2.BORDER_REPLICATE), 0, 1) * 255)
        assert np.abs(unscaled - ref).mean() > 2 * err, (err, np.abs(unscaled - ref).mean())
    bound = {"gaussian_blur": 1.5, "motion_blur": 6.0, "fog": 4.0, "glass_blur": 8.0}[kind]
    assert err < bound, err
    assert _hf_energy(ours.astype(np.uint8)) < _hf_energy(small) or kind == "fog"


def test_the_tables_apply_unscaled_at_256_px():
    img = _synthetic(4, size=256).astype(np.float32) / 255
    out = np.asarray(noise.apply(jnp.asarray(_synthetic(4, size=256))[None],
                                 {"kind": jnp.array([KIND["gaussian_blur"]]), "severity": jnp.array([4]),
                                  "seed": jnp.zeros(1, jnp.uint32)}))[0]
    k = 2 * noise.gaussian_radius(4.0) + 1
    ref = np.round(np.clip(cv2.GaussianBlur(img, (k, k), 4.0, borderType=cv2.BORDER_REPLICATE), 0, 1) * 255)
    assert noise.reference_shape(256, 256) == (256, 256) and np.abs(out.astype(int) - ref).max() <= 1


def test_redraw_gives_each_frame_its_own_draw():
    """`redraw` 1 (the reference protocol) folds the frame into the seed: another frame, another blur angle /
    fog / shuffle; redraw 0 and no frame keep one draw per episode, bit for bit as before."""
    img = jnp.asarray(_synthetic(5, size=64))[None].repeat(2, 0)
    base = {"kind": jnp.full(2, KIND["motion_blur"]), "severity": jnp.full(2, 6), "seed": jnp.full(2, 9, jnp.uint32)}
    plain = np.asarray(_apply(img, base))
    at = lambda redraw, frame: np.asarray(_apply(img, {**base, "redraw": jnp.full(2, redraw),  # noqa: E731
                                                       "frame": jnp.full(2, frame)}))
    np.testing.assert_array_equal(at(0, 3), plain)
    np.testing.assert_array_equal(at(0, 7), plain)
    f3, f7 = at(1, 3), at(1, 7)
    np.testing.assert_array_equal(f3, at(1, 3))                            # reproducible
    assert np.abs(f3.astype(int) - f7).mean() > 0.5 and np.abs(f3.astype(int) - plain).mean() > 0.5


def test_level_zero_is_bit_exact_and_seeds_are_deterministic(every_severity):
    np.testing.assert_array_equal(every_severity.again(), every_severity.all_out)
    np.testing.assert_array_equal(every_severity.identity, every_severity.img)
    for k in RANDOM:
        other, same = every_severity.other_seed[k], every_severity.out[k][4]
        assert np.abs(other.astype(int) - same).mean() > 0.5, k


def test_sample_levels_and_bad_input():
    keys = jax.random.split(jax.random.PRNGKey(0), 400)
    every = jax.jit(lambda ks: [jax.vmap(lambda k: noise.sample(k, lv))(ks).image for lv in range(1, 6)])(keys)
    for level in range(1, 6):
        p = every[level - 1]
        assert set(np.unique(p["severity"])) == {2 * level - 1, 2 * level}
        assert set(np.unique(p["kind"])) == set(range(1, len(noise.CORRUPTIONS)))
    a, b = noise.sample(keys[0], 3), noise.sample(keys[0], 3)
    jax.tree.map(np.testing.assert_array_equal, a, b)
    assert int(noise.sample(keys[0], 0).image["kind"]) == 0
    with pytest.raises(ValueError, match="level"):
        noise.sample(keys[0], 7)
    with pytest.raises(ValueError, match="uint8"):
        noise.apply(jnp.zeros((2, 8, 8, 3), jnp.float32), noise.identity().image)
    with pytest.raises(ValueError, match="lack"):
        noise.apply(jnp.zeros((2, 8, 8, 3), jnp.uint8), {"kind": jnp.zeros(2, jnp.int32)})


# -- in the env: rendering only (the transform never touches the physics, so no settling steps) ----

@pytest.fixture(scope="module")
def sim():
    from mjx_tasks.sim.batched import BatchedEnv, RenderConfig
    from mjx_tasks.sim.env import EnvConfig, LiberoEnv

    env = LiberoEnv(EnvConfig(suite="libero_spatial", tasks=(0, 1), settle_steps=0), num_worlds=2)
    benv = BatchedEnv(env, RenderConfig(resolution=128), image_transform=noise.apply)
    tasks, inits, key = jnp.array([0, 1]), jnp.array([0, 3]), jax.random.PRNGKey(0)
    plain = jax.jit(lambda k: benv.reset(k, tasks, inits))(key)
    # The perturbed reset also applies the transform to the clean images, for comparison (one compile).
    perturbed = jax.jit(lambda k, p, clean: (benv.reset(k, tasks, inits, perturbation=p),
                                             noise.apply(clean, p.image)))
    return SimpleNamespace(env=env, plain=plain, si=base.scene_info(env),
                           reset=lambda p: perturbed(key, p, plain.obs["agentview"]))


def test_noise_changes_only_the_agentview(sim):
    tasks, eps = jnp.array([0, 1]), jnp.array([0, 3])
    zero, _ = sim.reset(base.batch(noise, jax.random.PRNGKey(1), 0, sim.si, tasks, eps))
    for k in ("agentview", "wrist"):
        np.testing.assert_array_equal(np.asarray(zero.obs[k]), np.asarray(sim.plain.obs[k]))
    fog = {"kind": jnp.array([0, KIND["fog"]]), "severity": jnp.array([0, 6]), "seed": jnp.array([0, 5], jnp.uint32)}
    s, expected = sim.reset(Perturbation(image=fog))                # world 0 clean, world 1 fogged
    ag, clean = np.asarray(s.obs["agentview"]), np.asarray(sim.plain.obs["agentview"])
    np.testing.assert_array_equal(ag, np.asarray(expected))
    np.testing.assert_array_equal(ag[0], clean[0])
    assert np.abs(ag[1].astype(int) - clean[1]).mean() > 10
    np.testing.assert_array_equal(np.asarray(s.obs["wrist"]), np.asarray(sim.plain.obs["wrist"]))
    np.testing.assert_array_equal(np.asarray(s.data.qpos), np.asarray(sim.plain.data.qpos))
