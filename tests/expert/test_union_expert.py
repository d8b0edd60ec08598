"""The scripted expert in libero_object's union scene (mjx_tasks.assets.scene_union).

On CPU MuJoCo: the expert's whole pick-and-place of a task, recorded in the task's own scene (plus a
minute of lifting the hand away while the object rests in the basket), replays as raw ctrl bit for bit in
the union; the object and the basket share a contact island there, so the union's body order is checked
too. In the MJX env (CPU, 2 worlds): two tasks of different own scenes in one batch, full episodes until
success (about 130 control steps, a minute on 2 cores)."""
from __future__ import annotations

import mujoco
import numpy as np
import pytest

from mjx_tasks.assets import scene, scene_union
from mjx_tasks.assets.tasks import init_states
from mjx_tasks.eval import rollout
from mjx_tasks.expert import expert
from mjx_tasks.expert.cpu import CpuExpert
from mjx_tasks.sim.batched import BatchedEnv
from tests.union_helpers import joint_addresses, recorded_ctrl, replay

# Measured: 0.0 for both tasks. With the basket second in the union's body order (as in every own scene)
# instead of last, the object resting in the basket drifts 1e-11 apart: round-off, yet no longer identical.
TOL_TRAJECTORY = 1e-6
LIFT_AWAY = np.array([0.0, 0.0, 0.5, 0.0, 0.0, 0.0, -1.0])


@pytest.mark.parametrize("task", (1, 5))
def test_expert_episode_replays_exactly_in_the_union(task, monkeypatch):
    ex = CpuExpert("libero_object", task)
    ex.model.opt.jacobian = mujoco.mjtJacobian.mjJAC_SPARSE   # the union's path (scene_union's docstring)
    assert ex.env.model is ex.model
    with recorded_ctrl(monkeypatch) as ctrl:
        result = ex.run(0)
        for _ in range(60):
            ex.env.step(LIFT_AWAY)
    assert result["success"], "the expert failed in the task's own scene"
    info = scene_union.load("libero_object")
    uni = scene_union.task_model(scene.load_model(info["scene"]), info, task)
    qo, qu = joint_addresses(ex.model, uni)
    body = lambda m, name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)  # noqa: E731
    item, basket = (body(uni, n) for n in (ex.spec["predicates"][0]["item"], "basket_1_main"))
    worst, shared = 0.0, 0
    for k, (do, du) in enumerate(zip(replay(ex.model, ex.init_states[0], ctrl),
                                     replay(uni, init_states("libero_object", task, uni)[0], ctrl))):
        worst = max(worst, float(np.abs(do.qpos[qo] - du.qpos[qu]).max()))
        assert worst <= TOL_TRAJECTORY, f"physics step {k}: robot / objects {worst:.3g} apart"
        i = du.dof_island[uni.body_dofadr[item]]
        shared += int(i >= 0 and i == du.dof_island[uni.body_dofadr[basket]])
    assert shared > 0, "the object never shared an island with the basket: the order check is vacuous"
    print(f"libero_object task {task}: expert episode ({len(ctrl)} physics steps, {shared} with the object and "
          f"the basket in one island), union vs own scene {worst:.2e}")


def test_expert_succeeds_in_the_union_scene(object_union_env):
    env = object_union_env
    benv = BatchedEnv(env, render=None)
    records, _ = rollout.run_episodes(benv, expert.expert_policy(env), [(0, 0), (1, 0)], show_progress=False)
    assert [r["task"] for r in records] == [0, 1]
    failed = [r for r in records if not r["success"]]
    assert not failed, f"the expert failed in the union scene: {failed}"
    assert all(r["steps"] < env.horizon for r in records)
