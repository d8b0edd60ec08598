"""The LIBERO-Plus tables from cell records: per suite (rows) x axis (columns), and per axis (rows) x level
(columns), each with pooled totals, as markdown, CSV and a PNG plot (drawn with OpenCV; no matplotlib).

Every entry is pooled, i.e. episode-weighted: successes / episodes over all the cells it covers (the
LIBERO-Plus score is the pooled mean, not the mean of axis means), with the binomial standard error
sqrt(p (1 - p) / n).
"""
from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

TOTAL = "total"


@dataclass(frozen=True)
class Entry:
    successes: int
    episodes: int

    @property
    def rate(self) -> float:
        return self.successes / self.episodes if self.episodes else float("nan")

    @property
    def se(self) -> float:
        p, n = self.rate, self.episodes
        return math.sqrt(p * (1.0 - p) / n) if n else float("nan")

    def __add__(self, other: "Entry") -> "Entry":
        return Entry(self.successes + other.successes, self.episodes + other.episodes)


@dataclass(frozen=True)
class Table:
    title: str
    row_label: str
    rows: tuple[str, ...]          # last one is TOTAL
    cols: tuple[str, ...]          # last one is TOTAL
    cells: dict[tuple[str, str], Entry]


def pool(records: Iterable[dict]) -> Entry:
    e = Entry(0, 0)
    for r in records:
        e = e + Entry(int(r["successes"]), int(r["episodes"]))
    return e


def _table(title: str, row_label: str, records: Sequence[dict], row_key, col_key,
           row_order: Sequence, col_order: Sequence) -> Table:
    rows = [str(r) for r in row_order if any(str(row_key(x)) == str(r) for x in records)]
    cols = [str(c) for c in col_order if any(str(col_key(x)) == str(c) for x in records)]
    cells: dict[tuple[str, str], Entry] = {}
    for r in rows:
        for c in cols:
            sel = [x for x in records if str(row_key(x)) == r and str(col_key(x)) == c]
            if sel:
                cells[(r, c)] = pool(sel)
        cells[(r, TOTAL)] = pool(x for x in records if str(row_key(x)) == r)
    for c in cols:
        cells[(TOTAL, c)] = pool(x for x in records if str(col_key(x)) == c)
    cells[(TOTAL, TOTAL)] = pool(records)
    return Table(title, row_label, tuple(rows) + (TOTAL,), tuple(cols) + (TOTAL,), cells)


def _order(values: Iterable, preferred: Sequence = ()) -> list:
    vals = list(dict.fromkeys(values))
    return [p for p in preferred if p in vals] + sorted((v for v in vals if v not in preferred), key=str)


def per_suite(records: Sequence[dict], axis_order: Sequence[str] = ()) -> Table:
    """Rows: suites; columns: axes (pooled over levels)."""
    return _table("Success rate per suite and axis (pooled over levels)", "suite", records,
                  lambda x: x["suite"], lambda x: x["axis"], _order(x["suite"] for x in records),
                  _order((x["axis"] for x in records), axis_order))


def per_axis(records: Sequence[dict], axis_order: Sequence[str] = ()) -> Table:
    """Rows: axes; columns: levels (pooled over suites)."""
    return _table("Success rate per axis and level (pooled over suites)", "axis", records,
                  lambda x: x["axis"], lambda x: x["level"], _order((x["axis"] for x in records), axis_order),
                  sorted({int(x["level"]) for x in records}))


def _fmt(e: Entry | None) -> str:
    if e is None or not e.episodes:
        return ""
    return f"{100 * e.rate:.1f} ± {100 * e.se:.1f} (n={e.episodes})"


def markdown(t: Table) -> str:
    head = [t.row_label] + [c if c != TOTAL else "pooled" for c in t.cols]
    lines = [f"**{t.title}** — success %, ± binomial SE, n = episodes", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in t.rows:
        name = "pooled" if r == TOTAL else r
        lines.append("| " + " | ".join([f"**{name}**" if r == TOTAL else name]
                                       + [_fmt(t.cells.get((r, c))) for c in t.cols]) + " |")
    return "\n".join(lines) + "\n"


def to_csv(t: Table) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow([t.row_label, "column", "successes", "episodes", "success_rate", "se"])
    for r in t.rows:
        for c in t.cols:
            e = t.cells.get((r, c))
            if e is not None and e.episodes:
                w.writerow([r, c, e.successes, e.episodes, f"{e.rate:.6f}", f"{e.se:.6f}"])
    return buf.getvalue()


def plot(t: Table, width: int = 900, height: int = 420) -> np.ndarray:
    """Bar chart of the rows' pooled totals with +-1 SE whiskers, uint8 BGR image (cv2.imwrite-ready)."""
    import cv2

    img = np.full((height, width, 3), 255, np.uint8)
    rows = list(t.rows)
    left, right, top, bottom = 60, 20, 40, 70
    ph, pw = height - top - bottom, width - left - right
    cv2.putText(img, t.title.split(" (")[0] + " (pooled, +-SE)", (left, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.55,
                (0, 0, 0), 1, cv2.LINE_AA)
    for k in range(0, 101, 20):  # y grid in percent
        y = top + ph - int(ph * k / 100)
        cv2.line(img, (left, y), (width - right, y), (220, 220, 220), 1)
        cv2.putText(img, f"{k}", (left - 35, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (80, 80, 80), 1, cv2.LINE_AA)
    slot = pw / max(1, len(rows))
    for i, r in enumerate(rows):
        e = t.cells.get((r, TOTAL))
        if e is None or not e.episodes:
            continue
        x0, x1 = int(left + i * slot + 0.15 * slot), int(left + (i + 1) * slot - 0.15 * slot)
        y = top + ph - int(round(ph * e.rate))
        color = (60, 60, 60) if r == TOTAL else (180, 120, 40)
        cv2.rectangle(img, (x0, y), (x1, top + ph), color, -1)
        lo, hi = (top + ph - int(round(ph * min(1.0, max(0.0, e.rate + s * e.se)))) for s in (-1, 1))
        xc = (x0 + x1) // 2
        cv2.line(img, (xc, lo), (xc, hi), (0, 0, 200), 2)
        cv2.putText(img, f"{100 * e.rate:.1f}", (x0, max(top + 12, y - 6)), cv2.FONT_HERSHEY_SIMPLEX, 0.42,
                    (0, 0, 0), 1, cv2.LINE_AA)
        label = "pooled" if r == TOTAL else r
        cv2.putText(img, label[:12], (x0, top + ph + 20), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.line(img, (left, top + ph), (width - right, top + ph), (0, 0, 0), 1)
    return img


def write(records: Sequence[dict], out_dir: Path, axis_order: Sequence[str] = ()) -> dict[str, Path]:
    """tables.md (both layouts), table_suite.csv, table_axis.csv and table_axis.png under `out_dir`."""
    import cv2

    out_dir.mkdir(parents=True, exist_ok=True)
    ts, ta = per_suite(records, axis_order), per_axis(records, axis_order)
    paths = {"markdown": out_dir / "tables.md", "suite_csv": out_dir / "table_suite.csv",
             "axis_csv": out_dir / "table_axis.csv", "axis_png": out_dir / "table_axis.png"}
    paths["markdown"].write_text(markdown(ts) + "\n" + markdown(ta) + "\n![per axis](table_axis.png)\n")
    paths["suite_csv"].write_text(to_csv(ts))
    paths["axis_csv"].write_text(to_csv(ta))
    if not cv2.imwrite(str(paths["axis_png"]), plot(ta)):
        raise OSError(f"could not write {paths['axis_png']}")
    return paths
