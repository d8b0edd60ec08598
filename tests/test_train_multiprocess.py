"""train.py across 2 processes (jax.distributed on localhost, one CPU device each) equals one process over
2 devices: the same program on a 2-device mesh, each process feeding its half of every global batch, so
the same losses and params after 3 steps, data parallel and FSDP (leaves split across the processes, a
checkpoint gathered from both); process 0 alone writes the run directory."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent / "expert"))

from effvla_jax import weights  # noqa: E402
from multiprocess_launch import launch  # noqa: E402
from demo_helpers import write_constructed_demos as _write  # noqa: E402


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("demos")
    _write(root, R=40, K=2, n=6)
    return root / "d"


def _train(demo_dir: Path, out: Path, n: int, devices: int, *extra: str) -> list[str]:
    argv = ["--substrate", "effvla", "--scale", "tiny", "--stage", "B", "--data", str(demo_dir), "--out", str(out),
            "--batch", "4", "--steps", "3", "--ckpt-every", "2", "--log-every", "1", "--warmup", "1", "--lr", "1e-3",
            "--quiet", *extra]
    return launch("train.py", argv, n, devices=devices)


def _params(ckpt: Path) -> dict[str, np.ndarray]:
    return dict(weights.load_safetensors(ckpt / "params.safetensors"))


def _losses(run: Path) -> list[float]:
    return [json.loads(x)["loss"] for x in (run / "log.jsonl").read_text().splitlines()]


@pytest.mark.parametrize("mode", ["dp", "fsdp"])
def test_two_processes_train_like_one_over_as_many_devices(demo_dir, tmp_path, mode):
    extra = ["--fsdp", "--fsdp-min-size", "256"] if mode == "fsdp" else []
    _train(demo_dir, tmp_path / "one", 1, 2, *extra)
    outs = _train(demo_dir, tmp_path / "two", 2, 1, *extra)
    one, two = tmp_path / "one", tmp_path / "two"
    assert len(_losses(two)) == 3
    np.testing.assert_allclose(_losses(two), _losses(one), rtol=0, atol=1e-6)
    for ckpt in ("final", "ckpt/step_0000002"):
        a, b = _params(one / ckpt), _params(two / ckpt)
        assert sorted(a) == sorted(b)
        for k in a:
            np.testing.assert_allclose(b[k], a[k], rtol=0, atol=1e-6, err_msg=k)
    args = json.loads((two / "args.json").read_text())
    assert args["processes"] == 2
    assert "in 2 processes" in outs[0] and "[train] done" in outs[0]
    assert "[train]" not in outs[1]                      # process 1 neither writes nor talks


def test_time_budget_is_decided_once_for_all_processes(demo_dir, tmp_path):
    """--minutes: the step count fitted after calibration and the budget check of every step are process
    0's (a process stopping alone would leave the others waiting in the next step's collectives); well
    inside the budget, both run every step and meet at the final checkpoint."""
    outs = _train(demo_dir, tmp_path / "t", 2, 1, "--minutes", "10")
    log = [json.loads(x) for x in (tmp_path / "t" / "log.jsonl").read_text().splitlines()]
    assert log[-1]["step"] == 3 and (tmp_path / "t" / "final" / "params.safetensors").exists()
    assert "steps fit --minutes 10" in outs[0]
