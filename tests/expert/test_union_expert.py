"""The scripted expert in libero_object's union scene: two tasks of different own scenes in one batch
(MJX-warp on CPU, 2 worlds), full episodes until success (about 130 control steps, a minute on 2 cores)."""
from __future__ import annotations

from mjx_tasks.eval import rollout
from mjx_tasks.expert import expert
from mjx_tasks.sim.batched import BatchedEnv


def test_expert_succeeds_in_the_union_scene(object_union_env):
    env = object_union_env
    benv = BatchedEnv(env, render=None)
    records, _ = rollout.run_episodes(benv, expert.expert_policy(env), [(0, 0), (1, 0)], show_progress=False)
    assert [r["task"] for r in records] == [0, 1]
    failed = [r for r in records if not r["success"]]
    assert not failed, f"the expert failed in the union scene: {failed}"
    assert all(r["steps"] < env.horizon for r in records)
