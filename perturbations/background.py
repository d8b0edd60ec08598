"""Background axis: per-world table / wall / floor textures from a pool (LIBERO-Plus "Background Textures").

The reference swaps the table texture (`_table_N` variants) or the table and wall style together
(`_tb_N`). Here the LIBERO asset textures are compiled into the scene once
(`SceneEdits(background_pool=True)`, mjx_tasks/assets/scene_background.py) and each world picks materials by
`geom_matid` of the surface geoms. The reference's levels are measured, not designed, so ours grow with
how much of the background changes and how far the new texture's mean colour is from the original's:
  level 1  table, a texture from the nearer half of the pool (by mean-colour distance)
  level 2  table, farther half
  level 3  table and walls, nearer half
  level 4  table and walls, farther half
  level 5  table, walls and floor, farther half
(Scenes whose objects stand on the floor use the floor as their table and have no separate floor.)
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjx_tasks.assets import scene_background
from mjx_tasks.sim.perturbation import Perturbation
from perturbations.base import SceneInfo, check_level

NAME = "background"
LEVEL_PLAN = {1: (("table",), "near"), 2: (("table",), "far"), 3: (("table", "wall"), "near"),
              4: (("table", "wall"), "far"), 5: (("table", "wall", "floor"), "far")}
SAME_TEXTURE = 2.0 / 255.0  # mean-colour distance below which a pool texture is the surface's own image


def _candidates(m: mujoco.MjModel) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per role: (geom ids, pool materials of the nearer half, of the farther half), ordered by distance."""
    geoms, pool = scene_background.surfaces(m), scene_background.pool(m)
    out = {}
    for role, g in geoms.items():
        if g.size == 0:
            continue
        if pool[role].size == 0:
            raise ValueError(f"the scene has no background pool for its {role}; build the env with "
                             "EnvConfig(edits=scene.SceneEdits(background_pool=True))")
        own = scene_background.texture_mean(m, scene_background.nominal_material(m, g))
        dist = np.array([np.linalg.norm(scene_background.texture_mean(m, int(p)) - own) for p in pool[role]])
        keep = np.argsort(dist, kind="stable")
        keep = keep[dist[keep] >= SAME_TEXTURE]
        half = len(keep) // 2
        out[role] = (g, pool[role][keep[:half]], pool[role][keep[half:]])
    return out


def identity(scene: SceneInfo) -> Perturbation:
    return Perturbation(model={"geom_matid": jnp.asarray(scene.mj_model.geom_matid, jnp.int32)})


def sample(key: jax.Array, level: int, scene: SceneInfo) -> Perturbation:
    level = check_level(level)
    matid = identity(scene).model["geom_matid"]
    if level == 0:
        return Perturbation(model={"geom_matid": matid})
    cands = _candidates(scene.mj_model)
    roles, half = LEVEL_PLAN[level]
    for role in roles:
        if role not in cands:
            continue
        geoms, near, far = cands[role]
        pick = near if half == "near" else far
        k = jax.random.fold_in(key, scene_background.ROLES.index(role))
        matid = matid.at[jnp.asarray(geoms)].set(jnp.asarray(pick)[jax.random.randint(k, (), 0, len(pick))])
    return Perturbation(model={"geom_matid": matid})
