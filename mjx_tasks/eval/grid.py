"""An evaluation grid: cells (suite x axis x level), the batches that run them, and the results file.

A cell's episodes are spread round-robin over the suite's tasks (episode j of a cell runs task
tasks[j % T] with that task's episode index j // T; the stored init state is that index mod 50), so a
cell of 70 episodes gives every task 7. Plain LIBERO is the cell (suite, "none", 0).

Batches: the worlds of one env share one scene, so the plan groups a suite's tasks by scene and lays
the episodes of every cell of that scene one after another, cut into batches of at most `max_worlds`
(libero_spatial / libero_goal: all 35 cells of a suite in one scene; libero_object / libero_10: one scene
per task). The plan is a pure function of the grid, so a resumed run builds exactly the same batches
(same worlds, same keys) and a cell's result does not depend on what ran before it.

Results: runs/<name>/cells.jsonl, one JSON line per finished cell, appended and fsynced; a killed run
leaves at most a torn last line, which `ResultStore.finished` ignores. Resume = run only the batches that
hold an unfinished cell and write only the unfinished cells (nothing counted twice).

Across processes (eval.py --num-processes N): `share` gives process I a contiguous run of the unfinished
cells, balanced by episodes, and `plan_share` plans its batches from that share alone; process I appends
to its own file (cells.jsonl for process 0, cells.p{I}.jsonl for the others), so no two processes ever
write one file (O_APPEND is not atomic across the hosts of a network filesystem), and `finished` reads all
of them, whichever process count wrote them.
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Iterable, Sequence

from mjx_tasks.assets.suites import EVAL_SUITES, get_suite, parse_tasks

NONE_AXIS = "none"  # the unperturbed cell (plain LIBERO)
# LIBERO-Plus: 4 suites x 7 axes x 5 levels; 10,030 episodes in the reference, here 70 per cell
# (7 per task) = 9,800. Plain LIBERO: 10 tasks x 50 init states per suite.
PLUS_AXES = ("camera", "init", "noise", "light", "background", "layout", "language")
PLUS_LEVELS = (1, 2, 3, 4, 5)
PLUS_EPISODES_PER_CELL = 70
LIBERO_EPISODES_PER_TASK = 50
GRIDS = ("libero-plus", "libero")


@dataclass(frozen=True)
class Cell:
    suite: str
    axis: str
    level: int
    episodes: int
    tasks: tuple[int, ...]

    @property
    def id(self) -> str:
        return f"{self.suite}/{self.axis}/{self.level}"

    def jobs(self) -> list[tuple[int, int]]:
        """(suite task id, episode index of that task) for every episode of the cell."""
        t = len(self.tasks)
        return [(self.tasks[j % t], j // t) for j in range(self.episodes)]


@dataclass(frozen=True)
class WorldJob:
    cell: int       # index into the grid's cells
    task: int       # suite task id
    episode: int    # episode index of that task in that cell


@dataclass(frozen=True)
class Batch:
    index: int
    suite: str
    scene_tasks: tuple[int, ...]   # the env's tasks (suite ids); worlds use positions into this
    jobs: tuple[WorldJob, ...]
    num_worlds: int                # >= len(jobs): a short batch repeats its last job (ignored)

    @property
    def cells(self) -> list[int]:
        return sorted({j.cell for j in self.jobs})


def make_cells(suites: Sequence[str], axes: Sequence[str], levels: Sequence[int], episodes_per_cell: int,
               tasks: Sequence[int] | None = None) -> list[Cell]:
    """Cells in a fixed order (suite, axis, level). Axis "none" takes level 0 only."""
    if episodes_per_cell < 1:
        raise ValueError(f"--episodes-per-cell must be >= 1, got {episodes_per_cell}")
    cells = []
    for s in suites:
        suite = get_suite(s)
        ts = tuple(parse_tasks(None, suite)) if tasks is None else tuple(tasks)
        parse_tasks(",".join(map(str, ts)), suite)  # validates
        if not ts:
            raise ValueError("no tasks selected")
        for a in axes:
            for lv in ((0,) if a == NONE_AXIS else levels):
                cells.append(Cell(s, a, int(lv), int(episodes_per_cell), ts))
    if not cells:
        raise ValueError("the grid has no cells")
    return cells


def parse_suites(text: str) -> list[str]:
    names = [t.strip() for t in text.split(",") if t.strip()]
    if names == ["all"]:
        return list(EVAL_SUITES)
    for n in names:
        get_suite(n)
    if not names:
        raise ValueError("no suite given")
    return list(dict.fromkeys(names))


def plan(cells: Sequence[Cell], scene_of: Any, max_worlds: int) -> list[Batch]:
    """Batches for the cells. `scene_of(suite, task) -> scene id`. Every batch of one scene has the same
    number of worlds (one compiled program per scene)."""
    if max_worlds < 1:
        raise ValueError(f"worlds per batch must be >= 1, got {max_worlds}")
    groups: dict[tuple[str, str], list[WorldJob]] = {}
    scene_tasks: dict[tuple[str, str], list[int]] = {}
    for ci, c in enumerate(cells):
        for task, ep in c.jobs():
            k = (c.suite, scene_of(c.suite, task))
            groups.setdefault(k, []).append(WorldJob(ci, task, ep))
            if task not in scene_tasks.setdefault(k, []):
                scene_tasks[k].append(task)
    batches: list[Batch] = []
    for k, jobs in groups.items():
        n = min(max_worlds, len(jobs))
        tasks = tuple(sorted(scene_tasks[k]))
        for i in range(0, len(jobs), n):
            batches.append(Batch(len(batches), k[0], tasks, tuple(jobs[i:i + n]), n))
    return batches


def share(cells: Sequence[Cell], finished: Iterable[str], num_processes: int, process_id: int) -> list[int]:
    """Process `process_id`'s cells (indices into `cells`, in grid order): the unfinished cells cut into
    `num_processes` contiguous runs of about equal episode count (a cell goes where its middle episode
    falls). Contiguous, so a process touches few scenes (each scene builds and compiles once per process)."""
    if not 0 <= process_id < num_processes:
        raise ValueError(f"process {process_id} of {num_processes}")
    done = set(finished)
    todo = [i for i, c in enumerate(cells) if c.id not in done]
    total = sum(cells[i].episodes for i in todo)
    out, start = [], 0
    for i in todo:
        mid2 = 2 * start + cells[i].episodes          # twice the middle episode's position (integers only)
        if mid2 * num_processes // (2 * total) == process_id:
            out.append(i)
        start += cells[i].episodes
    return out


def plan_share(cells: Sequence[Cell], indices: Sequence[int], scene_of: Any, max_worlds: int) -> list[Batch]:
    """`plan` of the cells `indices` alone, with the jobs' cell numbers still indexing `cells`."""
    batches = plan([cells[i] for i in indices], scene_of, max_worlds) if indices else []
    return [replace(b, jobs=tuple(replace(j, cell=indices[j.cell]) for j in b.jobs)) for b in batches]


def config_hash(config: dict) -> str:
    return hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()[:16]


@dataclass
class ResultStore:
    """runs/<name>/: config.json (what produced the results) and cells.jsonl (one line per finished cell);
    in a multi-process run, process I > 0 appends to cells.p{I}.jsonl instead, and only process 0 writes
    config.json."""
    root: Path
    config: dict = field(default_factory=dict)
    process: int = 0          # which process of the run writes through this store

    @property
    def cells_path(self) -> Path:
        """This process's record file."""
        return self.root / ("cells.jsonl" if self.process == 0 else f"cells.p{self.process}.jsonl")

    def record_files(self) -> list[Path]:
        """Every process's record file that exists: cells.jsonl, then cells.p1.jsonl, cells.p2.jsonl, ..."""
        def number(p: Path) -> int:
            tail = p.name[len("cells.p"):-len(".jsonl")]
            return int(tail) if tail.isdigit() else -1
        others = sorted((p for p in self.root.glob("cells.p*.jsonl") if number(p) > 0), key=number)
        first = self.root / "cells.jsonl"
        return ([first] if first.exists() else []) + others

    def open(self, config: dict) -> None:
        """Start or resume: a directory holding finished cells of a different config is refused (results
        would mix); one whose run ended before any cell finished is taken over."""
        self.root.mkdir(parents=True, exist_ok=True)
        config = json.loads(json.dumps(config))   # as it will read back (tuples -> lists)
        self.config = config
        p = self.root / "config.json"
        if p.exists():
            old, new = json.loads(p.read_text()).get("result_config", {}), config.get("result_config", {})
            if old != new and self.finished():
                diff = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
                raise SystemExit(f"{self.root} holds results of a different configuration (differs in: "
                                 f"{', '.join(diff)}); pass another --name, or delete the directory")
        if self.process != 0:
            return                                # process 0 writes the run's config
        tmp = p.with_suffix(".tmp")
        tmp.write_text(json.dumps(config, indent=1, sort_keys=True))
        os.replace(tmp, p)

    def finished(self) -> dict[str, dict]:
        """Finished cells by id, from every process's file. A torn last line (the process was killed
        mid-write) is ignored."""
        out: dict[str, dict] = {}
        for path in self.record_files():
            for line in path.read_text().splitlines():
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    continue
                if isinstance(rec, dict) and "cell" in rec:
                    out.setdefault(rec["cell"], rec)   # first write wins: a cell is never counted twice
        return out

    def append(self, record: dict) -> None:
        self.root.mkdir(parents=True, exist_ok=True)
        data = self.cells_path.read_bytes() if self.cells_path.exists() else b""
        with self.cells_path.open("a") as f:
            if data and not data.endswith(b"\n"):
                f.write("\n")   # close a torn line left by a killed run, so this record parses
            f.write(json.dumps(record, sort_keys=True) + "\n")
            f.flush()
            os.fsync(f.fileno())


def cell_record(cell: Cell, episodes: Iterable[dict], wall_s: float, env_steps: int, extra: dict) -> dict:
    """The JSON line of a finished cell: counts per task, every episode, timing apportioned by worlds."""
    eps = sorted(episodes, key=lambda e: (e["task"], e["episode"]))
    per_task: dict[str, list[int]] = {}
    for e in eps:
        n_s = per_task.setdefault(str(e["task"]), [0, 0])
        n_s[0] += 1
        n_s[1] += int(e["success"])
    n, s = len(eps), sum(int(e["success"]) for e in eps)
    return {"cell": cell.id, "suite": cell.suite, "axis": cell.axis, "level": cell.level, "episodes": n,
            "successes": s, "success_rate": s / n if n else 0.0, "per_task": per_task, "episode_results": eps,
            "wall_s": wall_s, "env_steps": env_steps, "env_steps_per_s": env_steps / wall_s if wall_s > 0 else None,
            **extra}


def cell_dict(cell: Cell) -> dict:
    return asdict(cell)
