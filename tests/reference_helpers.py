"""Shared by the reference-protocol tests: a table imported from the constructed LIBERO-plus checkout of
tests/perturbations/test_perturb_reference.py, with only the axes that run on a scene's default bundle."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

from perturbations.reference import import_checkout

BUILDER = Path(__file__).resolve().parent / "perturbations" / "test_perturb_reference.py"
DEFAULT_BUNDLE_AXES = ("Camera Viewpoints", "Robot Initial States", "Sensor Noise", "Language Instructions")


def checkout_builder():
    """The constructed-checkout builder module (loaded once per process by path: tests/ is not a package
    for pytest's rootdir-relative imports of test modules)."""
    name = "reference_checkout_builder"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, BUILDER)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


def constructed_table(checkout_dir: Path, table_dir: Path, with_text: bool = True) -> Path:
    """Import the constructed checkout's libero_spatial tasks of DEFAULT_BUNDLE_AXES into `table_dir`."""
    ref = checkout_builder()
    entries = {"libero_spatial": [e for e in ref.ENTRIES["libero_spatial"] if e[1] in DEFAULT_BUNDLE_AXES]}
    return import_checkout(ref.make_checkout(checkout_dir, entries), table_dir, with_text=with_text)
