"""The paper's headline numbers as data, keyed by (substrate, scale) in this repository's naming, so that
bench/make_results.py can put them beside our records without a number typed into prose.

Source: ../shared/PAPER.md, "Headline numbers to compare against (RTX 5090, torch.compile)", which
condenses the paper's Table tab:substrates (the 8 substrates at V = L = A = l), tab:deviations (the A and
V sweeps of EffVLA) and tab:depth-width (the L sweeps of EffVLA and pi0). Three cells are not in PAPER.md's
table and come from tab:substrates of the full text (seed/effvla_paper.tex): OFT-TF-r4, EffVLA-r4
(OFT-TF-vlminit-r4) and pi0-vlminit at l/l/l, LIBERO-Plus only (the paper reports no latency for them).

Naming (effvla_jax/scales.py, effvla_jax/policy.py): scale is "V/L/A"; a sweep shrinks one module from l,
so "EffVLA, A = s" is "l/l/s", "EffVLA, L = s" is "l/s/l", "EffVLA, V = s" is "s/l/l". PAPER.md's
"pi0, L = l" is the pi0 l/l/l cell (77.4 %, 53.7 ms in both tables), stored once. FAST's latency is given
only as "~5x EffVLA": stored as None with that note, not as a derived number.

LIBERO-Plus % is the paper's pooled (episode-weighted) score over 4 suites x 7 axes; latency is end to end
per 8-step action chunk, bf16, batch 1, compiled (PAPER.md, "Training and evaluation protocol").
"""
from __future__ import annotations

from dataclasses import dataclass

HARDWARE = "RTX 5090, torch.compile"
# Our substrate names in effvla_jax.policy.SUBSTRATES order (tests/test_paper_tables.py keeps them equal);
# used to order table rows without importing JAX into the results generator.
SUBSTRATES = ("fast", "oft", "oft_tf", "oft_tf_r4", "effvla", "effvla_r4", "pi0", "pi0_vlminit")


@dataclass(frozen=True)
class PaperCell:
    label: str                 # the cell as the paper / PAPER.md names it
    plus_pct: float            # LIBERO-Plus success, %, pooled over suites and axes
    latency_ms: float | None   # None: the paper gives no number (see note)
    note: str = ""             # what the paper says where a number is missing


CELLS: dict[tuple[str, str], PaperCell] = {
    ("effvla", "l/l/l"): PaperCell("EffVLA", 79.8, 39.2),
    ("oft_tf", "l/l/l"): PaperCell("OFT-TF (random init)", 72.7, 39.9),
    ("oft", "l/l/l"): PaperCell("OFT (MLP)", 79.0, 40.1),
    ("pi0", "l/l/l"): PaperCell("pi0 (= pi0, L = l)", 77.4, 53.7),
    ("fast", "l/l/l"): PaperCell("FAST", 57.7, None, "~5x EffVLA"),
    ("effvla", "l/l/s"): PaperCell("EffVLA, A = s", 70.4, 36.9),
    ("effvla", "l/l/m"): PaperCell("EffVLA, A = m", 78.0, 38.4),
    ("effvla", "l/s/l"): PaperCell("EffVLA, L = s", 78.1, 27.8),
    ("effvla", "l/m/l"): PaperCell("EffVLA, L = m", 76.8, 30.6),
    ("effvla", "s/l/l"): PaperCell("EffVLA, V = s", 76.4, 36.4),
    ("pi0", "l/s/l"): PaperCell("pi0, L = s", 70.9, 76.5),
    ("pi0", "l/m/l"): PaperCell("pi0, L = m", 72.8, 53.8),
    # Full text, tab:substrates only (not in PAPER.md's table): no latency reported.
    ("oft_tf_r4", "l/l/l"): PaperCell("OFT-TF-r4", 74.8, None, "not reported"),
    ("effvla_r4", "l/l/l"): PaperCell("EffVLA-r4 (OFT-TF-vlminit-r4)", 79.6, None, "not reported"),
    ("pi0_vlminit", "l/l/l"): PaperCell("pi0-vlminit", 75.2, None, "not reported"),
}


def plus_at_anchor(substrate: str) -> float | None:
    """The paper's l/l/l LIBERO-Plus % for a substrate (None if the paper has none)."""
    cell = CELLS.get((substrate, "l/l/l"))
    return cell.plus_pct if cell else None


def latency_text(cell: PaperCell) -> str:
    """The paper's latency as a table cell: the number, or its note where it gives none."""
    return f"{cell.latency_ms:.1f}" if cell.latency_ms is not None else (cell.note or "-")
