"""The arm's reach (mjx_tasks.expert.reach) and what the expert does with it. libero_spatial task 6's bowl
stands at the back of the table: grasped by its far rim, the Panda's elbow runs onto its joint limit, past
the wrist's farthest reach, and the carry stalls short of the plate (the CPU expert kept 32 of its 50
init states before grasps were ranked by reach)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjx_tasks.expert import expert, reach
from mjx_tasks.expert import primitives as prim
from mjx_tasks.expert.cpu import CpuExpert

_CACHE: dict[tuple[str, int], CpuExpert] = {}


def cpu_expert(suite: str, task: int) -> CpuExpert:
    if (suite, task) not in _CACHE:
        _CACHE[(suite, task)] = CpuExpert(suite, task)
    return _CACHE[(suite, task)]


def _arm(ex: CpuExpert) -> list[int]:
    m = ex.env.model
    return [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in ex.robot["arm_joints"]]


def test_reach_model_measures_the_stretched_elbow():
    ex = cpu_expert("libero_spatial", 6)
    rc, m = ex.plan.reach, ex.env.model
    arm = _arm(ex)
    d = mujoco.MjData(m)
    lo, hi = m.jnt_range[arm[3]]
    dist = []
    for q in np.linspace(lo, hi, 200):
        d.qpos[m.jnt_qposadr[arm]] = ex.robot["init_qpos"]
        d.qpos[m.jnt_qposadr[arm[3]]] = q
        mujoco.mj_kinematics(m, d)
        dist.append(np.linalg.norm(d.xanchor[arm[5]] - d.xanchor[arm[1]]))
    assert rc.limit == pytest.approx(dist[-1], abs=1e-6), "the limit is the elbow's straight end of its range"
    assert max(dist) > rc.limit + 0.005, "the farthest reach lies inside the range (the trap the expert avoids)"
    assert rc.comfortable < rc.limit
    assert rc.wrist_radius == pytest.approx(0.088, abs=1e-3)   # the Panda's link-7 offset


def test_wrist_distance_bounds_the_real_wrist_from_below():
    """At every settled state of a rollout the real wrist is no nearer the shoulder than the model's best
    case (to the init pose's slight tilt of the hand), and not far from it."""
    ex = cpu_expert("libero_spatial", 6)
    rc, arm = ex.plan.reach, _arm(ex)
    ex.reset(3)
    gaps = []
    for _ in ex.steps(60):
        d = ex.env.data
        real = np.linalg.norm(d.xanchor[arm[5]] - d.xanchor[arm[1]])
        model = float(reach.wrist_distance(jnp.asarray(rc.shoulder), rc.wrist_up, rc.wrist_radius,
                                           jnp.asarray(ex.env.eef_pos)))
        gaps.append(real - model)
    assert min(gaps) > -0.01 and max(gaps) < 0.03, (min(gaps), max(gaps))


def test_grasp_choice_keeps_the_far_bowl_within_reach():
    """Task 6, init 3: the bowl's far-side rim grasps put the wrist past the comfortable reach; the chosen
    one does not (before, the cheapest by yaw was one of them)."""
    ex = cpu_expert("libero_spatial", 6)
    tb = ex.tables
    ex.reset(3)
    ob = prim.observe(tb, {k: jnp.asarray(v) for k, v in expert.numpy_obs(ex.env.data, 0, ex.atoms()).items()})
    r = prim.row(tb, 0, 0)
    xb, Rb = ob.xpos[r["body"]], ob.xmat[r["body"]]
    ps = jax.tree_util.tree_map(lambda x: x[0], expert.initial_state(1))
    cw, _, best = prim.choose_grasp(tb, r, ps, ob, xb, Rb)
    over = np.asarray(prim._overreach(tb, r, ob, cw, xb))
    ok = np.asarray(r["cand_ok"])
    assert over[ok].max() > 0.01, "some candidates of this state must be out of comfortable reach"
    assert over[int(best)] == 0.0


@pytest.mark.parametrize("task,inits", [(6, (3, 10, 22)),   # the far bowl: the carry stalled short of the plate
                                        (7, (22,))])        # a high carry to the far plate drifted off it
def test_cpu_expert_places_the_bowl_where_it_used_to_fail(task, inits):
    ex = cpu_expert("libero_spatial", task)
    for i in inits:
        r = ex.run(i)
        assert r["success"], f"task {task} init {i}: ended in sub-goal {r['sub']} phase {r['phase']} " \
                             f"after {r['tries']} retries"


def test_carry_comes_down_once_past_the_boxes_it_cleared():
    """Task 7, init 24: the lift clears the cabinet beside the stove (the latched height); on the way to
    the far plate the carry comes down, so the arm does not arrive stretched above it and drift off the
    place while lowering (with the carry held at the lift height this episode released the bowl 3.5 cm
    off the plate's centre)."""
    ex = cpu_expert("libero_spatial", 7)
    ex.reset(24)
    lowest, height, success = np.inf, None, False
    for _, before, cmd, _, atoms, _ in ex.steps(ex.horizon):
        if int(before.sub) == 0 and int(before.phase) == 4:
            height = float(before.height)
            lowest = min(lowest, float(cmd.pos[2]))
        if atoms.all():
            success = True
            break
    assert height is not None, "the episode never carried"
    assert lowest < height - 0.05, (lowest, height)
    assert success
