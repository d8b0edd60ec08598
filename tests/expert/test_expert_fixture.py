"""Behaviour unchanged: the CPU expert replays the actions recorded in tests/fixtures/expert_actions.npz
bit for bit (recorded by tools/make_expert_fixture.py on the code before issue 20's package moves)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from mjx_tasks.expert.cpu import CpuExpert

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "expert_actions.npz"


def test_cpu_expert_actions_match_the_recorded_fixture_bit_for_bit():
    rec = np.load(FIXTURE)
    ex = CpuExpert(str(rec["suite"]), int(rec["task"]))
    ex.reset(int(rec["init"]))
    actions, sub, phase, eef = [], [], [], []
    for _, before, _, a, _, _ in ex.steps(len(rec["actions"])):
        actions.append(a)
        sub.append(int(before.sub))
        phase.append(int(before.phase))
        eef.append(np.array(ex.env.eef_pos))
    actions = np.stack(actions)
    assert actions.dtype == rec["actions"].dtype
    diff = np.flatnonzero((actions != rec["actions"]).any(axis=1))
    assert not len(diff), f"actions differ from step {diff[0] + 1} on: {actions[diff[0]]} vs {rec['actions'][diff[0]]}"
    np.testing.assert_array_equal(np.array(sub), rec["sub"])
    np.testing.assert_array_equal(np.array(phase), rec["phase"])
    np.testing.assert_array_equal(np.stack(eef), rec["eef_pos"])
