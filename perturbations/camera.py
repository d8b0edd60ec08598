"""Camera-viewpoint axis: only the agentview camera moves (LIBERO-Plus "Camera Viewpoints").

The reference moves the camera in this order (libero/envs/problems/*: `_setup_camera`), all rotations
applied in the world frame:
  V  orbit about the y-parallel axis through PIVOT = (0, 0, 0.8) by -V degrees (V = 15 tilts it up);
  H  orbit about the world z axis by H degrees;
  S  scale the distance from PIVOT by S (orientation kept);
  R  in-place yaw: the orientation turned about world z by R degrees (position kept);
  E  in-place pitch: the orientation turned about world y by -E degrees (position kept).
Each reference variant perturbs one group: an orbit (H, with V of 0 or 15 degrees), a distance scale S,
or an in-place turn (R and E together). Among its 1,599 camera variants the groups occur 992 : 313 : 294
and V = 15 in 549 of the 992 orbits; `sample` draws the group with those frequencies.

The reference's difficulty labels were measured after the fact, so the per-level ranges here are ours:
the magnitude of the drawn group is uniform in the level's fifth of the reference range,
  level L: |H| in 1 + 74 [(L-1)/5, L/5] deg,  S in 1.15 + 0.85 [(L-1)/5, L/5],  |R|, |E| in 2 + 8 [(L-1)/5, L/5] deg,
with random signs, so level 1 stays near the training view and level 5 reaches |H| = 75 deg, S = 2, |R|, |E| = 10 deg.
The perturbation is the camera's full per-world `cam_pos` / `cam_quat` (all cameras; only agentview's row differs).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco

from mjx_tasks.sim.perturbation import Perturbation
from perturbations.base import SceneInfo, check_level

NAME = "camera"
CAMERA = "agentview"
PIVOT = (0.0, 0.0, 0.8)
GROUP_FREQ = (992.0, 313.0, 294.0)     # orbit, scale, in-place turn (reference variant counts)
TILT_FREQ = 549.0 / 992.0              # orbits with V = 15 deg
TILT_DEG = 15.0
H_RANGE, S_RANGE, TURN_RANGE = (1.0, 75.0), (1.15, 2.0), (2.0, 10.0)


# -- rotations (quaternions w, x, y, z, as MuJoCo stores them) -----------------------------------

def axis_angle_quat(axis, degrees) -> jax.Array:
    axis = jnp.asarray(axis, jnp.float32)
    half = jnp.deg2rad(jnp.asarray(degrees, jnp.float32)) / 2
    return jnp.concatenate([jnp.cos(half)[None], jnp.sin(half) * axis / jnp.linalg.norm(axis)])


def quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
    aw, av, bw, bv = a[0], a[1:], b[0], b[1:]
    return jnp.concatenate([(aw * bw - av @ bv)[None], aw * bv + bw * av + jnp.cross(av, bv)])


def rotate(q: jax.Array, v: jax.Array) -> jax.Array:
    """v rotated by the unit quaternion q."""
    w, u = q[0], q[1:]
    t = 2.0 * jnp.cross(u, v)
    return v + w * t + jnp.cross(u, t)


def forward(quat: jax.Array) -> jax.Array:
    """A MuJoCo camera's viewing direction (its frame's -z axis) in the world."""
    return -rotate(quat, jnp.array([0.0, 0.0, 1.0], jnp.float32))


def agentview_pose(pos, quat, h, v, s, r, e) -> tuple[jax.Array, jax.Array]:
    """The reference's camera move (module docstring), angles in degrees; (0, 0, 1, 0, 0) is the identity."""
    pos, quat = jnp.asarray(pos, jnp.float32), jnp.asarray(quat, jnp.float32)
    pivot = jnp.asarray(PIVOT, jnp.float32)
    y, z = jnp.array([0.0, 1.0, 0.0]), jnp.array([0.0, 0.0, 1.0])
    qv = axis_angle_quat(y, -jnp.asarray(v, jnp.float32))
    pos, quat = pivot + rotate(qv, pos - pivot), quat_mul(qv, quat)
    qh = axis_angle_quat(z, h)
    pos, quat = rotate(qh, pos), quat_mul(qh, quat)   # the z axis through the world origin holds the pivot
    pos = pivot + s * (pos - pivot)
    quat = quat_mul(axis_angle_quat(z, r), quat)
    quat = quat_mul(axis_angle_quat(y, -jnp.asarray(e, jnp.float32)), quat)
    return pos, quat / jnp.linalg.norm(quat)


# -- the axis --------------------------------------------------------------------------------------

def camera_id(m: mujoco.MjModel) -> int:
    c = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, CAMERA)
    if c < 0:
        raise ValueError(f"the scene has no {CAMERA!r} camera")
    if m.cam_bodyid[c] != 0 or m.cam_mode[c] != mujoco.mjtCamLight.mjCAMLIGHT_FIXED:
        raise ValueError(f"{CAMERA!r} must be a fixed camera of the world body to be moved in world coordinates")
    return int(c)


def identity(scene: SceneInfo) -> Perturbation:
    m = scene.mj_model
    return Perturbation(model={"cam_pos": jnp.asarray(m.cam_pos, jnp.float32),
                               "cam_quat": jnp.asarray(m.cam_quat, jnp.float32)})


def draw(key: jax.Array, level: int) -> jax.Array:
    """(H, V, S, R, E) for one world at `level` (see the module docstring)."""
    level = check_level(level)
    if level == 0:
        return jnp.array([0.0, 0.0, 1.0, 0.0, 0.0], jnp.float32)
    kg, kt, ku, ks = jax.random.split(key, 4)
    group = jax.random.choice(kg, 3, p=jnp.asarray(GROUP_FREQ) / sum(GROUP_FREQ))
    u = jax.random.uniform(ku, (3,), minval=(level - 1) / 5, maxval=level / 5)
    sign = jnp.where(jax.random.bernoulli(ks, 0.5, (3,)), 1.0, -1.0)
    lerp = lambda rng, x: rng[0] + (rng[1] - rng[0]) * x  # noqa: E731
    orbit, scale, turn = group == 0, group == 1, group == 2
    h = jnp.where(orbit, sign[0] * lerp(H_RANGE, u[0]), 0.0)
    v = jnp.where(orbit & jax.random.bernoulli(kt, TILT_FREQ), TILT_DEG, 0.0)
    s = jnp.where(scale, lerp(S_RANGE, u[0]), 1.0)
    r = jnp.where(turn, sign[1] * lerp(TURN_RANGE, u[1]), 0.0)
    e = jnp.where(turn, sign[2] * lerp(TURN_RANGE, u[2]), 0.0)
    return jnp.stack([h, v, s, r, e]).astype(jnp.float32)


def sample(key: jax.Array, level: int, scene: SceneInfo) -> Perturbation:
    if check_level(level) == 0:
        return identity(scene)
    m = scene.mj_model
    c = camera_id(m)
    h, v, s, r, e = draw(key, level)
    pos, quat = agentview_pose(m.cam_pos[c], m.cam_quat[c], h, v, s, r, e)
    base = identity(scene).model
    return Perturbation(model={"cam_pos": base["cam_pos"].at[c].set(pos), "cam_quat": base["cam_quat"].at[c].set(quat)})
