"""The reference-protocol route of bench/gpu_session.sh on CPU, as the GPU machine runs it: a
`--protocol libero-plus` pack (python -m mjx_tasks.eval.carry) unpacked into an empty cache, then the
`refplus:SUITE` part twice (the second resumes and runs nothing), its records and files. The table is the
constructed LIBERO-plus checkout of tests/perturbations/test_perturb_reference.py (camera, robot, noise and
language tasks, so the scene's default bundle), the run capped by REFPLUS_FLAGS."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest

from mjx_tasks.eval import carry
from tests.reference_helpers import constructed_table

REPO = Path(__file__).resolve().parents[1]


def _table(tmp_path: Path, with_text: bool = True) -> Path:
    return constructed_table(tmp_path / "LIBERO-plus", tmp_path / ("table" if with_text else "table_no_text"),
                             with_text=with_text)


def _lines(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


def test_pack_needs_the_rewritten_instructions_and_the_protocol(tmp_path):
    bare = _table(tmp_path, with_text=False)
    with pytest.raises(ValueError, match="no rewritten instructions"):
        carry.reference_needs(["libero_spatial"], str(bare))
    for argv, msg in ((["--table", str(bare)], "--table belongs to --protocol libero-plus"),
                      (["--protocol", "libero-plus", "--axes", "all"], "drop --axes")):
        r = subprocess.run([sys.executable, "-m", "mjx_tasks.eval.carry", "pack", "--suites", "libero_spatial",
                            "--out", str(tmp_path / "x.tar.xz"), *argv], cwd=REPO, capture_output=True, text=True,
                           env={**os.environ, "PYTHONPATH": str(REPO)})
        assert r.returncode != 0 and msg in r.stderr
    r = subprocess.run([sys.executable, "-m", "mjx_tasks.eval.carry", "pack", "--protocol", "libero-plus",
                        "--table", str(bare), "--suites", "libero_spatial", "--out", str(tmp_path / "x.tar.xz")],
                       cwd=REPO, capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert r.returncode == 1 and r.stderr.strip().count("\n") == 0 and "re-import it with text" in r.stderr


def test_refplus_part_runs_from_its_pack_alone_and_resumes(tmp_path):
    table = _table(tmp_path)
    pack = tmp_path / "refplus_spatial.tar.xz"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    r = subprocess.run([sys.executable, "-m", "mjx_tasks.eval.carry", "pack", "--protocol", "libero-plus", "--table",
                        str(table), "--suites", "libero_spatial", "--out", str(pack)], cwd=REPO, env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    with tarfile.open(pack) as tar:
        names = tar.getnames()
        assert tar.extractfile(carry.TABLE_NAME).read() == table.read_bytes()   # the table, as imported
    assert any(n.startswith("libero/bundles/") for n in names) and "libero/tasks/libero_spatial/09_init.npy" in names

    cache = tmp_path / "cache"                   # the GPU machine's: nothing but the pack
    env = {**env, "EFFVLA_CACHE": str(cache), "RESULTS": str(tmp_path / "results"), "RUNS": str(tmp_path / "runs"),
           "REFPLUS_FLAGS": "--max-tasks 1 --max-steps 4 --max-worlds 4", "EFFVLA_COMMIT": "refplus-test"}
    r = subprocess.run([sys.executable, "-m", "mjx_tasks.assets.carry", "unpack", str(pack)], cwd=REPO, env=env,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    for _ in range(2):
        r = subprocess.run(["bash", "bench/gpu_session.sh", "refplus:libero_spatial"], cwd=REPO, env=env,
                           capture_output=True, text=True, timeout=900)
        assert r.returncode == 0, (r.stdout + r.stderr)[-4000:]
    first, again = _lines(tmp_path / "results" / "eval_grid.jsonl")
    for rec in (first, again):
        assert rec["protocol"] == "libero-plus" and rec["tasks"] == rec["tasks_planned"] == 4
        assert rec["by_axis_tasks"] == {"camera": 1, "robot": 1, "language": 1, "noise": 1}
        assert rec["max_tasks"] == 1 and rec["git_commit"] == "refplus-test" and not rec["stopped_early"]
    assert first["batches_run"] == 1 and first["env_steps"] > 0 and first["grid_rollout_s"] > 0
    assert again["batches_run"] == 0 and again["env_steps"] == 0 and again["grid_env_steps"] == first["grid_env_steps"]
    assert "--protocol libero-plus --policy expert --suites libero_spatial" in first["command"]
    cells = _lines(tmp_path / "results" / "refplus-expert-libero_spatial_cells.jsonl")
    assert sorted(t["index"] for c in cells for t in c["tasks"]) == [0, 3, 4, 5]
    assert "| total |" in (tmp_path / "results" / "refplus-expert-libero_spatial_tables.md").read_text()
