"""Side-by-side picture: our MJX-warp agentview and wrist images next to the reference LIBERO env's own
offscreen render (robosuite + MuJoCo's OpenGL renderer), same task, same init state, after settling.

    MUJOCO_GL=osmesa python tools/render_comparison.py --out docs/agentview_vs_reference.png

Both are shown upright (the reference's `*_image` observations are stored upside down; see
mjx_tasks/sim/render.py).
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def reference_images(suite: str, task: int, init: int, res: int) -> list[np.ndarray]:
    from mjx_tasks.assets import reference
    from mjx_tasks.assets.suites import SETTLE_ACTION, SETTLE_STEPS

    env, info = reference.make_env(suite, task, render=True, resolution=res)
    env.seed(0)
    env.reset()
    reference.set_state(env, info["init_states"][init])
    for _ in range(SETTLE_STEPS):
        obs, _, _, _ = env.step(np.asarray(SETTLE_ACTION))
    env.close()
    return [obs["agentview_image"][::-1], obs["robot0_eye_in_hand_image"][::-1]]


def our_images(suite: str, task: int, init: int, res: int) -> list[np.ndarray]:
    import jax
    import jax.numpy as jnp

    from mjx_tasks.sim.batched import BatchedEnv, RenderConfig
    from mjx_tasks.sim.env import EnvConfig, LiberoEnv

    env = LiberoEnv(EnvConfig(suite=suite, tasks=(task,)), num_worlds=1)
    benv = BatchedEnv(env, RenderConfig(resolution=res))
    s = jax.jit(lambda k: benv.reset(k, jnp.array([0]), jnp.array([init])))(jax.random.PRNGKey(0))
    return [np.asarray(s.obs["agentview"][0]), np.asarray(s.obs["wrist"][0])]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suite", default="libero_spatial")
    p.add_argument("--task", type=int, default=0)
    p.add_argument("--init", type=int, default=0)
    p.add_argument("--resolution", type=int, default=256)
    p.add_argument("--out", default="docs/agentview_vs_reference.png")
    a = p.parse_args()
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
    import cv2

    ours = our_images(a.suite, a.task, a.init, a.resolution)
    ref = reference_images(a.suite, a.task, a.init, a.resolution)
    rows = []
    for label, imgs in (("EffVLA-JAX (MJX-warp batch renderer)", ours), ("reference LIBERO (robosuite, MuJoCo OpenGL)", ref)):
        row = np.concatenate(imgs, axis=1).copy()
        cv2.putText(row, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
        rows.append(row)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), cv2.cvtColor(np.concatenate(rows, axis=0), cv2.COLOR_RGB2BGR))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
