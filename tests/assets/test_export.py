"""Export fidelity: our cached scene, loaded with a task's fixture poses and init state, puts every body
exactly where the reference LIBERO env does."""
from __future__ import annotations

import json

import mujoco
import numpy as np
import pytest

from mjx_tasks.assets import paths, reference, scene
from mjx_tasks.assets.export import export_task

CASES = [("libero_spatial", 0), ("libero_object", 3), ("libero_goal", 8), ("libero_10", 2)]


def _our_model(suite: str, index: int):
    spec = json.loads(export_task(suite, index).read_text())
    m = scene.load_model(spec["scene"])
    for name, pose in spec["fixture_poses"].items():
        b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
        m.body_pos[b], m.body_quat[b] = pose["pos"], pose["quat"]
    return m, spec


@pytest.mark.parametrize("suite,index", CASES)
def test_body_poses_match_reference(suite, index):
    ours, spec = _our_model(suite, index)
    env, info = reference.make_env(suite, index)
    try:
        env.seed(0)
        env.reset()  # the fixture poses recorded by the export come from this seeded reset
        ref_m = env.sim.model._model
        assert ours.nbody == ref_m.nbody and ours.nq == ref_m.nq
        names = [mujoco.mj_id2name(ours, mujoco.mjtObj.mjOBJ_BODY, b) for b in range(ours.nbody)]
        assert names == [mujoco.mj_id2name(ref_m, mujoco.mjtObj.mjOBJ_BODY, b) for b in range(ref_m.nbody)]
        d = mujoco.MjData(ours)
        for k in (0, 17, 49):
            state = info["init_states"][k]
            reference.set_state(env, state)
            d.qpos[:], d.qvel[:] = state[1:1 + ours.nq], state[1 + ours.nq:]
            mujoco.mj_forward(ours, d)
            rd = env.sim.data
            np.testing.assert_allclose(d.xpos, rd.body_xpos, atol=1e-9, err_msg=f"{suite} {index} init {k}")
            np.testing.assert_allclose(np.abs(np.sum(d.xquat * rd.body_xquat, axis=1)), 1.0, atol=1e-9)
            # The goal's sites (regions) too: the predicates read them.
            for p in spec["predicates"]:
                if "site" in p:
                    s = mujoco.mj_name2id(ours, mujoco.mjtObj.mjOBJ_SITE, p["site"])
                    np.testing.assert_allclose(d.site_xpos[s], rd.site_xpos[s], atol=1e-9)
    finally:
        env.close()


def test_task_json_and_init_states():
    spec = json.loads(export_task("libero_spatial", 0).read_text())
    assert spec["language"] == "pick up the black bowl between the plate and the ramekin and place it on the plate"
    assert spec["goal"] == [["on", "akita_black_bowl_1", "plate_1"]]
    assert spec["predicates"][0]["kind"] == "on_object" and spec["horizon"] == 220
    init = np.load(paths.task_dir("libero_spatial") / "00_init.npy")
    m = scene.load_model(spec["scene"])
    assert init.shape == (50, 1 + m.nq + m.nv)


def test_spatial_tasks_share_one_scene():
    scenes = {json.loads(export_task("libero_spatial", t).read_text())["scene"] for t in range(10)}
    assert len(scenes) == 1


def test_unknown_task_is_a_clear_error():
    with pytest.raises(ValueError, match="out of range"):
        reference.task_info("libero_spatial", 10)
    with pytest.raises(ValueError, match="unknown LIBERO suite"):
        reference.task_info("libero_nope", 0)
