"""The paper's substrate contrasts, read on our records: for each pair the paper compares, its LIBERO-Plus
difference at l/l/l beside ours at `sim`, with a one-word reading that the records decide.

Pooled success rates are episode-weighted with the binomial SE sqrt(p(1-p)/n); a difference's SE is the
two SEs in quadrature. The paper gives no per-cell SE; PAPER.md's protocol puts it near PAPER_SE (1.4
points at ~1,000 rollouts per cell), so a paper difference counts as real beyond 2 x sqrt(2) x PAPER_SE.
Ours compare LIBERO-Plus over the grids both substrates have (else the unperturbed suites both have).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from bench import paper

PAPER_SE = 1.4            # points, per cell (PAPER.md: "binomial SE ~1.4 points")
# Heads initialised from the LM's last layers (effvla_jax.policy.VLM_INIT; tests/test_paper_tables.py keeps
# them equal): without a trained backbone (`train.py --backbone`) that copy is of random layers.
VLM_INIT = ("effvla", "effvla_r4", "pi0_vlminit")


def binomial_se(p: float, n: int) -> float:
    """Standard error of a success rate p over n independent episodes."""
    return math.sqrt(p * (1.0 - p) / n) if n > 0 else float("nan")


def pool(records: list[dict]) -> tuple[float, int]:
    """Episode-weighted success rate and total episodes (the paper's pooled score, not a mean of cells)."""
    n = sum(int(r["episodes"]) for r in records)
    return (sum(float(r["success_rate"]) * int(r["episodes"]) for r in records) / n if n else 0.0), n


@dataclass(frozen=True)
class Contrast:
    a: str
    b: str
    tests: str          # what the pair isolates


CONTRASTS = (
    Contrast("effvla", "oft_tf", "VLM-init vs random init (KV-share, 1 pass)"),
    Contrast("effvla_r4", "oft_tf_r4", "VLM-init vs random init (KV-share, 4 passes)"),
    Contrast("effvla", "oft", "KV-share head (VLM-init) vs MLP head"),
    Contrast("oft_tf_r4", "oft_tf", "4 passes vs 1 (random init)"),
    Contrast("effvla_r4", "effvla", "4 passes vs 1 (VLM-init)"),
    Contrast("pi0", "oft_tf", "flow matching (DiT) vs L1 (random init)"),
    Contrast("pi0_vlminit", "pi0", "VLM-init plain blocks vs DiT (flow matching)"),
    Contrast("effvla", "fast", "parallel L1 head vs autoregressive FAST"),
)

# per substrate: {"plus": {suite: [records]}, "libero": {suite: [records]}, "steps": {step counts},
#                 "backbone": whether every record's policy started from a trained backbone}
Split = dict[str, dict]


def difference(ra: dict[str, list[dict]], rb: dict[str, list[dict]]) -> tuple[float, float, list[str]] | None:
    """(a - b in points, its SE, the suites compared) over the suites both have, or None."""
    common = sorted(set(ra) & set(rb))
    if not common:
        return None
    (pa, na), (pb, nb) = (pool([r for s in common for r in recs[s]]) for recs in (ra, rb))
    return 100 * (pa - pb), 100 * math.hypot(binomial_se(pa, na), binomial_se(pb, nb)), common


def reading(paper_delta: float | None, ours: tuple[float, float, list[str]] | None) -> str:
    if ours is None:
        return "not measured yet"
    d, se, _ = ours
    real = abs(d) >= 2 * se
    if paper_delta is None:
        return "no paper number" if not real else f"ours {'+' if d > 0 else '-'} (no paper number)"
    paper_real = abs(paper_delta) >= 2 * math.sqrt(2) * PAPER_SE
    if paper_real and real:
        return "holds" if (d > 0) == (paper_delta > 0) else "reversed"
    if paper_real:
        return "not seen (ours within 2 SE)"
    return "both within noise" if not real else "ours differ; the paper's within its noise"


def render(split: dict[str, Split]) -> list[str]:
    """The contrast table's markdown lines (header first)."""
    head = ["a - b", "what it tests", "paper Δ LIBERO-Plus (l/l/l)", "ours Δ", "compared on", "steps a / b",
            "reading"]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for c in CONTRASTS:
        pa, pb = paper.plus_at_anchor(c.a), paper.plus_at_anchor(c.b)
        pd = pa - pb if pa is not None and pb is not None else None
        sa, sb = split.get(c.a), split.get(c.b)
        ours = None
        if sa and sb:
            ours = difference(sa["plus"], sb["plus"]) or difference(sa["libero"], sb["libero"])
        note = reading(pd, ours)
        steps = "-"
        if sa and sb:
            steps = f"{', '.join(map(str, sorted(sa['steps']))) or '-'} / {', '.join(map(str, sorted(sb['steps']))) or '-'}"
            if ours is not None and sa["steps"] != sb["steps"]:
                note += "; unequal steps"
            if ours is not None and any(s in VLM_INIT and not split[s]["backbone"] for s in (c.a, c.b)):
                note += "; VLM-init from an untrained LM"
        cells = [f"{c.a} - {c.b}", c.tests, "-" if pd is None else f"{pd:+.1f}",
                 "-" if ours is None else f"{ours[0]:+.1f} ± {ours[1]:.1f}",
                 "-" if ours is None else ", ".join(ours[2]), steps, note]
        out.append("| " + " | ".join(cells) + " |")
    return out
