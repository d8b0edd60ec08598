"""`scene.DEFAULT_EDITS` against the unedited export (`scene.RAW`), on CPU MuJoCo with CpuOSCEnv.

The edits are for speed only, so each is checked for doing what it says and for leaving the physics
alone: decimated render meshes are visual-only and within the face budget, meshes no geom uses are
stubbed (same id), file textures within the
size budget, collision geometry / inertia / joints / actuators bit-identical, excluded contact pairs
only between fixture bodies, and the same scripted reach / rotate / grasp / lift from several init
states gives the same robot, end-effector, object and fixture-joint trajectories.
"""
from __future__ import annotations

import json

import mujoco
import numpy as np
import pytest

from mjx_tasks.assets import paths, scene
from mjx_tasks.assets.suites import SETTLE_ACTION, SETTLE_STEPS
from mjx_tasks.sim.cpu_reference import PROBE_PLAN, CpuOSCEnv, probe_action

# (suite, task, init states): the libero_spatial scene, the libero_goal scene, and a libero_10 scene
# with another cabinet and a wine rack.
CASES = [("libero_spatial", 0, (0, 25)), ("libero_goal", 6, (0, 25)), ("libero_10", 3, (0,))]

# Measured with the task's fixture poses (CPU MuJoCo 3.17; DEFAULT_EDITS = 2000 faces, 256 px, fixture filter):
# every compared quantity was bit-identical, raw vs edited, at every step of the probe (max deviation
# 0.0 for robot qpos, eef position, free-object positions and drawer / knob joints, from init states
# 0, 1, 2, 25 of libero_spatial 0 and libero_goal 6 and 0 of libero_10 3). The edits touch no collision
# geometry, and with the fixtures placed no fixture pair is in contact, so the excluded pairs never
# generated a contact. 1 um leaves room for round-off (a reordered contact list) and nothing more.
TOL_TRAJECTORY = 1e-6
# Vertex clustering pulls a mesh's extreme vertices inward by up to half a grid cell: measured bounding
# box shifts were at most 2.7% of the mesh's extent (the 42k-face bowl: 3.1 mm of 11 cm), in all 3 scenes.
TOL_BBOX_FRACTION = 0.06
# Area-filtered downscaling keeps a texture's mean colour: measured within 0.008 / 255 per channel (a
# swapped BGR/RGB order would move the wood textures' means by tens).
TOL_TEXTURE_MEAN = 1.0


def _ids(case) -> str:
    return f"{case[0]}-{case[1]}"


@pytest.fixture(scope="module", params=CASES, ids=[_ids(c) for c in CASES])
def scenes(request):
    suite, task, inits = request.param
    task_path = paths.task_dir(suite) / f"{task:02d}.json"
    if not task_path.exists():
        pytest.skip(f"{task_path} not exported")
    spec = json.loads(task_path.read_text())
    sid = spec["scene"]
    xml = (paths.scene_dir() / sid / "scene.xml").read_text()
    raw = scene.build_model(xml, scene.RAW)          # a few seconds: no bundle (it would be ~250 MB)
    edited = scene.load_model(sid, scene.DEFAULT_EDITS)  # the cached bundle, built on first use (~1 min)
    init = np.load(paths.task_dir(suite) / f"{task:02d}_init.npy")
    return {"suite": suite, "task": task, "spec": spec, "xml": xml, "raw": raw, "edited": edited,
            "robot": scene.robot_spec(sid), "init": init[list(inits)]}


# -- the edits did what they say ---------------------------------------------------------------------

def _collision_geoms(m: mujoco.MjModel) -> np.ndarray:
    return np.flatnonzero((m.geom_contype != 0) | (m.geom_conaffinity != 0))


def _mesh_users(m: mujoco.MjModel, geoms: np.ndarray) -> set[int]:
    return {int(m.geom_dataid[g]) for g in geoms if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH}


def _mesh_box(m: mujoco.MjModel, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Bounding box of mesh k in its asset frame (compiled vertices are in the mesh's inertial frame)."""
    v = m.mesh_vert[m.mesh_vertadr[k]:m.mesh_vertadr[k] + m.mesh_vertnum[k]].astype(np.float64)
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, m.mesh_quat[k])
    v = v @ rot.reshape(3, 3).T + m.mesh_pos[k]
    return v.min(0), v.max(0)


def _mesh_arrays(m: mujoco.MjModel, k: int) -> tuple[np.ndarray, np.ndarray]:
    va, fa = m.mesh_vertadr[k], m.mesh_faceadr[k]
    return m.mesh_vert[va:va + m.mesh_vertnum[k]], m.mesh_face[fa:fa + m.mesh_facenum[k]]


def test_render_meshes_decimated_collision_meshes_untouched(scenes):
    raw, ed = scenes["raw"], scenes["edited"]
    budget = scene.DEFAULT_EDITS.render_faces
    if budget is None:
        pytest.skip("DEFAULT_EDITS does not decimate")
    assert ed.nmesh == raw.nmesh
    all_geoms = np.arange(raw.ngeom)
    collision = _mesh_users(raw, _collision_geoms(raw))
    visual_only = _mesh_users(raw, all_geoms) - collision
    decimated = 0
    unused = scene.unused_meshes(raw)
    assert unused == scene.unused_meshes(ed)          # the same ids, still used by no geom
    for k in range(raw.nmesh):
        name = mujoco.mj_id2name(raw, mujoco.mjtObj.mjOBJ_MESH, k)
        if k in unused:  # stubbed: a tetrahedron under the same name and id
            assert scene.DEFAULT_EDITS.stub_unused_meshes and (ed.mesh_vertnum[k], ed.mesh_facenum[k]) == (4, 4), name
            assert mujoco.mj_id2name(ed, mujoco.mjtObj.mjOBJ_MESH, k) == name
            continue
        if k in visual_only and raw.mesh_facenum[k] > budget:
            assert 0 < ed.mesh_facenum[k] <= budget, f"{name}: {raw.mesh_facenum[k]} -> {ed.mesh_facenum[k]} faces"
            (a0, a1), (b0, b1) = _mesh_box(raw, k), _mesh_box(ed, k)
            shift = np.abs(np.concatenate([a0 - b0, a1 - b1])).max()
            assert shift <= TOL_BBOX_FRACTION * (a1 - a0).max(), f"{name}: bounding box moved {shift:.4f} m"
            assert (ed.mesh_texcoordnum[k] > 0) == (raw.mesh_texcoordnum[k] > 0), f"{name}: texture coords lost"
            decimated += 1
        else:  # collision meshes, and render meshes within budget, are the raw ones
            for x, y in zip(_mesh_arrays(raw, k), _mesh_arrays(ed, k)):
                np.testing.assert_array_equal(x, y, err_msg=name)
    assert decimated > 0, "no mesh above the face budget: the check is vacuous"


def test_file_textures_downscaled(scenes):
    raw, ed = scenes["raw"], scenes["edited"]
    size = scene.DEFAULT_EDITS.texture_size
    if size is None:
        pytest.skip("DEFAULT_EDITS does not downscale textures")
    spec = mujoco.MjSpec.from_string(scenes["xml"])
    assert len(spec.textures) == raw.ntex == ed.ntex
    shrunk = 0
    for k, tex in enumerate(spec.textures):
        w, h = int(ed.tex_width[k]), int(ed.tex_height[k])
        if not tex.file:  # builtin (procedural) textures are left alone
            assert (w, h) == (raw.tex_width[k], raw.tex_height[k])
            continue
        cube_strip = ed.tex_type[k] != mujoco.mjtTexture.mjTEXTURE_2D and h == 6 * w
        assert w <= size and (h <= size or cube_strip), f"texture {tex.name}: {w}x{h} > {size}"
        if max(raw.tex_width[k], raw.tex_height[k]) > size:
            shrunk += 1
        mean = lambda m: m.tex_data[m.tex_adr[k]:m.tex_adr[k] + m.tex_width[k] * m.tex_height[k] * m.tex_nchannel[k]] \
            .reshape(-1, m.tex_nchannel[k]).astype(np.float64).mean(0)  # noqa: E731
        np.testing.assert_allclose(mean(ed), mean(raw), atol=TOL_TEXTURE_MEAN, err_msg=f"texture {tex.name} colours")
    assert shrunk > 0, "no texture above the size budget: the check is vacuous"


_PHYSICS_PREFIXES = ("body_", "jnt_", "dof_", "actuator_", "eq_", "tendon_")
# dof_length is a rotational dof's "size", from the extent of *all* geoms of its body (render meshes
# included), so decimation changes it by up to 3%. MuJoCo uses it only to scale velocities for island
# sleeping (checked below to be off) and the viewer's perturbations, not in the dynamics.
_DERIVED_FROM_RENDER_GEOMETRY = {"dof_length"}
_SIZES = ("nq", "nv", "nu", "na", "nbody", "njnt", "ngeom", "nsite", "neq", "ntendon", "nmesh", "ntex")


def test_physics_fields_unchanged(scenes):
    raw, ed = scenes["raw"], scenes["edited"]
    for n in _SIZES:
        assert getattr(raw, n) == getattr(ed, n), n
    checked = []
    for name in dir(raw):
        if not name.startswith(_PHYSICS_PREFIXES) or name in _DERIVED_FROM_RENDER_GEOMETRY:
            continue
        x = getattr(raw, name)
        if isinstance(x, np.ndarray):
            np.testing.assert_array_equal(getattr(ed, name), x, err_msg=name)
            checked.append(name)
    assert {"body_mass", "body_inertia", "body_pos", "dof_damping", "actuator_gainprm"} <= set(checked)
    assert not ed.opt.enableflags & mujoco.mjtEnableBit.mjENBL_SLEEP, "sleeping on: dof_length would matter"
    # Every geom field of every collision geom (visual geoms may sit in a decimated mesh's new frame).
    coll = _collision_geoms(raw)
    np.testing.assert_array_equal(_collision_geoms(ed), coll)
    for name in dir(raw):
        x = getattr(raw, name)
        if name.startswith("geom_") and isinstance(x, np.ndarray) and x.shape[:1] == (raw.ngeom,):
            np.testing.assert_array_equal(getattr(ed, name)[coll], x[coll], err_msg=name)
    for name in dir(raw.opt):
        if not name.startswith("_") and not callable(getattr(raw.opt, name)):
            np.testing.assert_array_equal(getattr(ed.opt, name), getattr(raw.opt, name), err_msg=f"opt.{name}")


def test_excluded_pairs_are_fixture_pairs(scenes):
    raw, ed = scenes["raw"], scenes["edited"]
    if not scene.DEFAULT_EDITS.filter_fixture_contacts:
        pytest.skip("DEFAULT_EDITS does not filter contacts")
    fixtures = set(scene.fixture_bodies(raw))
    raw_pairs = {int(s) for s in raw.exclude_signature}
    new = [int(s) for s in ed.exclude_signature if int(s) not in raw_pairs]
    assert raw_pairs <= {int(s) for s in ed.exclude_signature}
    assert new, "no pair excluded"
    for s in new:
        b1, b2 = s >> 16, s & 0xFFFF
        names = [mujoco.mj_id2name(raw, mujoco.mjtObj.mjOBJ_BODY, b) for b in (b1, b2)]
        assert b1 in fixtures and b2 in fixtures, f"excluded pair {names} is not fixture-fixture"


# -- the physics is the same -------------------------------------------------------------------------

def _settled_state(env: CpuOSCEnv, init: np.ndarray) -> np.ndarray:
    env.reset_to(init)
    for _ in range(SETTLE_STEPS):
        env.step(np.asarray(SETTLE_ACTION))
    d = env.data
    return np.concatenate([[d.time], d.qpos, d.qvel])


def _contacts(env: CpuOSCEnv, state: np.ndarray, fixtures: set[int]) -> tuple[int, int]:
    """(all contacts, contacts between two fixture / static bodies) after mj_forward at `state`."""
    env.reset_to(state)
    m, d = env.model, env.data
    pairs = [(int(m.geom_bodyid[c.geom1]), int(m.geom_bodyid[c.geom2])) for c in d.contact[:d.ncon]]
    return d.ncon, sum(a in fixtures and b in fixtures for a, b in pairs)


def test_contact_count_at_settled_state(scenes):
    """Measured, settled init state 0 (raw -> edited contacts): with the task's fixture poses nothing is
    removed (libero_spatial 87 -> 87, libero_goal 37 -> 37, libero_10 3 24 -> 24: MuJoCo already skips
    pairs of world-welded bodies and placed fixtures do not touch); with the export's unplaced poses the
    filter removes exactly the fixture-fixture contacts (303 -> 87, 533 -> 37, 120 -> 24). There, the raw
    scene's interpenetrating fixtures push two drawers ~2.8 cm open during settling; edited they stay shut."""
    raw, ed, robot, spec = scenes["raw"], scenes["edited"], scenes["robot"], scenes["spec"]
    fixtures = set(scene.fixture_bodies(raw)) | {0}
    report, overlapping = [], 0
    # With the task's fixture poses (what LIBERO and LiberoEnv run) and with the export's unplaced poses,
    # where fixtures interpenetrate by construction.
    for label, poses in (("task poses", spec.get("fixture_poses")), ("xml poses", None)):
        env_raw, env_ed = CpuOSCEnv(raw, robot, poses), CpuOSCEnv(ed, robot, poses)
        state = _settled_state(env_raw, scenes["init"][0])
        (n_raw, ff_raw), (n_ed, ff_ed) = _contacts(env_raw, state, fixtures), _contacts(env_ed, state, fixtures)
        report.append(f"{label}: raw {n_raw} ({ff_raw} fixture-fixture) -> edited {n_ed} ({ff_ed})")
        overlapping += ff_raw
        assert ff_ed == 0, report[-1]
        assert n_ed == n_raw - ff_raw, f"the filter removed other contacts too: {report[-1]}"
    assert overlapping > 0, "no fixture-fixture contact in either layout: the filter check is vacuous"
    print(f"{scenes['suite']} {scenes['task']} contacts at the settled init state: " + "; ".join(report))


def test_probe_trajectories_match(scenes):
    raw, ed, robot, spec = scenes["raw"], scenes["edited"], scenes["robot"], scenes["spec"]
    poses = spec.get("fixture_poses")
    env_raw, env_ed = CpuOSCEnv(raw, robot, poses), CpuOSCEnv(ed, robot, poses)
    m = env_raw.model
    robot_joints = {mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)
                    for n in robot["arm_joints"] + robot["gripper_joints"]}
    free = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
    fixture_joints = [j for j in range(m.njnt) if j not in robot_joints and j not in free]
    robot_adr = np.array([m.jnt_qposadr[j] for j in sorted(robot_joints)])
    obj_adr = np.array([m.jnt_qposadr[j] + np.arange(3) for j in free])
    fix_adr = np.array([m.jnt_qposadr[j] for j in fixture_joints], dtype=int)
    target_name = next(a[1] for a in spec["goal"] if a[1] in spec["objects"])
    body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"{target_name}_main")
    assert body >= 0
    worst = {"robot qpos": 0.0, "eef": 0.0, "objects": 0.0, "fixture joints": 0.0}
    for init in scenes["init"]:
        env_raw.reset_to(init)
        env_ed.reset_to(init)
        settled = None
        for phase, n in PROBE_PLAN:
            if phase != "settle" and settled is None:
                settled = env_raw.qpos[obj_adr]
            for k in range(n):
                a = probe_action(phase, k, env_raw.eef_pos, env_raw.data.xpos[body])
                env_raw.step(a)
                env_ed.step(a)
                q, qe = env_raw.qpos, env_ed.qpos
                dev = {"robot qpos": np.abs(q[robot_adr] - qe[robot_adr]).max(),
                       "eef": np.abs(env_raw.eef_pos - env_ed.eef_pos).max(),
                       "objects": np.abs(q[obj_adr] - qe[obj_adr]).max(),
                       "fixture joints": np.abs(q[fix_adr] - qe[fix_adr]).max() if fix_adr.size else 0.0}
                for key, v in dev.items():
                    worst[key] = max(worst[key], float(v))
                    assert v <= TOL_TRAJECTORY, f"{phase} step {k}: {key} deviates by {v:.3g}"
        moved = np.abs(env_raw.qpos[obj_adr] - settled).max()
        assert moved > 1e-3, f"the probe moved no object ({moved:.2g} m): it no longer checks contact"
    print(f"{scenes['suite']} {scenes['task']} max deviation raw vs edited: "
          + ", ".join(f"{k} {v:.2e}" for k, v in worst.items()))
