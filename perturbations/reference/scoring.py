"""Success rates over reference tasks, with the reference's task-count-weighted Total.

The reference runs every task once and reports per-axis success rates and a Total over all tasks
(README leaderboard: its Total is the per-axis rates weighted by the axes' task counts, e.g. OpenVLA-OFT's
56.4, 31.9, 79.5, 88.7, 93.3, 75.8, 74.2 over 1599, 1550, 1537, 1142, 1076, 1601, 1525 tasks give 69.6,
not the plain mean 71.4). A count-weighted mean of any grouping is the pooled rate over the tasks, so
every table here is pooled: the Total of a run over some suites is comparable with the leaderboard's only
when the run covers all four (their shares: `suite_weights`). Unlabeled tasks (difficulty level None:
121 libero_goal light tasks) count in the Total and their axis, under level None in `by_level`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterable, Mapping


@dataclass(frozen=True)
class Rate:
    successes: int
    tasks: int

    @property
    def rate(self) -> float:
        return self.successes / self.tasks if self.tasks else float("nan")


@dataclass(frozen=True)
class Scores:
    total: Rate
    by_suite: dict[str, Rate]
    by_axis: dict[str, Rate]
    by_level: dict[tuple[str, int | None], Rate]         # (axis, level)
    by_suite_axis: dict[tuple[str, str], Rate]


def _add(groups: dict, key, ok: bool) -> None:
    s, n = groups.get(key, (0, 0))
    groups[key] = (s + int(ok), n + 1)


def weighted_total(results: Iterable[tuple[Any, bool]] | Mapping[Any, bool]) -> Scores:
    """Rates from per-task outcomes: (task, success) pairs, or a {task: success} mapping, where a task is
    anything with `suite`, `axis` and `level` (table.Task). Each task counts once, so the Total (and every
    group) is weighted by task count."""
    pairs = results.items() if isinstance(results, Mapping) else results
    total, suite, axis, level, suite_axis = {}, {}, {}, {}, {}
    for task, ok in pairs:
        _add(total, None, bool(ok))
        _add(suite, task.suite, bool(ok))
        _add(axis, task.axis, bool(ok))
        _add(level, (task.axis, task.level), bool(ok))
        _add(suite_axis, (task.suite, task.axis), bool(ok))
    if not total:
        raise ValueError("no task results to score")
    rates = lambda g: {k: Rate(*v) for k, v in g.items()}  # noqa: E731
    return Scores(total=Rate(*total[None]), by_suite=rates(suite), by_axis=rates(axis), by_level=rates(level),
                  by_suite_axis=rates(suite_axis))


def weighted_mean(rates: Mapping[Any, float], counts: Mapping[Any, int]) -> float:
    """Group rates weighted by their task counts (the reference's Total from its per-axis numbers)."""
    missing = set(rates) - set(counts)
    if missing:
        raise ValueError(f"no task counts for {sorted(map(str, missing))}")
    n = sum(counts[k] for k in rates)
    return sum(rates[k] * counts[k] for k in rates) / n


def suite_weights(tasks: Iterable[Any]) -> dict[str, float]:
    """Each suite's share of the tasks (a table or its tasks): its weight in the Total."""
    counts: dict[str, int] = {}
    for t in tasks:
        counts[t.suite] = counts.get(t.suite, 0) + 1
    n = sum(counts.values())
    return {s: c / n for s, c in counts.items()}
