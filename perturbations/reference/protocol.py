"""The reference's task list as batches of per-world perturbations for our env (LIBERO-Plus protocol).

    batches = plan(load_table(), suites=["libero_spatial"])            # per (suite, scene, axis)
    for b in batches:
        req = b.requirements()                                          # cells.env_requirements of the axis
        env = LiberoEnv(EnvConfig(b.suite, b.task_ids, edits=SceneEdits(**req["edits"])), num_worlds=len(b))
        info = base.scene_info(env)
        ws = worlds(b, info, table)                                     # one World per reference task
        state = benv.reset(rng, b.positions, b.init_index, perturbation=stack(ws))
        prompts = [w.instruction for w in ws]

A `World` is one reference task run as one episode: `perturbation` is the Perturbation `cells.cell` gives one
world (no strings in it, so it stacks, vmaps and goes through `cells.combine`), `instruction` the text the
policy gets, `provenance` what is the reference's and what is ours ({"source": "reference" | "partial" |
"ours", "notes": [...]}, JSON-ready). Each axis, with the reference's parameters (table.py's fields):
  camera     agentview pose of `_setup_camera` (problems/*.py) for the task's (H, V, S, R, E): our
             camera.agentview_pose step by step, rounded to 4 decimals after each step as the reference does;
  robot      init axis in mode "reference": the stored arm pose of init state 0, the controller (nullspace
             target, cached pose) at the variant's `init_qpos` (MountedPanda{K} / OnTheGroundPanda{K});
  noise      noise.CORRUPTIONS index of (N - 1) // 10 + 1 and severity (N - 1) % 10 + 1 (env_wrapper.py
             ControlEnv.step), at 256 px (noise.py), drawn again every frame as the reference does
             (`redraw`: the draws are seeded by the task and the frame's step count);
  language   no env change; the rewrite is `instruction` (our language axis indexes language.json, which
             does not hold the reference's text, so the text travels beside the pytree, not in it);
  light, background  ours (the reference's scene files and textures are in its asset pack): our axis at
             the task's difficulty label (UNLABELED_LEVEL where it has none), drawn from a key of the task;
  layout     shift (`_levelK_sampleJ`): every object the base task's BDDL puts in a table region moves by
             that region's centre offset, and what rests on it (layout_geometry's support roots) with it;
             fixtures stay (the env places them per task; their static geoms cannot move per world), so
             tasks whose offsets move fixture regions are "partial" with `fixtures_not_moved`;
             add (`_add_N`): our parked distractors (SceneEdits(distractors=5)) at the reference's table
             points, upright, as many as the task adds: "ours", the reference's new meshes are in its pack.
Every world starts from init state 0 of its base task (benchmark `get_task_init_states`), except that
layout tasks in the reference start from their own stored state (init_files/libero_newobj, one per task):
a shift task that moves no fixture starts from exactly that state when the table holds it (`Layout.start`,
init_files.py; the arm at its stored nominal pose, the objects where the reference's sampler put them,
which is not init state 0's objects plus the offsets), the others from init state 0 moved as above (their
states hold objects at moved fixtures; add tasks' hold the reference's new objects). Nothing here is random
except what the reference leaves to its asset pack or its per-frame noise; those draws are fixed by
(suite, task index, seed).
"""
from __future__ import annotations

import dataclasses
import functools
import json
import zlib
from dataclasses import dataclass, field
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mjx_tasks.assets import paths, scene_distractors
from mjx_tasks.assets.tasks import init_states, own_state_width, states_in_model
from mjx_tasks.sim.perturbation import Perturbation
from perturbations import background, camera, cells, init, light, noise
from perturbations.base import SceneInfo
from perturbations.layout_geometry import rect_distance, tables
from perturbations.reference import names
from perturbations.reference.table import BaseTask, CameraView, ReferenceTable, Task

INSTRUCTIONS = ("reference", "clean")
UNLABELED_LEVEL = 3          # our level for light tasks the reference leaves unlabeled (121 in libero_goal)
ROUND = 4                    # decimals `_setup_camera` rounds every intermediate pose to
OVERLAP_TOL = 0.01           # m: footprint circles are conservative; a deeper overlap than this is flagged
# Problem classes' `workspace_offset` xy (problems/*.py): table regions are relative to it. Only the study
# table is off the origin.
WORKSPACE_XY = {"libero_study_tabletop_manipulation": (-0.2, 0.0)}
_OURS_FROM_REFERENCE = {v: k for k, v in names.OUR_AXIS.items()}
_POSE = jax.jit(camera.agentview_pose)     # ~6 calls per camera world: compiled once, not traced each time


# -- instructions ------------------------------------------------------------------------------------

def instruction(task: Task, mode: str = "reference") -> str:
    """What the policy is told: "reference" the reference's (the rewrite for a language task, else the name
    as words with its suffix, `grab_language_from_filename`), "clean" LIBERO's instruction of the base task."""
    if mode not in INSTRUCTIONS:
        raise ValueError(f"instruction mode must be one of {INSTRUCTIONS}, got {mode!r}")
    return task.instruction if mode == "reference" else task.clean_instruction


# -- batches -----------------------------------------------------------------------------------------

def _task_json(suite: str, index: int) -> dict:
    path = paths.task_dir(suite) / f"{index:02d}.json"
    if not path.exists():
        raise FileNotFoundError(f"{path} missing: the scene cache has no {suite} task {index} "
                                "(run `python -m mjx_tasks.assets.export`)")
    return json.loads(path.read_text())


@functools.lru_cache(maxsize=None)
def suite_scenes(suite: str) -> dict[int, str]:
    """{LIBERO task index: scene id} of a suite, from the scene cache's task JSONs (`"scene"`)."""
    n = len(names.LIBERO_TASKS.get(suite, ()))
    if not n:
        raise ValueError(f"unknown suite {suite!r}; the reference has {', '.join(names.LIBERO_TASKS)}")
    return {i: _task_json(suite, i)["scene"] for i in range(n)}


@dataclass(frozen=True, eq=False)
class Batch:
    """Reference tasks of one axis that run in one env: one world per task, init state 0 of its base."""
    suite: str
    scene: str                                  # scene id in the cache (the task JSONs' "scene")
    axis: str                                   # the reference's axis (names.AXES)
    task_ids: tuple[int, ...]                   # the env's tasks: every task of the suite on this scene
    tasks: tuple[Task, ...]                     # one world each, in the table's order
    modes: dict[str, str] = field(default_factory=dict)   # cells modes of our axis

    def __len__(self) -> int:
        return len(self.tasks)

    @property
    def our_axis(self) -> str:
        return names.OUR_AXIS[self.axis]

    @property
    def bases(self) -> tuple[int, ...]:
        return tuple(t.base for t in self.tasks)

    @property
    def positions(self) -> np.ndarray:
        """[N] each world's task as a position in `task_ids` (what BatchedEnv.reset takes)."""
        return np.array([self.task_ids.index(b) for b in self.bases], np.int32)

    @property
    def init_index(self) -> np.ndarray:
        return np.zeros(len(self.tasks), np.int32)

    @property
    def worlds(self) -> tuple[tuple[Task, int, int], ...]:
        """(task, base index, init index) per world."""
        return tuple((t, t.base, 0) for t in self.tasks)

    def requirements(self) -> dict[str, Any]:
        """What the env must be built with (cells.env_requirements of this batch's axis and modes)."""
        return cells.env_requirements([self.our_axis], self.modes)


def _axis_name(a: str) -> str:
    a = _OURS_FROM_REFERENCE.get(a, a) if a not in names.AXES else a
    if a not in names.AXES:
        raise ValueError(f"unknown axis {a!r}; the reference's are {', '.join(names.AXES)} (init = robot)")
    return a


def _modes(axis: str, tasks: Sequence[Task]) -> dict[str, str]:
    if axis == "robot":
        return {"init": "reference"}         # the reference restores the stored arm pose (init.py)
    if axis == "layout":                     # distractors only where some task adds objects
        return {"layout": "either" if any(t.layout.kind == "add" for t in tasks) else "shift"}
    return {}


def plan(table: ReferenceTable, suites: Sequence[str] | None = None, axes: Sequence[str] | None = None,
         bases: Sequence[int] | None = None, per_axis: int | None = None) -> list[Batch]:
    """The table's tasks as batches, one per (suite, scene, axis), in the order suites, scenes (by their
    first task), axes (names.AXES). `axes` may use our names ("init" for robot). `bases` keeps only the
    tasks of those LIBERO tasks (indices in each suite), `per_axis` only the first that many tasks of each
    (suite, axis) in the table's order (a rehearsal: the Total is then not the benchmark's)."""
    suites = list(table.suites if suites is None else suites)
    missing = [s for s in suites if s not in table.suites]
    if missing:
        raise ValueError(f"the table has no tasks of {missing}; it has {', '.join(table.suites)}")
    if per_axis is not None and per_axis < 1:
        raise ValueError(f"tasks per axis must be >= 1, got {per_axis}")
    wanted = list(names.AXES) if axes is None else list(dict.fromkeys(_axis_name(a) for a in axes))
    out = []
    for suite in suites:
        scenes = suite_scenes(suite)
        groups: dict[tuple[str, str], list[Task]] = {}
        taken: dict[str, int] = {}
        for t in table.select(suite=suite):
            if t.axis not in wanted or (bases is not None and t.base not in bases):
                continue
            if per_axis is not None and taken.get(t.axis, 0) >= per_axis:
                continue
            taken[t.axis] = taken.get(t.axis, 0) + 1
            groups.setdefault((scenes[t.base], t.axis), []).append(t)
        order = list(dict.fromkeys(scenes.values()))
        for scene, axis in sorted(groups, key=lambda k: (order.index(k[0]), names.AXES.index(k[1]))):
            tasks = tuple(groups[scene, axis])
            out.append(Batch(suite=suite, scene=scene, axis=axis,
                             task_ids=tuple(i for i, s in scenes.items() if s == scene), tasks=tasks,
                             modes=_modes(axis, tasks)))
    return out


# -- one world ---------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class World:
    task: Task
    perturbation: Perturbation         # one world's (cells.cell's per-world structure)
    instruction: str
    provenance: dict[str, Any]


def task_key(task: Task, seed: int = 0) -> jax.Array:
    """A key of the task alone (suite, reference index, seed): the same world in any batch."""
    key = jax.random.fold_in(jax.random.PRNGKey(seed), zlib.crc32(task.suite.encode()) & 0x7FFFFFFF)
    return jax.random.fold_in(key, task.index)


def reference_pose(pos, quat, view: CameraView) -> tuple[np.ndarray, np.ndarray]:
    """`_setup_camera`'s agentview pose: V, then H, then S, R, E, each a camera.agentview_pose step, with
    the reference's rounding of position and quaternion to ROUND decimals after each step."""
    h, v, s, r, e = view.signed()
    p, q = np.asarray(pos, np.float64), np.asarray(quat, np.float64)

    def step(p, q, *hvsre):
        pp, qq = _POSE(p, q, *(np.float32(x) for x in hvsre))
        return np.round(np.asarray(pp, np.float64), ROUND), np.round(np.asarray(qq, np.float64), ROUND)

    if v:
        p, q = step(p, q, 0.0, v, 1.0, 0.0, 0.0)
    p, q = step(p, q, h, 0.0, 1.0, 0.0, 0.0)       # rounded even at H = 0, as the reference does
    if s != 1.0:
        p = step(p, q, 0.0, 0.0, s, 0.0, 0.0)[0]
    if r:
        q = step(p, q, 0.0, 0.0, 1.0, r, 0.0)[1]
    if e:
        q = step(p, q, 0.0, 0.0, 1.0, 0.0, e)[1]
    return p, q / np.linalg.norm(q)                 # MuJoCo normalises the set quaternion at compile


def _camera(task: Task, scene: SceneInfo) -> Perturbation:
    c = camera.camera_id(scene.mj_model)
    pos, quat = reference_pose(scene.mj_model.cam_pos[c], scene.mj_model.cam_quat[c], task.camera)
    model = camera.identity(scene).model
    return Perturbation(model={"cam_pos": model["cam_pos"].at[c].set(jnp.asarray(pos, jnp.float32)),
                               "cam_quat": model["cam_quat"].at[c].set(jnp.asarray(quat, jnp.float32))})


def _robot(task: Task, scene: SceneInfo) -> Perturbation:
    if task.robot_qpos is None or len(task.robot_qpos) != 7:
        raise ValueError(f"{task.name}: no 7-joint robot variant qpos in the table")
    q = jnp.asarray(task.robot_qpos, jnp.float32)
    # init's reference-mode structure with the variant's pose where the axis would put nominal + r u
    return dataclasses.replace(init.axis("reference").identity(scene), nullspace_target=q, reset_qpos=q)


def _noise(task: Task, seed: int) -> Perturbation:
    kind = noise.CORRUPTIONS.index(names.noise_kind(task.noise))
    seed32 = jax.random.bits(task_key(task, seed), (), jnp.uint32)
    return Perturbation(image={"kind": jnp.int32(kind), "severity": jnp.int32(names.noise_severity(task.noise)),
                               "seed": seed32, "redraw": jnp.int32(1)})   # drawn again every frame, as the reference


def _objects(scene: SceneInfo) -> dict[str, int]:
    """BDDL instance -> index in layout_geometry's objects (bodies are `<instance>_main`)."""
    return {n[:-len("_main")] if n.endswith("_main") else n: i for i, n in enumerate(tables(scene).obj_names)}


def _start_qpos(scene: SceneInfo, base: int) -> np.ndarray:
    """qpos of the base task's init state 0 in the scene model's layout (distractors parked)."""
    return init_states(scene.suite, base, scene.mj_model)[0, 1:1 + scene.mj_model.nq].astype(np.float64)


def _centres(scene: SceneInfo, qpos: np.ndarray) -> np.ndarray:
    """[N, 2] the objects' footprint centres (layout_geometry's circles) at `qpos`."""
    tb = tables(scene)
    return np.array([qpos[a:a + 2] + scene_distractors.quat_rotate(qpos[a + 3:a + 7], c.astype(np.float64))[:2]
                     for a, c in zip(tb.obj_qadr, tb.obj_center)]).reshape(-1, 2)


def _gaps(scene: SceneInfo, pos: int, points: np.ndarray, radii: np.ndarray, others: np.ndarray,
          other_radii: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Clearance of footprint circles to the obstacles (fixtures, robot) [P] and to other circles [P, O]."""
    fixture = np.min(rect_distance(points[:, None], tables(scene).rects[pos][None]), axis=1) - radii
    pair = np.linalg.norm(points[:, None] - others[None], axis=-1) - radii[:, None] - other_radii[None]
    return fixture, pair


STATE_FILES = "init_files/libero_newobj"


def _stored_start(task: Task, scene: SceneInfo, fixtures: list[str]) -> tuple[np.ndarray | None, str]:
    """(qpos [nq] of the reference's stored start state in the scene's layout, or None and why not). Fixture
    moves rule it out: the state holds objects at the moved fixtures, which ours keep in place."""
    start = task.layout.start
    if start is None:
        return None, f"not in the table (re-import from a checkout with {STATE_FILES})"
    if fixtures:
        return None, "its objects sit at fixtures that ours keep in place"
    width = own_state_width(task.suite, task.base)
    if len(start) != width:
        return None, f"{len(start)} numbers, the base task's scene has {width}"
    return states_in_model(np.asarray(start, np.float64)[None], task.suite, task.base,
                           scene.mj_model)[0, 1:1 + scene.mj_model.nq], ""


def _shift(task: Task, base: BaseTask, scene: SceneInfo, pos: int) -> tuple[Perturbation, dict]:
    tb = tables(scene)
    offsets, index = task.layout.offset_map(), _objects(scene)
    shift, own = np.zeros((len(tb.obj_names), 2)), np.zeros(len(tb.obj_names), bool)
    fixtures = []
    for inst, region in base.placements.items():
        dxy = offsets.get(region, (0.0, 0.0))
        if inst in base.fixtures:
            if dxy != (0.0, 0.0):
                fixtures.append(inst)
            continue
        if inst not in index:
            raise ValueError(f"{task.name}: object {inst!r} of the base task is not in the scene")
        shift[index[inst]], own[index[inst]] = dxy, True
    root = tb.root[pos]
    for i in np.flatnonzero(~own):         # what rests on a moved object moves with it (its support's shift)
        if root[i] >= 0 and own[root[i]]:
            shift[i] = shift[root[i]]
    moved = np.any(shift != 0, axis=1)
    stored, why_not = _stored_start(task, scene, fixtures)
    if stored is not None:
        # The reference's own start: objects where its sampler put them in the moved regions, the arm at its
        # stored (nominal) pose; qvel stays init state 0's (both are at rest).
        pert = Perturbation(qpos_delta=jnp.asarray(stored - _start_qpos(scene, task.base), jnp.float32),
                            layout={"shifted": jnp.asarray(moved), "placed": jnp.zeros(len(tb.d_names), bool)})
        return pert, {"source": "reference", "start_state": "reference",
                      "notes": [f"init state: the reference's stored start state ({STATE_FILES})"]}
    delta = np.zeros(scene.mj_model.nq)
    for i, a in enumerate(tb.obj_qadr):
        delta[a:a + 2] = shift[i]
    notes = ["init state: the base task's state 0 with objects moved by their regions' offsets (the reference "
             f"starts from its stored state: {why_not})"]
    prov: dict[str, Any] = {"source": "reference", "start_state": "ours"}
    # Diagnostic: a moved object now (deeper) into an obstacle or another object, where the reference's
    # re-sampled state would be collision-free; circles are conservative, so only a worse overlap counts.
    q0 = _start_qpos(scene, task.base)
    c0, c1, rad = _centres(scene, q0), _centres(scene, q0 + delta), tb.radius[pos].astype(np.float64)
    (f0, p0), (f1, p1) = _gaps(scene, pos, c0, rad, c0, rad), _gaps(scene, pos, c1, rad, c1, rad)
    np.fill_diagonal(p0, np.inf)
    np.fill_diagonal(p1, np.inf)
    worse = moved & ((f1 < np.minimum(f0, 0.0) - OVERLAP_TOL) | np.any(p1 < np.minimum(p0, 0.0) - OVERLAP_TOL, axis=1))
    if worse.any():
        prov["overlaps"] = [tb.obj_names[i] for i in np.flatnonzero(worse)]
        notes.append(f"ours: after the shift {', '.join(prov['overlaps'])} overlap a fixture or object of our "
                     f"scene by {OVERLAP_TOL * 100:.0f} cm more than at the start (footprint circles)")
    if fixtures:
        on_fixtures = [tb.obj_names[i] for i in np.flatnonzero(root < 0)]
        prov.update(source="partial", fixtures_not_moved=sorted(fixtures))
        notes.append(f"ours: fixtures stay (the reference moves {', '.join(sorted(fixtures))}"
                     + (f"; objects on fixtures stay too: {', '.join(on_fixtures)}" if on_fixtures else "") + ")")
    pert = Perturbation(qpos_delta=jnp.asarray(delta, jnp.float32),
                        layout={"shifted": jnp.asarray(moved), "placed": jnp.zeros(len(tb.d_names), bool)})
    return pert, {**prov, "notes": notes}


def workspace_xy(problem: str) -> tuple[float, float]:
    """The xy the problem class's table regions are relative to (its `workspace_offset`)."""
    return next((xy for p, xy in WORKSPACE_XY.items() if problem.startswith(p)), (0.0, 0.0))


def _add(task: Task, base: BaseTask, scene: SceneInfo, pos: int) -> tuple[Perturbation, dict]:
    tb = tables(scene)
    added, nd = task.layout.added, len(tb.d_names)
    if len(added) > nd:
        raise ValueError(f"{task.name} adds {len(added)} objects; this scene has {nd} distractors. Build the env "
                         "with edits=SceneEdits(distractors=5) (Batch.requirements())")
    ok_cells = tb.cells[pos][tb.cell_ok[pos].any(axis=0)]   # real cells on the surface (the rest is padding)
    wx, wy = workspace_xy(base.problem)
    delta = np.zeros(scene.mj_model.nq)
    placed = np.zeros(nd, bool)
    centres, rad = _centres(scene, _start_qpos(scene, task.base)), tb.radius[pos].astype(np.float64)
    blocked = []
    for k, a in enumerate(added):                # distractor k stands for the task's k-th added object
        point = np.array([a.x + wx, a.y + wy])
        z = ok_cells[np.argmin(np.linalg.norm(ok_cells[:, :2] - point, axis=1)), 2] if len(ok_cells) else 0.0
        parked = tb.d_parked[k].astype(np.float64)
        quat = parked[3:]                        # parked upright; no yaw (the reference's point has none)
        origin = point - scene_distractors.quat_rotate(quat, tb.d_center[k].astype(np.float64))[:2]
        target = np.r_[origin, z + tb.d_rest[k] + scene_distractors.DROP_CLEARANCE, quat]
        delta[tb.d_qadr[k]:tb.d_qadr[k] + 7] = target - parked
        placed[k] = True
        fixture, pair = _gaps(scene, pos, point[None], tb.d_radius[k:k + 1].astype(np.float64), centres, rad)
        if fixture[0] < -OVERLAP_TOL or np.any(pair < -OVERLAP_TOL):
            blocked.append(tb.d_names[k])
    swaps = ", ".join(f"{tb.d_names[k]} for {a.category}" for k, a in enumerate(added))
    notes = [f"ours: distractor objects instead of the reference's new meshes ({swaps})",
             "init state: the base task's state 0 (the reference samples a new one with the added objects)"]
    prov: dict[str, Any] = {"source": "ours", "distractors": [[tb.d_names[k], a.category] for k, a in enumerate(added)]}
    if blocked:
        prov["overlaps"] = blocked
        notes.append(f"ours: at the reference's points, {', '.join(blocked)} overlap a fixture or object of init "
                     f"state 0 by over {OVERLAP_TOL * 100:.0f} cm (footprint circles)")
    pert = Perturbation(qpos_delta=jnp.asarray(delta, jnp.float32),
                        layout={"shifted": jnp.zeros(len(tb.obj_names), bool), "placed": jnp.asarray(placed)})
    return pert, {**prov, "notes": notes}


@functools.lru_cache(maxsize=16)
def _sampler(axis: str, level: int, scene: SceneInfo):
    """Our light / background draw for one world, jitted per (level, scene): their host-side tables (the
    texture pool's colour order) are then built once, not once per world."""
    module = light if axis == "light" else background
    return jax.jit(lambda key: module.sample(key, level, scene))


def _ours_level(task: Task) -> tuple[int, list[str]]:
    if task.level is None:
        return UNLABELED_LEVEL, [f"level: the reference leaves this task unlabeled; ours runs level {UNLABELED_LEVEL}"]
    return task.level, []


def world_perturbation(task: Task, scene: SceneInfo, table: ReferenceTable | None = None, *,
                       instructions: str = "reference", seed: int = 0) -> World:
    """One reference task as one world of `scene` (an env built with `Batch.requirements()` of its batch).
    `table` is needed for layout tasks (the base task's placements); `seed` only varies what is ours (light,
    background draws, the noise's random draws)."""
    if task.suite != scene.suite or task.base not in scene.task_ids:
        raise ValueError(f"{task.name}: {task.suite} task {task.base} is not in this scene "
                         f"({scene.suite} tasks {list(scene.task_ids)})")
    pos = scene.task_ids.index(task.base)
    prov: dict[str, Any] = {"source": "reference", "notes": []}
    if task.axis == "camera":
        pert = _camera(task, scene)
    elif task.axis == "robot":
        pert = _robot(task, scene)
    elif task.axis == "noise":
        pert = _noise(task, seed)
        prov["notes"] = ["the corruption's random draws are ours, one per frame as the reference's (seeded by "
                         "the task and the frame)"]
    elif task.axis == "language":
        pert = Perturbation()
    elif task.axis in ("light", "background"):
        level, notes = _ours_level(task)
        pert = _sampler(task.axis, level, scene)(task_key(task, seed))
        what = f"light variant {task.light}" if task.axis == "light" else f"{task.background[0]} texture " \
            f"{task.background[1]}"
        prov = {"source": "ours", "notes": [f"ours: our {task.axis} axis at level {level} (the reference's {what} "
                                            "is in its asset pack)"] + notes}
    elif task.axis == "layout":
        if table is None:
            raise ValueError(f"{task.name}: a layout task needs the table (its base task's placements)")
        base = table.bases[task.suite][task.base]
        pert, prov = (_add if task.layout.kind == "add" else _shift)(task, base, scene, pos)
    else:
        raise ValueError(f"{task.name}: unknown axis {task.axis!r}")
    if instructions == "clean":
        prov["notes"] = list(prov["notes"]) + ["instruction: LIBERO's clean one (--instructions clean)"]
    return World(task=task, perturbation=pert, instruction=instruction(task, instructions), provenance=prov)


def worlds(batch: Batch, scene: SceneInfo, table: ReferenceTable | None = None, *,
           instructions: str = "reference", seed: int = 0) -> list[World]:
    """`world_perturbation` for every task of the batch, checked against the env's scene."""
    if scene.suite != batch.suite or tuple(scene.task_ids) != batch.task_ids:
        raise ValueError(f"the scene runs {scene.suite} tasks {list(scene.task_ids)}; the batch needs "
                         f"{batch.suite} tasks {list(batch.task_ids)}")
    return [world_perturbation(t, scene, table, instructions=instructions, seed=seed) for t in batch.tasks]


def stack(ws: Sequence[World]) -> Perturbation:
    """The worlds' perturbations with a leading world axis: BatchedEnv.reset's `perturbation`."""
    if not ws:
        raise ValueError("no worlds to stack")
    structure = jax.tree.structure(ws[0].perturbation)
    odd = [w.task.name for w in ws if jax.tree.structure(w.perturbation) != structure]
    if odd:
        raise ValueError(f"worlds of different axes cannot share a batch: {odd[:3]}")
    return jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *[w.perturbation for w in ws])
