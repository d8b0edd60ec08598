"""Records the CPU expert's actions on one libero_spatial world into tests/fixtures/expert_actions.npz.

tests/expert/test_expert_fixture.py replays the same world and asserts the same actions bit for bit, so a
refactoring that moves code (issue 20's package layout) is shown not to change what the expert does.

    python tools/make_expert_fixture.py            (rewrite the fixture: only when behaviour is meant to change)
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from mjx_tasks.expert.cpu import CpuExpert

SUITE, TASK, INIT, STEPS = "libero_spatial", 0, 0, 150
OUT = Path(__file__).resolve().parents[1] / "tests" / "fixtures" / "expert_actions.npz"


def record(suite: str = SUITE, task: int = TASK, init: int = INIT, steps: int = STEPS) -> dict[str, np.ndarray]:
    """The expert's action, sub-goal, phase and the CPU env's eef position after each of `steps` steps."""
    ex = CpuExpert(suite, task)
    ex.reset(init)
    actions, sub, phase, eef = [], [], [], []
    for _, before, _, a, _, _ in ex.steps(steps):
        actions.append(a)
        sub.append(int(before.sub))
        phase.append(int(before.phase))
        eef.append(np.array(ex.env.eef_pos))
    return {"suite": np.array(suite), "task": np.array(task), "init": np.array(init),
            "actions": np.stack(actions), "sub": np.array(sub, np.int32), "phase": np.array(phase, np.int32),
            "eef_pos": np.stack(eef)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default=str(OUT))
    a = p.parse_args()
    rec = record()
    np.savez(a.out, **rec)
    print(f"{a.out}: {len(rec['actions'])} steps, actions {rec['actions'].dtype}, phases {sorted(set(rec['phase']))}")


if __name__ == "__main__":
    main()
