"""The parts of a BDDL problem file the task table needs, read as the reference reads them.

The reference tokenizes with bddl 1.0.1's `bddl.parsing.scan_tokens` (`;` comments dropped, the WHOLE
text lowercased, tokens split at whitespace and parentheses) and reads the groups in
libero/libero/envs/bddl_utils.py: `get_problem_info` (problem name, `:language` tokens joined by single
spaces: the instruction a `_language_K` task gives the policy), `robosuite_parse_problem` (`:objects` and
`:fixtures` as `name ... - category` runs, `:init` predicates) and `get_regions` (a region's key is
`<target>_<name>`, `:ranges` a list of (x_min, y_min, x_max, y_max) rectangles in metres in the frame of
the target's top, `:yaw_rotation` a (low, high) pair in radians, default (0, 0)).
"""
from __future__ import annotations

import ast
import math
import operator
import re
from dataclasses import dataclass, field
from pathlib import Path

_TOKEN = re.compile(r"[()]|[^\s()]+")


def tokens(text: str) -> list:
    """Nested token lists of a BDDL text, as `scan_tokens` builds them (lowercased, comments dropped)."""
    text = re.sub(r";.*$", "", text, flags=re.MULTILINE).lower()
    stack: list[list] = []
    cur: list = []
    for t in _TOKEN.findall(text):
        if t == "(":
            stack.append(cur)
            cur = []
        elif t == ")":
            if not stack:
                raise ValueError("BDDL: unbalanced ')'")
            done, cur = cur, stack.pop()
            cur.append(done)
        else:
            cur.append(t)
    if stack or len(cur) != 1 or not isinstance(cur[0], list):
        raise ValueError("BDDL: unbalanced parentheses or more than one top-level form")
    return cur[0]


@dataclass(frozen=True)
class Region:
    target: str                                        # the fixture or table it lies on
    rects: tuple[tuple[float, float, float, float], ...]  # (x_min, y_min, x_max, y_max), m
    yaw: tuple[float, float] = (0.0, 0.0)              # rad

    @property
    def centre(self) -> tuple[float, float]:
        """Centre of the first rectangle (the one the reference's target zone is built from)."""
        x0, y0, x1, y1 = self.rects[0]
        return (x0 + x1) / 2, (y0 + y1) / 2


@dataclass(frozen=True)
class Problem:
    problem: str                                       # lowercased, as TASK_MAPPING keys it
    language: str                                      # `:language` tokens joined by spaces
    regions: dict[str, Region] = field(default_factory=dict)   # key `<target>_<name>`
    objects: dict[str, str] = field(default_factory=dict)      # instance -> category
    fixtures: dict[str, str] = field(default_factory=dict)
    init: tuple[tuple[str, ...], ...] = ()            # e.g. ("on", "plate_1", "main_table_plate_region")

    def placements(self) -> dict[str, str]:
        """Instance -> the region (with ranges) its `:init` `On`/`In` puts it in."""
        out = {}
        for p in self.init:
            if len(p) == 3 and p[0] in ("on", "in") and p[2] in self.regions and self.regions[p[2]].rects:
                out[p[1]] = p[2]
        return out


def _typed_list(group: list) -> dict[str, str]:
    """`a b - cat c - cat2` -> {a: cat, b: cat, c: cat2} (robosuite_parse_problem's `:objects` loop)."""
    out, pending, items = {}, [], list(group)
    while items:
        t = items.pop(0)
        if t == "-":
            cat = items.pop(0)
            out.update({name: cat for name in pending})
            pending = []
        else:
            pending.append(t)
    out.update({name: "object" for name in pending})   # untyped trailing names: the reference's "object"
    return out


_OPS = {ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul, ast.Div: operator.truediv}


def _number(text: str) -> float:
    """A yaw value: get_regions `eval`s it with `pi` in scope; we accept numbers, pi and + - * /."""
    def ev(n):
        if isinstance(n, ast.Constant) and isinstance(n.value, (int, float)):
            return float(n.value)
        if isinstance(n, ast.Name) and n.id == "pi":
            return math.pi
        if isinstance(n, ast.UnaryOp) and isinstance(n.op, (ast.USub, ast.UAdd)):
            return -ev(n.operand) if isinstance(n.op, ast.USub) else ev(n.operand)
        if isinstance(n, ast.BinOp) and type(n.op) in _OPS:
            return _OPS[type(n.op)](ev(n.left), ev(n.right))
        raise ValueError(f"BDDL: unsupported yaw value {text!r}")
    return ev(ast.parse(text, mode="eval").body)


def _regions(group: list) -> dict[str, Region]:
    out = {}
    for region in group[1:]:
        name, target, rects, yaw = region[0], None, [], (0.0, 0.0)
        for attr in region[1:]:
            if attr[0] == ":target":
                target = attr[1]
            elif attr[0] == ":ranges":
                for r in attr[1]:
                    if len(r) != 4:
                        raise ValueError(f"BDDL: region {name} has a range of {len(r)} numbers, not 4")
                    rects.append(tuple(float(x) for x in r))
            elif attr[0] == ":yaw_rotation":
                for value in attr[1]:          # the reference keeps the last pair
                    yaw = tuple(_number(x) for x in value)
        if target is None:
            raise ValueError(f"BDDL: region {name} has no :target")
        out[f"{target}_{name}"] = Region(target=target, rects=tuple(rects), yaw=yaw)
    return out


def parse(text: str) -> Problem:
    """The problem of a BDDL text (see the module docstring)."""
    top = tokens(text)
    if not top or top[0] != "define":
        raise ValueError("BDDL: not a (define ...) problem")
    info: dict = {"problem": "unknown", "language": ""}
    for group in top[1:]:
        if not isinstance(group, list) or not group:
            continue
        head = group[0]
        if head == "problem":
            info["problem"] = group[-1]
        elif head == ":language":
            info["language"] = " ".join(t for t in group[1:] if isinstance(t, str))
        elif head == ":regions":
            info["regions"] = _regions(group)
        elif head == ":objects":
            info["objects"] = _typed_list(group[1:])
        elif head == ":fixtures":
            info["fixtures"] = _typed_list(group[1:])
        elif head == ":init":
            info["init"] = tuple(tuple(p) for p in group[1:] if isinstance(p, list)
                                 and all(isinstance(t, str) for t in p))
    return Problem(**info)


def read(path: str | Path) -> Problem:
    return parse(Path(path).read_text())
