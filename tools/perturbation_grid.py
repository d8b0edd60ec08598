"""Picture for the README: one task's agentview under each LIBERO-Plus axis at levels 1, 3 and 5.

    python tools/perturbation_grid.py --out docs/perturbation_grid.png          # CPU, a few minutes

Rows are the seven axes, columns the unperturbed view and the levels. All 1 + 7 x 3 images are one
batch of worlds in one env built with what every axis needs (perturbations.cells.env_requirements:
background pool, parked distractors, shadows, the sensor-noise transform), so the unperturbed image
is that env at level 0. Each world carries every axis's cell, its own axis at the level and the
others at level 0 (perturbations.cells.combine), reset and settled as in an evaluation. The language
row shows the level's instruction under the (unchanged) image.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

AXES = ("camera", "init", "noise", "light", "background", "layout", "language")


def world_cells(scene, key, task: int, episode: int, levels: tuple[int, ...]) -> tuple[Any, list[tuple[str, int]]]:
    """The batch (a Perturbation): world 0 unperturbed, then (axis, level) for every axis and level, each world
    carrying every axis (its own at `level`, the rest at 0) so that all worlds share one pytree structure."""
    import jax

    from perturbations import cells

    labels = [("nominal", 0)] + [(a, lv) for a in AXES for lv in levels]
    one = {(a, lv): cells.cell(a, key, lv, scene, [task], [episode]) for a in AXES for lv in (0,) + levels}
    worlds = [cells.combine([one[(a, level if a == axis else 0)] for a in AXES]) for axis, level in labels]
    return jax.tree.map(lambda *x: np.concatenate([np.asarray(v) for v in x]), *worlds), labels


def render(suite: str, task: int, episode: int, resolution: int, seed: int, levels: tuple[int, ...]):
    import jax
    import jax.numpy as jnp

    from mjx_tasks.assets import scene as scene_lib
    from mjx_tasks.sim.batched import BatchedEnv, RenderConfig
    from mjx_tasks.sim.env import EnvConfig, LiberoEnv
    from perturbations import base, cells

    req = cells.env_requirements(AXES)
    n = 1 + len(AXES) * len(levels)
    env = LiberoEnv(EnvConfig(suite=suite, tasks=(task,), edits=scene_lib.SceneEdits(**req["edits"])), num_worlds=n)
    benv = BatchedEnv(env, RenderConfig(cameras=("agentview",), resolution=resolution, **req["render"]),
                      image_transform=req["image_transform"])
    info = base.scene_info(env)
    pert, labels = world_cells(info, jax.random.PRNGKey(seed), 0, episode, levels)
    tasks = jnp.zeros(n, jnp.int32)
    inits = jnp.asarray(cells.init_index(info, np.full(n, episode)), jnp.int32)
    reset = jax.jit(lambda k, p: benv.reset(k, tasks, inits, perturbation=p))
    state = reset(jax.random.PRNGKey(seed), jax.tree.map(jnp.asarray, pert))
    images = np.asarray(state.obs["agentview"])
    if not np.all(np.isfinite(np.asarray(state.data.qpos))):
        raise RuntimeError("a perturbed world went NaN while settling")
    texts = cells.instructions(pert, info, np.zeros(n, np.int64))
    return images, labels, texts


def _label(img: np.ndarray, text: str) -> np.ndarray:
    import cv2

    out = img.copy()
    scale = img.shape[0] / 512
    (w, h), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    cv2.rectangle(out, (0, 0), (w + 6, h + 8), (0, 0, 0), -1)
    cv2.putText(out, text, (3, h + 4), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def _wrap(text: str, width: int, scale: float) -> list[str]:
    """Greedy word wrap by measured text width."""
    import cv2

    rows: list[str] = []
    for word in text.split():
        line = f"{rows[-1]} {word}" if rows else word
        if rows and cv2.getTextSize(line, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0] <= width - 6:
            rows[-1] = line
        else:
            rows.append(word)
    return rows


def _captions(texts: list[str], width: int) -> list[np.ndarray]:
    """Each text as black lines on white, all as tall as the longest."""
    import cv2

    scale = width / 700
    step = int(28 * scale) + 4
    wrapped = [_wrap(t, width, scale) for t in texts]
    lines = max(len(w) for w in wrapped)
    out = []
    for rows in wrapped:
        img = np.full((lines * step + 6, width, 3), 255, np.uint8)
        for i, row in enumerate(rows):
            cv2.putText(img, row, (3, (i + 1) * step), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1, cv2.LINE_AA)
        out.append(img)
    return out


def grid(images: np.ndarray, labels: list[tuple[str, int]], texts: list[str], levels: tuple[int, ...]) -> np.ndarray:
    """Rows: axes; columns: unperturbed, then the levels (the language row gets its instructions below)."""
    res, pad = images.shape[1], 4
    rows = []
    for a in AXES:
        tiles, caps = [_label(images[0], f"{a}: level 0")], [texts[0]]
        for lv in levels:
            i = labels.index((a, lv))
            tiles.append(_label(images[i], f"{a}: level {lv}"))
            caps.append(texts[i])
        if a == "language":
            tiles = [np.concatenate([t, c]) for t, c in zip(tiles, _captions(caps, res))]
        sep = np.full((tiles[0].shape[0], pad, 3), 255, np.uint8)
        rows.append(np.concatenate(sum([[t, sep] for t in tiles], [])[:-1], axis=1))
    hsep = np.full((pad, rows[0].shape[1], 3), 255, np.uint8)
    return np.concatenate(sum([[r, hsep] for r in rows], [])[:-1], axis=0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suite", default="libero_spatial")
    p.add_argument("--task", type=int, default=0, help="task index in the suite")
    p.add_argument("--episode", type=int, default=0, help="episode (init state) index")
    p.add_argument("--levels", default="1,3,5")
    p.add_argument("--resolution", type=int, default=256)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="docs/perturbation_grid.png")
    a = p.parse_args()
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    import cv2

    from perturbations import cells

    levels = tuple(lv for lv in cells.parse_levels(a.levels) if lv > 0)
    if not levels:
        raise SystemExit("--levels must include at least one level above 0")
    t0 = time.perf_counter()
    images, labels, texts = render(a.suite, a.task, a.episode, a.resolution, a.seed, levels)
    picture = grid(images, labels, texts, levels)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), picture[:, :, ::-1]):
        raise RuntimeError(f"could not write {out}")
    # How much each world's image differs from the unperturbed one (language: identical by design).
    diff = {f"{ax}{lv}": round(float(np.abs(images[i].astype(int) - images[0]).mean()), 2)
            for i, (ax, lv) in enumerate(labels) if i}
    print(f"wrote {out} ({picture.shape[1]}x{picture.shape[0]}) in {time.perf_counter() - t0:.0f} s; "
          f"mean |pixel - nominal|: {diff}")


if __name__ == "__main__":
    main()
