"""Expert demonstrations: generated in batch (MJX-warp + renderer), written as shards, read back.

    python train.py demos --suites libero_spatial,libero_object --out data/demos/stage_b
    python -m mjx_tasks.demos --suites libero_90 --out data/demos/stage_a      (same CLI)

On-disk format "effvla-demos/1" (a directory):
  index.json   {"format", "cameras": ["agentview", "wrist"], "image_size": R, "image_every": K,
                "action_dim": 7, "proprio_dim": 8, "proprio": PROPRIO_LAYOUT,
                "tasks": [{"suite", "task", "instruction"}, ...],          (ep_task indexes this)
                "shards": [{"file", "episodes", "steps", "frames"}, ...],
                "counts": {"<suite>/<task>": {"attempted": a, "kept": k}}, "config": {...}}
  shard_00000/ (one per `--shard-episodes` kept episodes): one `<name>.npy` per array:
    proprio    f32   [S, 8]      every control step of every episode, episodes back to back
    actions    f32   [S, 7]      the expert's action at that step (OSC_POSE, gripper -1 open / +1 close)
    <camera>   uint8 [F, R, R, 3] one image per camera at every K-th step of each episode (t % K == 0)
    frame_step int64 [F]         the step row (into proprio/actions) of each frame
    ep_offsets int64 [E + 1]     episode e owns step rows ep_offsets[e]:ep_offsets[e+1]
    ep_frame_offsets int64 [E + 1]
    ep_task int32 [E], ep_init int32 [E], ep_success bool [E]
Shards are written atomically (temp directory + rename) and index.json is rewritten after each, so a
reader never sees a partial shard and an interrupted generation keeps what it finished. Reading
memory-maps the .npy files (`DemoSet`), so a corpus larger than RAM streams from disk by page.
(Plain .npy keeps mjx_tasks free of effvla_jax imports and needs no reader beyond numpy.)

Only successful episodes are kept (unless keep_failed, used by tests); per-task attempted / kept
counts are reported. Images are rendered at the step they belong to, before that step's action.
"""
from __future__ import annotations

import argparse
import functools
import json
import math
import os
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mjx_tasks.sim import obs_format

FORMAT = "effvla-demos/1"
PROPRIO_LAYOUT = "eef_pos[3] + eef_axis_angle[3] (of eef_quat xyzw) + gripper_qpos[2]"
PROPRIO_DIM = 8
_EEF8 = obs_format.ObsFormat(proprio="eef8")


class DemoError(ValueError):
    """A demo directory or shard that cannot be used; the message names the file and the field."""


# ----------------------------------------------------------------------------- observation layout

def quat_to_axis_angle(q: jax.Array) -> jax.Array:
    """xyzw quaternion(s) [..., 4] -> axis * angle [..., 3] (robosuite's quat2axisangle, batched)."""
    return obs_format.quat2axisangle(q)


def proprio_vector(obs: dict[str, jax.Array]) -> jax.Array:
    """The 8-D proprio of PROPRIO_LAYOUT from the env's observation dict (batched or not): the
    `eef8` layout of mjx_tasks.sim.obs_format, which the evaluation's policy adapter uses too."""
    return obs_format.proprio(_EEF8, obs).astype(jnp.float32)


# ----------------------------------------------------------------------------- writing

@dataclass
class Episode:
    task: int            # index into the writer's task table
    init: int
    success: bool
    proprio: np.ndarray  # [T, 8]
    actions: np.ndarray  # [T, 7]
    images: dict[str, np.ndarray]  # camera -> [ceil(T / K), R, R, 3] uint8


class ShardWriter:
    """Collects episodes and writes them as shards + index.json (see the module docstring).

    out=None keeps the shards in memory instead (`DemoSet([writer])` reads them): the on-the-fly
    mode of train.py, where demos are generated in the training process and never touch a disk."""

    def __init__(self, out: str | os.PathLike | None, cameras: tuple[str, ...], image_size: int, image_every: int,
                 shard_episodes: int = 64, config: dict | None = None):
        self.out = None if out is None else Path(out)
        if self.out is not None:
            self.out.mkdir(parents=True, exist_ok=True)
            if (self.out / "index.json").exists():
                raise DemoError(f"{self.out}: already holds a demo set (index.json); choose another --out")
        self.cameras, self.image_size, self.image_every = tuple(cameras), int(image_size), int(image_every)
        self.shard_episodes = max(1, int(shard_episodes))
        self.tasks: list[dict] = []
        self._task_ids: dict[tuple[str, int], int] = {}
        self.counts: dict[str, dict[str, int]] = {}
        self.shards: list[dict] = []
        self.memory: list[dict[str, np.ndarray]] = []      # the shards' arrays when out is None
        self.pending: list[Episode] = []
        self.config = config or {}

    def task_index(self, suite: str, task: int, instruction: str) -> int:
        k = (suite, int(task))
        if k not in self._task_ids:
            self._task_ids[k] = len(self.tasks)
            self.tasks.append({"suite": suite, "task": int(task), "instruction": instruction})
            self.counts[f"{suite}/{task}"] = {"attempted": 0, "kept": 0}
        return self._task_ids[k]

    def add(self, ep: Episode, keep: bool) -> None:
        t = self.tasks[ep.task]
        c = self.counts[f"{t['suite']}/{t['task']}"]
        c["attempted"] += 1
        if not keep:
            return
        T = len(ep.actions)
        nf = math.ceil(T / self.image_every)
        for cam in self.cameras:
            im = ep.images[cam]
            if im.shape != (nf, self.image_size, self.image_size, 3) or im.dtype != np.uint8:
                raise DemoError(f"episode of task {t}: {cam} images are {im.dtype}{list(im.shape)}, expected "
                                f"uint8{[nf, self.image_size, self.image_size, 3]}")
        if ep.proprio.shape != (T, PROPRIO_DIM) or ep.actions.shape[1:] != (7,):
            raise DemoError(f"episode of task {t}: proprio {ep.proprio.shape} / actions {ep.actions.shape}")
        c["kept"] += 1
        self.pending.append(ep)
        if len(self.pending) >= self.shard_episodes:
            self.flush()

    def flush(self) -> None:
        if self.pending:
            self._write_shard(self.pending)
            self.pending = []
        self._write_index()

    def _write_shard(self, eps: list[Episode]) -> None:
        lens = np.array([len(e.actions) for e in eps], np.int64)
        nfr = np.array([len(e.images[self.cameras[0]]) if self.cameras else 0 for e in eps], np.int64)
        offs = np.concatenate([[0], np.cumsum(lens)])
        foffs = np.concatenate([[0], np.cumsum(nfr)])
        frame_step = np.concatenate([offs[i] + np.arange(nfr[i]) * self.image_every for i in range(len(eps))])
        tensors: dict[str, np.ndarray] = {
            "proprio": np.concatenate([e.proprio for e in eps]).astype(np.float32),
            "actions": np.concatenate([e.actions for e in eps]).astype(np.float32),
            "frame_step": frame_step.astype(np.int64),
            "ep_offsets": offs, "ep_frame_offsets": foffs,
            "ep_task": np.array([e.task for e in eps], np.int32),
            "ep_init": np.array([e.init for e in eps], np.int32),
            "ep_success": np.array([e.success for e in eps], bool),
        }
        for cam in self.cameras:
            tensors[cam] = np.concatenate([e.images[cam] for e in eps]).astype(np.uint8)
        name = f"shard_{len(self.shards):05d}"
        entry = {"file": name, "episodes": len(eps), "steps": int(offs[-1]), "frames": int(foffs[-1])}
        if self.out is None:
            self.memory.append(tensors)
            self.shards.append(entry)
            return
        tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{name}-", dir=self.out))
        os.chmod(tmp, 0o777 & ~_umask())       # mkdtemp makes 0700; a shard is as readable as a plain mkdir
        try:
            for k, v in tensors.items():
                np.save(tmp / f"{k}.npy", np.ascontiguousarray(v))
            if (self.out / name).exists():
                shutil.rmtree(self.out / name)          # a leftover of an interrupted run, not indexed
            os.replace(tmp, self.out / name)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        self.shards.append(entry)

    def index(self) -> dict:
        """The index.json document of what has been flushed so far."""
        return {"format": FORMAT, "cameras": list(self.cameras), "image_size": self.image_size,
                "image_every": self.image_every, "action_dim": 7, "proprio_dim": PROPRIO_DIM,
                "proprio": PROPRIO_LAYOUT, "tasks": self.tasks, "shards": self.shards, "counts": self.counts,
                "config": self.config}

    def _write_index(self) -> None:
        if self.out is None:
            return
        tmp = self.out / "index.json.tmp"
        tmp.write_text(json.dumps(self.index(), indent=1))
        tmp.replace(self.out / "index.json")


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


# ----------------------------------------------------------------------------- reading

class DemoSet:
    """Memory-mapped view of one or more demo directories (or in-memory `ShardWriter(None, ...)`s):
    frames are the training samples."""

    def __init__(self, paths: str | os.PathLike | ShardWriter | list, cameras: tuple[str, ...] | None = None):
        paths = [paths] if isinstance(paths, (str, os.PathLike, ShardWriter)) else list(paths)
        if not paths:
            raise DemoError("no demo directories given")
        self.tasks: list[dict] = []
        self.shards: list[dict[str, np.ndarray]] = []
        self.counts: dict[str, dict[str, int]] = {}
        f_shard, f_row = [], []
        self.image_size = None
        for source in paths:
            where, idx, load = _open_source(source)
            cams = tuple(idx["cameras"]) if cameras is None else tuple(cameras)
            missing_cam = [c for c in cams if c not in idx["cameras"]]
            if missing_cam:
                raise DemoError(f"{where}: no camera(s) {missing_cam}; it has {idx['cameras']}")
            if self.image_size is None:
                self.image_size, self.cameras = int(idx["image_size"]), cams
            elif (int(idx["image_size"]), cams) != (self.image_size, self.cameras):
                raise DemoError(f"{where}: image_size {idx['image_size']} / cameras {cams} differ from the "
                                f"first demo set's {self.image_size} / {self.cameras}")
            t0 = len(self.tasks)
            self.tasks += idx["tasks"]
            for k, v in idx.get("counts", {}).items():
                c = self.counts.setdefault(k, {"attempted": 0, "kept": 0})
                c["attempted"] += v["attempted"]
                c["kept"] += v["kept"]
            R = self.image_size
            need = ("proprio", "actions", "frame_step", "ep_offsets", "ep_frame_offsets", "ep_task") + cams
            for i, sh in enumerate(idx["shards"]):
                f, t = load(i, sh, need)
                F, S = sh["frames"], sh["steps"]
                for cam in cams:
                    im = t[cam]
                    if im.dtype != np.uint8 or im.shape != (F, R, R, 3):
                        raise DemoError(f"{f}: {cam} images are {im.dtype}{list(im.shape)}, the index says "
                                        f"uint8{[F, R, R, 3]}")
                if t["proprio"].shape != (S, PROPRIO_DIM) or t["actions"].shape != (S, 7):
                    raise DemoError(f"{f}: proprio {t['proprio'].shape} / actions {t['actions'].shape}, "
                                    f"expected ({S}, {PROPRIO_DIM}) / ({S}, 7)")
                if len(t["frame_step"]) != F or len(t["ep_offsets"]) != sh["episodes"] + 1:
                    raise DemoError(f"{f}: frame_step / ep_offsets lengths disagree with the index")
                # Per frame: the last step row of its episode (action chunks stop there).
                ends = t["ep_offsets"][1:]
                ep_of_frame = np.searchsorted(t["ep_frame_offsets"][1:], np.arange(F), side="right")
                t["frame_end"] = ends[ep_of_frame]
                t["frame_task"] = (t["ep_task"][ep_of_frame] + t0).astype(np.int32)
                self.shards.append(t)
                f_shard.append(np.full(F, len(self.shards) - 1, np.int32))
                f_row.append(np.arange(F, dtype=np.int64))
        self.frame_shard = np.concatenate(f_shard) if f_shard else np.zeros(0, np.int32)
        self.frame_row = np.concatenate(f_row) if f_row else np.zeros(0, np.int64)
        if len(self.frame_shard) == 0:
            where = [s if not isinstance(s, ShardWriter) else "in-memory demos" for s in paths]
            raise DemoError(f"{where}: the demo set holds no frames (no successful episodes?)")

    def __len__(self) -> int:
        return len(self.frame_shard)

    @property
    def instructions(self) -> list[str]:
        return [t["instruction"] for t in self.tasks]

    def all_actions(self) -> np.ndarray:
        """Every action of the corpus [S, 7] (for normalisation statistics / FAST fitting)."""
        return np.concatenate([np.asarray(s["actions"]) for s in self.shards])

    def get(self, frames: np.ndarray, chunk: int) -> dict[str, np.ndarray]:
        """Samples for frame indices: images uint8 [B, n_cam, R, R, 3], proprio [B, 8], actions
        [B, chunk, 7] (steps past the episode end repeat its last action), task [B] int32."""
        frames = np.asarray(frames, np.int64)
        B, R = len(frames), self.image_size
        images = np.empty((B, len(self.cameras), R, R, 3), np.uint8)
        proprio = np.empty((B, PROPRIO_DIM), np.float32)
        actions = np.empty((B, chunk, 7), np.float32)
        task = np.empty((B,), np.int32)
        for i, fi in enumerate(frames):
            sh = self.shards[self.frame_shard[fi]]
            r = self.frame_row[fi]
            s = int(sh["frame_step"][r])
            end = int(sh["frame_end"][r])
            for c, cam in enumerate(self.cameras):
                images[i, c] = sh[cam][r]
            proprio[i] = sh["proprio"][s]
            rows = np.minimum(np.arange(s, s + chunk), end - 1)
            actions[i] = sh["actions"][rows]
            task[i] = sh["frame_task"][r]
        return {"images": images, "proprio": proprio, "actions": actions, "task": task}


def _open_source(source: str | os.PathLike | ShardWriter):
    """(name for messages, index document, load(i, shard_entry, names) -> (name, {array name: array}))."""
    if isinstance(source, ShardWriter):
        if source.pending:
            raise DemoError("in-memory demos: flush() the writer before reading it")

        def from_memory(i: int, sh: dict, need: tuple[str, ...]):
            arrays = source.memory[i]
            lack = [k for k in need if k not in arrays]
            if lack:
                raise DemoError(f"in-memory demos {sh['file']}: lacks arrays {lack}")
            return f"in-memory demos {sh['file']}", {k: arrays[k] for k in need}
        return "in-memory demos", source.index(), from_memory
    path = Path(source)
    idx_path = path / "index.json"
    if not idx_path.is_file():
        raise DemoError(f"{path}: no index.json (not a demo directory; make one with `python train.py demos`)")
    try:
        idx = json.loads(idx_path.read_text())
    except json.JSONDecodeError as e:
        raise DemoError(f"{idx_path}: not valid JSON ({e})") from None
    if idx.get("format") != FORMAT:
        raise DemoError(f"{idx_path}: format {idx.get('format')!r}, expected {FORMAT!r}")

    def from_disk(i: int, sh: dict, need: tuple[str, ...]):
        f = path / sh["file"]
        if not f.is_dir():
            raise DemoError(f"{idx_path}: lists shard {sh['file']!r} ({sh['episodes']} episodes), which "
                            f"is missing: {f}")
        lack = [k for k in need if not (f / f"{k}.npy").is_file()]
        if lack:
            raise DemoError(f"{f}: lacks arrays {lack}")
        try:
            return f, {k: np.load(f / f"{k}.npy", mmap_mode="r") for k in need}
        except ValueError as e:
            raise DemoError(f"{f}: unreadable array ({e})") from None
    return idx_path, idx, from_disk


# ----------------------------------------------------------------------------- generation

def _scene_groups(suite: str, tasks: list[int]) -> list[list[int]]:
    from mjx_tasks.assets.tasks import load_task

    groups: dict[str, list[int]] = {}
    for t in tasks:
        groups.setdefault(load_task(suite, t)["scene"], []).append(t)
    return list(groups.values())


def make_block_fn(benv, spec, block: int):
    """jit(state, pstate, key) -> (state, pstate, images [N, n_cam, R, R, 3], proprio [block, N, 8],
    actions [block, N, 7], active [block, N]): render once, then `block` closed-loop expert steps."""
    from mjx_tasks.sim.policy import policy_obs, query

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
             show_progress: bool = True) -> None:
    """Run the expert on `episodes` init states of each task (batched by scene) and feed the writer."""
    from mjx_tasks import expert
    from mjx_tasks.sim.batched import BatchedEnv, RenderConfig
    from mjx_tasks.sim.env import EnvConfig, LiberoEnv
    from mjx_tasks.assets.progress import Progress

    K = writer.image_every
    for group in _scene_groups(suite, tasks):
        jobs = [(pos, i) for pos in range(len(group)) for i in range(episodes)]
        n = min(worlds, len(jobs))
        env = LiberoEnv(EnvConfig(suite=suite, tasks=tuple(group)), num_worlds=n)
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
    from mjx_tasks.assets.suites import get_suite, parse_tasks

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
                       keep_failed: bool = False, show_progress: bool = True) -> ShardWriter:
    """Expert demos of (suite, tasks) jobs (`parse_specs`) kept in memory: `DemoSet([writer])` reads
    them. Same episodes as `train.py demos` with the same settings."""
    writer = ShardWriter(None, cameras, resolution, image_every,
                         config={"jobs": [[s, t] for s, t in jobs], "episodes": episodes, "image_every": image_every,
                                 "resolution": resolution, "max_steps": max_steps, "seed": seed})
    for suite, tasks in jobs:
        generate(suite, tasks, episodes, writer, worlds=worlds or default_worlds(), max_steps=max_steps,
                 seed=seed, keep_failed=keep_failed, show_progress=show_progress)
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
    from mjx_tasks.assets.suites import EVAL_SUITES, get_suite, parse_tasks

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
                 max_steps=a.max_steps, seed=a.seed, keep_failed=a.keep_failed, show_progress=not a.quiet)
        writer.flush()
    writer.flush()
    _report(writer)
    print(f"[demos] {time.time() - t0:.0f}s", file=sys.stderr)
    return {"out": str(writer.out), "counts": writer.counts, "shards": writer.shards}


if __name__ == "__main__":
    main()
