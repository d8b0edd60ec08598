"""Host-side training data: instruction tokens, action normalisation, deterministic batches.

The conventions here are the contract between training and evaluation (a checkpoint's meta records
them, see `obs_meta`); the eval adapter must build observations with the same functions:
- instruction -> `encode_instructions(cfg, texts)`, which is effvla_jax.prompt's (Qwen2.5 ChatML
  with the default system turn, cut / right-padded to cfg.max_text_tokens, ids folded into toy vocabs).
- actions: by default (`none`) the expert's env actions as they are (in [-1, 1]), so eval needs no
  post-processing; `q99` min-max normalises dims 0-5 between the corpus' 1st / 99th percentiles
  (OpenVLA-OFT's bounds_q99), and then eval must apply `ActionNorm.unnormalize` (checkpoint meta).
- images: demo frames at their stored size; training augments (train_step.augment) and resizes to
  the model's size, evaluation only resizes (augment with enabled=False).
- proprio: mjx_tasks.expert.demos.proprio_vector (8-D), unnormalised.
Batches are a pure function of (seed, step): epoch e visits frames in permutation(seed, e), so a
resumed run sees exactly the data the uninterrupted one would have.
"""

from __future__ import annotations

import functools
import threading
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from effvla_jax import fast_tokenizer, policy, prompt

__all__ = ["ActionNorm", "encode_instructions", "batch_frames", "Batcher", "frame_table", "RandomFrames",
           "obs_meta", "fast_ids_host"]



class Frames(Protocol):
    """What the batcher needs of a demo set (mjx_tasks.assets.demo_format.DemoSet)."""
    def __len__(self) -> int: ...
    def get(self, frames: np.ndarray, chunk: int) -> dict[str, np.ndarray]: ...
    @property
    def instructions(self) -> list[str]: ...


# ----------------------------------------------------------------------------- instructions

def encode_instructions(cfg: policy.PolicyConfig, texts: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """(tokens int32 [n, T], mask bool [n, T]) for cfg.max_text_tokens = T: exactly what the
    evaluation adapter (mjx_tasks.eval.effvla_policy, through prompt.encode_instructions) feeds the policy."""
    out = prompt.encode_instructions(cfg, list(texts))
    if not out["token_mask"].any(axis=1).all():
        raise ValueError("an instruction encodes to no tokens")
    return out["tokens"], out["token_mask"]


# ----------------------------------------------------------------------------- actions

@dataclass(frozen=True)
class ActionNorm:
    """kind 'none': actions used as they are (the expert's are already in [-1, 1]; clipped), so the
    policy's output is the env action, which is what eval's adapter sends. kind 'q99': dims marked
    `normalized` mapped [low, high] -> [-1, 1] (bounds_q99); eval must then apply `unnormalize`
    with the checkpoint's meta['obs']['action_norm']."""
    kind: str = "none"
    low: tuple[float, ...] = (-1.0,) * 7
    high: tuple[float, ...] = (1.0,) * 7
    normalized: tuple[bool, ...] = (True,) * 6 + (False,)

    @staticmethod
    def fit(actions: np.ndarray, kind: str = "none", max_rows: int = 1_000_000, seed: int = 0) -> "ActionNorm":
        if kind not in ("none", "q99"):
            raise ValueError(f"action normalisation must be 'none' or 'q99', got {kind!r}")
        a = np.asarray(actions, np.float32)
        if a.ndim != 2 or a.shape[1] != 7 or not len(a):
            raise ValueError(f"ActionNorm.fit: actions must be [S, 7] with S > 0, got {a.shape}")
        if kind == "none":
            return ActionNorm()
        if len(a) > max_rows:
            a = a[np.random.default_rng(seed).choice(len(a), max_rows, replace=False)]
        lo, hi = np.quantile(a, 0.01, axis=0), np.quantile(a, 0.99, axis=0)
        hi = np.where(hi - lo < 1e-6, lo + 1e-6, hi)
        return ActionNorm("q99", tuple(map(float, lo)), tuple(map(float, hi)))

    def normalize(self, a: np.ndarray) -> np.ndarray:
        if self.kind == "none":
            return np.clip(a, -1.0, 1.0).astype(np.float32)
        lo, hi, m = np.asarray(self.low), np.asarray(self.high), np.asarray(self.normalized)
        n = np.clip(2.0 * (a - lo) / (hi - lo) - 1.0, -1.0, 1.0)
        return np.where(m, n, a).astype(np.float32)

    def unnormalize(self, x: Any) -> Any:
        """Works on numpy and jax arrays [..., 7]."""
        if self.kind == "none":
            return x
        lo, hi, m = np.asarray(self.low, np.float32), np.asarray(self.high, np.float32), np.asarray(self.normalized)
        xp = np if isinstance(x, np.ndarray) else __import__("jax.numpy", fromlist=["numpy"])
        return xp.where(m, (x + 1.0) * 0.5 * (hi - lo) + lo, x)

    def to_meta(self) -> dict:
        return {"kind": self.kind, "low": list(self.low), "high": list(self.high),
                "normalized": list(self.normalized)}

    @staticmethod
    def from_meta(d: dict) -> "ActionNorm":
        return ActionNorm(d.get("kind", "q99"), tuple(d["low"]), tuple(d["high"]),
                          tuple(bool(x) for x in d["normalized"]))


def obs_meta(cfg: policy.PolicyConfig, norm: ActionNorm, cameras: tuple[str, ...], demo_image_size: int) -> dict:
    """What an evaluator needs to feed this policy; stored in the checkpoint meta under 'obs'."""
    return {"cameras": list(cameras), "image_size": cfg.vision.image_size, "demo_image_size": demo_image_size,
            "resize": "linear antialiased, no crop at eval", "proprio": "mjx_tasks.expert.demos.proprio_vector",
            "prompt": "effvla_jax.prompt.encode_instructions", "obs_format": "effvla",
            "action_norm": norm.to_meta(), "chunk": cfg.chunk}


def fast_ids_host(cfg: policy.PolicyConfig, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """FAST ids [B, M] + mask of normalised chunks (host BPE; long sequences truncated to M)."""
    if cfg.fast_tokenizer is None:
        raise ValueError("FAST needs a fitted tokenizer on the config")
    M = cfg.fast.max_tokens
    ids, mask = np.zeros((len(actions), M), np.int32), np.zeros((len(actions), M), bool)
    for b, a in enumerate(np.clip(actions, -1.0, 1.0)):
        t = np.asarray(fast_tokenizer.encode(cfg.fast_tokenizer.tok, a), np.int32)[:M]
        ids[b, :len(t)], mask[b, :len(t)] = t, True
    return ids, mask


# ----------------------------------------------------------------------------- batches

def batch_frames(n: int, batch: int, step: int, seed: int) -> np.ndarray:
    """Frame indices of global step `step`: consecutive slices of per-epoch permutations."""
    if n < 1:
        raise ValueError("empty dataset")
    start = step * batch
    out = []
    while len(out) < batch:
        e, off = divmod(start + len(out), n)
        perm = _epoch_permutation(n, seed, e)
        out.extend(perm[off:off + batch - len(out)].tolist())
    return np.asarray(out, np.int64)


@functools.lru_cache(maxsize=4)
def _epoch_permutation(n: int, seed: int, epoch: int) -> np.ndarray:
    # drawn once per epoch, not once per step (a permutation of 64k frames is ~1 ms of host time)
    perm = np.random.default_rng([seed, epoch]).permutation(n)
    perm.flags.writeable = False
    return perm


class Batcher:
    """Deterministic batches for policy.loss with a background prefetch thread."""

    def __init__(self, data: Frames, cfg: policy.PolicyConfig, norm: ActionNorm, batch: int, seed: int,
                 prefetch: int = 2, rows: slice | None = None):
        self.data, self.cfg, self.norm, self.batch, self.seed = data, cfg, norm, batch, seed
        self.rows = slice(None) if rows is None else rows   # this process's rows of each global batch
        self.tokens, self.token_mask = encode_instructions(cfg, data.instructions)
        self.prefetch = prefetch
        self._cache: dict[int, dict] = {}
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None

    def make(self, step: int) -> dict[str, np.ndarray]:
        return self.fields(batch_frames(len(self.data), self.batch, step, self.seed)[self.rows])

    def fields(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        """The batch of these frames (the rows of `make`'s batch are `fields` of its frame indices)."""
        s = self.data.get(idx, self.cfg.chunk)
        n_img = self.cfg.num_images
        if s["images"].shape[1] < n_img:
            raise ValueError(f"the model reads {n_img} images, the demos hold {s['images'].shape[1]} cameras")
        b = {"images": s["images"][:, :n_img], "tokens": self.tokens[s["task"]],
             "token_mask": self.token_mask[s["task"]], "actions": self.norm.normalize(s["actions"])}
        if self.cfg.proprio_dim:
            if s["proprio"].shape[1] != self.cfg.proprio_dim:
                raise ValueError(f"proprio_dim {self.cfg.proprio_dim} != demo proprio {s['proprio'].shape[1]}")
            b["proprio"] = s["proprio"]
        if self.cfg.substrate == "fast":
            b["fast_tokens"], b["fast_mask"] = fast_ids_host(self.cfg, b["actions"])
        return b

    def row_bytes(self) -> int:
        """Bytes of one frame's batch fields (what `frame_table` holds per frame)."""
        b = self.fields(np.zeros(1, np.int64))
        return int(sum(x.nbytes for x in b.values()))

    def get(self, step: int) -> dict[str, np.ndarray]:
        """Batch `step`; starts preparing the next ones in the background."""
        with self._lock:
            b = self._cache.pop(step, None)
        if b is None:
            b = self.make(step)
        if self.prefetch and (self._thread is None or not self._thread.is_alive()):
            self._thread = threading.Thread(target=self._fill, args=(step + 1,), daemon=True)
            self._thread.start()
        return b

    def _fill(self, start: int) -> None:
        for s in range(start, start + self.prefetch):
            with self._lock:
                if s in self._cache:
                    continue
            b = self.make(s)
            with self._lock:
                for k in [k for k in self._cache if k < start]:
                    del self._cache[k]
                self._cache[s] = b


def frame_table(batcher: Batcher, rows_per_slice: int = 4096) -> dict[str, np.ndarray]:
    """Every frame's batch fields, [n_frames, ...] per key, so that batch `step` is the table's rows
    `batch_frames(n, batch, step, seed)`: a training loop that keeps this table on the device gathers its
    batches there instead of preparing and copying each one on the host. Filled slice by slice into
    preallocated arrays (peak host memory: the table plus one slice)."""
    n = len(batcher.data)
    first = batcher.fields(np.arange(min(rows_per_slice, n), dtype=np.int64))
    table = {k: np.empty((n,) + v.shape[1:], v.dtype) for k, v in first.items()}
    for lo in range(0, n, rows_per_slice):
        part = first if lo == 0 else batcher.fields(np.arange(lo, min(lo + rows_per_slice, n), dtype=np.int64))
        for k, v in part.items():
            table[k][lo:lo + len(v)] = v
    return table


class RandomFrames:
    """`n` frames of random images, actions and proprio of one task: a Frames for timing the data path
    without demos (train.py bench --feed host|table)."""

    def __init__(self, n: int, cfg: policy.PolicyConfig, image_size: int = 128, seed: int = 0):
        rng = np.random.default_rng(seed)
        self.image_size = image_size
        self.images = rng.integers(0, 256, (n, cfg.num_images, image_size, image_size, 3), np.uint8)
        self.actions = rng.uniform(-1, 1, (n, cfg.action_dim)).astype(np.float32)
        self.proprio = rng.normal(size=(n, max(cfg.proprio_dim, 1))).astype(np.float32)

    def __len__(self) -> int:
        return len(self.images)

    def get(self, frames: np.ndarray, chunk: int) -> dict[str, np.ndarray]:
        later = np.minimum(frames[:, None] + np.arange(chunk), len(self) - 1)    # one long episode
        return {"images": self.images[frames], "actions": self.actions[later], "proprio": self.proprio[frames],
                "task": np.zeros(len(frames), np.int64)}

    @property
    def instructions(self) -> list[str]:
        return ["put the black bowl on the plate"]
