"""The jitter floor of the fidelity replays (mjx_tasks.fidelity.floor), and the chaotic init state that
motivated it: libero_spatial task 5 init 1 drops the bowl 11 cm onto the ramekin, concentric with it,
so a 10 um shift decides which side it falls off during LIBERO's settling steps (CPU MuJoCo, float64).
CPU only; no LIBERO packages needed (the scene cache and CpuOSCEnv)."""
from __future__ import annotations

import json
from dataclasses import dataclass

import mujoco
import numpy as np
import pytest

from mjx_tasks.assets import paths, scene
from mjx_tasks.assets.suites import SETTLE_ACTION, SETTLE_STEPS
from mjx_tasks.fidelity import floor as fidelity_floor
from mjx_tasks.sim.cpu_reference import CpuOSCEnv

SUITE, TASK, INIT, BOWL = "libero_spatial", 5, 1, "akita_black_bowl_1_main"


@pytest.fixture(scope="module")
def task5():
    spec = json.loads((paths.task_dir(SUITE) / f"{TASK:02d}.json").read_text())
    m = scene.load_model(spec["scene"])
    flat = np.load(paths.task_dir(SUITE) / f"{TASK:02d}_init.npy")[INIT].astype(np.float64)
    return m, scene.robot_spec(spec["scene"]), spec, flat


def _settled_bowl(m, robot, spec, flat) -> np.ndarray:
    env = CpuOSCEnv(m, robot, spec.get("fixture_poses"))
    env.reset_to(flat)
    for _ in range(SETTLE_STEPS):
        env.step(np.asarray(SETTLE_ACTION))
    return env.data.xpos[mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_BODY, BOWL)].copy()


def test_jitter_state_moves_only_free_xy(task5):
    m, _, _, flat = task5
    cols = fidelity_floor.free_xy_columns(m)
    nfree = sum(int(m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE) for j in range(m.njnt))
    assert len(cols) == 2 * nfree > 0
    a = fidelity_floor.jitter_state(m, flat, 1e-5, np.random.default_rng(3))
    b = fidelity_floor.jitter_state(m, flat, 1e-5, np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)                     # seeded
    moved = np.flatnonzero(a != flat)
    assert set(moved) == set(cols.tolist())                 # x, y of free joints only (z, quats, qvel untouched)
    assert 0 < np.abs(a - flat).max() < 1e-4
    np.testing.assert_array_equal(fidelity_floor.jitter_state(m, flat, 0.0, np.random.default_rng(0)), flat)
    with pytest.raises(ValueError, match="shape"):
        fidelity_floor.jitter_state(m, flat[:-1], 1e-5, np.random.default_rng(0))
    with pytest.raises(ValueError, match="sigma"):
        fidelity_floor.jitter_state(m, flat, -1.0, np.random.default_rng(0))


def test_task5_settle_is_a_bifurcation_the_f32_floor_misses(task5):
    m, robot, spec, flat = task5
    j = next(j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE
             and mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, int(m.jnt_bodyid[j])) == BOWL)
    a = 1 + int(m.jnt_qposadr[j])
    ramekin = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "glazed_rim_porcelain_ramekin_1_main")
    ja = 1 + int(m.jnt_qposadr[next(j for j in range(m.njnt) if m.jnt_bodyid[j] == ramekin)])
    # The stored state: bowl concentric with the ramekin, 11 cm above it.
    np.testing.assert_allclose(flat[a:a + 2], flat[ja:ja + 2], atol=1e-9)
    assert flat[a + 2] - flat[ja + 2] > 0.1
    base = _settled_bowl(m, robot, spec, flat)
    f32 = _settled_bowl(m, robot, spec, flat.astype(np.float32).astype(np.float64))
    shifted = flat.copy()
    shifted[a:a + 2] -= 1e-5
    moved = _settled_bowl(m, robot, spec, shifted)
    assert np.linalg.norm(f32 - base) < 1e-3               # the float32 floor sees under a millimetre ...
    assert np.linalg.norm(moved - base) > 0.03             # ... a 10 um shift sends the bowl > 30 mm elsewhere


@dataclass
class _T:
    objects: np.ndarray
    success: np.ndarray


def _trace(end_x: float, ok: bool) -> _T:
    obj = np.zeros((3, 2, 3))
    obj[-1, 0, 0] = end_x
    return _T(objects=obj, success=np.array([False, False, ok]))


def test_jitter_floor_verdicts(task5):
    m, _, _, flat = task5
    cpu, mjx = _trace(0.0, False), _trace(0.3, True)
    outcomes = iter([(0.001, False), (0.29, True), (0.002, False)])
    f = fidelity_floor.jitter_floor(lambda s: _trace(*next(outcomes)), m, flat, cpu, mjx, 3)
    assert f["n"] == 3 and f["first_success_step"] == [None, 2, None] and f["success_rate"] == pytest.approx(1 / 3)
    assert f["chaotic"] and f["mjx_outcome_reached"]
    np.testing.assert_allclose(f["obj_err_end_vs_cpu_m"], [0.001, 0.29, 0.002])
    np.testing.assert_allclose(f["obj_err_end_vs_mjx_m"], [0.299, 0.01, 0.298])
    assert f["obj_err_end_vs_cpu_max_m"] == pytest.approx(0.29)
    # All jittered replays agree with the CPU run: a systematic MJX difference, not chaos.
    g = fidelity_floor.jitter_floor(lambda s: _trace(0.001, False), m, flat, cpu, mjx, 2)
    assert not g["chaotic"] and not g["mjx_outcome_reached"]
    assert "not reached" in fidelity_floor.format_floor(g) and "chaotic" in fidelity_floor.format_floor(f)
    with pytest.raises(ValueError, match=">= 1"):
        fidelity_floor.jitter_floor(lambda s: cpu, m, flat, cpu, mjx, 0)
    recs = [{"success_agree": False, "jitter": f}, {"success_agree": False, "jitter": g},
            {"success_agree": True, "jitter": g}, {"success_agree": True}]
    assert fidelity_floor.summarize_floor(recs) == {"episodes": 3, "chaotic": 1, "success_disagree": 2,
                                                    "success_disagree_within_floor": 1}
    assert fidelity_floor.summarize_floor([{"success_agree": True}]) is None
