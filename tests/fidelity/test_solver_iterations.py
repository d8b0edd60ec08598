"""mjx_tasks.fidelity.solver_iterations: the per-step solver iteration counts it reads (against MjData read
after every mj_step by hand), the batch maximum it predicts from them, the iteration cap, and one short
expert episode through the whole study."""
from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from mjx_tasks.fidelity import solver_iterations as SI

# Two stacks of two boxes dropped on a plane, apart (two constraint islands), each upper box tilted onto its
# lower one: contacts that take the Newton solver several iterations while they settle.
XML = """<mujoco><option timestep="0.002"/><worldbody><geom type="plane" size="1 1 .1"/>
<body pos="0 0 .2"><freejoint/><geom type="box" size=".05 .05 .05"/></body>
<body pos="0.02 0 .35" euler="10 20 0"><freejoint/><geom type="box" size=".05 .05 .05"/></body>
<body pos="0.5 0 .2"><freejoint/><geom type="box" size=".05 .05 .05"/></body>
<body pos="0.49 0.01 .4" euler="-15 5 30"><freejoint/><geom type="box" size=".05 .05 .05"/></body>
</worldbody></mujoco>"""


def _drop(m: mujoco.MjModel, steps: int = 400) -> tuple[list[int], list[int], int]:
    """(counted, read by hand: the largest count over the step's islands, most islands seen) over a
    CpuOSCEnv-like loop: mj_forward, then mj_step, every substep."""
    d, truth, islands = mujoco.MjData(m), [], 0
    with SI.counting_iterations() as counted:
        mujoco.mj_forward(m, d)
        for _ in range(steps):
            mujoco.mj_forward(m, d)
            mujoco.mj_step(m, d)
            truth.append(int(d.solver_niter[:max(1, d.nisland)].max()))
            islands = max(islands, int(d.nisland))
    return counted, truth, islands


def test_counts_are_each_steps_own_solve():
    m = mujoco.MjModel.from_xml_string(XML)
    counted, truth, islands = _drop(m)
    assert counted == truth and max(truth) > 2 and islands == 2   # not vacuous: two islands, several iterations
    assert mujoco.get_mjcb_control() is None                # the callback is gone after the block
    SI.one_problem(m)                                        # as MJX-warp: one problem, island 0's slot
    counted, truth, islands = _drop(m)
    assert counted == truth and islands == 0 and max(truth) > 2


def test_expected_batch_max():
    assert SI.expected_batch_max([1, 1, 1], 4096) == 1.0
    assert SI.expected_batch_max([1, 3], 1) == 2.0           # the mean of one draw
    assert math.isclose(SI.expected_batch_max([1, 3], 10), 1 + 2 * (1 - 0.5 ** 10))
    assert SI.expected_batch_max([1] * 999 + [9], 4096) > 8.8   # a 0.1% tail sets the batch's pace
    with pytest.raises(ValueError, match="no iteration counts"):
        SI.expected_batch_max([], 1)


def test_the_cap_bounds_the_counts_of_a_copy():
    m = mujoco.MjModel.from_xml_string(XML)
    capped = SI.with_iterations(m, 1)
    assert capped.opt.iterations == 1 and m.opt.iterations == 100
    counted, _, _ = _drop(capped)
    assert max(counted) == 1
    with pytest.raises(ValueError, match="must be >= 1"):
        SI.with_iterations(m, 0)


def test_a_short_expert_episode_through_the_study():
    ex = SI.islands_off_expert("libero_spatial", 0)
    assert ex.env.model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_ISLAND
    rec = SI.study_episode(ex, 0, caps=(100, 2), max_steps=6)
    assert rec["steps"] == 6 and rec["substeps"] == 25 * (6 + 10)          # the settle's 10 steps counted too
    assert sum(rec["niter_hist"].values()) == rec["substeps"] and rec["niter_max"] >= 1
    assert rec["caps"][100]["obj_err_end_m"] == 0.0                        # the scene's own cap: the same replay
    assert rec["over_cap"][100] == 0.0 and 0.0 <= rec["over_cap"][2] <= 1.0
    assert rec["floor"]["obj_err_end_m"] < 1e-3 and rec["replay_success"] == rec["expert_success"]
    assert rec["expected_batch_max"][4096] >= rec["expected_batch_max"][64] >= rec["niter_mean"]


def test_bad_flags_are_one_line():
    with pytest.raises(SystemExit, match="solver_iterations: --caps must be >= 1"):
        SI.main(["--caps", "0", "--tasks", "0"])
    with pytest.raises(SystemExit, match="solver_iterations: "):
        SI.main(["--tasks", "12"])


def test_the_summary_pools_the_episodes_histograms():
    ep = lambda hist, end: {"niter_hist": hist, "floor": {"obj_err_end_m": 0.0},  # noqa: E731
                            "caps": {4: {"success_agree": True, "obj_err_end_m": end}}}
    out = SI.summarize([ep({1: 3, 5: 1}, 0.1), ep({2: 2}, 0.3)])
    assert out["niter_hist"] == {1: 3, 2: 2, 5: 1} and out["substeps"] == 6 and out["niter_max"] == 5
    assert math.isclose(out["niter_mean"], 12 / 6) and out["over_cap"] == {4: 1 / 6}
    assert out["per_cap"] == {4: {"success_agree": 2, "obj_err_end_median_m": 0.2}} and out["episodes"] == 2
