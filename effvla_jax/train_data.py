"""Host-side training data: instruction tokens, action normalisation, deterministic batches.

The conventions here are the contract between training and evaluation (a checkpoint's meta records
them, see `obs_meta`); the eval adapter must build observations with the same functions:
- instruction -> `encode_instructions(cfg, texts)`: Qwen2.5 ChatML user turn (no system turn) when
  the LM has the real Qwen vocabulary, else (tiny test scale) UTF-8 bytes folded into the vocab;
  right-padded to cfg.max_text_tokens with a validity mask.
- actions: dims 0-5 min-max normalised to [-1, 1] between the corpus' 1st and 99th percentiles
  (OpenVLA-OFT's bounds_q99), clipped; the gripper (dim 6, already -1 / +1) passes through.
  The policy predicts normalised actions; `ActionNorm.unnormalize` maps them back.
- images: demo frames at their stored size; training augments (train_step.augment) and resizes to
  the model's size, evaluation only resizes (augment with enabled=False).
- proprio: mjx_tasks.demos.proprio_vector (8-D), unnormalised.
Batches are a pure function of (seed, step): epoch e visits frames in permutation(seed, e), so a
resumed run sees exactly the data the uninterrupted one would have.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from effvla_jax import policy

__all__ = ["ActionNorm", "encode_instructions", "batch_frames", "Batcher", "obs_meta", "fast_ids_host"]

QWEN_VOCAB_MIN = 151643     # an LM with at least this many ids uses the real Qwen2.5 tokenizer


class Frames(Protocol):
    """What the batcher needs of a demo set (mjx_tasks.demos.DemoSet)."""
    def __len__(self) -> int: ...
    def get(self, frames: np.ndarray, chunk: int) -> dict[str, np.ndarray]: ...
    @property
    def instructions(self) -> list[str]: ...


# ----------------------------------------------------------------------------- instructions

def encode_instructions(cfg: policy.PolicyConfig, texts: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """(tokens int32 [n, T], mask bool [n, T]) for cfg.max_text_tokens = T."""
    T = cfg.max_text_tokens
    toks = np.zeros((len(texts), T), np.int32)
    mask = np.zeros((len(texts), T), bool)
    if cfg.language.vocab_size >= QWEN_VOCAB_MIN:
        from effvla_jax.tokenizer import QwenTokenizer

        tok = QwenTokenizer.load()
        seqs = [tok.chat_prompt(t, system=None) for t in texts]
    else:
        hi = cfg.fast_ids()[0] if cfg.substrate == "fast" else cfg.language.vocab_size
        seqs = [[b % hi for b in t.encode("utf-8")] for t in texts]
    for i, s in enumerate(seqs):
        if len(s) > T:
            raise ValueError(f"instruction {texts[i]!r} needs {len(s)} tokens > max_text_tokens={T}")
        if not s:
            raise ValueError(f"instruction {i} is empty")
        toks[i, :len(s)], mask[i, :len(s)] = s, True
    return toks, mask


# ----------------------------------------------------------------------------- actions

@dataclass(frozen=True)
class ActionNorm:
    low: tuple[float, ...]
    high: tuple[float, ...]
    normalized: tuple[bool, ...] = (True,) * 6 + (False,)

    @staticmethod
    def fit(actions: np.ndarray, max_rows: int = 1_000_000, seed: int = 0) -> "ActionNorm":
        a = np.asarray(actions, np.float32)
        if a.ndim != 2 or a.shape[1] != 7 or not len(a):
            raise ValueError(f"ActionNorm.fit: actions must be [S, 7] with S > 0, got {a.shape}")
        if len(a) > max_rows:
            a = a[np.random.default_rng(seed).choice(len(a), max_rows, replace=False)]
        lo, hi = np.quantile(a, 0.01, axis=0), np.quantile(a, 0.99, axis=0)
        hi = np.where(hi - lo < 1e-6, lo + 1e-6, hi)
        return ActionNorm(tuple(map(float, lo)), tuple(map(float, hi)))

    def normalize(self, a: np.ndarray) -> np.ndarray:
        lo, hi, m = np.asarray(self.low), np.asarray(self.high), np.asarray(self.normalized)
        n = np.clip(2.0 * (a - lo) / (hi - lo) - 1.0, -1.0, 1.0)
        return np.where(m, n, a).astype(np.float32)

    def unnormalize(self, x: Any) -> Any:
        """Works on numpy and jax arrays [..., 7]."""
        lo, hi, m = np.asarray(self.low, np.float32), np.asarray(self.high, np.float32), np.asarray(self.normalized)
        xp = np if isinstance(x, np.ndarray) else __import__("jax.numpy", fromlist=["numpy"])
        return xp.where(m, (x + 1.0) * 0.5 * (hi - lo) + lo, x)

    def to_meta(self) -> dict:
        return {"low": list(self.low), "high": list(self.high), "normalized": list(self.normalized)}

    @staticmethod
    def from_meta(d: dict) -> "ActionNorm":
        return ActionNorm(tuple(d["low"]), tuple(d["high"]), tuple(bool(x) for x in d["normalized"]))


def obs_meta(cfg: policy.PolicyConfig, norm: ActionNorm, cameras: tuple[str, ...], demo_image_size: int) -> dict:
    """What an evaluator needs to feed this policy; stored in the checkpoint meta under 'obs'."""
    return {"cameras": list(cameras), "image_size": cfg.vision.image_size, "demo_image_size": demo_image_size,
            "resize": "linear antialiased, no crop at eval", "proprio": "mjx_tasks.demos.proprio_vector",
            "prompt": "qwen chatml user turn" if cfg.language.vocab_size >= QWEN_VOCAB_MIN else "utf8 bytes",
            "action_norm": norm.to_meta(), "chunk": cfg.chunk}


def fast_ids_host(cfg: policy.PolicyConfig, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """FAST ids [B, M] + mask of normalised chunks (host BPE; long sequences truncated to M)."""
    from effvla_jax import fast_tokenizer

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
        perm = np.random.default_rng([seed, e]).permutation(n)
        out.extend(perm[off:off + batch - len(out)].tolist())
    return np.asarray(out, np.int64)


class Batcher:
    """Deterministic batches for policy.loss with a background prefetch thread."""

    def __init__(self, data: Frames, cfg: policy.PolicyConfig, norm: ActionNorm, batch: int, seed: int,
                 prefetch: int = 2):
        self.data, self.cfg, self.norm, self.batch, self.seed = data, cfg, norm, batch, seed
        self.tokens, self.token_mask = encode_instructions(cfg, data.instructions)
        self.prefetch = prefetch
        self._cache: dict[int, dict] = {}
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None

    def make(self, step: int) -> dict[str, np.ndarray]:
        idx = batch_frames(len(self.data), self.batch, step, self.seed)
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
