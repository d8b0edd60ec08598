"""Carry packs with the scene bundles that LIBERO-Plus axes need: mjx_tasks.assets.carry's CLI, given the
axes' scene edits (perturbations.cells.env_requirements), which the assets package cannot import.

    python -m mjx_tasks.eval.carry pack --suites libero_spatial --axes all --out .carry/libero_spatial-plus.tar.xz
"""
from __future__ import annotations

from mjx_tasks.assets import carry
from perturbations import cells


def axes_edits(axes: str) -> dict:
    """The SceneEdits fields the axes of an --axes value need (e.g. 'all', 'layout,background')."""
    return cells.env_requirements(cells.parse_axes(axes))["edits"]


def main(argv: list[str] | None = None) -> None:
    carry.main(argv, axes_edits=axes_edits)


if __name__ == "__main__":
    main()
