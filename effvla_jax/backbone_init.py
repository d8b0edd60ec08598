"""Start a policy from the trained backbone of another checkpoint (issue 24, item 2: VLM-init that means
something).

A new policy of any substrate takes the vision tower, the projector (where its tensors have the same
names and shapes) and the language backbone of a checkpoint of another substrate (e.g. a stage-B OFT
run); the source's action head is ignored. A head whose config has `vlm_init=True` (EffVLA, EffVLA-r4,
pi0-vlminit) is then initialised from the LOADED backbone's last layers by `policy.vlm_init` (the
mapping `policy.create` applies to its random LM: head layer j = LM layer L-D+j); every other head
(OFT, OFT-TF, pi0, FAST, ...) keeps its random init, so it equals the head of a run created from the
same seed without a backbone (the random-init control).

The source's vision and language configs must equal the new policy's (execution-only fields such as
`attn_impl` and `scan_layers` aside), and so must the vocabulary map (`token_map`): otherwise
`BackboneError` names the first field or tensor that differs, in one line.

    params, info = backbone_init.init_policy(key, cfg, "runs/oft_sim/final")   # = policy.create + load
    params, info = backbone_init.apply(params, cfg, src_params, src_cfg)       # onto created params

`info` (JSON-able) says where the backbone came from and what was loaded; train.py stores it in
args.json and in the checkpoint meta as "backbone".
"""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import jax
import numpy as np

from effvla_jax import checkpoint, policy, weights

__all__ = ["BackboneError", "EXECUTION_FIELDS", "check_configs", "read_config", "check_checkpoint", "apply",
           "init_policy"]

# Config fields that change how a module runs, not its parameters.
EXECUTION_FIELDS = {"vision": ("attn_impl",), "language": ("attn_impl", "scan_layers")}


class BackboneError(ValueError):
    """The checkpoint's backbone does not fit the new policy (one line naming what differs)."""


def _label(cfg: policy.PolicyConfig) -> str:
    return f"{cfg.substrate} {cfg.scale}"


def check_configs(src_cfg: policy.PolicyConfig, cfg: policy.PolicyConfig) -> None:
    """Raise BackboneError naming the first vision / language config field (or token_map) that differs."""
    for part in ("vision", "language"):
        a, b = getattr(src_cfg, part), getattr(cfg, part)
        for f in dataclasses.fields(b):
            if f.name in EXECUTION_FIELDS[part]:
                continue
            va, vb = getattr(a, f.name), getattr(b, f.name)
            if va != vb:
                raise BackboneError(f"{part}.{f.name} is {va!r} in the checkpoint ({_label(src_cfg)}), "
                                    f"{vb!r} in the new policy ({_label(cfg)})")
    if src_cfg.token_map != cfg.token_map:
        def n(tm):
            return "the full vocabulary" if tm is None else f"a {len(tm)}-id map"
        raise BackboneError(f"token_map differs: {n(src_cfg.token_map)} in the checkpoint ({_label(src_cfg)}), "
                            f"{n(cfg.token_map)} in the new policy ({_label(cfg)})")


def _mismatch(part: str, src: Any, dst: Any) -> str | None:
    """None when the two subtrees have the same tensor names and shapes, else what differs first."""
    fs, fd = weights.flatten({part: src}), weights.flatten({part: dst})
    for k in fd:
        if k not in fs:
            return f"tensor {k!r} is missing from the checkpoint"
        if tuple(np.shape(fs[k])) != tuple(np.shape(fd[k])):
            return (f"tensor {k!r} is {list(np.shape(fs[k]))} in the checkpoint, "
                    f"{list(np.shape(fd[k]))} in the new policy")
    extra = [k for k in fs if k not in fd]
    if extra:
        return f"tensor {extra[0]!r} of the checkpoint has no place in the new policy"
    return None


def _take(src: Any, dst: Any) -> Any:
    """src's arrays (copies) in dst's structure and dtypes."""
    return jax.tree.map(lambda d, s: np.array(s, dtype=np.dtype(d.dtype), copy=True), dst, src)


def apply(params: dict, cfg: policy.PolicyConfig, src_params: dict, src_cfg: policy.PolicyConfig,
          source: dict | None = None) -> tuple[dict, dict]:
    """(params with the source's vision, projector (if it fits) and language, and a VLM-init head
    re-initialised from that language; info). `params` are the new policy's (policy.create of `cfg`);
    nothing of them is modified in place. `source`: extra JSON-able provenance for `info`."""
    check_configs(src_cfg, cfg)
    out = dict(params)
    for part in ("vision", "language"):
        why = _mismatch(part, src_params[part], params[part])
        if why:
            raise BackboneError(why)
        out[part] = _take(src_params[part], params[part])
    why = _mismatch("projector", src_params["projector"], params["projector"])
    if why is None:
        out["projector"] = _take(src_params["projector"], params["projector"])
    if cfg.head.vlm_init:
        out["head"] = policy.vlm_init(out["language"], params["head"], cfg.head.depth)
        L = cfg.language.num_layers
        head = f"vlm_init: head layer j = loaded LM layer {L - cfg.head.depth}+j ({cfg.head.depth} layers)"
    else:
        head = "random (the substrate's own init)"
    info = {**(source or {}), "substrate": src_cfg.substrate, "scale": src_cfg.scale,
            "loaded": ["vision"] + (["projector"] if why is None else []) + ["language"],
            "projector": "loaded" if why is None else f"random ({why})", "head": head}
    return out, info


def read_config(path: str | os.PathLike) -> tuple[policy.PolicyConfig, dict]:
    """(PolicyConfig, meta) of a checkpoint from its config.json alone (no tensors read)."""
    path = Path(path).absolute()
    doc = checkpoint._read_config(path)
    return checkpoint.config_from_dict(doc["policy"], where=f"{path}/config.json policy"), dict(doc.get("meta") or {})


def check_checkpoint(path: str | os.PathLike, cfg: policy.PolicyConfig) -> None:
    """check_configs of a checkpoint directory's config against `cfg`, reading no tensors (a cheap
    check before anything slow, e.g. making demos)."""
    check_configs(read_config(path)[0], cfg)


def init_policy(key: jax.Array, cfg: policy.PolicyConfig, path: str | os.PathLike) -> tuple[dict, dict]:
    """policy.create(key, cfg) with the backbone of the checkpoint directory `path` (see `apply`); the
    configs are checked before anything is created."""
    path = Path(path).absolute()
    src_params, src_cfg, meta = checkpoint.load(path)
    check_configs(src_cfg, cfg)
    train = meta.get("train") or {}
    source = {"path": str(path), "step": meta.get("step"), "stage": train.get("stage"),
              "data": train.get("data"), "command": meta.get("command")}
    return apply(policy.create(key, cfg), cfg, src_params, src_cfg, source)
