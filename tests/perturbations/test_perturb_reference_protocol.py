"""The LIBERO-Plus protocol's per-world perturbations (perturbations/reference/protocol.py) on the real
libero_spatial scene (from the cache, no MJX env) and constructed reference tasks: each axis carries the
reference's parameters, checked against its formulas (written here from sylvestf/LIBERO-plus, cited), and
the plan groups tasks by scene and axis."""
from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mjx_tasks.assets import scene as scene_lib, scene_distractors
from mjx_tasks.assets import paths
from mjx_tasks.assets.tasks import init_states, scene_info_from_cache, states_in_model
from perturbations import camera, cells, init, noise
from perturbations.layout_geometry import tables
from perturbations.reference import AddedObject, BaseTask, CameraView, Layout, ReferenceTable, Task, names
from perturbations.reference import protocol as P

SPATIAL = "libero_spatial"
EDITS = scene_lib.SceneEdits(background_pool=True, distractors=5)   # a bundle the layout / background tests need
QPOS_141 = (0.06802353, -0.12420725, 0.01, -2.4, -0.02, 2.2, 0.79)
FIXTURES = {"main_table": "table", "wooden_cabinet_1": "wooden_cabinet", "flat_stove_1": "flat_stove"}
OBJECTS = {"akita_black_bowl_1": "akita_black_bowl", "akita_black_bowl_2": "akita_black_bowl",
           "cookies_1": "cookies", "glazed_rim_porcelain_ramekin_1": "glazed_rim_porcelain_ramekin",
           "plate_1": "plate"}


def _base(index: int, placements: dict) -> BaseTask:
    return BaseTask(suite=SPATIAL, index=index, name=names.LIBERO_TASKS[SPATIAL][index],
                    problem="libero_tabletop_manipulation", family="mounted", objects=OBJECTS, fixtures=FIXTURES,
                    regions={r: (0.0, 0.0, 0.01, 0.01) for r in placements.values()}, placements=placements)


# Base 0: every object on the table in its own region. Base 3: the first bowl stands on the cookie box and the
# second on a fixture (layout_geometry's support roots, asserted below), so neither has a region of its own.
BASE0 = _base(0, {"akita_black_bowl_1": "main_table_bowl_region", "plate_1": "main_table_plate_region",
                  "cookies_1": "main_table_box_region", "glazed_rim_porcelain_ramekin_1": "main_table_ramekin_region",
                  "akita_black_bowl_2": "main_table_next_region", "wooden_cabinet_1": "main_table_cabinet_region",
                  "flat_stove_1": "main_table_stove_region"})
BASE3 = _base(3, {"cookies_1": "main_table_box_region", "plate_1": "main_table_plate_region",
                  "glazed_rim_porcelain_ramekin_1": "main_table_ramekin_region",
                  "wooden_cabinet_1": "main_table_cabinet_region", "flat_stove_1": "main_table_stove_region"})


def _task(suite: str, index: int, base: int, axis: str, suffix: str, level: int | None = 1, **kw) -> Task:
    base_name = names.LIBERO_TASKS[suite][base]
    return Task(suite=suite, index=index, name=base_name + suffix, base=base, base_name=base_name, axis=axis,
                level=level, **kw)


def _view(h, v, s, r, e) -> dict:
    return {"camera": CameraView(h, v, s / 100, r, e)}


def _shift(offsets: dict) -> Layout:
    return Layout(kind="shift", variant=2, sample=1, offsets=tuple((k, dx, dy) for k, (dx, dy) in offsets.items()))


ADDED = (AddedObject("box_of_tea_1", "box_of_tea", "main_table_add_object_region_0", 0.25, 0.2),
         AddedObject("bottle_of_oil_1", "bottle_of_oil", "main_table_add_object_region_1", -0.4, 0.4),
         AddedObject("canned_food_1", "canned_food__1", "main_table_add_object_region_2", -0.4, 0.2))
SHIFT0 = {"main_table_bowl_region": (0.004, -0.003), "main_table_box_region": (-0.01, 0.006),
          "main_table_plate_region": (0.0, 0.0)}
SHIFT3 = {"main_table_box_region": (0.01, -0.02), "main_table_plate_region": (0.0, 0.0),
          "main_table_cabinet_region": (0.003, 0.004)}
VIEWS = [(15, 15, 100, 0, 0), (0, 0, 100, 4, 352), (0, 0, 140, 0, 0), (300, 0, 100, 0, 0), (345, 15, 100, 0, 0),
         (0, 0, 100, 0, 353)]

TASKS = [
    *[_task(SPATIAL, i, (0, 3)[i % 2], "camera", "_view_{}_{}_{}_{}_{}_initstate_0".format(*v), camera=_view(*v)[
        "camera"]) for i, v in enumerate(VIEWS)],
    _task(SPATIAL, 6, 3, "robot", "_view_0_0_100_0_0_initstate_141", 5, robot=141, robot_qpos=QPOS_141),
    *[_task(SPATIAL, 7 + i, 0, "noise", f"_view_0_0_100_0_0_initstate_0_noise_{n}", 2, noise=n)
      for i, n in enumerate((1, 10, 11, 23, 40, 50))],
    _task(SPATIAL, 13, 0, "language", "_language_2_view_0_0_100_0_0_initstate_0", 1, language=2,
          text="kindly lift the dark bowl"),
    _task(SPATIAL, 14, 0, "light", "_light_3", None, light=3),
    _task(SPATIAL, 15, 3, "background", "_table_4", 4, background=("table", 4)),
    _task(SPATIAL, 16, 0, "layout", "_level2_sample1", 3, layout=_shift(SHIFT0)),
    _task(SPATIAL, 17, 3, "layout", "_level2_sample1", 3, layout=_shift(SHIFT3)),
    _task(SPATIAL, 18, 0, "layout", "_add_13", 4, layout=Layout(kind="add", variant=13, added=ADDED)),
    _task("libero_10", 0, 2, "camera", "_view_300_0_100_0_0_initstate_0", 5, camera=CameraView(300, 0, 1.0, 0, 0)),
    _task("libero_10", 1, 0, "camera", "_view_15_0_100_0_0_initstate_0", 2, camera=CameraView(15, 0, 1.0, 0, 0)),
    _task("libero_10", 2, 1, "camera", "_view_0_0_120_0_0_initstate_0", 3, camera=CameraView(0, 0, 1.2, 0, 0)),
    _task("libero_10", 3, 2, "noise", "_view_0_0_100_0_0_initstate_0_noise_33", 3, noise=33),
]
TABLE = ReferenceTable(tasks=tuple(TASKS), bases={SPATIAL: (BASE0, None, None, BASE3) + (None,) * 6,
                                                  "libero_10": (None,) * 10},
                       robots={"mounted": {141: QPOS_141}}, source={})


def _named(suffix: str, suite: str = SPATIAL, base: int | None = None) -> Task:
    (t,) = [t for t in TASKS if t.suite == suite and t.name.endswith(suffix) and (base is None or t.base == base)]
    return t


@pytest.fixture(scope="module")
def scene():
    return scene_info_from_cache(SPATIAL, tuple(range(10)), EDITS)


def _world(task: Task, scene, **kw) -> P.World:
    return P.world_perturbation(task, scene, TABLE, **kw)


# -- the reference's formulas, from their definitions -------------------------------------------------

def setup_camera(pos_av, quat_av, h, v, s, r, e):
    """problems/libero_tabletop_manipulation.py `_setup_camera` with that file's rotate_around_y (scipy
    rotvec of -degrees about y, positions about the axis through (0, 0, 0.8)), rotate_around_z (scipy euler
    "z", positions about the origin) and scale_distance_from_pivot (pivot (0, 0, 0.8)); quaternions [w, x, y, z];
    the angles are the name's ints, every intermediate pose rounded to 4 decimals."""
    pivot = np.array([0.0, 0.0, 0.8])
    r4 = lambda x: [round(float(c), 4) for c in x]  # noqa: E731
    y = lambda d: Rotation.from_rotvec(np.radians(-d) * np.array([0, 1, 0]))  # noqa: E731
    z = lambda d: Rotation.from_euler("z", d, degrees=True)  # noqa: E731

    def turn(rot, q):
        out = (rot * Rotation.from_quat([q[1], q[2], q[3], q[0]])).as_quat()
        return [out[3], out[0], out[1], out[2]]

    pos, quat = pos_av, quat_av
    if int(v) != 0:
        pos, quat = r4(y(int(v)).apply(np.array(pos) - pivot) + pivot), r4(turn(y(int(v)), quat))
    pos, quat = r4(z(int(h)).apply(pos)), r4(turn(z(int(h)), quat))
    if float(s) != 1.0:
        pos = r4(pivot + (np.array(pos) - pivot) * float(s))
    if int(r) != 0:
        quat = r4(turn(z(int(r)), quat))
    if int(e) != 0:
        quat = r4(turn(y(int(e)), quat))
    return np.array(pos), np.array(quat) / np.linalg.norm(quat)


def control_env_noise(n: int) -> tuple[str, int]:
    """envs/env_wrapper.py ControlEnv.step: the if-chain on self.noise."""
    for i, kind in enumerate(("motion_blur", "gaussian_blur", "zoom_blur", "fog", "glass_blur")):
        if n <= 10 * (i + 1):
            return kind, n - 10 * i
    raise ValueError(n)


# -- axes ---------------------------------------------------------------------------------------------

def test_camera_pose_is_setup_cameras(scene):
    m = scene.mj_model
    c = camera.camera_id(m)
    pos_av = [0.6586131746834771, 0.0, 1.6103500240372423]            # _setup_camera's tabletop pos_av / quat_av
    quat_av = [0.6380177736282349, 0.3048497438430786, 0.30484986305236816, 0.6380177736282349]
    np.testing.assert_allclose(m.cam_pos[c], pos_av, atol=1e-7)
    np.testing.assert_allclose(m.cam_quat[c], quat_av, atol=1e-7)
    for view in VIEWS:
        t = _named("_view_{}_{}_{}_{}_{}_initstate_0".format(*view))
        w = _world(t, scene)
        pos, quat = np.asarray(w.perturbation.model["cam_pos"]), np.asarray(w.perturbation.model["cam_quat"])
        p_ref, q_ref = setup_camera(pos_av, quat_av, view[0], view[1], view[2] / 100, view[3], view[4])
        np.testing.assert_allclose(pos[c], p_ref, atol=1e-6)
        assert min(np.abs(quat[c] - q_ref).max(), np.abs(quat[c] + q_ref).max()) < 1e-6, view
        others = np.arange(m.ncam) != c
        np.testing.assert_array_equal(pos[others], np.float32(m.cam_pos[others]))
        np.testing.assert_array_equal(quat[others], np.float32(m.cam_quat[others]))
        assert w.provenance == {"source": "reference", "notes": []}


def test_robot_world_carries_the_variants_qpos(scene):
    t = _named("_initstate_141")
    w = _world(t, scene)
    p = w.perturbation
    np.testing.assert_array_equal(np.asarray(p.nullspace_target), np.float32(QPOS_141))
    np.testing.assert_array_equal(np.asarray(p.reset_qpos), np.float32(QPOS_141))
    assert not np.asarray(p.qpos_delta).any()                      # reference mode: the stored arm pose
    # the structure cells.cell gives one world of the init axis in reference mode
    ours = cells.cell("init", jax.random.PRNGKey(0), 5, scene, [3], [0], mode="reference")
    one = jax.tree.map(lambda x: x[0], ours)
    assert jax.tree.structure(one) == jax.tree.structure(p)
    assert jax.tree.map(np.shape, one) == jax.tree.map(np.shape, p)
    assert jax.tree.structure(init.axis("reference").identity(scene)) == jax.tree.structure(p)


def test_noise_kind_and_severity(scene):
    for n in (1, 10, 11, 23, 40, 50):
        w = _world(_named(f"_noise_{n}"), scene)
        img = w.perturbation.image
        assert (noise.CORRUPTIONS[int(img["kind"])], int(img["severity"])) == control_env_noise(n)
        assert img["seed"].dtype == np.uint32
        assert int(img["redraw"]) == 1                      # a new draw every frame, as ControlEnv.step
        assert w.provenance["source"] == "reference" and "one per frame" in w.provenance["notes"][0]
        assert jax.tree.structure(w.perturbation) == jax.tree.structure(noise.identity())
    a, b = _world(_named("_noise_23"), scene), _world(_named("_noise_23"), scene, seed=1)
    assert int(a.perturbation.image["seed"]) == int(_world(_named("_noise_23"), scene).perturbation.image["seed"])
    assert int(a.perturbation.image["seed"]) != int(b.perturbation.image["seed"])


def _delta_xy(scene, delta) -> dict[str, np.ndarray]:
    tb = tables(scene)
    return {n[:-5]: np.asarray(delta)[a:a + 2] for n, a in zip(tb.obj_names, tb.obj_qadr)}


def test_layout_shift_moves_exactly_the_shifted_regions_objects(scene):
    tb = tables(scene)
    w = _world(_named("_level2_sample1", base=0), scene)
    delta = np.asarray(w.perturbation.qpos_delta)
    moved = {"akita_black_bowl_1": SHIFT0["main_table_bowl_region"], "cookies_1": SHIFT0["main_table_box_region"]}
    for inst, d in _delta_xy(scene, delta).items():
        np.testing.assert_allclose(d, moved.get(inst, (0.0, 0.0)), atol=1e-7, err_msg=inst)
    expect = np.zeros_like(delta)
    for inst, dxy in moved.items():
        a = tb.obj_qadr[tb.obj_names.index(inst + "_main")]
        expect[a:a + 2] = dxy
    np.testing.assert_array_equal(delta, np.float32(expect))          # nothing else: z, quaternions, arm, distractors
    assert [tb.obj_names[i] for i in np.flatnonzero(w.perturbation.layout["shifted"])] == [
        "akita_black_bowl_1_main", "cookies_1_main"]
    assert not np.asarray(w.perturbation.layout["placed"]).any()
    assert w.provenance["source"] == "reference" and "fixtures_not_moved" not in w.provenance


def test_layout_shift_carries_stacks_and_flags_fixtures(scene):
    tb = tables(scene)
    root = {n[:-5]: r for n, r in zip(tb.obj_names, tb.root[3])}
    idx = {n[:-5]: i for i, n in enumerate(tb.obj_names)}
    assert root["akita_black_bowl_1"] == idx["cookies_1"] and root["akita_black_bowl_2"] == -1   # precondition
    w = _world(_named("_level2_sample1", base=3), scene)
    d = _delta_xy(scene, w.perturbation.qpos_delta)
    box = SHIFT3["main_table_box_region"]
    np.testing.assert_allclose(d["cookies_1"], box, atol=1e-7)
    np.testing.assert_allclose(d["akita_black_bowl_1"], box, atol=1e-7)       # rests on the box: moves with it
    for inst in ("akita_black_bowl_2", "plate_1", "glazed_rim_porcelain_ramekin_1"):
        assert not d[inst].any(), inst
    assert np.count_nonzero(np.asarray(w.perturbation.qpos_delta)) == 4
    prov = w.provenance
    assert prov["source"] == "partial" and prov["fixtures_not_moved"] == ["wooden_cabinet_1"]
    assert any("akita_black_bowl_2" in n for n in prov["notes"])


def _stored(base: int, moves: dict) -> tuple[float, ...]:
    """A stored start state in the base task's own scene layout (as the reference's files hold it): its init
    state 0 with the arm at the nominal pose and the named objects' xy moved."""
    state = np.load(paths.task_dir(SPATIAL) / f"{base:02d}_init.npy")[0].copy()
    own = scene_info_from_cache(SPATIAL, (base,))
    state[1:8] = own.nominal_arm_qpos
    tb = tables(own)
    for inst, dxy in moves.items():
        a = tb.obj_qadr[tb.obj_names.index(inst + "_main")]
        state[1 + a:3 + a] += dxy
    return tuple(state)


def test_layout_shift_starts_from_the_stored_state_where_it_can(scene):
    moved = {"akita_black_bowl_1": (0.011, -0.02), "cookies_1": (-0.013, 0.004)}
    start = _stored(0, moved)
    task = dataclasses.replace(_named("_level2_sample1", base=0),
                               layout=dataclasses.replace(_shift(SHIFT0), start=start))
    w = _world(task, scene)
    m = scene.mj_model
    begin = init_states(SPATIAL, 0, m)[0, 1:1 + m.nq] + np.asarray(w.perturbation.qpos_delta, np.float64)
    expect = states_in_model(np.asarray(start)[None], SPATIAL, 0, m)[0, 1:1 + m.nq]     # distractors parked
    np.testing.assert_allclose(begin, expect, atol=2e-6)
    np.testing.assert_allclose(begin[:7], scene.nominal_arm_qpos, atol=2e-6)         # the arm: the stored pose
    assert w.provenance["start_state"] == "reference" and w.provenance["source"] == "reference"
    assert [tables(scene).obj_names[i] for i in np.flatnonzero(w.perturbation.layout["shifted"])] == [
        "akita_black_bowl_1_main", "cookies_1_main"]
    # moved fixtures (base 3: the cabinet's region) or a state of another model: our shifted state 0, and why
    for t, why in ((dataclasses.replace(_named("_level2_sample1", base=3),
                                        layout=dataclasses.replace(_shift(SHIFT3), start=_stored(3, {}))), "fixtures"),
                   (dataclasses.replace(task, layout=dataclasses.replace(task.layout, start=start[:-1])), "numbers")):
        w = _world(t, scene)
        assert w.provenance["start_state"] == "ours" and why in w.provenance["notes"][0]
        assert not np.asarray(w.perturbation.qpos_delta)[:7].any()                    # the arm stays state 0's


def test_layout_add_places_distractors_at_the_named_points(scene):
    tb = tables(scene)
    w = _world(_named("_add_13"), scene)
    delta = np.asarray(w.perturbation.qpos_delta, np.float64)
    placed = np.asarray(w.perturbation.layout["placed"])
    assert placed.tolist() == [True, True, True, False, False]
    for k, a in enumerate(tb.d_qadr):
        q = tb.d_parked[k] + delta[a:a + 7]
        if k >= len(ADDED):
            assert not delta[a:a + 7].any()                           # the others stay parked
            continue
        centre = q[:2] + scene_distractors.quat_rotate(q[3:], tb.d_center[k].astype(np.float64))[:2]
        np.testing.assert_allclose(centre, (ADDED[k].x, ADDED[k].y), atol=1e-5)   # footprint centre on the point
        np.testing.assert_array_equal(q[3:], tb.d_parked[k][3:])      # upright as parked
        surface = q[2] - tb.d_rest[k] - scene_distractors.DROP_CLEARANCE
        assert abs(surface - 0.90) < 0.01                            # the table top (table_offset z 0.90)
    objects = np.concatenate([delta[a:a + 7] for a in tb.obj_qadr])
    assert not objects.any() and not delta[:9].any()
    prov = w.provenance
    assert prov["source"] == "ours"
    assert prov["notes"][0].startswith("ours: distractor objects instead of the reference's new meshes")
    assert [c for _, c in prov["distractors"]] == [a.category for a in ADDED]
    assert P.workspace_xy("libero_study_tabletop_manipulation") == (-0.2, 0.0)
    assert P.workspace_xy("libero_tabletop_manipulation") == (0.0, 0.0)


def test_layout_add_needs_the_distractor_scene():
    plain = scene_info_from_cache(SPATIAL, tuple(range(10)))
    with pytest.raises(ValueError, match="distractors=5"):
        P.world_perturbation(_named("_add_13"), plain, TABLE)


def test_provenance_marks_light_background_and_add_as_ours(scene):
    src = {t.name: _world(t, scene).provenance["source"] for t in TASKS if t.suite == SPATIAL}
    for t in TASKS:
        if t.suite != SPATIAL:
            continue
        ours = t.axis in ("light", "background") or (t.layout is not None and t.layout.kind == "add")
        assert (src[t.name] == "ours") == ours, t.name
    light = _world(_named("_light_3"), scene)
    assert any(f"level {P.UNLABELED_LEVEL}" in n for n in light.provenance["notes"])       # unlabeled
    assert set(light.perturbation.model) >= {"light_diffuse", "light_dir"}
    again = _world(_named("_light_3"), scene)                          # deterministic in the task
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(np.array_equal(a, b)), light.perturbation, again.perturbation))
    bg = _world(_named("_table_4"), scene)
    assert "geom_matid" in bg.perturbation.model and "level 4" in bg.provenance["notes"][0]


def test_instructions(scene):
    cam = _named("_view_0_0_100_4_352_initstate_0")
    assert P.instruction(cam) == " ".join(cam.name.split("_")) and P.instruction(cam).endswith("view 0 0 100 4 352 "
                                                                                                  "initstate 0")
    assert P.instruction(cam, "clean") == " ".join(cam.base_name.split("_"))
    lang = _named("_language_2_view_0_0_100_0_0_initstate_0")
    w = _world(lang, scene)
    assert w.instruction == "kindly lift the dark bowl" and w.perturbation.parts() == {}
    assert _world(lang, scene, instructions="clean").instruction == P.instruction(lang, "clean")
    kitchen = _named("_view_300_0_100_0_0_initstate_0", "libero_10")
    assert P.instruction(kitchen) == "turn on the stove and put the moka pot on it view 300 0 100 0 0 initstate 0"
    with pytest.raises(ValueError):
        P.instruction(cam, "ours")


# -- plan and batches ---------------------------------------------------------------------------------

def test_plan_groups_by_scene_and_axis():
    batches = P.plan(TABLE)
    assert sum(len(b) for b in batches) == len(TASKS)
    assert [(b.suite, b.axis, b.bases) for b in batches] == [
        (SPATIAL, "camera", (0, 3, 0, 3, 0, 3)), (SPATIAL, "robot", (3,)), (SPATIAL, "language", (0,)),
        (SPATIAL, "light", (0,)), (SPATIAL, "background", (3,)), (SPATIAL, "noise", (0,) * 6),
        (SPATIAL, "layout", (0, 3, 0)),
        ("libero_10", "camera", (0, 1)),                    # LIVING_ROOM_SCENE2: tasks 0 and 1 share a scene
        ("libero_10", "camera", (2,)), ("libero_10", "noise", (2,))]
    for b in batches:
        scenes = P.suite_scenes(b.suite)
        assert {scenes[t.base] for t in b.tasks} == {b.scene} and {t.axis for t in b.tasks} == {b.axis}
        assert b.task_ids == tuple(i for i, s in scenes.items() if s == b.scene)
        assert b.init_index.tolist() == [0] * len(b) and [w[1:] for w in b.worlds] == [(t.base, 0) for t in b.tasks]
        np.testing.assert_array_equal(np.asarray(b.task_ids)[b.positions], b.bases)
    assert batches[0].task_ids == tuple(range(10)) and batches[7].task_ids == (0, 1) and batches[8].task_ids == (2,)
    robot, layout, noise_batch = batches[1], batches[6], batches[5]
    assert robot.modes == {"init": "reference"} and robot.our_axis == "init"
    assert layout.modes == {"layout": "either"} and layout.requirements()["edits"] == {"distractors": 5}
    assert noise_batch.requirements()["image_transform"] is noise.apply
    assert batches[0].requirements() == {"edits": {}, "render": {}, "image_transform": None}
    shift_only = ReferenceTable(tasks=(_named("_level2_sample1", base=0),), bases=TABLE.bases, robots={}, source={})
    assert P.plan(shift_only)[0].modes == {"layout": "shift"}
    picked = P.plan(TABLE, suites=[SPATIAL], axes=["init", "noise"])
    assert [b.axis for b in picked] == ["robot", "noise"]
    with pytest.raises(ValueError, match="unknown axis"):
        P.plan(TABLE, axes=["weather"])
    with pytest.raises(ValueError, match="no tasks of"):
        P.plan(TABLE, suites=["libero_goal"])


def test_batch_worlds_stack_for_the_env(scene):
    (layout,) = [b for b in P.plan(TABLE, suites=[SPATIAL], axes=["layout"])]
    ws = P.worlds(layout, scene, TABLE)
    stacked = P.stack(ws)
    assert stacked.qpos_delta.shape == (3, scene.mj_model.nq)
    assert cells.combine([stacked]).qpos_delta.shape == (3, scene.mj_model.nq)
    assert [d["layout"] for d in cells.describe(stacked)] == [{"shifted": 2, "distractors": 0},
                                                              {"shifted": 2, "distractors": 0},
                                                              {"shifted": 0, "distractors": 3}]
    (cams,) = P.plan(TABLE, suites=[SPATIAL], axes=["camera"])
    assert P.stack(P.worlds(cams, scene, TABLE)).model["cam_pos"].shape == (6, scene.mj_model.ncam, 3)
    with pytest.raises(ValueError, match="different axes"):
        P.stack([ws[0], P.world_perturbation(_named("_noise_1"), scene, TABLE)])
    other = scene_info_from_cache(SPATIAL, (0, 3), EDITS)
    with pytest.raises(ValueError, match="the batch needs"):
        P.worlds(layout, other, TABLE)
