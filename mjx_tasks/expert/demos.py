"""Expert demonstrations generated in batch (MJX-warp + renderer) and written as shards
(mjx_tasks.assets.demo_format, which also reads them back).

    python train.py demos --suites libero_spatial,libero_object --out data/demos/stage_b
    python -m mjx_tasks.expert.demos --suites libero_90 --out data/demos/stage_a      (same CLI)

Only successful episodes are kept (unless keep_failed, used by tests); per-task attempted / kept
counts are reported. Images are rendered at the step they belong to, before that step's action.
"""
from __future__ import annotations

import argparse
import functools
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mjx_tasks.assets.demo_format import DemoError, Episode, ShardWriter
from mjx_tasks.assets.progress import Progress
from mjx_tasks.assets.suites import EVAL_SUITES, get_suite, parse_tasks
from mjx_tasks.assets.tasks import task_scene
from mjx_tasks.expert import expert
from mjx_tasks.sim import obs_format
from mjx_tasks.sim.batched import BatchedEnv, RenderConfig
from mjx_tasks.sim.env import EnvConfig, LiberoEnv
from mjx_tasks.sim.policy import policy_obs, query

_EEF8 = obs_format.ObsFormat(proprio="eef8")


# ----------------------------------------------------------------------------- observation layout

def quat_to_axis_angle(q: jax.Array) -> jax.Array:
    """xyzw quaternion(s) [..., 4] -> axis * angle [..., 3] (robosuite's quat2axisangle, batched)."""
    return obs_format.quat2axisangle(q)


def proprio_vector(obs: dict[str, jax.Array]) -> jax.Array:
    """The 8-D proprio of demo_format.PROPRIO_LAYOUT from the env's observation dict (batched or not): the
    `eef8` layout of mjx_tasks.sim.obs_format, which the evaluation's policy adapter uses too."""
    return obs_format.proprio(_EEF8, obs).astype(jnp.float32)


# ----------------------------------------------------------------------------- generation

def _scene_groups(suite: str, tasks: list[int], union_scenes: bool = False) -> list[list[int]]:
    """Tasks that share one env (one batch, one compiled program): those of one scene, where `union_scenes`
    the union scene of their group (mjx_tasks.assets.scene_union: all of libero_object, some of libero_10)."""
    groups: dict[str, list[int]] = {}
    for t in tasks:
        groups.setdefault(task_scene(suite, t, union_scenes), []).append(t)
    return list(groups.values())


def make_block_fn(benv, spec, block: int):
    """jit(state, pstate, key) -> (state, pstate, images [N, n_cam, R, R, 3], proprio [block, N, 8],
    actions [block, N, 7], active [block, N]): render once, then `block` closed-loop expert steps."""
    cams = benv.render_config.cameras

    def run(state, pstate, key):
        state = benv.with_images(state)
        images = jnp.stack([state.obs[c] for c in cams], axis=1)

        def body(carry, k):
            s, ps = carry
            s, obs = policy_obs(benv, spec, s)
            a, ps = query(spec, obs, ps, k, benv.num_worlds)
            out = (proprio_vector(s.obs), a[:, 0], ~s.done)
            return (benv.step(s, a[:, 0], render=False), ps), out

        (state, pstate), (pro, act, active) = jax.lax.scan(body, (state, pstate), jax.random.split(key, block))
        return state, pstate, images, pro, act, active

    return jax.jit(run)


def generate(suite: str, tasks: list[int], episodes: int, writer: ShardWriter, *, worlds: int = 64,
             max_steps: int | None = None, seed: int = 0, keep_failed: bool = False,
             show_progress: bool = True, union_scenes: bool = False) -> None:
    """Run the expert on `episodes` init states of each task (batched by scene; `union_scenes`: the tasks of
    a union scene in one batch) and feed the writer."""
    K = writer.image_every
    for group in _scene_groups(suite, tasks, union_scenes):
        jobs = [(pos, i) for pos in range(len(group)) for i in range(episodes)]
        n = min(worlds, len(jobs))
        env = LiberoEnv(EnvConfig(suite=suite, tasks=tuple(group), union_scene=union_scenes), num_worlds=n)
        if episodes > env.num_init_states:
            raise DemoError(f"--episodes {episodes} > the {env.num_init_states} fixed init states per task of {suite}")
        benv = BatchedEnv(env, RenderConfig(cameras=writer.cameras, resolution=writer.image_size))
        spec = expert.expert_policy(env)
        horizon = env.horizon if max_steps is None else min(max_steps, env.horizon)
        blocks = math.ceil(horizon / K)
        # Rendered at reset too, so the state entering the block function always carries images (one
        # compilation of it, not two).
        reset = jax.jit(functools.partial(benv.reset, render=True))
        init = jax.jit(lambda s: spec.init(dict(s.obs)))
        run = make_block_fn(benv, spec, K)
        tids = [writer.task_index(suite, t, env.instructions[p]) for p, t in enumerate(group)]
        key = jax.random.PRNGKey(seed)
        batches = [jobs[i:i + n] for i in range(0, len(jobs), n)]
        bar = Progress(len(batches) * blocks, desc=f"demos {suite} tasks {group[0]}..{group[-1]}",
                       unit="block") if show_progress else None
        for b, batch in enumerate(batches):
            pad = batch + [batch[-1]] * (n - len(batch))
            key, kr = jax.random.split(key)
            state = reset(kr, jnp.asarray([j[0] for j in pad], jnp.int32), jnp.asarray([j[1] for j in pad], jnp.int32))
            pstate = init(state)
            ims, pros, acts, acts_on = [], [], [], []
            for c in range(blocks):
                key, k = jax.random.split(key)
                state, pstate, im, pro, act, on = run(state, pstate, k)
                ims.append(np.asarray(im)), pros.append(np.asarray(pro)), acts.append(np.asarray(act))
                acts_on.append(np.asarray(on))
                if bar:
                    bar.update(1, postfix=f"batch {b + 1}/{len(batches)} success {np.asarray(state.success).mean():.2f}")
                if np.asarray(state.done).all():
                    if bar:
                        bar.update(blocks - c - 1)
                    break
            if np.asarray(state.metrics["overflow"]).any():
                raise RuntimeError("MJX-warp buffer overflow during demo generation; raise EnvConfig buffer sizes")
            pro = np.concatenate(pros)[:horizon]       # [T, N, 8]
            act = np.concatenate(acts)[:horizon]
            on = np.concatenate(acts_on)[:horizon]
            im = np.stack(ims, axis=1)                  # [N, blocks_run, n_cam, R, R, 3]
            success = np.asarray(state.success)
            for w, (pos, init_i) in enumerate(batch):
                T = int(on[:, w].sum())                 # steps taken before the episode ended
                if T == 0:
                    continue
                nf = math.ceil(T / K)
                images = {cam: np.ascontiguousarray(im[w, :nf, ci]) for ci, cam in enumerate(writer.cameras)}
                ep = Episode(task=tids[pos], init=int(init_i), success=bool(success[w]),
                             proprio=pro[:T, w], actions=act[:T, w], images=images)
                writer.add(ep, keep=bool(success[w]) or keep_failed)
        if bar:
            bar.close()
        del env, benv


def parse_specs(specs: list[str]) -> list[tuple[str, list[int]]]:
    """["SUITE" or "SUITE:TASKS", ...] -> [(suite, task indices), ...]; ValueError names a bad one."""
    jobs = []
    for spec in specs:
        suite, _, sel = spec.partition(":")
        try:
            jobs.append((suite, parse_tasks(sel or None, get_suite(suite))))
        except ValueError as e:
            raise ValueError(f"{spec}: {e}") from None
    return jobs


def default_worlds() -> int:
    """Worlds per demo batch: a suite's 500 episodes at once on a GPU, 2 on CPU."""
    return 500 if any(d.platform == "gpu" for d in jax.devices()) else 2


def generate_in_memory(jobs: list[tuple[str, list[int]]], *, episodes: int = 50, image_every: int = 2,
                       resolution: int = 128, cameras: tuple[str, ...] = ("agentview", "wrist"),
                       max_steps: int | None = None, worlds: int | None = None, seed: int = 0,
                       keep_failed: bool = False, show_progress: bool = True,
                       union_scenes: bool = False) -> ShardWriter:
    """Expert demos of (suite, tasks) jobs (`parse_specs`) kept in memory: `DemoSet([writer])` reads
    them. Same episodes as `train.py demos` with the same settings."""
    writer = ShardWriter(None, cameras, resolution, image_every,
                         config={"jobs": [[s, t] for s, t in jobs], "episodes": episodes, "image_every": image_every,
                                 "resolution": resolution, "max_steps": max_steps, "seed": seed,
                                 "union_scenes": union_scenes})
    for suite, tasks in jobs:
        generate(suite, tasks, episodes, writer, worlds=worlds or default_worlds(), max_steps=max_steps,
                 seed=seed, keep_failed=keep_failed, show_progress=show_progress, union_scenes=union_scenes)
    writer.flush()
    _report(writer)
    return writer


def _report(writer: ShardWriter, stream=sys.stderr) -> None:
    tot_a = sum(c["attempted"] for c in writer.counts.values())
    tot_k = sum(c["kept"] for c in writer.counts.values())
    for k, c in writer.counts.items():
        print(f"  {k:24s} kept {c['kept']:4d} / {c['attempted']:4d}", file=stream)
    print(f"[demos] kept {tot_k} / {tot_a} episodes in {len(writer.shards)} shard(s) -> {writer.out or 'memory'}",
          file=stream)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(prog="train.py demos", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suites", default=",".join(EVAL_SUITES),
                   help="comma list; stage A corpus: libero_90, stage B: the 4 eval suites (default)")
    p.add_argument("--tasks", default=None, help="task indices per suite, e.g. '0,3-5' (default: all)")
    p.add_argument("--episodes", type=int, default=50, help="init states per task (<= 50)")
    p.add_argument("--out", required=True, help="output directory (must not hold a demo set yet)")
    p.add_argument("--worlds", type=int, default=None, help="worlds per batch (default 500 GPU, 2 CPU)")
    p.add_argument("--resolution", type=int, default=128, help="image size in px (sim scale: 128)")
    p.add_argument("--cameras", default="agentview,wrist")
    p.add_argument("--image-every", type=int, default=1,
                   help="store images every K control steps (training samples are those frames)")
    p.add_argument("--shard-episodes", type=int, default=64)
    p.add_argument("--max-steps", type=int, default=None, help="cap on control steps (default: suite horizon)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--keep-failed", action="store_true", help="keep failed episodes too (debugging)")
    p.add_argument("--union-scenes", action="store_true",
                   help="libero_object's tasks in its union scene: one batch and one compilation for the suite")
    p.add_argument("--quiet", action="store_true")
    a = p.parse_args(argv)
    suites = [s.strip() for s in a.suites.split(",") if s.strip()]

    def bad(msg: str):
        raise SystemExit(f"train.py demos: {msg}")
    if not suites:
        bad(f"--suites {a.suites!r} names no suite")
    try:                                   # names and task lists checked before any simulator is built
        jobs = [(s, parse_tasks(a.tasks, get_suite(s))) for s in suites]
    except ValueError as e:
        bad(str(e))
    if not 1 <= a.episodes <= 50:
        bad(f"--episodes must be in 1..50 (LIBERO's fixed init states per task), got {a.episodes}")
    for flag, v, lo in (("--worlds", a.worlds, 1), ("--resolution", a.resolution, 8), ("--image-every", a.image_every, 1),
                        ("--shard-episodes", a.shard_episodes, 1), ("--max-steps", a.max_steps, 1)):
        if v is not None and v < lo:
            bad(f"{flag} must be >= {lo}, got {v}")
    if (Path(a.out) / "index.json").exists():
        bad(f"{a.out} already holds a demo set (index.json); choose another --out")
    worlds = a.worlds or default_worlds()
    cams = tuple(c for c in a.cameras.split(",") if c)
    writer = ShardWriter(a.out, cams, a.resolution, a.image_every, a.shard_episodes,
                         config={k: v for k, v in vars(a).items()})
    t0 = time.time()
    for s, tasks in jobs:
        generate(s, tasks, a.episodes, writer, worlds=worlds,
                 max_steps=a.max_steps, seed=a.seed, keep_failed=a.keep_failed, show_progress=not a.quiet,
                 union_scenes=a.union_scenes)
        writer.flush()
    writer.flush()
    _report(writer)
    print(f"[demos] {time.time() - t0:.0f}s", file=sys.stderr)
    return {"out": str(writer.out), "counts": writer.counts, "shards": writer.shards}


if __name__ == "__main__":
    main()
