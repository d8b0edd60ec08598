"""A dependency-free progress bar for long loops (export, rollouts, benchmarks)."""
from __future__ import annotations

import sys
import time


class Progress:
    def __init__(self, total: int, desc: str = "", unit: str = "it", stream=None, min_interval: float = 0.5):
        self.total, self.desc, self.unit = max(1, int(total)), desc, unit
        self.stream = stream or sys.stderr
        self.n, self.t0, self.last, self.min_interval = 0, time.perf_counter(), 0.0, min_interval
        self.postfix = ""
        self.drawn = None       # (n, postfix) last written: close() does not write the same state twice

    def update(self, k: int = 1, postfix: str | None = None) -> None:
        self.n += k
        if postfix is not None:
            self.postfix = postfix
        now = time.perf_counter()
        if now - self.last >= self.min_interval or self.n >= self.total:
            self.last = now
            self._draw(now)

    def _draw(self, now: float) -> None:
        frac = min(1.0, self.n / self.total)
        elapsed = now - self.t0
        rate = self.n / elapsed if elapsed > 0 else 0.0
        eta = f"{(self.total - self.n) / rate:.0f}s" if rate > 0 else "?"
        bar = "#" * int(24 * frac) + "-" * (24 - int(24 * frac))
        msg = (f"\r{self.desc} [{bar}] {self.n}/{self.total} {self.unit} {elapsed:.0f}s"
               f" eta {eta} {rate:.2f} {self.unit}/s {self.postfix}")
        self.stream.write(msg)
        self.stream.flush()
        self.drawn = (self.n, self.postfix)

    def close(self) -> None:
        if self.drawn != (self.n, self.postfix):   # on a pipe "\r" overwrites nothing: no duplicate last line
            self._draw(time.perf_counter())
        self.stream.write("\n")
        self.stream.flush()

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
