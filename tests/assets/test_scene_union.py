"""The union scenes (mjx_tasks.assets.scene_union) against each task's own scene, on CPU MuJoCo: libero_object's
(all ten tasks) in full, libero_10's two task groups for what their tasks name and how their states map (their
physics: tests/expert/test_union_expert.py).

Built from the exported scenes on first use (~10 s with the tasks' bundles built). Checked: every name a
task's goal and fixtures use resolves; the stored init states map onto the union by joint name; the parked
objects touch nothing, stay put and show in no camera; and a scripted reach / grasp / lift recorded in a
task's own scene, replayed as raw `ctrl` through `mujoco.mj_step` in both models, gives the same robot and
object trajectories.
"""
from __future__ import annotations

import json

import mujoco
import numpy as np
import pytest

from mjx_tasks.assets import paths, scene, scene_union
from mjx_tasks.assets.tasks import init_states
from mjx_tasks.sim.cpu_reference import PROBE_PLAN, CpuOSCEnv, probe_action
from tests.union_helpers import joint_addresses, recorded_ctrl, replay

SUITE = "libero_object"
TASKS = tuple(range(10))
# The probe, then a second approach / grasp / lift of the target and a long hold: 220 control steps,
# 5,500 physics steps. Measured: bit-identical (0.0) for all 10 tasks from init state 0. 1 um is the
# requirement; round-off grows fast here (LIBERO's 1 ms contact time constant): the same task's own scene
# run with the dense instead of the sparse Jacobian ends up 1.5 cm (task 1) to 25 cm (task 0) apart.
PLAN = PROBE_PLAN + (("above", 30), ("down", 10), ("close", 6), ("lift", 20), ("settle", 100))
TOL_TRAJECTORY = 1e-6
J, B = mujoco.mjtObj.mjOBJ_JOINT, mujoco.mjtObj.mjOBJ_BODY


@pytest.fixture(scope="module")
def union():
    if not (paths.task_dir(SUITE) / "09.json").exists():
        pytest.skip(f"{SUITE} not exported")
    info = scene_union.load(SUITE)
    return info, scene.load_model(info["scene"])


def _spec(task: int) -> dict:
    return json.loads((paths.task_dir(SUITE) / f"{task:02d}.json").read_text())


def _parked_bodies(m: mujoco.MjModel, info: dict, task: int) -> list[int]:
    used = set(info["tasks"][str(task)]["objects"])
    return [mujoco.mj_name2id(m, B, f"{o}_main") for o in info["objects"] if o not in used]


def test_union_holds_every_task(union):
    info, m = union
    assert scene_union.union_of_model(m) == SUITE and m.opt.jacobian == mujoco.mjtJacobian.mjJAC_SPARSE
    objects = sorted({o for t in TASKS for o in _spec(t)["objects"]})
    assert sorted(info["objects"]) == objects and info["objects"][-1] == "basket_1"   # the goals' container last
    for t in TASKS:
        spec = _spec(t)
        for p in spec["predicates"]:
            for key, kind in (("item", B), ("support", B), ("site", mujoco.mjtObj.mjOBJ_SITE)):
                if key in p:
                    assert mujoco.mj_name2id(m, kind, p[key]) >= 0, f"task {t}: {p[key]} not in the union"
        for name in list(spec["fixture_poses"]) + [f"{o}_main" for o in spec["objects"]]:
            assert mujoco.mj_name2id(m, B, name) >= 0, f"task {t}: body {name} not in the union"
    # Differing placement regions are LIBERO's init samplers' sites, which no goal uses.
    assert set(info["sites_differing"]) <= {"floor_target_object_region", "floor_other_object_region_0"}


def test_init_states_map_by_joint_name(union):
    info, m = union
    for t in (0, 7):
        own = scene.load_model(_spec(t)["scene"])
        raw = np.load(paths.task_dir(SUITE) / f"{t:02d}_init.npy")
        mapped = init_states(SUITE, t, m)
        assert mapped.shape == (len(raw), 1 + m.nq + m.nv)
        qo, qu = joint_addresses(own, m)
        np.testing.assert_array_equal(mapped[:, 1 + qu], raw[:, 1 + qo])
        np.testing.assert_array_equal(mapped[:, 0], raw[:, 0])
        for b in _parked_bodies(m, info, t):          # parked: at qpos0, at rest
            j = int(m.body_jntadr[b])
            qa, da = m.jnt_qposadr[j], m.jnt_dofadr[j]
            np.testing.assert_array_equal(mapped[:, 1 + qa:1 + qa + 7], np.broadcast_to(m.qpos0[qa:qa + 7], (len(raw), 7)))
            assert not mapped[:, 1 + m.nq + da:1 + m.nq + da + 6].any()
        vo, vu = joint_addresses(own, m, dofs=True)
        np.testing.assert_array_equal(mapped[:, 1 + m.nq + vu], raw[:, 1 + own.nq + vo])


@pytest.mark.parametrize("task", TASKS)
def test_trajectory_matches_the_own_scene(union, task, monkeypatch):
    info, m = union
    spec = _spec(task)
    own = scene.load_model(spec["scene"])
    own.opt.jacobian = mujoco.mjtJacobian.mjJAC_SPARSE   # the union's path (see scene_union's docstring)
    uni = scene_union.task_model(m, info, task)
    init = np.load(paths.task_dir(SUITE) / f"{task:02d}_init.npy")[0]
    target = mujoco.mj_name2id(own, B, spec["predicates"][0]["item"])
    env = CpuOSCEnv(own, scene.robot_spec(spec["scene"]))
    env.reset_to(init)
    with recorded_ctrl(monkeypatch) as ctrl:
        for phase, n in PLAN:
            for k in range(n):
                env.step(probe_action(phase, k, env.eef_pos, env.data.xpos[target]))
    assert len(ctrl) == 25 * sum(n for _, n in PLAN)

    qo, qu = joint_addresses(own, uni)
    parked = _parked_bodies(uni, info, task)
    parked_q = np.concatenate([uni.jnt_qposadr[uni.body_jntadr[b]] + np.arange(7) for b in parked])
    worst, start = 0.0, None
    for k, (do, du) in enumerate(zip(replay(own, init, ctrl), replay(uni, init_states(SUITE, task, uni)[0], ctrl))):
        if start is None:
            start = do.xpos[target].copy()
        worst = max(worst, float(np.abs(do.qpos[qo] - du.qpos[qu]).max()))
        assert worst <= TOL_TRAJECTORY, f"physics step {k}: robot / objects {worst:.3g} apart"
        touching = {int(uni.geom_bodyid[g]) for c in du.contact[:du.ncon] for g in (c.geom1, c.geom2)}
        assert not touching & set(parked), f"physics step {k}: a parked object has a contact"
    np.testing.assert_array_equal(du.qpos[parked_q], uni.qpos0[parked_q])   # gravity compensated exactly
    assert np.abs(do.xpos[target] - start).max() > 1e-3, "the probe moved nothing: the check is vacuous"
    print(f"{SUITE} task {task}: union vs own scene, max deviation {worst:.2e} over {len(ctrl)} physics steps")


def test_parked_objects_show_in_no_camera(union):
    """Every camera renders the same image with the parked objects drawn and hidden (CPU OpenGL)."""
    info, m = union
    task = 3
    uni = scene_union.task_model(m, info, task)
    d = mujoco.MjData(uni)
    state = init_states(SUITE, task, uni)[0]
    d.qpos[:], d.qvel[:] = state[1:1 + uni.nq], state[1 + uni.nq:]
    mujoco.mj_forward(uni, d)
    hidden = mujoco.MjvOption()
    hidden.geomgroup[:] = 1
    shown = mujoco.MjvOption()
    shown.geomgroup[:] = 1
    parked = set(_parked_bodies(uni, info, task))
    uni.geom_group[[g for g in range(uni.ngeom) if int(uni.geom_bodyid[g]) in parked]] = 5
    hidden.geomgroup[5] = 0
    assert uni.ncam >= 6
    r = mujoco.Renderer(uni, 96, 96)
    try:
        for c in range(uni.ncam):
            images = []
            for opt in (shown, hidden):
                r.update_scene(d, camera=c, scene_option=opt)
                images.append(r.render().copy())
            name = mujoco.mj_id2name(uni, mujoco.mjtObj.mjOBJ_CAMERA, c)
            np.testing.assert_array_equal(images[0], images[1], err_msg=f"camera {name} sees a parked object")
        # The check can fail: the parked objects, moved in front of the agentview camera, do show.
        a = mujoco.mj_name2id(uni, mujoco.mjtObj.mjOBJ_CAMERA, "agentview")
        for k, b in enumerate(sorted(parked)):
            d.qpos[uni.jnt_qposadr[uni.body_jntadr[b]]:][:3] = [0.1 * k, 0.0, 0.1]
        mujoco.mj_forward(uni, d)
        images = []
        for opt in (shown, hidden):
            r.update_scene(d, camera=a, scene_option=opt)
            images.append(r.render().copy())
        assert np.any(images[0] != images[1])
    finally:
        r.close()


def test_a_union_carry_pack_holds_the_union_instead_of_the_task_scenes(union):
    from mjx_tasks.assets import carry

    info, _ = union
    files, sizes = carry.pack_files([f"{SUITE}:0-1"], union=True)
    names = {str(f.relative_to(paths.cache_root())) for f in files}
    assert list(sizes) == [info["scene"]]
    assert f"libero/unions/{SUITE}.json" in names and f"libero/scenes/{info['scene']}/robot.json" in names
    assert {f"libero/tasks/{SUITE}/{t:02d}{ext}" for t in (0, 1) for ext in (".json", "_init.npy")} <= names
    assert not any(n.startswith("libero/scenes/scene_") or "/scene_" in n for n in names)
    plain, _ = carry.pack_files([f"{SUITE}:0-1"])
    assert len({f for f in plain if f.suffix == ".mjb"}) == 2


def test_difference_names_what_tells_two_scenes_apart():
    a = '<mujoco><option timestep="0.002"/><worldbody><body name="table"><geom size="1"/></body></worldbody></mujoco>'
    assert scene_union._difference(a, a.replace('"table"', '"desk"')) == "bodies in one scene only: desk, table"
    assert scene_union._difference(a, a.replace('size="1"', 'size="2"')) == "body table differs"
    assert scene_union._difference(a, a.replace("0.002", "0.001")) == "<option> differs"


def test_plan_groups_the_tasks_that_can_share_a_scene():
    """libero_10 (issue 22 item 2): of its 9 scenes, the living-room tasks with a basket or two plates and the
    two stove tasks can share a union each; the rest differ in fixtures, or (task 6) in where a goal's region sits."""
    from mjx_tasks.assets import export
    try:
        for t in range(10):
            export.export_task("libero_10", t)        # a no-op where exported
    except Exception as e:  # noqa: BLE001 - no LIBERO assets on this machine
        pytest.skip(f"libero_10 cannot be exported here: {e}")
    groups = scene_union.plan("libero_10")
    assert [g["tasks"] for g in groups] == [[0, 1, 4, 7], [2, 8], [3], [5], [6], [9]]
    assert [g["own_scenes"] for g in groups] == [3, 2, 1, 1, 1, 1]
    assert [tuple(g["tasks"]) for g in groups if len(g["tasks"]) > 1] == list(scene_union.UNION_GROUPS["libero_10"])
    by_first = {g["tasks"][0]: g["not_joined"] for g in groups}
    assert "flat_stove_1" in by_first[2]["the group of task 0"]
    assert "living_room_table_plate_right_region" in by_first[6]["the group of task 0"]
    assert "microwave_1_main" in by_first[9]["the group of task 0"]
    if (paths.task_dir(SUITE) / "09.json").exists():
        assert [g["tasks"] for g in scene_union.plan(SUITE)] == [list(TASKS)]


def test_union_names_say_which_tasks_share_a_scene():
    assert scene_union.union_names() == ["libero_object", "libero_10-0-1-4-7", "libero_10-2-8"]
    assert scene_union.union_names("libero_10") == ["libero_10-0-1-4-7", "libero_10-2-8"]
    assert scene_union.union_names("libero_spatial") == []
    assert [scene_union.group_of("libero_10", t) for t in range(10)] == [
        "libero_10-0-1-4-7", "libero_10-0-1-4-7", "libero_10-2-8", None, "libero_10-0-1-4-7", None, None,
        "libero_10-0-1-4-7", "libero_10-2-8", None]
    assert scene_union.group_of("libero_object", 9) == "libero_object"
    assert scene_union.group_of("libero_goal", 0) is None
    assert scene_union.parse_name("libero_10-2-8") == ("libero_10", (2, 8))
    assert scene_union.parse_name("libero_object") == ("libero_object", None)
    for bad in ("libero_10", "libero_10-2", "libero_spatial"):
        with pytest.raises(ValueError, match=f"no union scene '{bad}'; there are: libero_object, libero_10-0-1-4-7"):
            scene_union.load(bad)


L10 = "libero_10"


@pytest.fixture(scope="module")
def l10_unions():
    if not (paths.task_dir(L10) / "09.json").exists():
        pytest.skip(f"{L10} not exported")
    return {name: (scene_union.load(name), scene.load_model(scene_union.load(name)["scene"]))
            for name in scene_union.union_names(L10)}


def test_libero_10_unions_hold_their_tasks(l10_unions):
    for name, (info, m) in l10_unions.items():
        _, group = scene_union.parse_name(name)
        assert scene_union.union_of_model(m) == name and sorted(map(int, info["tasks"])) == sorted(group)
        specs = {t: json.loads((paths.task_dir(L10) / f"{t:02d}.json").read_text()) for t in group}
        assert sorted(info["objects"]) == sorted({o for s in specs.values() for o in s["objects"]})
        supports = [p.get("support", "").removesuffix("_main") for s in specs.values() for p in s["predicates"]]
        if "basket_1_contain_region" in {p.get("site") for s in specs.values() for p in s["predicates"]}:
            supports.append("basket_1")
        supports = [o for o in supports if o in info["objects"]]
        assert set(info["objects"][len(info["objects"]) - len(set(supports)):]) == set(supports)   # goals' holders last
        for t, spec in specs.items():
            for p in spec["predicates"]:
                for key, kind in (("item", B), ("support", B), ("site", mujoco.mjtObj.mjOBJ_SITE)):
                    if key in p:
                        assert mujoco.mj_name2id(m, kind, p[key]) >= 0, f"task {t}: {p[key]} not in {name}"
                for j in p.get("joints", ()):
                    assert mujoco.mj_name2id(m, J, j["joint"]) >= 0, f"task {t}: joint {j['joint']} not in {name}"
            for body in list(spec["fixture_poses"]) + [f"{o}_main" for o in spec["objects"]]:
                assert mujoco.mj_name2id(m, B, body) >= 0, f"task {t}: body {body} not in {name}"
            # the task's own scene's joints all map; every other object is parked, at qpos0, at rest
            own = scene.load_model(spec["scene"])
            raw = np.load(paths.task_dir(L10) / f"{t:02d}_init.npy")[:3]
            mapped = init_states(L10, t, m)[:3]
            qo, qu = joint_addresses(own, m)
            np.testing.assert_array_equal(mapped[:, 1 + qu], raw[:, 1 + qo])
            for b in _parked_bodies(m, info, t):
                qa = m.jnt_qposadr[m.body_jntadr[b]]
                np.testing.assert_array_equal(mapped[:, 1 + qa:1 + qa + 7], np.broadcast_to(m.qpos0[qa:qa + 7], (3, 7)))
    # a task's states go only into its own union
    (_, m_basket), (_, m_stove) = l10_unions.values()
    with pytest.raises(ValueError, match="union scene libero_10-2-8, which does not hold libero_10 task 0"):
        init_states(L10, 0, m_stove)


def test_a_libero_10_union_pack_holds_two_unions_and_four_own_scenes(l10_unions):
    from mjx_tasks.assets import carry

    files, sizes = carry.pack_files([L10], union=True)
    names = {str(f.relative_to(paths.cache_root())) for f in files}
    own = {json.loads((paths.task_dir(L10) / f"{t:02d}.json").read_text())["scene"] for t in (3, 5, 6, 9)}
    assert set(sizes) == {info["scene"] for info, _ in l10_unions.values()} | own
    assert {f"libero/unions/{n}.json" for n in l10_unions} <= names
    assert len(carry.pack_files([L10])[1]) == 9                       # without: the suite's nine own scenes
