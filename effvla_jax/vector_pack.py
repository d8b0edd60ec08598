"""A layer's 1-D weights (norm scales, biases) packed into one array, for inference.

At batch 1 the host's work per jitted call grows with the number of argument arrays (on an H200 under
the profiler: 3.9 ms for the ~620 arrays of fused EffVLA l/l/l before the first kernel). A Qwen2 layer
has 3 vectors next to its 4 matrices, a SigLIP layer 8 next to 4: packing them leaves 5 arrays per layer.
The vectors are sliced back out inside the program, where they only feed elementwise fusions (no copy
of a GEMM operand, unlike slicing stacked matrices).

`pack(layer)` -> a `VectorPack` (a pytree: the matrices, one flat vector, and the static recipe);
`unpack(x)` restores the layer dict and passes anything else through, so layer code calls it first.
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

Params = Any


@jax.tree_util.register_pytree_node_class
class VectorPack:
    """matrices: the layer dict without its 1-D leaves; flat: those leaves concatenated; recipe: their
    (path, size) in order (static: part of the tree structure, so one compile per layer shape)."""

    def __init__(self, matrices: Params, flat: jax.Array, recipe: tuple[tuple[tuple[str, ...], int], ...]):
        self.matrices, self.flat, self.recipe = matrices, flat, recipe

    def tree_flatten(self):
        return (self.matrices, self.flat), self.recipe

    @classmethod
    def tree_unflatten(cls, recipe, children):
        return cls(children[0], children[1], recipe)


def _items(d: dict, prefix: tuple[str, ...] = ()):
    for k in sorted(d):
        v = d[k]
        if isinstance(v, dict):
            yield from _items(v, prefix + (k,))
        else:
            yield prefix + (k,), v


def _set(d: dict, path: tuple[str, ...], value) -> None:
    for k in path[:-1]:
        d = d.setdefault(k, {})
    d[path[-1]] = value


def pack(layer: Params) -> Params:
    """The layer (a nested dict of arrays) with its 1-D leaves in one vector; a VectorPack passes through.
    All packed vectors must share a dtype (they do: params are cast as a whole)."""
    if isinstance(layer, VectorPack):
        return layer
    vectors = [(p, v) for p, v in _items(layer) if v.ndim == 1]
    if not vectors:
        return layer
    dtypes = {v.dtype for _, v in vectors}
    if len(dtypes) > 1:
        raise ValueError(f"vector_pack.pack: 1-D weights of mixed dtypes {sorted(map(str, dtypes))}")
    matrices: dict = {}
    for p, v in _items(layer):
        if v.ndim != 1:
            _set(matrices, p, v)
    flat = jnp.concatenate([v for _, v in vectors])
    return VectorPack(matrices, flat, tuple((p, int(v.shape[0])) for p, v in vectors))


def unpack(x: Params) -> Params:
    """The layer dict back (static slices of the flat vector); anything but a VectorPack unchanged."""
    if not isinstance(x, VectorPack):
        return x
    out = jax.tree.map(lambda a: a, x.matrices)  # a fresh dict tree: never mutate the caller's
    start = 0
    for path, size in x.recipe:
        _set(out, path, x.flat[start:start + size])
        start += size
    return out
