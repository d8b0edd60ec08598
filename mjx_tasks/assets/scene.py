"""Scene models: the raw LIBERO export, and compact bundles with the edits that make MJX fast.

`build_model(xml, edits)` applies, through MjSpec, only edits that leave the physics of what the
task is about unchanged:
- `render_faces`: visual-only meshes (no collision) are decimated by vertex clustering to about this
  many faces. The renderer is ray-bound and the scanned objects have up to 42k faces each.
- `texture_size`: file textures are downscaled (area filter) so their longer side is at most this;
  128-256 px cameras cannot resolve the 4096 px originals.
- `filter_fixture_contacts`: no contacts between two bodies that both belong to the static scene
  (table, walls) or to fixtures (cabinets, stoves, racks), whatever their joints (drawers, knobs);
  objects and the robot still collide with everything. With the fixtures at their task poses this
  removes no contact at a settled init state in any of the 21 scenes (MuJoCo already skips pairs
  welded to the world, and placed fixtures do not touch); it guards against fixture-fixture
  interpenetration when fixtures are moved (unplaced, they overlap: 216 of libero_spatial's 303
  contacts), and it keeps MJX's collision pair list free of pairs that never matter.
  tests/assets/test_scene_edits.py checks that all three edits leave robot and object trajectories unchanged.
A bundle is the compiled result saved as MJB, cached per (scene, edits): it loads without the LIBERO
asset packages, so it is what travels to the GPU machine.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import tempfile
from dataclasses import dataclass
from pathlib import Path

import mujoco

from mjx_tasks.assets import meshes, paths, scene_background, scene_distractors


BUNDLE_VERSION = 1  # bump when an edit's implementation changes, so cached bundles are rebuilt


@dataclass(frozen=True)
class SceneEdits:
    render_faces: int | None = 2000
    texture_size: int | None = 256
    filter_fixture_contacts: bool = True
    stub_unused_meshes: bool = True    # meshes no geom uses (object scenes carry a 180k-vertex room) -> 4 vertices
    # Additions for LIBERO-Plus perturbations (perturbations/background.py, perturbations/layout.py):
    background_pool: bool = False      # table / wall / floor material pool, selected per world by geom_matid
    distractors: int = 0               # extra LIBERO objects parked off the table, moved in per world

    def tag(self) -> str:
        if self == RAW:
            return "raw"
        key = dict(dataclasses.asdict(self), version=BUNDLE_VERSION)
        for name in ("background_pool", "distractors"):  # absent at default: existing bundle names stay
            if key[name] == getattr(SceneEdits, name):
                del key[name]
        return hashlib.sha1(json.dumps(key, sort_keys=True).encode()).hexdigest()[:8]


RAW = SceneEdits(render_faces=None, texture_size=None, filter_fixture_contacts=False, stub_unused_meshes=False)
DEFAULT_EDITS = SceneEdits()


# A tetrahedron: the smallest mesh MuJoCo compiles (it needs a volume), for meshes nothing uses.
_STUB_VERTS = [0.0, 0.0, 0.0, 0.01, 0.0, 0.0, 0.0, 0.01, 0.0, 0.0, 0.0, 0.01]
_STUB_FACES = [0, 2, 1, 0, 1, 3, 0, 3, 2, 1, 2, 3]


def unused_meshes(m: mujoco.MjModel) -> set[int]:
    used = {int(m.geom_dataid[g]) for g in range(m.ngeom) if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH}
    return set(range(m.nmesh)) - used


def _stub_unused_meshes(spec: mujoco.MjSpec, m: mujoco.MjModel) -> None:
    """Replace meshes no geom uses by a tetrahedron, keeping every mesh id. The LIBERO object scenes
    carry an unused 180k-vertex room mesh: it was 40% of their bundle and half of their BVH nodes."""
    for mid in sorted(unused_meshes(m)):
        mesh = spec.mesh(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_MESH, mid))
        mesh.file = ""
        mesh.scale = [1.0, 1.0, 1.0]
        mesh.uservert, mesh.userface = list(_STUB_VERTS), list(_STUB_FACES)
        mesh.usernormal, mesh.userfacenormal = [], []
        mesh.usertexcoord, mesh.userfacetexcoord = [], []


def _downscale_textures(spec: mujoco.MjSpec, size: int, workdir: Path) -> None:
    import cv2

    for tex in spec.textures:
        if not tex.file:
            continue
        img = cv2.imread(tex.file, cv2.IMREAD_UNCHANGED)
        if img is None:
            raise FileNotFoundError(f"texture {tex.name!r}: cannot read {tex.file}")
        h, w = img.shape[:2]
        if max(h, w) <= size:
            continue
        s = size / max(h, w)
        small = cv2.resize(img, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
        out = workdir / f"{len(list(workdir.iterdir()))}_{Path(tex.file).name}"
        cv2.imwrite(str(out), small)
        tex.file = str(out)


def fixture_bodies(m: mujoco.MjModel) -> list[int]:
    """Bodies of the static scene and of fixtures: everything but the robot and free-floating objects."""
    free_roots = {int(m.body_rootid[m.jnt_bodyid[j]]) for j in range(m.njnt)
                  if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE}
    out = []
    for b in range(1, m.nbody):
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or ""
        if name.startswith(("robot0_", "gripper0_", "mount0_")) or int(m.body_rootid[b]) in free_roots:
            continue
        out.append(b)
    return out


def _filter_fixture_contacts(spec: mujoco.MjSpec, m: mujoco.MjModel) -> int:
    bodies = [b for b in fixture_bodies(m)
              if any(m.geom_bodyid[g] == b and (m.geom_contype[g] or m.geom_conaffinity[g]) for g in range(m.ngeom))]
    welded = lambda b: int(m.body_weldid[b])  # noqa: E731  MuJoCo already skips pairs welded together
    n = 0
    for i, a in enumerate(bodies):
        for b in bodies[i + 1:]:
            if welded(a) == welded(b):
                continue
            ex = spec.add_exclude()
            ex.bodyname1 = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, a)
            ex.bodyname2 = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b)
            n += 1
    return n


def build_model(xml: str, edits: SceneEdits = DEFAULT_EDITS) -> mujoco.MjModel:
    """Compile the exported scene XML with `edits` applied."""
    raw = mujoco.MjModel.from_xml_string(xml)
    if edits == RAW:
        return raw
    spec = mujoco.MjSpec.from_string(xml)
    with tempfile.TemporaryDirectory() as tmp:
        if edits.render_faces:
            meshes.decimate_meshes(spec, raw, edits.render_faces)
        if edits.stub_unused_meshes:
            _stub_unused_meshes(spec, raw)
        if edits.texture_size:
            _downscale_textures(spec, edits.texture_size, Path(tmp))
        if edits.filter_fixture_contacts:
            _filter_fixture_contacts(spec, raw)
        if edits.background_pool:
            scene_background.add_pool(spec, raw, Path(tmp), edits.texture_size)
        if edits.distractors:
            scene_distractors.add(spec, raw, edits.distractors)
        return spec.compile()


def bundle_path(scene_id: str, edits: SceneEdits = DEFAULT_EDITS) -> Path:
    return paths.bundle_dir() / f"{scene_id}-{edits.tag()}.mjb"


def load_model(scene_id: str, edits: SceneEdits = DEFAULT_EDITS) -> mujoco.MjModel:
    """The scene as a compiled model: from its bundle, building the bundle first if needed."""
    path = bundle_path(scene_id, edits)
    if not path.exists():
        xml_path = paths.scene_dir() / scene_id / "scene.xml"
        if not xml_path.exists():
            raise FileNotFoundError(
                f"scene {scene_id} is neither bundled ({path}) nor exported ({xml_path}); run "
                "`python -m mjx_tasks.assets.export` on a machine with the LIBERO asset packages")
        model = build_model(xml_path.read_text(), edits)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        mujoco.mj_saveModel(model, str(tmp), None)
        tmp.replace(path)
        return model
    return mujoco.MjModel.from_binary_path(str(path))


def with_fixture_poses(m: mujoco.MjModel, fixture_poses: dict) -> mujoco.MjModel:
    """A copy of `m` with a task's fixture placement (export.py's `fixture_poses`: body name -> pos, quat),
    as LIBERO sets body_pos / body_quat at reset."""
    import copy

    m = copy.deepcopy(m)
    for name, pose in fixture_poses.items():
        b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
        if b < 0:
            raise ValueError(f"fixture body {name!r} not in the scene")
        m.body_pos[b], m.body_quat[b] = pose["pos"], pose["quat"]
    return m


def robot_spec(scene_id: str) -> dict:
    """The scene's robot.json (controller constants read off the reference robot by the export)."""
    p = paths.scene_dir() / scene_id / "robot.json"
    if not p.exists():
        raise FileNotFoundError(f"{p} missing: export the scene (python -m mjx_tasks.assets.export) or unpack a carry pack")
    return json.loads(p.read_text())
