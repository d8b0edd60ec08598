"""Sampled episodes into a rerun recording (.rrd): both cameras, actions as scalars, the EEF trajectory
and the object poses in 3D, success events. Entity paths: `<cell>/<task>_<episode>/...`, timeline `step`.

rerun-sdk is the optional `viz` extra (pinned in requirements.lock); it is imported only when asked for.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

ACTION_NAMES = ("dx", "dy", "dz", "rx", "ry", "rz", "gripper")


def open_recording(path: Path, application_id: str = "effvla_eval") -> Any:
    try:
        import rerun as rr
    except ImportError:
        raise SystemExit("--rerun needs rerun-sdk (pip install the `viz` extra: rerun-sdk, pyarrow, psutil)") from None
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(application_id)
    rec.save(str(path))
    return rec


def log_episode(rec: Any, prefix: str, trace: dict[str, np.ndarray], cameras: Sequence[str], instruction: str,
                body_names: Sequence[str], object_bodies: Sequence[int]) -> None:
    """`trace`: one world's per-step arrays ([T, ...]: action, eef_pos, xpos, success, done, cameras)."""
    import rerun as rr

    prefix = prefix.strip("/")
    rec.log(f"{prefix}/instruction", rr.TextDocument(instruction), static=True)
    T = len(trace["success"])
    ends = np.flatnonzero(trace["done"])
    last = int(ends[0]) + 1 if ends.size else T
    eef = np.asarray(trace["eef_pos"], np.float32)
    obj = list(object_bodies)
    labels = [body_names[b] for b in obj]
    for t in range(last):
        rec.set_time("step", sequence=t)
        for c in cameras:
            rec.log(f"{prefix}/camera/{c}", rr.Image(np.asarray(trace[c][t])))
        for i, name in enumerate(ACTION_NAMES):
            rec.log(f"{prefix}/action/{name}", rr.Scalars(float(trace["action"][t, i])))
        rec.log(f"{prefix}/world/eef_trajectory", rr.LineStrips3D([eef[:t + 1]]))
        if obj:
            rec.log(f"{prefix}/world/objects", rr.Points3D(np.asarray(trace["xpos"][t][obj], np.float32),
                                                          labels=labels, radii=0.01))
        if bool(trace["success"][t]) and (t == 0 or not bool(trace["success"][t - 1])):
            rec.log(f"{prefix}/events", rr.TextLog(f"success at step {t + 1}", level="INFO"))
    if not bool(trace["success"][last - 1]):
        rec.log(f"{prefix}/events", rr.TextLog(f"failed after {last} steps", level="WARN"))
