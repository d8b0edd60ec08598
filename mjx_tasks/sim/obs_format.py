"""What a policy sees: the env's observation turned into images + proprio in a policy's own conventions.

`--obs-format` is a preset name or `ORIENT-SIZE[-PROPRIO]`:
  ORIENT   upright  our renders as they are (row 0 = top of the scene, as a person sees it);
           flipud   robosuite's raw `*_image` orientation (OpenGL rows, bottom-up): what LIBERO's
                    HDF5 demonstrations store;
           rot180   robosuite's raw image rotated by 180 degrees (`img[::-1, ::-1]`), the standard
                    preprocessing of LIBERO-trained policies (OpenVLA / OpenVLA-OFT / openpi's LIBERO
                    examples); it equals our image mirrored left-right.
  SIZE     square side in pixels (the scene is rendered at this size unless --render-size says
           otherwise, then resized bilinearly with antialiasing).
  PROPRIO  eef8     [eef_pos (3), axis-angle of eef_quat (3), gripper_qpos (2)] (OpenVLA-OFT's and
                    openpi's LIBERO state; robosuite's quat2axisangle);
           joints9  [joint_pos (7), gripper_qpos (2)];
           none     no proprio.
Presets: `effvla` = upright-128-eef8 (what our training pipeline renders; the size follows the model),
`libero` = rot180-224-eef8, `libero-256` = rot180-256-eef8, `robosuite` = flipud-128-eef8.
Images are [N, n_cameras, S, S, 3] uint8 in camera order (agentview, wrist).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import jax
import jax.numpy as jnp

ORIENTATIONS = ("upright", "flipud", "rot180")
PROPRIO = {"eef8": 8, "joints9": 9, "none": 0}


@dataclass(frozen=True)
class ObsFormat:
    orientation: str = "upright"
    size: int = 128
    proprio: str = "eef8"
    cameras: tuple[str, ...] = ("agentview", "wrist")

    @property
    def proprio_dim(self) -> int:
        return PROPRIO[self.proprio]

    @property
    def name(self) -> str:
        return f"{self.orientation}-{self.size}-{self.proprio}"


PRESETS = {"effvla": ObsFormat("upright", 128, "eef8"), "libero": ObsFormat("rot180", 224, "eef8"),
           "libero-256": ObsFormat("rot180", 256, "eef8"), "robosuite": ObsFormat("flipud", 128, "eef8")}


def parse(text: str, size: int | None = None) -> ObsFormat:
    """A preset or ORIENT-SIZE[-PROPRIO]; `size` overrides the preset's (e.g. the model's image size)."""
    if text in PRESETS:
        fmt = PRESETS[text]
    else:
        parts = text.split("-")
        ok = len(parts) in (2, 3) and parts[0] in ORIENTATIONS and parts[1].isdigit() and \
            (len(parts) == 2 or parts[2] in PROPRIO)
        if not ok:
            raise ValueError(f"bad --obs-format {text!r}: a preset ({', '.join(PRESETS)}) or ORIENT-SIZE[-PROPRIO] "
                             f"with ORIENT in {ORIENTATIONS}, PROPRIO in {tuple(PROPRIO)} (e.g. rot180-224-eef8)")
        fmt = ObsFormat(parts[0], int(parts[1]), parts[2] if len(parts) == 3 else "eef8")
    if size is not None:
        fmt = replace(fmt, size=int(size))
    if not 8 <= fmt.size <= 1024:
        raise ValueError(f"--obs-format image size must be in 8..1024, got {fmt.size}")
    return fmt


def quat2axisangle(quat_xyzw: jax.Array) -> jax.Array:
    """robosuite.utils.transform_utils.quat2axisangle, batched: [..., 4] (x, y, z, w) -> [..., 3]."""
    w = jnp.clip(quat_xyzw[..., 3], -1.0, 1.0)
    den = jnp.sqrt(jnp.maximum(1.0 - w * w, 0.0))
    small = jnp.isclose(den, 0.0)
    scale = jnp.where(small, 0.0, 2.0 * jnp.arccos(w) / jnp.where(small, 1.0, den))
    return quat_xyzw[..., :3] * scale[..., None]


def orient(images: jax.Array, orientation: str) -> jax.Array:
    """[..., H, W, 3] from our upright renders to `orientation`."""
    if orientation == "upright":
        return images
    if orientation == "flipud":
        return images[..., ::-1, :, :]
    if orientation == "rot180":
        return images[..., :, ::-1, :]   # rot180(flipud(x)) = fliplr(x)
    raise ValueError(f"unknown orientation {orientation!r}; choose from {ORIENTATIONS}")


def resize(images: jax.Array, size: int) -> jax.Array:
    """uint8 [N, H, W, 3] -> uint8 [N, size, size, 3] (bilinear, antialiased); a no-op at the same size."""
    if images.shape[-3:-1] == (size, size):
        return images
    x = jax.image.resize(images.astype(jnp.float32), images.shape[:-3] + (size, size, images.shape[-1]),
                         "linear", antialias=True)
    return jnp.clip(jnp.round(x), 0, 255).astype(jnp.uint8)


def proprio(fmt: ObsFormat, obs: dict) -> jax.Array | None:
    if fmt.proprio == "eef8":
        return jnp.concatenate([obs["eef_pos"], quat2axisangle(obs["eef_quat"]), obs["gripper_qpos"]], -1)
    if fmt.proprio == "joints9":
        return jnp.concatenate([obs["joint_pos"], obs["gripper_qpos"]], -1)
    return None


def apply(fmt: ObsFormat, obs: dict) -> dict[str, jax.Array]:
    """Env obs (batched) -> {"images": uint8 [N, n_cam, S, S, 3], "proprio": f32 [N, P] (absent for none)}."""
    missing = [c for c in fmt.cameras if c not in obs]
    if missing:
        raise KeyError(f"obs format {fmt.name} needs camera(s) {missing}; the env rendered {sorted(obs)}")
    ims = [resize(orient(obs[c], fmt.orientation), fmt.size) for c in fmt.cameras]
    out = {"images": jnp.stack(ims, axis=1)}
    p = proprio(fmt, obs)
    if p is not None:
        out["proprio"] = p.astype(jnp.float32)
    return out
