"""The scripted expert in the union scenes (mjx_tasks.assets.scene_union): libero_object's and libero_10's.

On CPU MuJoCo: the expert's whole successful episode of a task, recorded in the task's own scene (plus a
minute of lifting the hand away while the objects rest at their goals), replays as raw ctrl bit for bit in
the task's union: every task of libero_10's two unions, two of libero_object's. Where the goal's container
is itself a free object (the basket, a plate), the object and it share a contact island, so the union's
body order is checked too. In the MJX env (CPU, 2 worlds): two tasks of different own scenes in one batch, full episodes until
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

# Measured: 0.0 for every case but libero_10 task 8 (2e-12: its two moka pots). With the basket second in the union's body order (as in every own scene)
# instead of last, the object resting in the basket drifts 1e-11 apart: round-off, yet no longer identical.
TOL_TRAJECTORY = 1e-6
LIFT_AWAY = np.array([0.0, 0.0, 0.5, 0.0, 0.0, 0.0, -1.0])


CASES = [("libero_object", 1), ("libero_object", 5)] + [("libero_10", t) for t in (0, 1, 2, 4, 7, 8)]


def _item_and_container(m: mujoco.MjModel, spec: dict) -> tuple[int, int | None]:
    """The body the task's first placing goal moves, and the free body it goes into or onto (None where that is
    a fixture, like libero_10's stove)."""
    p = next(p for p in spec["predicates"] if "item" in p)
    item = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, p["item"])
    if "support" in p:
        holder = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, p["support"])
    else:
        holder = int(m.site_bodyid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, p["site"])])
    root = int(m.body_rootid[holder])
    return item, (root if m.body_dofnum[root] > 0 else None)


@pytest.mark.parametrize("suite,task", CASES)
def test_expert_episode_replays_exactly_in_the_union(suite, task, monkeypatch):
    ex = CpuExpert(suite, task)
    own = ex.env.model            # the task's scene with its fixture poses (a copy where it has any)
    own.opt.jacobian = mujoco.mjtJacobian.mjJAC_SPARSE   # the union's path (scene_union's docstring)
    with recorded_ctrl(monkeypatch) as ctrl:
        result = ex.run(0)
        for _ in range(60):
            ex.env.step(LIFT_AWAY)
    assert result["success"], "the expert failed in the task's own scene"
    name = scene_union.group_of(suite, task)
    info = scene_union.load(name)
    uni = scene.with_fixture_poses(scene_union.task_model(scene.load_model(info["scene"]), info, task),
                                   ex.spec.get("fixture_poses") or {})
    assert scene_union.union_of_model(uni) == name and len(info["tasks"]) > 1
    qo, qu = joint_addresses(own, uni)
    item, container = _item_and_container(uni, ex.spec)
    worst, shared = 0.0, 0
    for k, (do, du) in enumerate(zip(replay(own, ex.init_states[0], ctrl),
                                     replay(uni, init_states(suite, task, uni)[0], ctrl))):
        worst = max(worst, float(np.abs(do.qpos[qo] - du.qpos[qu]).max()))
        assert worst <= TOL_TRAJECTORY, f"physics step {k}: robot / objects {worst:.3g} apart"
        if container is not None:
            i = du.dof_island[uni.body_dofadr[item]]
            shared += int(i >= 0 and i == du.dof_island[uni.body_dofadr[container]])
    if container is not None:
        assert shared > 0, "the object never shared an island with its container: the order check is vacuous"
    print(f"{suite} task {task} in {name}: expert episode ({len(ctrl)} physics steps, {shared} with the object "
          f"and its container in one island), union vs own scene {worst:.2e}")


def test_expert_succeeds_in_the_union_scene(object_union_env):
    env = object_union_env
    benv = BatchedEnv(env, render=None)
    records, _ = rollout.run_episodes(benv, expert.expert_policy(env), [(0, 0), (1, 0)], show_progress=False)
    assert [r["task"] for r in records] == [0, 1]
    failed = [r for r in records if not r["success"]]
    assert not failed, f"the expert failed in the union scene: {failed}"
    assert all(r["steps"] < env.horizon for r in records)
