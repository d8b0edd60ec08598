"""Carry packs with the scene bundles that LIBERO-Plus axes need: mjx_tasks.assets.carry's CLI, given the
axes' scene edits (perturbations.cells.env_requirements), which the assets package cannot import.

    python -m mjx_tasks.eval.carry pack --suites libero_spatial --axes all --out .carry/libero_spatial-plus.tar.xz
    python -m mjx_tasks.eval.carry pack --protocol libero-plus --suites libero_object --out .carry/refplus_object.tar.xz

`--protocol libero-plus` packs what `eval.py --protocol libero-plus` reads for those suites (and tasks):
the imported task table as libero_plus/tasks.json (it holds the reference's rewritten instructions, read
from your checkout: keep the pack out of the repository) and each scene's bundle built with the edits of
the axes its reference tasks have (reference_run.MODES), the task JSONs and init states.
"""
from __future__ import annotations

import lzma

from mjx_tasks.assets import carry
from mjx_tasks.assets.suites import get_suite, parse_tasks
from mjx_tasks.eval import reference_run
from perturbations import cells
from perturbations.reference import load_table

TABLE_NAME = "libero_plus/tasks.json"      # where load_table looks by default, under the cache root


def axes_edits(axes: str) -> dict:
    """The SceneEdits fields the axes of an --axes value need (e.g. 'all', 'layout,background')."""
    return cells.env_requirements(cells.parse_axes(axes))["edits"]


def reference_needs(suites: list[str], table: str | None = None) -> tuple[dict[str, dict], list[tuple[str, bytes]]]:
    """({scene id: SceneEdits fields}, [(TABLE_NAME, the table's JSON)]) for `eval.py --protocol libero-plus`
    on `suites` ('SUITE' or 'SUITE:TASKS'), as reference_run builds each scene's env."""
    t = load_table(table)
    if not t.has_text:       # the GPU machine cannot re-import; language tasks would fail there
        raise ValueError(f"{t.path} holds no rewritten instructions (imported with --no-text); re-import it "
                         "with text before packing for --protocol libero-plus")
    edits: dict[str, dict] = {}
    for entry in suites:
        s, _, sel = entry.partition(":")
        _, scene_axes = reference_run.chunks(t, [s], None, 1 << 30, bases=parse_tasks(sel or None, get_suite(s)))
        for (_, sid), axes in scene_axes.items():
            edits[sid] = cells.env_requirements(axes, reference_run.MODES)["edits"]
    raw = t.path.read_bytes()
    return edits, [(TABLE_NAME, lzma.decompress(raw) if t.path.name.endswith(".xz") else raw)]


def main(argv: list[str] | None = None) -> None:
    carry.main(argv, axes_edits=axes_edits, reference_needs=reference_needs)


if __name__ == "__main__":
    main()
