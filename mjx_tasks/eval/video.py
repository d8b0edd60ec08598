"""Episode videos: mp4 (OpenCV) of the recorded cameras side by side, the instruction and the outcome drawn on.

Frames come from the rollout trace (mjx_tasks.eval.rollout.batch_program `record=`): one per control step
(20 Hz), the images the policy saw (sensor noise included). The video stops a second after the episode ends.
"""
from __future__ import annotations

import textwrap
from pathlib import Path
from typing import Sequence

import numpy as np

FPS = 20
MIN_HEIGHT = 256


def _caption(frame: np.ndarray, lines: Sequence[str], color: tuple[int, int, int], top: bool) -> None:
    import cv2

    h = 18
    y0 = 4 if top else frame.shape[0] - h * len(lines) - 4
    cv2.rectangle(frame, (0, y0 - 2), (frame.shape[1], y0 + h * len(lines) + 2), (0, 0, 0), -1)
    for i, line in enumerate(lines):
        cv2.putText(frame, line, (6, y0 + h * (i + 1) - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, color, 1, cv2.LINE_AA)


def compose(images: Sequence[np.ndarray], instruction: str, status: str, ok: bool | None) -> np.ndarray:
    """One BGR frame: the cameras' RGB images [H, W, 3] side by side, scaled to >= MIN_HEIGHT px."""
    import cv2

    frame = np.concatenate([np.asarray(im, np.uint8) for im in images], axis=1)
    scale = max(1, int(np.ceil(MIN_HEIGHT / frame.shape[0])))
    frame = cv2.resize(frame, (frame.shape[1] * scale, frame.shape[0] * scale), interpolation=cv2.INTER_NEAREST)
    frame = np.ascontiguousarray(frame[..., ::-1])
    width = max(20, frame.shape[1] // 8)
    _caption(frame, textwrap.wrap(instruction, width)[:3] or [""], (255, 255, 255), top=True)
    color = (255, 255, 255) if ok is None else ((80, 220, 80) if ok else (80, 80, 240))
    _caption(frame, [status], color, top=False)
    return frame


def write_episode(path: Path, frames: dict[str, np.ndarray], success: np.ndarray, done: np.ndarray,
                  instruction: str, title: str = "", fps: int = FPS) -> Path:
    """`frames`: camera -> uint8 [T, H, W, 3]; `success`, `done`: [T] per step. Writes an mp4 and returns it."""
    import cv2

    cams = list(frames)
    T = len(success)
    ends = np.flatnonzero(np.asarray(done))
    last = min(T, (int(ends[0]) + 1 + fps) if ends.size else T)
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = None
    try:
        for t in range(last):
            ok = bool(success[t])
            status = f"{title} step {t + 1}" + (" SUCCESS" if ok else (" FAILED" if done[t] else ""))
            frame = compose([frames[c][t] for c in cams], instruction, status.strip(),
                            ok if (ok or done[t]) else None)
            if writer is None:
                writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps,
                                         (frame.shape[1], frame.shape[0]))
                if not writer.isOpened():
                    raise OSError(f"OpenCV cannot write mp4 to {path}")
            writer.write(frame)
    finally:
        if writer is not None:
            writer.release()
    return path
