"""Batched camera images from the MuJoCo-Warp ray-tracing renderer.

A render context holds per-world buffers, so it is built once per (scene, number of worlds, cameras,
resolution) and threaded through the jitted code as `ctx = renderer.rc.pytree()`.

Image orientation: row 0 is the top of the image and column 0 its left, as a person sees the scene
from the camera. robosuite's `agentview_image` (and every LIBERO dataset made with it) is this image
flipped vertically (OpenGL's bottom-up row order); `tests/sim/test_render.py` checks that relation.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from mjx_tasks.assets.meshes import VISUAL_GROUPS


class Renderer:
    def __init__(self, m: mujoco.MjModel, nworld: int, cameras: tuple[str, ...], resolution: int = 128,
                 *, shadows: bool = False, per_world_fovy: bool = False):
        ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, c) for c in cameras]
        missing = [c for c, i in zip(cameras, ids) if i < 0]
        if missing:
            raise ValueError(f"camera(s) {missing} not in the scene; it has "
                             f"{[mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(m.ncam)]}")
        if resolution < 8:
            raise ValueError(f"resolution must be >= 8 px, got {resolution}")
        self.cameras, self.cam_ids, self.resolution, self.nworld = tuple(cameras), ids, resolution, nworld
        active = [i in ids for i in range(m.ncam)]
        self.rc = mjx.create_render_context(
            m, nworld=nworld, cam_res=(resolution, resolution), cam_active=active,
            render_rgb=True, render_depth=False, use_textures=True, use_shadows=shadows,
            enabled_geom_groups=list(VISUAL_GROUPS), use_precomputed_rays=not per_world_fovy,
            enable_backface_culling=False)
        from mujoco.mjx.warp import render_context

        warp_rc = render_context.get(self.rc.pytree())
        adr = warp_rc.rgb_adr.numpy()  # one entry per active camera, in model order
        order = sorted(ids)
        self._adr = [int(adr[order.index(i)]) for i in ids]

    def __call__(self, model_fn, world_args, dx: mjx.Data) -> tuple[jax.Array, mjx.Data]:
        """uint8 [B, cams, H, W, 3] for a batch of worlds: dx batched on axis 0, and each world's model
        `model_fn(world_args[i])` (per-world model fields: camera, lights, materials, body poses)."""
        ctx = self.rc.pytree()

        def one(args, d):
            mx = model_fn(args)
            d = mjx.refit_bvh(mx, d, ctx)
            rgb, _, d = mjx.render(mx, d, ctx)
            return rgb, d

        rgb, dx = jax.vmap(one)(world_args, dx)
        n = self.resolution * self.resolution
        images = [unpack_rgb(jax.lax.dynamic_slice_in_dim(rgb, a, n, axis=rgb.ndim - 1), self.resolution)
                  for a in self._adr]
        return jnp.stack(images, axis=-4), dx


def unpack_rgb(packed: jax.Array, res: int) -> jax.Array:
    """uint32 pixels (B in the low byte, then G, R) -> uint8 [..., H, W, 3]."""
    packed = packed.astype(jnp.uint32)
    rgb = jnp.stack([(packed >> 16) & 0xFF, (packed >> 8) & 0xFF, packed & 0xFF], axis=-1).astype(jnp.uint8)
    return rgb.reshape(packed.shape[:-1] + (res, res, 3))


def to_reference_orientation(images: np.ndarray) -> np.ndarray:
    """Our upright images -> robosuite's `*_image` observation layout (vertically flipped)."""
    return np.asarray(images)[..., ::-1, :, :]
