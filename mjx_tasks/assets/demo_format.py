"""The demonstration format "effvla-demos/1": shards written by `ShardWriter`, read back by `DemoSet`.

Numpy only: training reads demos through this module without the simulator (train.py hands a `DemoSet`
to effvla_jax.train_data, which only needs its `Frames` protocol); demo generation
(mjx_tasks.expert.demos) writes them.

On-disk format (a directory):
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
"""
from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

FORMAT = "effvla-demos/1"
PROPRIO_LAYOUT = "eef_pos[3] + eef_axis_angle[3] (of eef_quat xyzw) + gripper_qpos[2]"
PROPRIO_DIM = 8


class DemoError(ValueError):
    """A demo directory or shard that cannot be used; the message names the file and the field."""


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
