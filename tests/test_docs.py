"""The README and docs stay true to the tree: the two commands match CI, links resolve, RESULTS.md is what
the records give (bench/make_results.py), and the README stays a short entry point."""
from __future__ import annotations

import importlib.util
import json
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")


def load_make_results():
    spec = importlib.util.spec_from_file_location("make_results", ROOT / "bench" / "make_results.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["make_results"] = module     # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def test_readme_starts_with_the_two_commands_ci_runs():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 150
    block = lines[lines.index("```bash") + 1: lines.index("```")]
    commands = [line.split("#")[0].strip() for line in block]
    assert commands == ["./install.sh", "python -m pytest -q -n 2"]
    ci = [line.strip() for line in (ROOT / ".ci" / "run").read_text().splitlines()]
    assert "./install.sh || exit 1" in ci and "python -m pytest -q -n 2" in ci


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_relative_links_resolve(doc: Path):
    missing = [target for target in LINK.findall(doc.read_text())
               if "://" not in target and not (doc.parent / target).exists()]
    assert not missing, f"{doc.name}: links to missing files {missing}"


def test_results_md_is_generated_from_the_records():
    make_results = load_make_results()
    text = make_results.render()
    assert (ROOT / "bench" / "RESULTS.md").read_text() == text, "run python bench/make_results.py"


def test_make_results_links_every_row_to_its_record(tmp_path: Path):
    make_results = load_make_results()
    records = [{"substrate": "effvla", "scale": "sim", "suite": "libero_spatial", "episodes": 500,
                "success_rate": 0.5123456, "train_minutes": 10, "device": "GPU-X", "date": "2026-12-24",
                "git_commit": "abc1234", "command": "python eval.py ..."},
               {"substrate": "oft", "scale": "sim", "suite": "libero_object", "episodes": 500,
                "success_rate": None, "device": "GPU-X", "date": "2026-12-24", "git_commit": "abc1234"}]
    (tmp_path / "policy_success.jsonl").write_text("\n".join(json.dumps(r) for r in records) + "\n\n")
    (tmp_path / "other.jsonl").write_text(json.dumps({"a": 1, "b": [1, 2], "device": "d"}) + "\n")
    text = make_results.render(tmp_path)
    per_file = text[text.index("## Learned policies"):]         # after the comparison sections (own tests)
    rows = [line for line in per_file.splitlines() if line.startswith("| effvla") or line.startswith("| oft")]
    assert rows[0] == ("| effvla | sim | libero_spatial | 500 | 0.5123 | 10 | GPU-X | 2026-12-24 | abc1234 | "
                       "[policy_success.jsonl:1](results/policy_success.jsonl#L1) |")
    assert rows[1].split(" | ")[4:6] == ["-", "-"]                 # missing fields show "-"
    assert text.index("## Learned policies") < text.index("## other.jsonl")   # known files first
    assert "| 1 | 1,2 | d | - | - | [other.jsonl:1]" in text      # unknown file: its common fields


def test_make_results_names_a_broken_record(tmp_path: Path):
    make_results = load_make_results()
    (tmp_path / "train.jsonl").write_text('{"kind": "train_run"}\nnot json\n')
    with pytest.raises(SystemExit, match=r"train.jsonl:2: not JSON"):
        make_results.render(tmp_path)
