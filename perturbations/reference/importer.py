"""Build the task table (perturbations/reference/table.py) from a local LIBERO-Plus checkout.

What is read, all under <checkout>/libero/libero/:
  benchmark/task_classification.json   {suite: [{"id", "name", "category", "difficulty_level"}]}: the task
                                       list, in the benchmark's order (id = position + 1), with its labels
  benchmark/libero_suite_task_map.py   `libero_task_map` (if present): must list the same names in the
                                       same order, since `Benchmark._make_benchmark` numbers tasks by it
  bddl_files/<suite>/*.bddl            base tasks (regions, objects, fixtures); `_language_K` rewrites;
                                       layout tasks' regions and added objects; light/background scene classes
  envs/robots/*.py                     robot variants' init_qpos (robots.py)
  init_files/libero_newobj/<suite>/    shift layout tasks' stored start states (init_files.py), where present
Camera, robot and noise tasks load their base's BDDL (names.bddl_file), so only their names are read.
Nothing of the checkout is imported or executed.
"""
from __future__ import annotations

import ast
import json
import lzma
import subprocess
from pathlib import Path

from perturbations.reference import bddl, init_files, names, robots
from perturbations.reference.table import FORMAT, table_path

PACKAGE = Path("libero") / "libero"


def package_dir(checkout: str | Path) -> Path:
    """<checkout>/libero/libero (a path to that folder itself is accepted too)."""
    root = Path(checkout).expanduser()
    for cand in (root / PACKAGE, root):
        if (cand / "benchmark" / "task_classification.json").exists():
            return cand
    raise FileNotFoundError(f"{root} is not a LIBERO-Plus checkout: no {PACKAGE}/benchmark/task_classification.json")


def _commit(root: Path) -> str | None:
    """HEAD of the checkout when it is a git work tree of its own (not a folder inside another repo)."""
    try:
        out = subprocess.run(["git", "-C", str(root), "rev-parse", "--show-toplevel", "HEAD"], capture_output=True,
                             text=True, check=True).stdout.split()
    except (OSError, subprocess.CalledProcessError):
        return None
    return out[1] if len(out) == 2 and Path(out[0]).resolve() == root.resolve() else None


def task_map(pkg: Path) -> dict[str, list[str]] | None:
    """`libero_task_map` of benchmark/libero_suite_task_map.py, read as a literal (None if absent)."""
    path = pkg / "benchmark" / "libero_suite_task_map.py"
    if not path.exists():
        return None
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "libero_task_map"
                                                for t in node.targets):
            return ast.literal_eval(node.value)
    raise ValueError(f"{path} has no `libero_task_map = {{...}}` literal")


def _rect(rects) -> list[float]:
    return [round(x, 7) for r in rects for x in r]


def _ranged(problem: bddl.Problem) -> dict[str, list[float]]:
    return {k: _rect(r.rects) for k, r in problem.regions.items() if r.rects}


def _base_entry(name: str, problem: bddl.Problem) -> dict:
    return {"name": name, "problem": problem.problem, "family": robots.family(problem.problem),
            "objects": problem.objects, "fixtures": problem.fixtures, "regions": _ranged(problem),
            "placements": problem.placements()}


class _Reader:
    """BDDL files of one suite, each parsed once."""

    def __init__(self, pkg: Path, suite: str):
        self.pkg, self.suite = pkg, suite
        self.dir, self.cache = pkg / "bddl_files" / suite, {}

    def __call__(self, filename: str) -> bddl.Problem:
        if filename not in self.cache:
            path = self.dir / filename
            if not path.exists():
                raise FileNotFoundError(f"the checkout has no {path}")
            self.cache[filename] = bddl.read(path)
        return self.cache[filename]


def _layout_fields(parts: names.NameParts, problem: bddl.Problem, base: bddl.Problem) -> dict:
    ly = {"add": parts.add} if parts.add else {"level": parts.level, "sample": parts.sample, "moved": parts.moved}
    out = {"ly": ly, "r": _ranged(problem)}
    yaw = {k: list(r.yaw) for k, r in problem.regions.items() if r.rects and tuple(r.yaw) != (0.0, 0.0)}
    if yaw:
        out["y"] = yaw
    place = problem.placements()
    added = [[inst, cat, place.get(inst)] for inst, cat in problem.objects.items() if inst not in base.objects]
    missing = [a[0] for a in added if a[2] is None]
    if missing:
        raise ValueError(f"added objects {missing} have no table region in their :init")
    if added:
        out["o"] = added
    return out


def _row(parts: names.NameParts, axis: str, entry: dict, base_i: int, read: _Reader, with_text: bool,
         variants: dict) -> dict:
    level = entry.get("difficulty_level")
    if level is not None and level not in range(1, 6):
        raise ValueError(f"{entry['name']}: difficulty_level {level!r} is not 1..5 or null")
    row = {"s": parts.suffix, "b": base_i, "a": axis, "l": level}
    base_problem = read(parts.base + ".bddl")
    if axis == "camera":
        row["v"] = list(parts.view)
    elif axis == "robot":
        fam = robots.family(base_problem.problem)
        if parts.robot not in variants.get(fam, {}):
            raise ValueError(f"{entry['name']}: robot variant {parts.robot} is not defined in the checkout's "
                             f"{robots.FAMILIES[fam][0]}")
        row["k"] = parts.robot
    elif axis == "noise":
        names.noise_kind(parts.noise)          # range check
        row["z"] = parts.noise
    elif axis == "language":
        row["g"] = parts.language
        if with_text:
            row["t"] = read(names.bddl_file(entry["name"])).language
    elif axis in ("light", "background"):
        if parts.light:
            row["li"] = parts.light
        else:
            row["bg"] = list(parts.background)
        row["sc"] = read(names.bddl_file(entry["name"])).problem
    elif axis == "layout":
        row.update(_layout_fields(parts, read(names.bddl_file(entry["name"])), base_problem))
        start = init_files.state_path(read.pkg, read.suite, entry["name"])
        if not parts.add and start.exists():
            # 7 decimals: below the float32 the env runs in, for positions of ~1 m and unit quaternions.
            # Add tasks' states hold the reference's new objects (its asset pack): not kept.
            row["st"] = [round(float(x), 7) for x in init_files.read_state(start)]
    return row


def build(checkout: str | Path, with_text: bool = True) -> dict:
    """The table (as table.py's JSON structure) of the checkout. `with_text=False` leaves out the rewritten
    instructions (the reference's text), e.g. for a table to be shared."""
    pkg = package_dir(checkout)
    classification = json.loads((pkg / "benchmark" / "task_classification.json").read_text())
    listed = task_map(pkg)
    variants = robots.read(pkg / "envs" / "robots")
    tasks, bases = {}, {}
    for suite, entries in classification.items():
        order = [e["name"] for e in entries]
        if listed is not None and listed.get(suite) != order:
            raise ValueError(f"{suite}: task_classification.json and libero_suite_task_map.py list different tasks "
                             "or orders; the benchmark numbers tasks by the task map")
        read = _Reader(pkg, suite)
        suite_bases: list = [None] * len(names.LIBERO_TASKS.get(suite, ()))
        rows = []
        for i, entry in enumerate(entries):
            if entry.get("id") != i + 1:
                raise ValueError(f"{suite} entry {i} has id {entry.get('id')}, expected {i + 1}")
            if entry["category"] not in names.CATEGORIES:
                raise ValueError(f"{entry['name']}: unknown category {entry['category']!r}")
            axis = names.CATEGORIES[entry["category"]]
            parts = names.parse_name(entry["name"])
            if parts.axes() != (axis,):
                raise ValueError(f"{entry['name']}: category {entry['category']!r} but the name perturbs "
                                 f"{list(parts.axes()) or 'nothing'}")
            b = names.base_index(suite, parts.base)
            if suite_bases[b] is None:
                suite_bases[b] = _base_entry(parts.base, read(parts.base + ".bddl"))
            rows.append(_row(parts, axis, entry, b, read, with_text, variants))
        tasks[suite], bases[suite] = rows, suite_bases
    root = pkg.parents[1] if pkg.name == "libero" and pkg.parent.name == "libero" else pkg
    return {"format": FORMAT, "source": {"path": str(root.resolve()), "commit": _commit(root)},
            "robots": {fam: {str(k): list(q) for k, q in sorted(v.items())} for fam, v in variants.items()},
            "bases": bases, "tasks": tasks}


def write(data: dict, path: str | Path) -> Path:
    """Write the table as JSON, one task row a line (readable diffs, a few MB); xz-compressed for a
    name ending in .xz."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    dump = lambda x: json.dumps(x, separators=(",", ":"))  # noqa: E731
    head = {k: v for k, v in data.items() if k != "tasks"}
    lines = ["{" + dump(head)[1:-1] + ',"tasks":{']
    for j, (suite, rows) in enumerate(data["tasks"].items()):
        lines.append(f"{dump(suite)}:[")
        lines.extend(dump(r) + ("," if i + 1 < len(rows) else "") for i, r in enumerate(rows))
        lines.append("]" + ("," if j + 1 < len(data["tasks"]) else ""))
    lines.append("}}")
    tmp = path.with_suffix(path.suffix + ".tmp")
    text = ("\n".join(lines) + "\n").encode()
    tmp.write_bytes(lzma.compress(text, preset=9) if path.name.endswith(".xz") else text)
    tmp.replace(path)
    return path


def import_checkout(checkout: str | Path, out: str | Path | None = None, with_text: bool = True) -> Path:
    """Read the checkout and write its table to `out` (a .json file or a folder; default the cache)."""
    return write(build(checkout, with_text=with_text), table_path(out))
