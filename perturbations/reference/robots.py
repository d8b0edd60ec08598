"""The reference's robot variants: `init_qpos` of `MountedPanda{K}` / `OnTheGroundPanda{K}`.

libero/libero/envs/robots/mounted_panda.py and on_the_ground_panda.py define, after the base class, 500
subclasses `MountedPanda1` .. `MountedPanda500` (and `OnTheGroundPanda1..500`) whose only change is an
`init_qpos` property returning `np.array([seven literal floats])`. A task `_initstate_K` with K != 0 runs
robot "Panda" + K (env_wrapper.py ControlEnv.__init__), which the problem class prefixes with "Mounted"
(tabletop, kitchen, study problems) or "OnTheGround" (living room, coffee table, floor problems).
We read the literals with `ast` (never importing the reference); the base classes' own `init_qpos` (an
expression with `np.pi`) is LIBERO's nominal pose and is not a variant.
"""
from __future__ import annotations

import ast
import re
from pathlib import Path

FAMILIES = {"mounted": ("mounted_panda.py", "MountedPanda"), "ground": ("on_the_ground_panda.py", "OnTheGroundPanda")}
# Problem classes (lowercased BDDL problem names) whose robot is OnTheGroundPanda (problems/*.py __init__).
GROUND_PROBLEMS = ("libero_living_room_tabletop_manipulation", "libero_coffee_table_manipulation",
                   "libero_floor_manipulation")


def family(problem: str) -> str:
    """"ground" for the living-room / coffee-table / floor problem classes and their subclasses, else "mounted"."""
    p = problem.lower()
    return "ground" if any(p.startswith(g) for g in GROUND_PROBLEMS) else "mounted"


def _returned_list(fn: ast.FunctionDef) -> list[float] | None:
    for stmt in fn.body:
        if isinstance(stmt, ast.Return) and isinstance(stmt.value, ast.Call) and stmt.value.args:
            try:
                values = ast.literal_eval(stmt.value.args[0])
            except ValueError:
                return None                     # not literal numbers (the base class's np.pi / 4)
            return [float(v) for v in values]
    return None


def variants(source: str, prefix: str) -> dict[int, tuple[float, ...]]:
    """{K: init_qpos} of the classes `<prefix>K` in a robots module's source."""
    pattern = re.compile(rf"{re.escape(prefix)}(\d+)")
    out = {}
    for node in ast.parse(source).body:
        m = pattern.fullmatch(node.name) if isinstance(node, ast.ClassDef) else None
        if not m:
            continue
        for item in node.body:
            if isinstance(item, ast.FunctionDef) and item.name == "init_qpos":
                q = _returned_list(item)
                if q is None or len(q) != 7:
                    raise ValueError(f"{node.name}.init_qpos is not a literal array of 7 numbers")
                out[int(m.group(1))] = tuple(q)
    return out


def read(robots_dir: str | Path) -> dict[str, dict[int, tuple[float, ...]]]:
    """{"mounted": {K: qpos}, "ground": {K: qpos}} for the families whose file exists."""
    robots_dir = Path(robots_dir)
    out = {}
    for fam, (filename, prefix) in FAMILIES.items():
        path = robots_dir / filename
        if path.exists():
            out[fam] = variants(path.read_text(), prefix)
    return out
