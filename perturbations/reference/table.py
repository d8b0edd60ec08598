"""The imported LIBERO-Plus task table: one row per reference task, and the API to read it.

File (JSON, written by `python -m perturbations.reference import PATH`, default
`mjx_tasks.assets.paths.cache_root() / "libero_plus" / "tasks.json"`):
  format      FORMAT
  source      {"path", "commit"} of the checkout it was read from
  robots      {"mounted" | "ground": {"K": [7 arm joint angles, rad]}}: MountedPanda{K} / OnTheGroundPanda{K}
  bases       {suite: [one entry per LIBERO task, by index]}: {"name", "problem", "family",
              "objects": {instance: category}, "fixtures": {...}, "regions": {key: [x0, y0, x1, y1, ...]},
              "placements": {instance: region key}}  (only bases some task uses; others are null)
  tasks       {suite: [rows in the reference's order: row i is benchmark task i, id i + 1]}, a row:
    s   name suffix (name = base name + s)     b   base task index     a   axis
    l   difficulty level (null: unlabeled)
    v   camera (H, V, S, R, E) as the name writes them (camera tasks)
    k   robot variant K (robot tasks)          z   noise code N (noise tasks)
    g   language rewrite K, t its instruction (language tasks; t only in a table imported with text)
    li  light variant N;  bg ["table" | "tb", N];  sc the BDDL problem (scene class) of a light/background task
    ly  {"add": N} or {"level": K, "sample": J, "moved": bool} (layout tasks), with
    r   {region key: [x0, y0, x1, y1, ...]} every placement region with ranges in the task's BDDL
        (m, in the frame of the region's target, rounded to 1e-7), y {key: [lo, hi]} yaw ranges that are
        not (0, 0), o [[instance, category, region key]] objects the task adds to its base's
Region keys are the reference's `<target>_<region>` (bddl_utils.get_regions).
"""
from __future__ import annotations

import json
import lzma
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from mjx_tasks.assets import paths
from perturbations.reference import names

FORMAT = "effvla/libero-plus-tasks/1"
IMPORT_COMMAND = "python -m perturbations.reference import /path/to/LIBERO-plus"


class TableMissing(FileNotFoundError):
    """No imported table where one was looked for."""


def default_path() -> Path:
    return paths.cache_root() / "libero_plus" / "tasks.json"


def table_path(path: str | Path | None) -> Path:
    """The table file for `path`: a .json / .json.xz file as given, else `<folder>/tasks.json`."""
    p = default_path() if path is None else Path(path)
    return p if p.name.endswith((".json", ".json.xz")) and not p.is_dir() else p / "tasks.json"


def read_json(path: Path) -> dict:
    """A table file, plain or xz-compressed (.json.xz)."""
    raw = lzma.decompress(path.read_bytes()) if path.name.endswith(".xz") else path.read_bytes()
    return json.loads(raw)


# -- the typed view --------------------------------------------------------------------------------

@dataclass(frozen=True)
class CameraView:
    """The agentview move of a task, as the reference's `_setup_camera` takes it: h, v, r, e in degrees
    as the name writes them (0..359; `signed()` gives -180..180, the same rotations), s the distance
    scale about the pivot (name's S / 100)."""
    h: int
    v: int
    s: float
    r: int
    e: int

    def signed(self) -> tuple[float, float, float, float, float]:
        """(H, V, S, R, E) with angles in -180..180: perturbations.camera.agentview_pose's arguments."""
        d = names.signed_degrees
        return float(d(self.h)), float(d(self.v)), self.s, float(d(self.r)), float(d(self.e))


@dataclass(frozen=True)
class AddedObject:
    instance: str
    category: str          # an object of the reference's new-object set (its asset pack)
    region: str
    x: float               # the region's centre (rounded to 1e-6 m): a fixed point on the table, as the
    y: float               # reference's add regions are 1e-6 m wide


@dataclass(frozen=True)
class Layout:
    """A layout task's BDDL placement regions. The reference samples every object and fixture in its
    `:init` region (bddl_base_domain.py `_add_placement_initializer`: fixtures take the region's yaw range,
    movable objects their own class's rotation) and runs the task from ONE stored state so sampled
    (benchmark `get_task_init_states`: init_files/libero_newobj/<suite>/<name>.pruned_init, one pickled
    state per task in its repository, in its model's layout: `start` of shift tasks, init_files.py). A shift
    task moves region centres (offsets); an add task keeps them and adds 1..5 objects ((N - 1) // 6 + 1 for
    N = 1..30 in the reference's files) on point regions."""
    kind: str              # "add" or "shift"
    variant: int           # add: N of `_add_N`; shift: K of `_levelK_sampleJ`
    sample: int = 0        # shift: J
    moved: bool = False    # libero_goal `_moved_levelK_sampleJ`
    regions: tuple[tuple[str, tuple[float, ...]], ...] = ()   # every ranged region: (key, rects flat)
    offsets: tuple[tuple[str, float, float], ...] = ()        # (key, dx, dy): centre minus the base's
    yaw: tuple[tuple[str, float, float], ...] = ()
    added: tuple[AddedObject, ...] = ()
    start: tuple[float, ...] | None = None   # shift: the reference's stored state [time, qpos, qvel], if imported

    def offset_map(self) -> dict[str, tuple[float, float]]:
        return {k: (dx, dy) for k, dx, dy in self.offsets}

    def region_map(self) -> dict[str, tuple[float, ...]]:
        return dict(self.regions)


@dataclass(frozen=True)
class Task:
    suite: str
    index: int                     # position in the reference's suite list (benchmark task i, id i + 1)
    name: str
    base: int                      # LIBERO task index of the base task
    base_name: str
    axis: str                      # names.AXES
    level: int | None              # the reference's difficulty label 1..5 (None: unlabeled)
    camera: CameraView | None = None
    robot: int = 0
    robot_qpos: tuple[float, ...] | None = None
    noise: int = 0
    language: int = 0
    text: str | None = None        # the rewritten instruction (language tasks of a table imported with text)
    light: int = 0
    background: tuple[str, int] | None = None
    scene: str | None = None
    layout: Layout | None = None

    @property
    def key(self) -> tuple[str, int]:
        return self.suite, self.index

    @property
    def noise_kind(self) -> str | None:
        return names.noise_kind(self.noise) if self.noise else None

    @property
    def noise_severity(self) -> int:
        return names.noise_severity(self.noise) if self.noise else 0

    @property
    def instruction(self) -> str:
        """What the reference's policy is told: the rewrite for a language task, else the name as words
        (names.name_instruction). A language task of a table imported without text raises."""
        if self.axis == "language":
            if self.text is None:
                raise ValueError(f"{self.name}: the table holds no rewritten instructions; re-import it with text")
            return self.text
        return names.name_instruction(self.name)

    @property
    def clean_instruction(self) -> str:
        """LIBERO's instruction of the base task (its name as words)."""
        return names.name_instruction(self.base_name)


@dataclass(frozen=True)
class BaseTask:
    suite: str
    index: int
    name: str
    problem: str
    family: str                    # "mounted" | "ground": the robot class family of its problem
    objects: dict[str, str]
    fixtures: dict[str, str]
    regions: dict[str, tuple[float, ...]]
    placements: dict[str, str]


@dataclass(frozen=True, eq=False)
class ReferenceTable:
    tasks: tuple[Task, ...]
    bases: dict[str, tuple[BaseTask | None, ...]]
    robots: dict[str, dict[int, tuple[float, ...]]]
    source: dict
    path: Path | None = None

    def __len__(self) -> int:
        return len(self.tasks)

    def __iter__(self) -> Iterator[Task]:
        return iter(self.tasks)

    @property
    def suites(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(t.suite for t in self.tasks))

    @property
    def has_text(self) -> bool:
        return all(t.text is not None for t in self.tasks if t.axis == "language")

    def task(self, suite: str, index: int) -> Task:
        rows = [t for t in self.tasks if t.suite == suite]
        if not 0 <= index < len(rows):
            raise IndexError(f"{suite} has {len(rows)} reference tasks, no task {index}")
        return rows[index]

    def select(self, suite: str | None = None, axis: str | None = None, level: int | None = None,
               base: int | None = None) -> tuple[Task, ...]:
        return tuple(t for t in self.tasks if (suite is None or t.suite == suite) and (axis is None or t.axis == axis)
                     and (level is None or t.level == level) and (base is None or t.base == base))

    def counts(self, *fields: str) -> dict[tuple, int]:
        """Task counts grouped by Task attributes, e.g. counts("suite", "axis")."""
        out: dict[tuple, int] = {}
        for t in self.tasks:
            k = tuple(getattr(t, f) for f in fields)
            out[k] = out.get(k, 0) + 1
        return out


# -- rows -> objects -------------------------------------------------------------------------------

def _centre(rect: list[float]) -> tuple[float, float]:
    return (rect[0] + rect[2]) / 2, (rect[1] + rect[3]) / 2


def _layout(row: dict, base: dict) -> Layout:
    ly, regions = row["ly"], row.get("r", {})
    offsets = []
    for key, rect in regions.items():
        if key in base["regions"]:
            (cx, cy), (bx, by) = _centre(rect), _centre(base["regions"][key])
            offsets.append((key, round(cx - bx, 6), round(cy - by, 6)))
    added = tuple(AddedObject(inst, cat, reg, *(round(c, 6) for c in _centre(regions[reg])))
                  for inst, cat, reg in row.get("o", []))
    common = dict(regions=tuple((k, tuple(v)) for k, v in regions.items()), offsets=tuple(offsets),
                  yaw=tuple((k, lo, hi) for k, (lo, hi) in row.get("y", {}).items()), added=added)
    if "add" in ly:
        return Layout(kind="add", variant=ly["add"], **common)
    return Layout(kind="shift", variant=ly["level"], sample=ly["sample"], moved=ly["moved"],
                  start=tuple(row["st"]) if "st" in row else None, **common)


def _task(suite: str, i: int, row: dict, bases: list, robots: dict) -> Task:
    base = bases[row["b"]]
    v = row.get("v")
    robot = row.get("k", 0)
    qpos = None
    if robot:
        qpos = tuple(robots[base["family"]][robot])
    return Task(suite=suite, index=i, name=base["name"] + row["s"], base=row["b"], base_name=base["name"],
                axis=row["a"], level=row["l"],
                camera=CameraView(v[0], v[1], v[2] / 100, v[3], v[4]) if v else None,
                robot=robot, robot_qpos=qpos, noise=row.get("z", 0), language=row.get("g", 0), text=row.get("t"),
                light=row.get("li", 0), background=tuple(row["bg"]) if "bg" in row else None, scene=row.get("sc"),
                layout=_layout(row, base) if "ly" in row else None)


def from_dict(data: dict, path: Path | None = None) -> ReferenceTable:
    if data.get("format") != FORMAT:
        raise ValueError(f"{path or 'table'}: format {data.get('format')!r}, expected {FORMAT!r}; re-run "
                         f"`{IMPORT_COMMAND}`")
    robots = {fam: {int(k): tuple(q) for k, q in variants.items()} for fam, variants in data["robots"].items()}
    tasks = tuple(_task(suite, i, row, data["bases"][suite], robots)
                  for suite, rows in data["tasks"].items() for i, row in enumerate(rows))
    bases = {suite: tuple(None if b is None else BaseTask(suite=suite, index=j, name=b["name"], problem=b["problem"],
                                                           family=b["family"], objects=b["objects"],
                                                           fixtures=b["fixtures"],
                                                           regions={k: tuple(r) for k, r in b["regions"].items()},
                                                           placements=b["placements"])
                          for j, b in enumerate(entries))
             for suite, entries in data["bases"].items()}
    return ReferenceTable(tasks=tasks, bases=bases, robots=robots, source=data.get("source", {}), path=path)


def load_table(path: str | Path | None = None) -> ReferenceTable:
    """The table at `path` (a tasks.json or its folder; default `default_path()`). Raises TableMissing,
    whose one-line message says how to import one, when there is none."""
    p = table_path(path)
    if not p.exists():
        raise TableMissing(f"no LIBERO-Plus task table at {p}; import one from a clone of "
                           f"https://github.com/sylvestf/LIBERO-plus: `{IMPORT_COMMAND}`")
    return from_dict(read_json(p), p)
