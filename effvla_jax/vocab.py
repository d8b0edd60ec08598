"""A reduced token vocabulary: the Qwen2.5 ids a corpus uses, renumbered densely.

LIBERO's instructions (the five suites and the LIBERO-Plus language rewrites) use a few hundred of
Qwen2.5's 151,665 ids, so at `sim` scale a full embedding would be most of the model's parameters and
most of its optimiser traffic. A token map keeps the ids a corpus uses:

    compact id 0      any Qwen id outside the map (unknown; also the padding id, which the mask hides)
    compact id i + 1  Qwen id ids[i]        (ids sorted ascending, no duplicates)

The map is part of the model: `PolicyConfig.token_map` holds `ids` (so a checkpoint's config.json
stores it), the language config's vocab_size is `1 + len(ids)` (plus FAST's ids after it), and the
tokenizer adapter (`prompt.encode_instructions`) applies `compact` after the ChatML prompt is
built. The `sim` map ships as data (`effvla_jax/data/sim_vocab.json`, written by
`python tools/make_sim_vocab.py` from the task instructions; tests/model/test_vocab.py checks it is
current and covers every instruction of the evaluation suites).
"""
from __future__ import annotations

import functools
import json
from pathlib import Path
from typing import Iterable

import numpy as np

__all__ = ["UNKNOWN", "SIM_VOCAB", "build", "compact", "expand", "size", "load", "sim_ids"]

UNKNOWN = 0
SIM_VOCAB = Path(__file__).with_name("data") / "sim_vocab.json"


def build(token_lists: Iterable[Iterable[int]]) -> tuple[int, ...]:
    """The sorted distinct Qwen ids of some tokenised texts."""
    ids = sorted({int(t) for toks in token_lists for t in toks})
    if ids and ids[0] < 0:
        raise ValueError(f"token ids must be >= 0, got {ids[0]}")
    return tuple(ids)


def size(ids: tuple[int, ...]) -> int:
    """Embedding rows a map needs: the unknown id plus one per kept id."""
    return 1 + len(ids)


def compact(ids: tuple[int, ...], qwen_ids: Iterable[int] | np.ndarray) -> np.ndarray:
    """Qwen ids -> compact ids (int32; ids outside the map -> UNKNOWN)."""
    table = np.asarray(ids, np.int64)
    q = np.asarray(list(qwen_ids) if not isinstance(qwen_ids, np.ndarray) else qwen_ids, np.int64)
    pos = np.searchsorted(table, q)
    hit = (pos < len(table)) & (table[np.minimum(pos, len(table) - 1)] == q) if len(table) else np.zeros(q.shape, bool)
    return np.where(hit, pos + 1, UNKNOWN).astype(np.int32)


def expand(ids: tuple[int, ...], compact_ids: Iterable[int] | np.ndarray) -> np.ndarray:
    """Compact ids -> Qwen ids (UNKNOWN -> -1)."""
    table = np.concatenate([[-1], np.asarray(ids, np.int64)])
    c = np.asarray(list(compact_ids) if not isinstance(compact_ids, np.ndarray) else compact_ids, np.int64)
    if c.size and (c.min() < 0 or c.max() >= len(table)):
        raise ValueError(f"compact ids must lie in [0, {len(table)}), got [{c.min()}, {c.max()}]")
    return table[c]


def load(path: str | Path) -> tuple[int, ...]:
    """The `ids` of a token-map file ({"ids": [...], ...}), validated."""
    doc = json.loads(Path(path).read_text())
    ids = tuple(int(x) for x in doc["ids"])
    if list(ids) != sorted(set(ids)):
        raise ValueError(f"{path}: ids must be sorted and distinct")
    return ids


@functools.lru_cache(maxsize=1)
def sim_ids() -> tuple[int, ...]:
    """The `sim` scale's token map (LIBERO instructions and rewrites)."""
    if not SIM_VOCAB.exists():
        raise FileNotFoundError(f"{SIM_VOCAB} is missing; run `python tools/make_sim_vocab.py`")
    return load(SIM_VOCAB)
