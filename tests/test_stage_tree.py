"""bench/stage_tree.sh: what the learned-policy route's first device call carries (docs/training.md).

The GPU image has no Qwen tokenizer data; the first GPU window of the route died in train.py on it. The staged
tokenizer package must load on its own, found through PYTHONPATH as on the GPU machine (/tmp/site).
"""
from __future__ import annotations

import os
import subprocess
import sys
import tarfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_stage_tree_carries_the_commit_and_a_loadable_tokenizer(tmp_path):
    stage = tmp_path / "stage"
    subprocess.run(["bash", str(ROOT / "bench/stage_tree.sh")], check=True, capture_output=True,
                   env={**os.environ, "STAGE": str(stage)})
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, check=True, capture_output=True,
                          text=True).stdout.strip()
    assert (stage / "COMMIT").read_text().strip() == head
    with tarfile.open(stage / "tree.tar.xz") as t:
        names = set(t.getnames())
    assert {"train.py", "eval.py", "bench/train_window.sh", "bench/train_session.sh"} <= names
    site = tmp_path / "site"
    with tarfile.open(stage / "qwen.tar.xz") as t:
        t.extractall(site, filter="data")
    code = ("from effvla_jax.tokenizer import QwenTokenizer, default_tokenizer_dir as d; "
            "print(d()); print(len(QwenTokenizer.load().chat_prompt('pick up the bowl')))")
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True,
                         env={**os.environ, "PYTHONPATH": f"{site}{os.pathsep}{ROOT}"}).stdout.split()
    assert Path(out[0]).is_relative_to(site), out[0]      # the staged copy, not an installed one
    assert int(out[1]) > 5
