"""Checkpoint I/O through numpy: safetensors read/write, sharded HF checkpoints, config.json.

The safetensors layout is parsed by hand (8-byte little-endian header length, a JSON header,
then raw little-endian tensor bytes) so that bf16 works without torch: `safetensors.numpy`
cannot produce bf16 arrays, `ml_dtypes.bfloat16` can. Tensors are memory-mapped, so loading a
multi-GB checkpoint costs nothing until a tensor is actually read.
"""

from __future__ import annotations

import difflib
import fnmatch
import json
import os
import tempfile
import warnings
from pathlib import Path
from typing import Any

import ml_dtypes
import numpy as np

__all__ = [
    "CheckpointError",
    "TensorDict",
    "load_safetensors",
    "save_safetensors",
    "load_checkpoint",
    "read_config",
    "take",
    "matched_prefix",
    "check_unexpected",
    "flatten",
    "unflatten",
]

# safetensors dtype tag <-> numpy dtype, always little-endian as the format demands.
_DTYPES: dict[str, np.dtype] = {
    "F64": np.dtype("<f8"),
    "F32": np.dtype("<f4"),
    "F16": np.dtype("<f2"),
    "BF16": np.dtype(ml_dtypes.bfloat16),
    "F8_E4M3": np.dtype(ml_dtypes.float8_e4m3fn),
    "F8_E5M2": np.dtype(ml_dtypes.float8_e5m2),
    "I64": np.dtype("<i8"),
    "I32": np.dtype("<i4"),
    "I16": np.dtype("<i2"),
    "I8": np.dtype("i1"),
    "U64": np.dtype("<u8"),
    "U32": np.dtype("<u4"),
    "U16": np.dtype("<u2"),
    "U8": np.dtype("u1"),
    "BOOL": np.dtype("?"),
}
# Keyed by dtype *name* so byte order never matters for the reverse lookup.
_TAGS: dict[str, str] = {dt.newbyteorder("=").name: tag for tag, dt in _DTYPES.items()}

_MAX_HEADER = 100 * 1024 * 1024  # the reference implementation's limit as well


class CheckpointError(ValueError):
    """A checkpoint or config that cannot be used; the message names the key and/or file."""


class TensorDict(dict):
    """A plain ``dict[str, np.ndarray]`` that also remembers where each tensor came from.

    ``files[key]`` is the file holding ``key``, ``path`` the checkpoint that was loaded (`take`
    uses both so its errors can name the file) and ``metadata`` a single file's __metadata__.
    """

    def __init__(self, *args: Any, path: str | None = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.path = path
        self.files: dict[str, str] = {}
        self.metadata: dict[str, str] = {}


# ------------------------------------------------------------------------------------------
# safetensors


def _parse_header(path: str, raw: bytes, data_size: int) -> tuple[dict, dict[str, str]]:
    try:
        header = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{path}: safetensors header is not valid JSON ({e})") from None
    if not isinstance(header, dict):
        raise CheckpointError(f"{path}: safetensors header is not a JSON object")
    metadata = header.pop("__metadata__", None) or {}
    if not isinstance(metadata, dict):
        raise CheckpointError(f"{path}: __metadata__ is not a JSON object")
    spans = []
    for key, info in header.items():
        where = f"{path}: tensor {key!r}"
        if not isinstance(info, dict) or not {"dtype", "shape", "data_offsets"} <= info.keys():
            raise CheckpointError(f"{where}: header entry needs dtype, shape and data_offsets")
        if info["dtype"] not in _DTYPES:
            raise CheckpointError(f"{where}: unsupported dtype {info['dtype']!r}")
        shape, offs = info["shape"], info["data_offsets"]
        if not (isinstance(shape, list) and all(isinstance(s, int) and s >= 0 for s in shape)):
            raise CheckpointError(f"{where}: bad shape {shape!r}")
        if not (isinstance(offs, list) and len(offs) == 2 and all(isinstance(o, int) for o in offs)
                and 0 <= offs[0] <= offs[1]):
            raise CheckpointError(f"{where}: bad data_offsets {offs!r}")
        nbytes = int(np.prod(shape, dtype=np.int64)) * _DTYPES[info["dtype"]].itemsize
        if offs[1] - offs[0] != nbytes:
            raise CheckpointError(f"{where}: data_offsets {offs} span {offs[1] - offs[0]} bytes, "
                                  f"but {info['dtype']}{shape} needs {nbytes}")
        if offs[1] > data_size:
            raise CheckpointError(f"{where}: data ends at byte {offs[1]} but the file holds only "
                                  f"{data_size} data bytes (truncated file?)")
        spans.append((offs[0], offs[1], key))
    spans.sort()
    for (_, end_a, key_a), (start_b, end_b, key_b) in zip(spans, spans[1:]):
        if start_b < end_a and end_b > start_b:  # zero-size tensors may share an offset
            raise CheckpointError(f"{path}: tensors {key_a!r} and {key_b!r} overlap")
    return header, {str(k): str(v) for k, v in metadata.items()}


def read_safetensors_header(path: str | os.PathLike) -> tuple[dict, dict[str, str]]:
    """The parsed (tensor entries, __metadata__) of a safetensors file, without mapping data."""
    header, metadata, _ = _read_header(str(path))
    return header, metadata


def _read_header(path: str) -> tuple[dict, dict[str, str], int]:
    try:
        size = os.path.getsize(path)
        with open(path, "rb") as f:
            head = f.read(8)
            if len(head) < 8:
                raise CheckpointError(f"{path}: file is {size} bytes, too short for a safetensors header")
            n = int.from_bytes(head, "little")
            if n > min(_MAX_HEADER, size - 8):
                raise CheckpointError(f"{path}: header length {n} exceeds the file size {size} "
                                      "(truncated or not a safetensors file)")
            raw = f.read(n)
    except OSError as e:
        raise CheckpointError(f"{path}: cannot read ({e.strerror or e})") from None
    header, metadata = _parse_header(path, raw, size - 8 - n)
    return header, metadata, 8 + n


def load_safetensors(path: str | os.PathLike) -> TensorDict:
    """Load one .safetensors file as read-only memory-mapped numpy arrays (bf16 as ml_dtypes)."""
    path = str(path)
    header, metadata, data_start = _read_header(path)
    data_size = os.path.getsize(path) - data_start
    out = TensorDict(path=path)
    out.metadata = metadata
    if not header:
        return out
    # One map for the whole data section; each tensor is a view into it.
    buf = (np.memmap(path, dtype=np.uint8, mode="r", offset=data_start, shape=(data_size,))
           if data_size > 0 else np.zeros((0,), np.uint8))
    for key, info in header.items():
        dt = _DTYPES[info["dtype"]]
        start, end = info["data_offsets"]
        arr = buf[start:end].view(dt).reshape(tuple(info["shape"]))
        out[key] = arr
        out.files[key] = path
    return out


def save_safetensors(path: str | os.PathLike, tensors: dict[str, np.ndarray],
                     metadata: dict[str, str] | None = None) -> None:
    """Write `tensors` as a safetensors file, atomically (temp file in the same dir + rename).

    Arrays are converted with `np.asarray` (so jax arrays work); tensors are laid out by
    decreasing itemsize and the header padded to 8 bytes, so every tensor is naturally aligned.
    """
    path = str(path)
    if metadata is not None:
        if not isinstance(metadata, dict) or not all(
                isinstance(k, str) and isinstance(v, str) for k, v in metadata.items()):
            raise CheckpointError(f"{path}: metadata must be a dict[str, str]")
    arrays: dict[str, np.ndarray] = {}
    for key, value in tensors.items():
        if not isinstance(key, str) or key == "__metadata__":
            raise CheckpointError(f"{path}: bad tensor name {key!r}")
        arr = np.asarray(value)
        tag = _TAGS.get(arr.dtype.name)
        if tag is None:
            raise CheckpointError(f"{path}: tensor {key!r} has unsupported dtype {arr.dtype}")
        arrays[key] = np.asarray(arr, dtype=_DTYPES[tag], order="C")  # also fixes byte order
    order = sorted(arrays, key=lambda k: (-arrays[k].dtype.itemsize, k))
    header: dict[str, Any] = {}
    if metadata:
        header["__metadata__"] = dict(metadata)
    offset = 0
    for key in order:
        a = arrays[key]
        header[key] = {"dtype": _TAGS[a.dtype.name], "shape": list(a.shape),
                       "data_offsets": [offset, offset + a.nbytes]}
        offset += a.nbytes
    raw = json.dumps(header, separators=(",", ":")).encode("utf-8")
    raw += b" " * (-(8 + len(raw)) % 8)
    parent = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".safetensors", dir=parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(len(raw).to_bytes(8, "little"))
            f.write(raw)
            for key in order:
                f.write(arrays[key].tobytes(order="C"))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


# ------------------------------------------------------------------------------------------
# HF checkpoints


def load_checkpoint(path: str | os.PathLike) -> TensorDict:
    """A .safetensors file, a sharded index file, or a directory holding either
    `model.safetensors` or `model.safetensors.index.json` (weight_map -> shard files)."""
    p = Path(path)
    if p.is_dir():
        if (p / "model.safetensors.index.json").is_file():
            p = p / "model.safetensors.index.json"
        elif (p / "model.safetensors").is_file():
            p = p / "model.safetensors"
        else:
            found = sorted(x.name for x in p.iterdir())[:10]
            raise CheckpointError(f"{p}: no model.safetensors or model.safetensors.index.json "
                                  f"in this directory (found {found})")
    if not p.exists():
        raise CheckpointError(f"{p}: no such checkpoint file")
    if not p.name.endswith(".json"):
        return load_safetensors(p)
    try:
        index = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{p}: cannot read index ({e})") from None
    weight_map = index.get("weight_map") if isinstance(index, dict) else None
    if not isinstance(weight_map, dict) or not weight_map:
        raise CheckpointError(f"{p}: index has no (or an empty) 'weight_map'")
    out = TensorDict(path=str(p))
    shards: dict[str, list[str]] = {}
    for key, shard in weight_map.items():
        shards.setdefault(shard, []).append(key)
    for shard, keys in shards.items():
        shard_path = p.parent / shard
        if not shard_path.is_file():
            raise CheckpointError(f"{p}: shard {shard!r} (holding {keys[0]!r} and {len(keys) - 1} "
                                  f"other tensors) is missing: {shard_path}")
        part = load_safetensors(shard_path)
        for key in keys:
            if key not in part:
                raise CheckpointError(f"{p}: weight_map puts {key!r} in {shard!r}, which lacks it")
        for key, arr in part.items():
            if key in out:
                raise CheckpointError(f"{p}: tensor {key!r} appears in both "
                                      f"{out.files[key]} and {shard_path}")
            out[key] = arr
            out.files[key] = str(shard_path)
    return out


def _normalise_config(cfg: dict, where: str) -> dict:
    cfg = dict(cfg)
    rope = cfg.get("rope_parameters")
    if isinstance(rope, dict) and "rope_theta" in rope:
        theta = rope["rope_theta"]
        if "rope_theta" in cfg and cfg["rope_theta"] != theta:
            raise CheckpointError(f"{where}: rope_theta {cfg['rope_theta']} disagrees with "
                                  f"rope_parameters.rope_theta {theta}")
        cfg["rope_theta"] = theta
        # transformers 5 folds rope_scaling into rope_parameters; restore the hub field.
        if rope.get("rope_type", "default") != "default" and cfg.get("rope_scaling") is None:
            cfg["rope_scaling"] = {k: v for k, v in rope.items() if k != "rope_theta"}
    if "dtype" in cfg:
        if "torch_dtype" in cfg and cfg["torch_dtype"] != cfg["dtype"]:
            raise CheckpointError(f"{where}: dtype {cfg['dtype']!r} disagrees with "
                                  f"torch_dtype {cfg['torch_dtype']!r}")
        cfg["torch_dtype"] = cfg["dtype"]
    for sub in ("text_config", "vision_config"):
        if isinstance(cfg.get(sub), dict):
            cfg[sub] = _normalise_config(cfg[sub], f"{where}: {sub}")
    return cfg


def read_config(path: str | os.PathLike) -> dict:
    """config.json (the file, or a directory holding it), in one normal form: top-level
    `rope_theta` and `torch_dtype` whether the file is hub-style or transformers-5-style
    (`rope_parameters`, `dtype`), also inside `text_config` / `vision_config`."""
    p = Path(path)
    if p.is_dir():
        p = p / "config.json"
    try:
        cfg = json.loads(p.read_text())
    except OSError as e:
        raise CheckpointError(f"{p}: cannot read config ({e.strerror or e})") from None
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{p}: config is not valid JSON ({e})") from None
    if not isinstance(cfg, dict):
        raise CheckpointError(f"{p}: config is not a JSON object")
    return _normalise_config(cfg, str(p))


def take(flat: dict[str, np.ndarray], key: str, shape: tuple[int, ...], *, transpose: bool = False,
         prefixes: tuple[str, ...] = ("",), used: set[str] | None = None) -> np.ndarray:
    """The first of `prefix + key` present in `flat`, axes reversed if `transpose` (HF Linear
    [out, in] -> our [in, out]), checked against `shape` after the transpose. The full name read
    is added to `used` (for `check_unexpected`)."""
    source = getattr(flat, "path", None)
    for prefix in prefixes:
        full = prefix + key
        if full in flat:
            if used is not None:
                used.add(full)
            arr = flat[full]
            stored = tuple(arr.shape)
            if transpose:
                arr = arr.T
            if tuple(arr.shape) != tuple(shape):
                files = getattr(flat, "files", {})
                src = files.get(full, source)
                raise CheckpointError(
                    f"tensor {full!r}{f' in {src}' if src else ''}: expected shape {tuple(shape)}"
                    f"{' after transpose' if transpose else ''}, found {tuple(arr.shape)}"
                    f"{f' (stored {stored})' if transpose else ''}")
            return arr
    tried = [p + key for p in prefixes]
    near = difflib.get_close_matches(tried[0], list(flat.keys()), n=3)
    raise CheckpointError(
        f"missing tensor {key!r}{f' in {source}' if source else ''} (tried {tried})"
        f"{f'; similar keys: {near}' if near else ''}")


def matched_prefix(flat: dict[str, np.ndarray], key: str, prefixes: tuple[str, ...]) -> str | None:
    """The prefix under which `take` finds `key` (the first of `prefixes` that holds it), or None."""
    return next((p for p in prefixes if p + key in flat), None)


_SHOWN = 5  # unexpected names quoted in a message; the count covers the rest


def check_unexpected(flat: dict[str, np.ndarray], used: set[str], *, scope: str = "",
                     skip: tuple[str, ...] = (), strict: bool = True, what: str = "checkpoint"
                     ) -> list[str]:
    """Names in `flat` under `scope` that the loader did not read (`used`) and no `skip` pattern
    (fnmatch, on the full name) marks as known to be skipped; sorted.

    Such tensors mean the checkpoint holds more than its config describes (extra layers, another
    architecture): with `strict` that is a CheckpointError naming the first few and the count;
    `strict=False` loads anyway and says the same in a warning.
    """
    extra = sorted(k for k in flat if k.startswith(scope) and k not in used
                   and not any(fnmatch.fnmatchcase(k, pat) for pat in skip))
    if not extra:
        return extra
    source = getattr(flat, "path", None)
    shown = ", ".join(repr(k) for k in extra[:_SHOWN]) + (", ..." if len(extra) > _SHOWN else "")
    msg = (f"{what}{f' {source}' if source else ''}: {len(extra)} unexpected tensor(s) the config does "
           f"not use: {shown}")
    if strict:
        raise CheckpointError(msg + " (strict=False loads without them)")
    warnings.warn(msg + " (ignored: strict=False)", stacklevel=3)
    return extra


# ------------------------------------------------------------------------------------------
# param trees <-> flat HF names


def flatten(tree: Any) -> dict[str, Any]:
    """Nested dicts/lists -> {'a.0.b': leaf}. Leaves are returned as given; None leaves are
    dropped (frozen optimiser slots, absent optional params)."""
    out: dict[str, Any] = {}

    def walk(node: Any, prefix: str) -> None:
        if isinstance(node, dict):
            items = node.items()
        elif isinstance(node, (list, tuple)):
            items = enumerate(node)
        else:
            if node is not None:
                out[prefix[:-1]] = node
            return
        for k, v in items:
            if isinstance(node, dict):
                if not isinstance(k, str) or not k or "." in k:
                    raise ValueError(f"flatten: key {k!r} under {prefix[:-1]!r} must be a non-empty "
                                     "str without '.'")
            walk(v, f"{prefix}{k}.")

    walk(tree, "")
    return out


def _is_index(part: str) -> bool:
    return part.isascii() and part.isdigit() and str(int(part)) == part


def unflatten(flat: dict[str, Any]) -> dict:
    """Inverse of `flatten`: split on '.', levels whose keys are all integers become lists."""
    root: dict = {}
    for name, value in flat.items():
        parts = name.split(".")
        if not all(parts):
            raise ValueError(f"unflatten: empty path component in {name!r}")
        node = root
        for i, part in enumerate(parts[:-1]):
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ValueError(f"unflatten: {'.'.join(parts[:i + 1])!r} is both a leaf and a subtree")
            node = child
        if parts[-1] in node:
            raise ValueError(f"unflatten: {name!r} is both a leaf and a subtree")
        node[parts[-1]] = value

    def listify(node: Any, path: str) -> Any:
        if not isinstance(node, dict):
            return node
        keys = list(node)
        if keys and all(_is_index(k) for k in keys):
            idx = sorted(int(k) for k in keys)
            if idx != list(range(len(idx))):
                raise ValueError(f"unflatten: list {path or '<root>'!r} has indices {idx[:8]}..., "
                                 "not 0..n-1")
            return [listify(node[str(i)], f"{path}.{i}".lstrip(".")) for i in idx]
        if any(_is_index(k) for k in keys):
            raise ValueError(f"unflatten: {path or '<root>'!r} mixes integer and name keys {keys[:8]}")
        return {k: listify(v, f"{path}.{k}".lstrip(".")) for k, v in node.items()}

    out = listify(root, "")
    if isinstance(out, list):
        raise ValueError("unflatten: the root must be a dict, got integer top-level keys")
    return out
