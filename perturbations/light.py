"""Lighting axis: per-world light colour, direction, position and shadows (LIBERO-Plus "Light Conditions").

The reference swaps in one of ~1,000 pre-generated scene files whose <light> elements differ in
diffuse, direction, specular and position (and shadows); those files are not public, so the ranges
follow its published summary (diffuse scaled ~0.2x to 2x, directions tilted up to ~60 deg). Per world,
with one strength u uniform in the upper three quarters of the level's fifth, u in [(L-0.75)/5, L/5]
(so level 1 always changes something):
  diffuse   every light's diffuse times 2**u (brighter) or 0.2**u (darker), one coin per world;
  specular  times an independent factor of the same law;
  ambient   every light gets a grey ambient of u * [0, 0.25] (scene lights have none);
  direction each light's direction tilted from its own by u * 60 deg, about a random horizontal axis;
  position  each light moved horizontally by up to u * 1 m (spot and point lights; a directional light
            has no position that matters);
  shadows   each light casts shadows with probability u (the MJWarp renderer reads this per world, but
            only in a renderer built with shadows on: RenderConfig(shadows=True)).
All draws are per light (lights vary independently within a world) except the brighter/darker coin.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from mjx_tasks.sim.perturbation import Perturbation
from perturbations.base import SceneInfo, check_level
from perturbations.camera import axis_angle_quat, rotate

NAME = "light"
DIFFUSE_UP, DIFFUSE_DOWN = 2.0, 0.2   # extreme factors at u = 1
AMBIENT_MAX = 0.25
TILT_MAX_DEG = 60.0
SHIFT_MAX = 1.0                       # m, horizontal
FIELDS = ("light_diffuse", "light_specular", "light_ambient", "light_dir", "light_pos", "light_castshadow")


def identity(scene: SceneInfo) -> Perturbation:
    m = scene.mj_model
    if m.nlight == 0:
        raise ValueError("the scene has no lights to perturb")
    model = {f: jnp.asarray(getattr(m, f), jnp.float32) for f in FIELDS if f != "light_castshadow"}
    model["light_castshadow"] = jnp.asarray(m.light_castshadow, bool)
    return Perturbation(model=model)


def _factor(key: jax.Array, u: jax.Array, shape=()) -> jax.Array:
    up = jax.random.bernoulli(key, 0.5, shape)
    return jnp.where(up, DIFFUSE_UP ** u, DIFFUSE_DOWN ** u)


def _tilt(key: jax.Array, d: jax.Array, degrees: jax.Array) -> jax.Array:
    """d turned by `degrees` about a random axis perpendicular to it (horizontal when d points down)."""
    az = jax.random.uniform(key, (), maxval=2 * jnp.pi)
    axis = jnp.array([jnp.cos(az), jnp.sin(az), 0.0])
    axis = axis - (axis @ d) * d                      # perpendicular to d: the turn is exactly `degrees` away
    axis = axis / jnp.maximum(jnp.linalg.norm(axis), 1e-6)
    out = rotate(axis_angle_quat(axis, degrees), d)
    return out / jnp.linalg.norm(out)


def sample(key: jax.Array, level: int, scene: SceneInfo) -> Perturbation:
    level = check_level(level)
    base = identity(scene).model
    if level == 0:
        return Perturbation(model=base)
    n = base["light_pos"].shape[0]
    ku, kd, ks, ka, kt, kp, kc = jax.random.split(key, 7)
    u = (level - 1 + jax.random.uniform(ku, (), minval=0.25, maxval=1.0)) / 5
    diffuse = base["light_diffuse"] * _factor(kd, u)
    specular = base["light_specular"] * _factor(ks, u, (n, 1))
    ambient = base["light_ambient"] + u * jax.random.uniform(ka, (n, 1), maxval=AMBIENT_MAX)
    dirs = jax.vmap(_tilt, in_axes=(0, 0, None))(jax.random.split(kt, n), base["light_dir"], u * TILT_MAX_DEG)
    ang = jax.random.uniform(kp, (n,), maxval=2 * jnp.pi)
    radius = u * SHIFT_MAX * jnp.sqrt(jax.random.uniform(jax.random.fold_in(kp, 1), (n,)))
    pos = base["light_pos"] + jnp.stack([radius * jnp.cos(ang), radius * jnp.sin(ang), jnp.zeros(n)], -1)
    shadows = jax.random.bernoulli(kc, u, (n,))
    return Perturbation(model={"light_diffuse": diffuse, "light_specular": specular,
                               "light_ambient": jnp.broadcast_to(ambient, base["light_ambient"].shape),
                               "light_dir": dirs, "light_pos": pos, "light_castshadow": shadows})
