"""The LIBERO-Plus task table: importer on a small constructed checkout in the reference's file formats,
the parameters it decodes checked against the reference's own formulas (written here from their
definitions in sylvestf/LIBERO-plus), the loader, the CLI and the task-count-weighted Total."""
from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from perturbations.reference import (IMPORT_COMMAND, TableMissing, build, import_checkout, load_table, names,
                                     weighted_mean, weighted_total)
from perturbations.reference import bddl as bddl_lib, init_files

REPO = Path(__file__).resolve().parents[2]
SPATIAL = names.LIBERO_TASKS["libero_spatial"][0]
KITCHEN = names.LIBERO_TASKS["libero_10"][2]       # KITCHEN_SCENE3_...: MountedPanda
LIVING = names.LIBERO_TASKS["libero_10"][0]        # LIVING_ROOM_SCENE2_...: OnTheGroundPanda


# -- the constructed checkout ----------------------------------------------------------------------

def _bddl(problem: str, language: str, regions: dict, fixtures: dict, objects: dict, init: list) -> str:
    """A problem file in the reference's layout. regions: {name: (target, rect | None, yaw | None)}."""
    out = [f"(define (problem {problem})", "  (:domain robosuite)", f"  (:language {language})", "    (:regions"]
    for name, (target, rect, yaw) in regions.items():
        out += [f"      ({name}", f"          (:target {target})"]
        if rect is not None:
            out += ["          (:ranges (", "              ({} {} {} {})".format(*rect), "            )", "          )"]
        if yaw is not None:
            out += ["          (:yaw_rotation (", "              ({} {})".format(*yaw), "            )", "          )"]
        out.append("      )")
    out += ["    )", "", "  (:fixtures"] + [f"    {k} - {v}" for k, v in fixtures.items()] + ["  )", ""]
    out += ["  (:objects"] + [f"    {k} - {v}" for k, v in objects.items()] + ["  )", ""]
    out += ["  ; placements", "  (:init"] + [f"    ({' '.join(p)})" for p in init] + ["  )", ""]
    out += ["  (:goal", "    (And (On bowl_1 plate_1))", "  )", "", ")"]
    return "\n".join(out)


BASE_REGIONS = {"plate_region": ("main_table", (0.04, 0.18, 0.08, 0.22), None),
                "bowl_region": ("main_table", (-0.06, 0.10, -0.02, 0.14), None),
                "cabinet_region": ("main_table", (0.00, -0.30, 0.02, -0.28), (3.141592653589793, 3.141592653589793)),
                "top_region": ("cabinet_1", None, None)}
FIXTURES = {"main_table": "table", "cabinet_1": "wooden_cabinet"}
OBJECTS = {"bowl_1": "akita_black_bowl", "plate_1": "plate"}
INIT = [("On", "bowl_1", "main_table_bowl_region"), ("On", "plate_1", "main_table_plate_region"),
        ("On", "cabinet_1", "main_table_cabinet_region")]
SHIFTED = {"plate_region": (0.05, 0.17, 0.09, 0.21), "bowl_region": (-0.075, 0.115, -0.035, 0.155),
           "cabinet_region": (0.01, -0.32, 0.03, -0.30)}
ADDED = {"box_of_tea_1": ("box_of_tea", (0.2499995, -0.1500005, 0.2500005, -0.1499995)),
         "bottle_of_oil_1": ("bottle_of_oil", (-0.3000005, 0.3999995, -0.2999995, 0.4000005))}
REWRITE = "Kindly  Lift the DARK bowl\n  and set it upon the plate"

QPOS_141 = [0.06802353, -0.12420725, 0.01, -2.4, -0.02, 2.2, 0.79]
QPOS_7 = [0.01, -0.15, 0.02, -2.45, 0.0, 2.23, 0.80]
ROBOT_SOURCE = """import numpy as np


class {p}(object):
    @property
    def init_qpos(self):
        return np.array([0, -1.61037389e-01, 0.00, -2.44459747e00, 0.00, 2.22675220e00, np.pi / 4])


class {p}{k}({p}):
    \"\"\"variant {k}\"\"\"

    @property
    def init_qpos(self):
        return np.array([{q}])
"""

ENTRIES = {
    "libero_spatial": [
        (SPATIAL + "_view_15_15_100_0_0_initstate_0", "Camera Viewpoints", 3),
        (SPATIAL + "_view_0_0_100_4_352_initstate_0", "Camera Viewpoints", 2),
        (SPATIAL + "_view_0_0_140_0_0_initstate_0", "Camera Viewpoints", 4),
        (SPATIAL + "_view_0_0_100_0_0_initstate_141", "Robot Initial States", 5),
        (SPATIAL + "_view_0_0_100_0_0_initstate_0_noise_23", "Sensor Noise", 2),
        (SPATIAL + "_language_2_view_0_0_100_0_0_initstate_0", "Language Instructions", 1),
        (SPATIAL + "_light_3", "Light Conditions", None),
        (SPATIAL + "_table_4", "Background Textures", 1),
        (SPATIAL + "_tb_5", "Background Textures", 2),
        (SPATIAL + "_level2_sample1", "Objects Layout", 3),
        (SPATIAL + "_add_8", "Objects Layout", 4),
    ],
    "libero_10": [
        (KITCHEN + "_view_300_0_100_0_0_initstate_0", "Camera Viewpoints", 5),
        (LIVING + "_view_0_0_100_0_0_initstate_7", "Robot Initial States", 1),
    ],
}


START = np.concatenate([[0.0], np.linspace(-1.0, 1.0, 91) + 1e-9])   # a stored state [time, qpos, qvel]


def _write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def make_checkout(root: Path, entries: dict = ENTRIES, task_map: dict | None = None) -> Path:
    pkg = root / "libero" / "libero"
    classification = {s: [{"id": i + 1, "name": n, "category": c, "difficulty_level": lv}
                          for i, (n, c, lv) in enumerate(rows)] for s, rows in entries.items()}
    _write(pkg / "benchmark" / "task_classification.json", json.dumps(classification, indent=2))
    task_map = task_map or {s: [n for n, _, _ in rows] for s, rows in entries.items()}
    _write(pkg / "benchmark" / "libero_suite_task_map.py", f"libero_task_map = {task_map!r}\n")
    sp = pkg / "bddl_files" / "libero_spatial"
    base = dict(regions=BASE_REGIONS, fixtures=FIXTURES, objects=OBJECTS, init=INIT)
    _write(sp / f"{SPATIAL}.bddl", _bddl("LIBERO_Tabletop_Manipulation", "Pick the bowl", **base))
    _write(sp / f"{SPATIAL}_language_2.bddl", _bddl("LIBERO_Tabletop_Manipulation", REWRITE, **base))
    _write(sp / f"{SPATIAL}_light_3.bddl", _bddl("Libero_Tabletop_Manipulation_light_X3", "Pick the bowl", **base))
    _write(sp / f"{SPATIAL}_table_4.bddl", _bddl("Libero_Tabletop_Manipulation_table_T4", "Pick the bowl", **base))
    _write(sp / f"{SPATIAL}_tb_5.bddl", _bddl("Libero_Tabletop_Manipulation_tb_W5", "Pick the bowl", **base))
    shifted = {k: (t, SHIFTED.get(k, r), y if y is not None else ((0.0, 0.0) if r else None))
               for k, (t, r, y) in BASE_REGIONS.items()}
    _write(sp / f"{SPATIAL}_level2_sample1.bddl", _bddl("LIBERO_Tabletop_Manipulation", "pick the bowl",
                                                        shifted, FIXTURES, OBJECTS, INIT))
    add_regions = dict(BASE_REGIONS)
    add_regions.update({f"add_object_region_{i}": ("main_table", rect, (0.0, 0.0))
                        for i, (_, (_, rect)) in enumerate(ADDED.items())})
    add_objects = {**OBJECTS, **{k: cat for k, (cat, _) in ADDED.items()}}
    add_init = INIT + [("On", k, f"main_table_add_object_region_{i}") for i, k in enumerate(ADDED)]
    _write(sp / f"{SPATIAL}_add_8.bddl", _bddl("LIBERO_Tabletop_Manipulation", "pick the bowl", add_regions,
                                               FIXTURES, add_objects, add_init))
    newobj = pkg / "init_files" / "libero_newobj" / "libero_spatial"
    init_files.write_state(newobj / f"{SPATIAL}_level2_sample1.pruned_init", START)
    init_files.write_state(newobj / f"{SPATIAL}_add_8.pruned_init", np.arange(200.0))   # holds new objects: not kept
    ten = pkg / "bddl_files" / "libero_10"
    _write(ten / f"{KITCHEN}.bddl", _bddl("LIBERO_Kitchen_Tabletop_Manipulation", "Turn it on", **base))
    _write(ten / f"{LIVING}.bddl", _bddl("LIBERO_Living_Room_Tabletop_Manipulation", "Put both", **base))
    robots = pkg / "envs" / "robots"
    _write(robots / "mounted_panda.py", ROBOT_SOURCE.format(p="MountedPanda", k=141, q=", ".join(map(str, QPOS_141))))
    _write(robots / "on_the_ground_panda.py", ROBOT_SOURCE.format(p="OnTheGroundPanda", k=7,
                                                                  q=", ".join(map(str, QPOS_7))))
    return root


@pytest.fixture(scope="module")
def checkout(tmp_path_factory):
    return make_checkout(tmp_path_factory.mktemp("LIBERO-plus"))


@pytest.fixture(scope="module")
def table(checkout, tmp_path_factory):
    return load_table(import_checkout(checkout, tmp_path_factory.mktemp("table")))


def _by_suffix(table, suffix):
    (task,) = [t for t in table if t.name.endswith(suffix)]
    return task


# -- the reference's formulas, from their definitions -----------------------------------------------

def ref_view(name: str):
    """env_wrapper.py ControlEnv.__init__: the name split at _view_ and _initstate_, H_V_S_R_E split at
    "_", scale_factor = float(int(S) / 100); _setup_camera then takes int() of the angles."""
    _, angle_view_initstate = name.split("_view_")
    angle_view, _ = angle_view_initstate.split("_initstate_")
    h, v, s, r, e = angle_view.split("_")
    return int(h), int(v), float(int(s) / 100), int(r), int(e)


def ref_noise(n: int):
    """env_wrapper.py ControlEnv.step: the if-chain on self.noise."""
    if n <= 10:
        return "motion_blur", n
    if n <= 20:
        return "gaussian_blur", n - 10
    if n <= 30:
        return "zoom_blur", n - 20
    if n <= 40:
        return "fog", n - 30
    return "glass_blur", n - 40


def ref_language_from_filename(x: str) -> str:
    """benchmark/__init__.py grab_language_from_filename, non-language branch (x ends in .bddl)."""
    if x[0].isupper():
        language = " ".join(x[x.find("SCENE") + (8 if "SCENE10" in x else 7):].split("_"))
    else:
        language = " ".join(x.split("_"))
    return language[:language.find(".bddl")]


def ref_camera_pose(pos, quat, h, v, s, r, e):
    """problems/libero_tabletop_manipulation.py _setup_camera with its rotate_around_y / rotate_around_z /
    scale_distance_from_pivot (pivot (0, 0, 0.8)), every intermediate rounded to 4 decimals."""
    pivot = np.array([0.0, 0.0, 0.8])
    rnd = lambda x: [round(float(c), 4) for c in x]  # noqa: E731
    as_rot = lambda q: Rotation.from_quat([q[1], q[2], q[3], q[0]])  # noqa: E731
    as_wxyz = lambda rot: [rot.as_quat()[3], *rot.as_quat()[:3]]  # noqa: E731

    def around_y(q, p, deg):
        rot = Rotation.from_rotvec(np.radians(-deg) * np.array([0, 1, 0]))
        return as_wxyz(rot * as_rot(q)), (None if p is None else rot.apply(np.array(p) - pivot) + pivot)

    def around_z(q, p, deg):
        rot = Rotation.from_euler("z", deg, degrees=True)
        return as_wxyz(rot * as_rot(q)), (None if p is None else rot.apply(p))

    if int(v) != 0:
        q, p = around_y(quat, pos, int(v))
        q, p = around_z(rnd(q), rnd(p), int(h))
    else:
        q, p = around_z(quat, pos, int(h))
    q, p = rnd(q), rnd(p)
    if float(s) != 1.0:
        p = rnd(pivot + (np.array(p) - pivot) * float(s))
    if int(r) != 0:
        q = rnd(around_z(q, None, int(r))[0])
    if int(e) != 0:
        q = rnd(around_y(q, None, int(e))[0])
    return np.array(p), np.array(q)


# -- the table ---------------------------------------------------------------------------------------

def test_rows_axes_levels_and_bases(table):
    assert len(table) == 13 and table.suites == ("libero_spatial", "libero_10")
    for suite, rows in ENTRIES.items():
        got = table.select(suite=suite)
        assert [t.name for t in got] == [n for n, _, _ in rows]
        assert [t.index for t in got] == list(range(len(rows)))
        assert [t.level for t in got] == [lv for _, _, lv in rows]
        assert [t.axis for t in got] == [names.CATEGORIES[c] for _, c, _ in rows]
    assert {t.base for t in table.select(suite="libero_spatial")} == {0}
    assert [t.base for t in table.select(suite="libero_10")] == [2, 0]
    b = table.bases["libero_spatial"][0]
    assert b.problem == "libero_tabletop_manipulation" and b.family == "mounted"
    assert b.placements == {"bowl_1": "main_table_bowl_region", "plate_1": "main_table_plate_region",
                            "cabinet_1": "main_table_cabinet_region"}
    assert b.regions["main_table_plate_region"] == BASE_REGIONS["plate_region"][1]
    assert "cabinet_1_top_region" not in b.regions                    # no ranges: not a table region
    assert table.bases["libero_10"][0].family == "ground" and table.bases["libero_10"][1] is None


def test_camera_tuple_and_pose_match_the_reference(table):
    from perturbations import camera

    pos = [0.6586131746834771, 0.0, 1.6103500240372423]           # _setup_camera's tabletop pos_av / quat_av
    quat = [0.6380177736282349, 0.3048497438430786, 0.30484986305236816, 0.6380177736282349]
    cams = table.select(axis="camera")
    assert len(cams) == 4
    for t in cams:
        c = t.camera
        assert (c.h, c.v, c.s, c.r, c.e) == ref_view(t.name)
        p_ref, q_ref = ref_camera_pose(pos, quat, c.h, c.v, c.s, c.r, c.e)
        p, q = (np.asarray(x, np.float64) for x in camera.agentview_pose(pos, quat, *c.signed()))
        q_ref = q_ref / np.linalg.norm(q_ref)
        np.testing.assert_allclose(p, p_ref, atol=2e-4)
        assert min(np.abs(q - q_ref).max(), np.abs(q + q_ref).max()) < 2e-4
    assert _by_suffix(table, "_view_0_0_100_4_352_initstate_0").camera.signed() == (0.0, 0.0, 1.0, 4.0, -8.0)
    assert _by_suffix(table, "_view_0_0_140_0_0_initstate_0").camera.s == 1.4
    for t in table.select(axis="robot") + table.select(axis="noise") + table.select(axis="language"):
        assert t.camera is None and ref_view(t.name) == (0, 0, 1.0, 0, 0)


def test_robot_variant_qpos_from_the_robots_files(table):
    mounted = _by_suffix(table, "_initstate_141")
    assert mounted.robot == 141 and mounted.robot_qpos == tuple(QPOS_141)
    ground = _by_suffix(table, "_initstate_7")                        # living room: OnTheGroundPanda7
    assert ground.robot == 7 and ground.robot_qpos == tuple(QPOS_7)
    assert table.robots == {"mounted": {141: tuple(QPOS_141)}, "ground": {7: tuple(QPOS_7)}}
    for t in table:
        if t.axis != "robot":
            assert t.robot == 0 and t.robot_qpos is None


def test_noise_code_decoding():
    for n in range(1, 51):
        assert (names.noise_kind(n), names.noise_severity(n)) == ref_noise(n)
    for bad in (0, 51):
        with pytest.raises(ValueError):
            names.noise_kind(bad)


def test_noise_task_and_our_corruption_names(table):
    from perturbations import noise

    t = _by_suffix(table, "_noise_23")
    assert (t.noise, t.noise_kind, t.noise_severity) == (23, "zoom_blur", 3)
    assert names.NOISE_KINDS == noise.CORRUPTIONS[1:]       # our kind index = the reference's (N - 1) // 10 + 1


def test_layout_shift_offsets_from_the_bddl(table):
    t = _by_suffix(table, "_level2_sample1")
    lay = t.layout
    assert (lay.kind, lay.variant, lay.sample, lay.moved) == ("shift", 2, 1, False)
    centre = lambda r: ((r[0] + r[2]) / 2, (r[1] + r[3]) / 2)  # noqa: E731  (the region's TargetZone centroid)
    offsets = lay.offset_map()
    for name, rect in SHIFTED.items():
        (x, y), (bx, by) = centre(rect), centre(BASE_REGIONS[name][1])
        np.testing.assert_allclose(offsets[f"main_table_{name}"], (x - bx, y - by), atol=1e-6)
        assert lay.region_map()[f"main_table_{name}"] == rect
    assert {k: (lo, hi) for k, lo, hi in lay.yaw} == {"main_table_cabinet_region": BASE_REGIONS["cabinet_region"][2]}
    assert lay.added == ()


def test_layout_shift_tasks_carry_the_stored_start_state(table, tmp_path):
    shift, add = _by_suffix(table, "_level2_sample1"), _by_suffix(table, "_add_8")
    assert shift.layout.start == tuple(round(float(x), 7) for x in START) and add.layout.start is None
    # the reference's file format (torch's zip archive around a pickled array) and a plain pickle both read
    path = init_files.write_state(tmp_path / "x.pruned_init", START[None])
    np.testing.assert_array_equal(init_files.read_state(path), START)
    (tmp_path / "plain.pruned_init").write_bytes(pickle.dumps(START))
    np.testing.assert_array_equal(init_files.read_state(tmp_path / "plain.pruned_init"), START)
    (tmp_path / "evil.pruned_init").write_bytes(pickle.dumps(Path("x")))       # only numpy may be rebuilt
    with pytest.raises(pickle.UnpicklingError, match="numpy arrays only"):
        init_files.read_state(tmp_path / "evil.pruned_init")


def test_layout_added_objects_at_their_table_points(table):
    lay = _by_suffix(table, "_add_8").layout
    assert (lay.kind, lay.variant) == ("add", 8)
    got = {a.instance: (a.category, a.region, a.x, a.y) for a in lay.added}
    assert got == {"box_of_tea_1": ("box_of_tea", "main_table_add_object_region_0", 0.25, -0.15),
                   "bottle_of_oil_1": ("bottle_of_oil", "main_table_add_object_region_1", -0.3, 0.4)}
    assert all(abs(dx) < 1e-9 and abs(dy) < 1e-9 for _, dx, dy in lay.offsets)   # the base regions stay


def test_instructions(table):
    lang = _by_suffix(table, "_language_2_view_0_0_100_0_0_initstate_0")
    # bddl.parsing.scan_tokens lowercases the file; get_problem_info joins the :language tokens by spaces
    assert lang.language == 2 and lang.instruction == " ".join(REWRITE.lower().split())
    for t in table:
        if t.axis != "language":
            assert t.instruction == ref_language_from_filename(t.name + ".bddl")
    cam = _by_suffix(table, "_view_0_0_100_4_352_initstate_0")
    assert cam.instruction.endswith("on the plate view 0 0 100 4 352 initstate 0")
    kitchen = table.select(suite="libero_10")[0]
    assert kitchen.instruction == "turn on the stove and put the moka pot on it view 300 0 100 0 0 initstate 0"
    assert kitchen.clean_instruction == "turn on the stove and put the moka pot on it"


def test_light_and_background_scene_classes(table):
    light = _by_suffix(table, "_light_3")
    assert (light.light, light.scene, light.level) == (3, "libero_tabletop_manipulation_light_x3", None)
    assert _by_suffix(table, "_table_4").background == ("table", 4)
    tb = _by_suffix(table, "_tb_5")
    assert tb.background == ("tb", 5) and tb.scene == "libero_tabletop_manipulation_tb_w5"


def test_import_without_text(checkout, tmp_path):
    t = load_table(import_checkout(checkout, tmp_path / "t.json.xz", with_text=False))
    lang = t.select(axis="language")[0]
    assert lang.text is None and not t.has_text
    with pytest.raises(ValueError, match="re-import"):
        lang.instruction
    assert "t" not in build(checkout, with_text=False)["tasks"]["libero_spatial"][5]


def test_importer_rejects_inconsistent_checkouts(tmp_path):
    bad = {"libero_spatial": [(SPATIAL + "_view_0_0_100_0_0_initstate_0_noise_3", "Camera Viewpoints", 1)]}
    with pytest.raises(ValueError, match="perturbs"):
        build(make_checkout(tmp_path / "a", bad))
    order = {s: list(reversed([n for n, _, _ in rows])) for s, rows in ENTRIES.items()}
    with pytest.raises(ValueError, match="different tasks or orders"):
        build(make_checkout(tmp_path / "b", task_map=order))
    with pytest.raises(FileNotFoundError, match="not a LIBERO-Plus checkout"):
        build(tmp_path / "nothing")


def test_bddl_tokens_follow_scan_tokens():
    assert bddl_lib.tokens("(define (Problem X) ; note\n (:language A  b\tC))") == \
        ["define", ["problem", "x"], [":language", "a", "b", "c"]]
    p = bddl_lib.parse("(define (problem P) (:regions (r (:target t) (:yaw_rotation ((-pi/2 pi))))))")
    assert p.regions["t_r"].yaw == (-np.pi / 2, np.pi) and p.regions["t_r"].rects == ()


# -- loader and CLI ----------------------------------------------------------------------------------

def test_loader_without_a_table_says_how_to_import(tmp_path, monkeypatch):
    monkeypatch.setenv("EFFVLA_CACHE", str(tmp_path))
    with pytest.raises(TableMissing) as err:
        load_table()
    msg = str(err.value)
    assert "\n" not in msg and IMPORT_COMMAND in msg and str(tmp_path / "libero_plus" / "tasks.json") in msg


def test_cli_import(checkout, tmp_path):
    env = {**os.environ, "EFFVLA_CACHE": str(tmp_path / "cache")}
    def run(*args):
        return subprocess.run([sys.executable, "-m", "perturbations.reference", *args], cwd=REPO, env=env,
                              capture_output=True, text=True)

    out = run("import", str(checkout), "--out", str(tmp_path / "out"))
    assert out.returncode == 0, out.stderr
    assert len(load_table(tmp_path / "out")) == 13 and "13 tasks" in out.stdout
    out = run("import", str(checkout))                                  # into $EFFVLA_CACHE/libero_plus/
    assert out.returncode == 0, out.stderr
    assert len(load_table(tmp_path / "cache" / "libero_plus" / "tasks.json")) == 13
    out = run("import", str(tmp_path / "nothing"))
    assert out.returncode == 1 and out.stderr.startswith("error:") and len(out.stderr.strip().splitlines()) == 1


# -- scoring -----------------------------------------------------------------------------------------

def test_weighted_total_on_constructed_results(table):
    mk = lambda suite, axis, level: SimpleNamespace(suite=suite, axis=axis, level=level)  # noqa: E731
    results = ([(mk("libero_spatial", "camera", 1), True)] * 3 + [(mk("libero_spatial", "camera", 1), False)]
               + [(mk("libero_spatial", "noise", 2), False)] * 2
               + [(mk("libero_goal", "camera", 5), True)] + [(mk("libero_goal", "light", None), False)] * 3)
    s = weighted_total(results)
    assert (s.total.successes, s.total.tasks) == (4, 10) and s.total.rate == 0.4
    assert s.by_suite["libero_spatial"].rate == 0.5 and s.by_suite["libero_goal"].rate == 0.25
    assert (s.by_axis["camera"].successes, s.by_axis["camera"].tasks) == (4, 5)
    assert s.by_level[("light", None)].tasks == 3 and s.by_level[("camera", 5)].rate == 1.0
    assert s.by_suite_axis[("libero_spatial", "noise")].rate == 0.0
    # the Total is the count-weighted mean of any grouping, not the plain mean of the groups
    by_suite = {k: r.rate for k, r in s.by_suite.items()}
    assert weighted_mean(by_suite, {k: r.tasks for k, r in s.by_suite.items()}) == pytest.approx(0.4)
    assert np.mean(list(by_suite.values())) != pytest.approx(0.4)
    by_task = weighted_total({t: t.suite == "libero_10" for t in table})     # a {Task: success} mapping
    assert (by_task.total.successes, by_task.total.tasks) == (2, 13) and by_task.by_suite["libero_10"].rate == 1.0
    with pytest.raises(ValueError):
        weighted_total([])


def test_weighting_reproduces_the_published_total():
    """README leaderboard, OpenVLA-OFT: per-axis rates and Total 69.6; task counts per axis from the
    reference's task_classification.json (all four suites)."""
    counts = {"camera": 1599, "robot": 1550, "language": 1537, "light": 1142, "background": 1076, "noise": 1601,
              "layout": 1525}
    rates = {"camera": 56.4, "robot": 31.9, "language": 79.5, "light": 88.7, "background": 93.3, "noise": 75.8,
             "layout": 74.2}
    assert sum(counts.values()) == 10030
    assert round(weighted_mean(rates, counts), 1) == 69.6 and round(np.mean(list(rates.values())), 1) != 69.6


@pytest.mark.skipif(not os.environ.get("LIBERO_PLUS_CHECKOUT"), reason="set LIBERO_PLUS_CHECKOUT to a real clone")
def test_real_checkout(tmp_path):
    t = load_table(import_checkout(os.environ["LIBERO_PLUS_CHECKOUT"], tmp_path))
    assert {s: len(t.select(suite=s)) for s in t.suites} == {"libero_spatial": 2402, "libero_object": 2518,
                                                              "libero_goal": 2591, "libero_10": 2519}
    assert {a: n for (a,), n in t.counts("axis").items()} == {
        "camera": 1599, "robot": 1550, "language": 1537, "light": 1142, "background": 1076, "noise": 1601,
        "layout": 1525}
    shift = [task for task in t.select(axis="layout") if task.layout.kind == "shift"]
    assert len(shift) == 696 and all(task.layout.start is not None for task in shift)   # init_files/libero_newobj
    for task in t.select(axis="robot"):          # MountedPanda{K}: nominal + r u, r = 0.1 * ceil(K / 100)
        nominal = np.array([0, -0.161037389, 0, -2.44459747, 0, 2.2267522, np.pi / 4])
        r = np.linalg.norm(np.array(task.robot_qpos) - nominal)
        assert r == pytest.approx(0.1 * ((task.robot - 1) // 100 + 1), abs=1e-6)
