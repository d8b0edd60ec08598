"""The LIBERO task suites: names, sizes and evaluation horizons."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Suite:
    name: str
    num_tasks: int
    # Max control steps per episode, as LIBERO evaluations (openpi, LIBERO-Plus) use them: the longest
    # human demonstration of the suite plus a margin.
    horizon: int


SUITES: dict[str, Suite] = {
    s.name: s
    for s in (
        Suite("libero_spatial", 10, 220),
        Suite("libero_object", 10, 280),
        Suite("libero_goal", 10, 300),
        Suite("libero_10", 10, 520),
        Suite("libero_90", 90, 400),
    )
}

EVAL_SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")

# LIBERO evaluations wait this many control steps after loading an init state, sending the "do nothing,
# gripper open" action, so that objects dropped in by the init state come to rest (openpi's
# `num_steps_wait`, which LIBERO-Plus's evaluation keeps).
SETTLE_STEPS = 10
SETTLE_ACTION = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0)


def get_suite(name: str) -> Suite:
    try:
        return SUITES[name]
    except KeyError:
        raise ValueError(f"unknown suite {name!r}; known suites: {', '.join(SUITES)}") from None


def parse_tasks(spec: str | None, suite: Suite) -> list[int]:
    """'0,3,5-7' -> [0, 3, 5, 6, 7]; None or 'all' -> every task of the suite."""
    if spec is None or spec == "all":
        return list(range(suite.num_tasks))
    out: list[int] = []
    for part in spec.split(","):
        part = part.strip()
        try:
            if "-" in part:
                lo, hi = (int(x) for x in part.split("-"))
                out.extend(range(lo, hi + 1))
            else:
                out.append(int(part))
        except ValueError:
            raise ValueError(f"bad task list {spec!r}: use indices like '0,3,5-7'") from None
    bad = [t for t in out if not 0 <= t < suite.num_tasks]
    if bad:
        raise ValueError(f"task index {bad[0]} out of range for {suite.name} (0..{suite.num_tasks - 1})")
    return out
