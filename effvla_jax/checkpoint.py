"""Policy checkpoints: a directory with params as safetensors + the exact PolicyConfig as JSON.

Layout of a checkpoint directory PATH:
  config.json              {"format": FORMAT, "policy": <every PolicyConfig field; nested configs as
                            objects>, "meta": <caller's JSON-able dict>}
  params.safetensors       params flattened with weights.flatten ('language.layers.3.q.kernel'),
                           stored in cfg.param_dtype
  fast_tokenizer.safetensors   only for FAST with a fitted tokenizer (fast_tokenizer.to_arrays)
  <name>.safetensors       optional extra trees (e.g. 'opt_state' for --resume), see `save(extra=)`

Writes are atomic: everything goes to a hidden temp directory next to PATH which is then renamed
onto PATH (a previous PATH is moved aside first and removed after), so a reader never sees a half
written checkpoint and a crash leaves either the old or the new one.

`load` rebuilds the structure from `policy.create` under `jax.eval_shape` (no compute) and checks
every tensor's name, shape and dtype against it, so a checkpoint that does not match its own
config fails with the offending key named instead of deep inside jit.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

import jax
import numpy as np

from effvla_jax import fast_tokenizer, policy, weights
from effvla_jax.fast_tokenizer import FastConfig
from effvla_jax.heads.common import HeadConfig
from effvla_jax.language import LanguageConfig
from effvla_jax.vision import VisionConfig
from effvla_jax.weights import CheckpointError

__all__ = ["FORMAT", "save", "load", "load_extra", "config_to_dict", "config_from_dict", "is_checkpoint"]

FORMAT = "effvla-ckpt/1"
_NESTED = {"vision": VisionConfig, "language": LanguageConfig, "head": HeadConfig, "fast": FastConfig}


# ----------------------------------------------------------------------------- config <-> JSON

def config_to_dict(cfg: policy.PolicyConfig) -> dict:
    """Every PolicyConfig field as JSON-able values (the FAST tokenizer itself is stored apart)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if f.name == "fast_tokenizer":
            continue
        out[f.name] = dataclasses.asdict(v) if dataclasses.is_dataclass(v) else v
    return out


def _build(kind: type, d: Any, where: str) -> Any:
    if d is None:
        return None
    if not isinstance(d, dict):
        raise CheckpointError(f"{where}: expected an object, got {type(d).__name__}")
    names = {f.name for f in dataclasses.fields(kind)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise CheckpointError(f"{where}: unknown {kind.__name__} fields {unknown} "
                              "(checkpoint written by a newer version?)")
    try:
        return kind(**d)
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{where}: {e}") from None


def config_from_dict(d: dict, tok: fast_tokenizer.FastTokenizer | None = None,
                     where: str = "config") -> policy.PolicyConfig:
    """Inverse of `config_to_dict`; `tok` re-attaches a FAST tokenizer."""
    d = dict(d)
    if d.get("token_map") is not None:          # JSON list -> the config's hashable tuple
        d["token_map"] = tuple(int(x) for x in d["token_map"])
    for name, kind in _NESTED.items():
        if name in d:
            d[name] = _build(kind, d[name], f"{where}.{name}")
    if tok is not None:
        d["fast_tokenizer"] = policy.fast_head.FrozenTokenizer(tok)
    return _build(policy.PolicyConfig, d, where)


# ----------------------------------------------------------------------------- save

def _flat_numpy(tree: Any) -> dict[str, np.ndarray]:
    # device_get first: one transfer per leaf, works for sharded/replicated arrays too.
    return {k: np.asarray(v) for k, v in weights.flatten(jax.device_get(tree)).items()}


def save(path: str | os.PathLike, params: Any, cfg: policy.PolicyConfig, meta: dict | None = None,
         extra: dict[str, Any] | None = None) -> Path:
    """Write a checkpoint directory atomically; returns its path.

    meta: JSON-able (step, stage, data, action normalisation, ...). extra: {name: pytree of arrays}
    stored as `<name>.safetensors` (optimiser state, RNG keys); read back with `load_extra`.
    """
    path = Path(path).absolute()
    meta = {} if meta is None else meta
    try:
        cfg_json = json.dumps({"format": FORMAT, "policy": config_to_dict(cfg), "meta": meta}, indent=1)
    except TypeError as e:
        raise CheckpointError(f"{path}: meta must be JSON-serialisable ({e})") from None
    extra = extra or {}
    for name in extra:
        if name in ("params", "fast_tokenizer", "config") or not name.isidentifier():
            raise CheckpointError(f"{path}: bad extra name {name!r}")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{path.name}-", dir=path.parent))
    try:
        weights.save_safetensors(tmp / "params.safetensors", _flat_numpy(params),
                                 {"format": FORMAT, "substrate": cfg.substrate})
        if cfg.fast_tokenizer is not None:
            tensors, tmeta = fast_tokenizer.to_arrays(cfg.fast_tokenizer.tok)
            weights.save_safetensors(tmp / "fast_tokenizer.safetensors", tensors, tmeta)
        for name, tree in extra.items():
            weights.save_safetensors(tmp / f"{name}.safetensors", _flat_numpy(tree))
        with open(tmp / "config.json", "w") as f:   # last: its presence marks a complete write
            f.write(cfg_json)
            f.flush()
            os.fsync(f.fileno())
        old = None
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=f".old-{path.name}-", dir=path.parent))
            os.replace(path, old / "ckpt")
        os.replace(tmp, path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


# ----------------------------------------------------------------------------- load

def is_checkpoint(path: str | os.PathLike) -> bool:
    return (Path(path) / "config.json").is_file() and (Path(path) / "params.safetensors").is_file()


def resolve(path: str | os.PathLike, log: Any = None) -> Path:
    """A checkpoint directory as given, or a train.py run directory's final/ (else its newest
    ckpt/step_*), saying on `log` (default stderr) which one it took. ValueError if neither."""
    p = Path(path)
    if not p.exists():
        raise ValueError(f"checkpoint {str(path)!r} does not exist")
    if is_checkpoint(p):
        return p
    latest = p / "ckpt" / "LATEST"
    for cand, what in ((p / "final", "the run's final checkpoint"),
                       (p / "ckpt" / latest.read_text().strip() if latest.is_file() else None,
                        "the run's newest step checkpoint (no final/ yet)")):
        if cand is not None and is_checkpoint(cand):
            print(f"[checkpoint] {path} is a run directory: using {cand} ({what})", file=log or sys.stderr)
            return cand
    raise ValueError(f"{path} is neither a checkpoint (config.json + params.safetensors) nor a train.py run "
                     "directory with final/ or ckpt/LATEST")


def _read_config(path: Path) -> dict:
    if not path.is_dir():
        raise CheckpointError(f"{path}: no such checkpoint directory")
    try:
        doc = json.loads((path / "config.json").read_text())
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no config.json (not a checkpoint, or an interrupted write)") from None
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{path}/config.json: not valid JSON ({e})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT or "policy" not in doc:
        raise CheckpointError(f"{path}/config.json: not an {FORMAT} checkpoint config "
                              f"(format={doc.get('format') if isinstance(doc, dict) else None!r})")
    return doc


def _fill(path: Path, flat: dict[str, np.ndarray], ref: Any) -> Any:
    """Arrays of `flat` placed into the structure of `ref` (ShapeDtypeStructs), checked."""
    want = weights.flatten(ref)
    missing = sorted(set(want) - set(flat))
    unexpected = sorted(set(flat) - set(want))
    if missing or unexpected:
        raise CheckpointError(f"{path}: tensors do not match the config: missing {missing[:5]}"
                              f"{'...' if len(missing) > 5 else ''}, unexpected {unexpected[:5]}"
                              f"{'...' if len(unexpected) > 5 else ''}")
    for k, s in want.items():
        a = flat[k]
        if tuple(a.shape) != tuple(s.shape) or np.dtype(a.dtype) != np.dtype(s.dtype):
            raise CheckpointError(f"{path}: tensor {k!r} is {a.dtype}{list(a.shape)}, the config "
                                  f"needs {np.dtype(s.dtype)}{list(s.shape)}")
    leaves, treedef = jax.tree.flatten(ref)
    names = list(weights.flatten(jax.tree.unflatten(treedef, list(range(len(leaves))))).items())
    order = [None] * len(leaves)
    for name, i in names:
        order[i] = np.array(flat[name])   # copy out of the memory map
    return jax.tree.unflatten(treedef, order)


def load(path: str | os.PathLike) -> tuple[dict, policy.PolicyConfig, dict]:
    """(params as numpy arrays, PolicyConfig, meta) of a checkpoint written by `save`."""
    path = Path(path).absolute()
    doc = _read_config(path)
    tok = None
    if (path / "fast_tokenizer.safetensors").is_file():
        td = weights.load_safetensors(path / "fast_tokenizer.safetensors")
        try:
            tok = fast_tokenizer.from_arrays(dict(td), td.metadata)
        except ValueError as e:
            raise CheckpointError(f"{path}/fast_tokenizer.safetensors: {e}") from None
    cfg = config_from_dict(doc["policy"], tok, f"{path}/config.json policy")
    ref = jax.eval_shape(lambda: policy.create(jax.random.PRNGKey(0), cfg))
    flat = weights.load_safetensors(path / "params.safetensors")
    return _fill(path, flat, ref), cfg, dict(doc.get("meta") or {})


def load_extra(path: str | os.PathLike, name: str, like: Any) -> Any:
    """The extra tree `name` of a checkpoint, checked against and shaped like `like`."""
    path = Path(path).absolute()
    f = path / f"{name}.safetensors"
    if not f.is_file():
        raise CheckpointError(f"{path}: checkpoint has no {name!r} state ({f.name} missing)")
    ref = jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), np.asarray(x).dtype
                                                      if not hasattr(x, "dtype") else x.dtype), like)
    return _fill(f, weights.load_safetensors(f), ref)


def cast(src: str | os.PathLike, dst: str | os.PathLike, dtype: str = "bfloat16") -> Path:
    """A copy of checkpoint `src` with its params stored in `dtype` (the config's param_dtype follows, the
    meta gains 'cast_from'): half the bytes of fp32 in bfloat16, for moving a trained backbone between
    machines (train.py --backbone casts it back to the new policy's param dtype)."""
    params, cfg, meta = load(src)
    target = np.dtype(policy.as_dtype(dtype))
    out = jax.tree.map(lambda x: np.asarray(x).astype(target), params)
    meta = {**meta, "cast_from": {"path": str(Path(src).absolute()), "param_dtype": cfg.param_dtype}}
    return save(dst, out, dataclasses.replace(cfg, param_dtype=dtype), meta)
