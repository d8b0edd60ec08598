"""Run-time geometry of the scripted expert, in JAX (one world; `jax.vmap` batches it).

Rotations, the servo that turns a target pose into a 7-D OSC_POSE action, and queries against the
scene's collision boxes at their current poses (all LIBERO objects and fixtures are unions of boxes):
the highest surface under a disc, and which gripper probe points would sit inside a box.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

UP = jnp.array([0.0, 0.0, 1.0])
POS_SCALE, ROT_SCALE = 0.05, 0.5   # robosuite OSC_POSE: metres / radians per unit action


def normalize(v: jax.Array, eps: float = 1e-9) -> jax.Array:
    return v / jnp.maximum(jnp.linalg.norm(v, axis=-1, keepdims=True), eps)


def horizontal(v: jax.Array) -> jax.Array:
    return normalize(v * jnp.array([1.0, 1.0, 0.0]))


def frame(x: jax.Array, z: jax.Array) -> jax.Array:
    """Rotation whose columns are x (re-orthogonalised against z), z cross x, z."""
    z = normalize(z)
    x = normalize(x - (x @ z) * z)
    return jnp.stack([x, jnp.cross(z, x), z], axis=1)


def grip_frame(finger: jax.Array, approach: jax.Array, current: jax.Array, site_finger: jax.Array,
               site_approach: jax.Array) -> jax.Array:
    """Eef site rotation that puts the site's finger axis along +-`finger` and its approach axis along
    `approach`; of the two signs (a parallel gripper is symmetric) the one nearer `current`."""
    site = frame(site_finger, site_approach)             # the same axes in the site frame
    a = frame(finger, approach) @ site.T                 # columns: finger, approach x finger, approach
    b = frame(-finger, approach) @ site.T
    # trace(R_target R^T) grows as the rotation between them shrinks.
    return jnp.where(jnp.trace(a @ current.T) >= jnp.trace(b @ current.T), a, b)


def axis_angle(R: jax.Array) -> jax.Array:
    """log map: rotation vector of R (angles up to about pi)."""
    cos = jnp.clip((jnp.trace(R) - 1.0) * 0.5, -1.0, 1.0)
    angle = jnp.arccos(cos)
    v = 0.5 * jnp.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s = jnp.sin(angle)
    scale = jnp.where(s > 1e-4, angle / jnp.maximum(s, 1e-4), 1.0)
    return v * scale


def rotation(axis: jax.Array, angle: jax.Array) -> jax.Array:
    a = normalize(axis)
    k = jnp.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return jnp.eye(3) + jnp.sin(angle) * k + (1.0 - jnp.cos(angle)) * (k @ k)


def servo(eef: jax.Array, R: jax.Array, target: jax.Array, R_target: jax.Array, grip: jax.Array,
          vmax: jax.Array, gain: float = 1.5, rot_gain: float = 1.5) -> jax.Array:
    """OSC_POSE action toward a pose: a P step (gain 1.5: the OSC is critically damped at gain 1, mildly
    underdamped here, and gravity / posture torques leave less steady error) capped at `vmax` metres per
    step, rotation capped at 0.5 rad per step."""
    d = gain * (target - eef)
    n = jnp.linalg.norm(d)
    d = d * jnp.minimum(1.0, vmax / jnp.maximum(n, 1e-9))
    w = rot_gain * axis_angle(R_target @ R.T)
    wn = jnp.linalg.norm(w)
    w = w * jnp.minimum(1.0, ROT_SCALE / jnp.maximum(wn, 1e-9))
    return jnp.concatenate([d / POS_SCALE, w / ROT_SCALE, jnp.atleast_1d(grip)])


def rotation_error(R_target: jax.Array, R: jax.Array) -> jax.Array:
    return jnp.linalg.norm(axis_angle(R_target @ R.T))


def box_aabbs(geom_xpos: jax.Array, geom_xmat: jax.Array, boxes: jax.Array, size: jax.Array):
    """World centres [B, 3], rotations [B, 3, 3] and axis-aligned half extents [B, 3] of the scene boxes."""
    c, R = geom_xpos[boxes], geom_xmat[boxes].reshape(-1, 3, 3)
    half = jnp.einsum("bij,bj->bi", jnp.abs(R), size)
    return c, R, half


def surface_height(centres: jax.Array, half: jax.Array, ignore: jax.Array, xy: jax.Array, radius: jax.Array,
                   floor: jax.Array, below: jax.Array | float = jnp.inf) -> jax.Array:
    """Top of the highest box whose footprint meets the square of half side `radius` around `xy`, whose
    top is under `below` (not a roof), and that is not ignored; `floor` if none."""
    near = jnp.all(jnp.abs(centres[:, :2] - xy) < half[:, :2] + radius, axis=1)
    top = centres[:, 2] + half[:, 2]
    ok = near & ~ignore & (top < below)
    return jnp.maximum(floor, jnp.max(jnp.where(ok, top, -jnp.inf)))


def points_in_boxes(points: jax.Array, centres: jax.Array, R: jax.Array, size: jax.Array, ignore: jax.Array,
                    margin: float = 0.003) -> jax.Array:
    """[P] bool: the point lies inside some box not ignored (boxes grown by `margin`). The box-frame
    coordinates are summed out by hand rather than by an einsum: all elementwise, XLA fuses it into the
    reduction over boxes instead of materialising [P, B, 3] (23x less scratch memory for 20k points)."""
    d = points[:, None, :] - centres[None]                                     # [P, B, 3]
    inside = ~ignore[None]
    for i in range(3):
        local = d[..., 0] * R[None, :, 0, i] + d[..., 1] * R[None, :, 1, i] + d[..., 2] * R[None, :, 2, i]
        inside = inside & (jnp.abs(local) < size[None, :, i] + margin)
    return jnp.any(inside, axis=1)
