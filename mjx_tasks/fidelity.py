"""Fidelity of the MJX-warp env to the reference LIBERO simulator: same init state + same actions.

For one task and init state an action sequence is produced in our MJX env (closed loop: a scripted probe
that reaches, grasps and lifts an object, or the scripted expert; or a recorded `.npy`), then replayed
open loop from the same init state
  - in the reference `ControlEnv` (robosuite 1.4 + CPU MuJoCo) with LIBERO's evaluation protocol:
    `env.seed(0); env.reset(); set_init_state`, 10 settling steps of [0, 0, 0, 0, 0, 0, -1];
  - in `CpuOSCEnv` (our controller, float64 numpy over CPU MuJoCo), on our edited scene model ("cpu")
    and on the unedited one ("cpu_raw"),
so that a difference splits into MJX-warp physics (mjx vs cpu), our scene edits (cpu vs cpu_raw) and
our controller (cpu_raw vs reference). Per step (step 0 = after settling) each run records the EEF (grip site) position, every free
object's position, the contact of every goal atom that has a contact term, each goal atom and success.
Fixture poses are drawn by the reference at every reset; the scene cache holds those of a seed-0 reset
(mjx_tasks/export.py), and the replay checks that the reference drew the same ones (or copies ours in).

Two ways to run it:
  - one shot, on CPU (MJX one world stepped from the host, then the replays):
        python eval.py fidelity --suite libero_spatial --task 0 --init 0 --steps 60 [--source expert]
  - split, because the GPU machine has no LIBERO: `record` runs the expert batched in MJX, one batch per
    scene, and writes an .npz (mjx_tasks.fidelity_record); `replay` (CPU, LIBERO installed) replays each
    recorded episode and appends one record per episode; `report` prints the headline numbers:
        python eval.py fidelity record --suite libero_goal --tasks 0-9 --init 0 --out runs/fidelity/goal.npz
        python eval.py fidelity replay runs/fidelity/*.npz --out bench/results/fidelity.jsonl
        python eval.py fidelity report bench/results/fidelity.jsonl --source expert
`replay --jitter N` adds N CPU replays per episode from the init state with the free objects' x, y moved
by ~10 um (mjx_tasks.fidelity_floor): an episode whose jittered replays disagree on success is chaotic
there, and an MJX outcome they reach is no evidence against MJX-warp's physics (`--tasks 4,5` picks
episodes of a recording).
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import functools
import io
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Protocol, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjx_tasks import fidelity_floor, paths, predicates
from mjx_tasks.fidelity_record import Episode, free_bodies
from mjx_tasks.suites import SETTLE_ACTION, SETTLE_STEPS, get_suite, parse_tasks

ACTION_DIM = 7
EEF_TOL_M = 0.005     # a run "diverges" once the EEF is this far off ...
OBJ_TOL_M = 0.01      # ... or any free object is this far off, or a contact / goal atom disagrees


# ---------------------------------------------------------------------------------------------
# What one run records
# ---------------------------------------------------------------------------------------------

@dataclass
class Trace:
    """One execution of an action sequence; row 0 is the settled state, row t the state after action t."""
    sim: str
    eef: np.ndarray          # [S+1, 3]
    objects: np.ndarray      # [S+1, O, 3]   free bodies, in the order the caller named them
    contacts: np.ndarray     # [S+1, C] bool  contact term of each goal atom that has one
    atoms: np.ndarray        # [S+1, A] bool
    success: np.ndarray      # [S+1] bool
    wall_s: float
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return len(self.eef) - 1


class Readout:
    """Reads the compared quantities off one model's Data, with ids resolved by name (so a raw and an
    edited model of the scene, or the reference's own compile, are read the same way)."""

    def __init__(self, m: mujoco.MjModel, spec: dict, objects: Sequence[str], eef_site: str):
        self.table = predicates.build_table(m, [spec["predicates"]])  # one task: index 0
        self.num_atoms = len(spec["predicates"])
        self.obj_ids = np.array([_id(m, mujoco.mjtObj.mjOBJ_BODY, n) for n in objects], np.int64)
        self.site = _id(m, mujoco.mjtObj.mjOBJ_SITE, eef_site)
        ic, oc = self.table.item_cells[0, :self.num_atoms], self.table.other_cells[0, :self.num_atoms]
        self.contact_atoms = np.flatnonzero((ic >= 0).any(1) & (oc >= 0).any(1))
        table = self.table
        self._atoms = jax.jit(lambda xpos, sxp, sxm, q, pairs: predicates.atoms(table, 0, xpos, sxp, sxm, q, pairs))

    def pairs(self, geom: np.ndarray) -> np.ndarray:
        """[G, G] bool from a contact list [n, 2] of geom ids (numpy twin of predicates.contact_pairs)."""
        G = self.table.num_groups
        g = self.table.geom_group[np.asarray(geom, np.int64).reshape(-1, 2)]
        g = g[(g >= 0).all(axis=1)]
        out = np.zeros((G, G), bool)
        out[g[:, 0], g[:, 1]] = True
        return out | out.T

    def touching(self, pairs: np.ndarray) -> np.ndarray:
        """[C] bool: for each goal atom with a contact term, do its two geom sets touch."""
        ic = self.table.item_cells[0, self.contact_atoms]
        oc = self.table.other_cells[0, self.contact_atoms]
        hit = pairs[np.maximum(ic, 0)[:, :, None], np.maximum(oc, 0)[:, None, :]]
        return (hit & (ic >= 0)[:, :, None] & (oc >= 0)[:, None, :]).any(axis=(1, 2))

    def read(self, d: mujoco.MjData) -> dict[str, np.ndarray]:
        pairs = self.pairs(d.contact.geom[:d.ncon])
        atoms = np.asarray(self._atoms(d.xpos, d.site_xpos, d.site_xmat, d.qpos, pairs))[:self.num_atoms]
        return {"eef": d.site_xpos[self.site].copy(), "objects": d.xpos[self.obj_ids].copy(),
                "contacts": self.touching(pairs), "atoms": atoms}


def _id(m: mujoco.MjModel, kind: mujoco.mjtObj, name: str) -> int:
    i = mujoco.mj_name2id(m, kind, name)
    if i < 0:
        raise ValueError(f"{kind.name[6:].lower()} {name!r} is not in the model")
    return int(i)


def _stack(sim: str, rows: list[dict[str, np.ndarray]], wall: float, success=None, **extra) -> Trace:
    atoms = np.array([r["atoms"] for r in rows], bool).reshape(len(rows), -1)
    ok = atoms.all(axis=1) if success is None else np.asarray(success, bool)
    return Trace(sim=sim, eef=np.array([r["eef"] for r in rows]), objects=np.array([r["objects"] for r in rows]),
                 contacts=np.array([r["contacts"] for r in rows], bool).reshape(len(rows), -1),
                 atoms=atoms, success=ok, wall_s=wall, extra=extra)


# ---------------------------------------------------------------------------------------------
# Action sources (run closed loop in MJX; what they emit is replayed open loop elsewhere)
# ---------------------------------------------------------------------------------------------

class ActionSource(Protocol):
    name: str

    def __call__(self, t: int, view: dict[str, Any]) -> np.ndarray:
        """Action [7] for control step t (0-based) given `view`: eef [3], eef_rot [3, 3] (grip site),
        objects {name: [3]}, qpos, and the MJX `state` (one world)."""


@dataclass
class Recorded:
    actions: np.ndarray
    name: str = "recorded"

    def __post_init__(self):
        self.actions = check_actions(self.actions)

    def __call__(self, t: int, view: dict[str, Any]) -> np.ndarray:
        return self.actions[t]


# The probe's plan after settling: (phase, control steps); past the end it holds the object.
PROBE_PLAN: tuple[tuple[str, int], ...] = (("above", 22), ("down", 14), ("close", 8), ("lift", 14))


@dataclass
class Probe:
    """Reach 10 cm above the target's grasp point while turning the fingers' closing axis onto the
    object's narrow side, descend, close the gripper, lift, hold. The grasp point is kept as an offset
    from the target's body origin (so it follows the object if it is pushed). Commands are proportional
    to the remaining error and saturate (5 cm, 0.5 rad per step), as a policy's would."""
    target: str
    grasp_offset: np.ndarray      # grasp point - body origin, world frame
    axis_local: np.ndarray        # the fingers' closing axis in the grip-site frame
    axis_goal: np.ndarray         # where it should point (world, horizontal unit vector)
    plan: tuple[tuple[str, int], ...] = PROBE_PLAN
    name: str = "probe"

    def phase(self, t: int) -> str:
        for name, n in self.plan:
            if t < n:
                return name
            t -= n
        return "hold"

    def __call__(self, t: int, view: dict[str, Any]) -> np.ndarray:
        phase = self.phase(t)
        a = np.zeros(ACTION_DIM)
        a[6] = -1.0 if phase in ("above", "down") else 1.0
        grasp = np.asarray(view["objects"][self.target]) + self.grasp_offset
        if phase in ("above", "down"):
            goal = grasp + [0.0, 0.0, 0.10 if phase == "above" else 0.0]
            a[:3] = np.clip((goal - np.asarray(view["eef"])) / 0.05, -1.0, 1.0)
        if phase == "above":
            c = np.asarray(view["eef_rot"]) @ self.axis_local
            err = np.arctan2(c[0] * self.axis_goal[1] - c[1] * self.axis_goal[0], c[:2] @ self.axis_goal[:2])
            err = (err + np.pi / 2) % np.pi - np.pi / 2   # the two fingers are interchangeable
            a[5] = np.clip(0.8 * err / 0.5, -1.0, 1.0) if abs(err) > 0.02 else 0.0
        elif phase == "lift":
            a[2] = 0.4
        return a


GRIPPER_SPAN_M = 0.065  # objects wider than this on their narrow side are grasped at their rim


def make_probe(m: mujoco.MjModel, qpos: np.ndarray, spec: dict, robot: dict, target: str | None = None) -> Probe:
    """A probe for the goal's first item (or `target`, a free body; for goals without an item: the free
    object nearest to the EEF), planned at `qpos`. The object's collision geoms give its horizontal
    extent along its principal axes: an object that fits the gripper is grasped at the centre of that
    box, across its narrow side; a wider one (a bowl, a plate) 1.5 cm below its top on the side nearest
    the EEF, across its wall, without turning."""
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    mujoco.mj_kinematics(m, d)
    site = _id(m, mujoco.mjtObj.mjOBJ_SITE, robot["eef_site"])
    eef, rot = d.site_xpos[site].copy(), d.site_xmat[site].reshape(3, 3).copy()
    names = free_bodies(m)
    if target is None:
        items = [p["item"] for p in spec["predicates"] if p.get("item") in names]
        if items:
            target = items[0]
        else:
            ids = [_id(m, mujoco.mjtObj.mjOBJ_BODY, n) for n in names]
            target = names[int(np.argmin(np.linalg.norm(d.xpos[ids] - eef, axis=1)))]
    if target not in names:
        raise ValueError(f"probe target {target!r} is not a free body; free bodies: {names}")
    b = _id(m, mujoco.mjtObj.mjOBJ_BODY, target)
    geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] == b and (m.geom_contype[g] or m.geom_conaffinity[g])]
    geoms = geoms or [g for g in range(m.ngeom) if m.geom_bodyid[g] == b]
    signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
    pts = np.concatenate([d.geom_xpos[g] + (m.geom_aabb[g, :3] + signs * m.geom_aabb[g, 3:])
                          @ d.geom_xmat[g].reshape(3, 3).T for g in geoms])  # corners of each geom's box
    axis = d.xaxis[_id(m, mujoco.mjtObj.mjOBJ_JOINT, robot["gripper_joints"][0])].copy()
    axis_local = rot.T @ axis
    xy = pts[:, :2] - pts[:, :2].mean(0)
    _, vecs = np.linalg.eigh(xy.T @ xy)
    narrow = vecs[:, 0]                              # smallest spread
    proj = xy @ vecs                                 # [n, 2] along (narrow, long)
    mid = pts[:, :2].mean(0) + vecs @ (0.5 * (proj.min(0) + proj.max(0)))
    width = float(np.ptp(proj[:, 0]))
    zlo, zhi = pts[:, 2].min(), pts[:, 2].max()
    if width <= GRIPPER_SPAN_M:
        goal = np.array([narrow[0], narrow[1], 0.0])
        grasp = np.array([mid[0], mid[1], 0.5 * (zlo + zhi)])
    else:
        goal = np.array([axis[0], axis[1], 0.0]) / np.linalg.norm(axis[:2])
        centre = np.array([*(0.5 * (pts[:, :2].min(0) + pts[:, :2].max(0))), 0.0])
        half = 0.5 * np.ptp(pts[:, :2] @ goal[:2])
        side = 1.0 if (eef - centre)[:2] @ goal[:2] >= 0 else -1.0
        grasp = centre + side * (half - 0.012) * goal
        grasp[2] = zhi - 0.015
    return Probe(target=target, grasp_offset=grasp - d.xpos[b], axis_local=axis_local, axis_goal=goal)


def check_actions(actions: np.ndarray) -> np.ndarray:
    a = np.asarray(actions, np.float64)
    if a.ndim != 2 or a.shape[1] != ACTION_DIM:
        raise ValueError(f"actions must have shape (steps, {ACTION_DIM}), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"actions contain NaN or inf (first at step {int(np.flatnonzero(~np.isfinite(a).all(1))[0])})")
    if np.abs(a).max(initial=0.0) > 1.0 + 1e-6:
        raise ValueError(f"actions must lie in [-1, 1] (max |a| = {np.abs(a).max():.3g})")
    return a


# ---------------------------------------------------------------------------------------------
# The three simulators
# ---------------------------------------------------------------------------------------------

class MjxRunner:
    """One world of a `LiberoEnv` stepped from the host, so a closed-loop source sees every step."""

    def __init__(self, env, task: int):
        if task not in env.task_ids:
            raise ValueError(f"task {task} is not in this env (tasks {list(env.task_ids)})")
        self.env, self.pos = env, env.task_ids.index(task)
        self.spec = env.specs[self.pos]
        self.objects = free_bodies(env.mj_model)
        self.readout = Readout(env.mj_model, self.spec, self.objects, env.robot["eef_site"])
        pos, ro = self.pos, self.readout
        table, site, obj_ids = ro.table, ro.site, jnp.asarray(ro.obj_ids)

        def reset(flat, init_index):
            return jax.vmap(lambda f: env.settle(env.reset_to(f, pos, init_index, 0)))(flat[None])

        def read(state):
            d, impl = state.data, state.data._impl
            valid = jnp.arange(impl.contact__geom.shape[0]) < impl.nacon[0]
            pairs = predicates.batched_contact_pairs(table, impl.contact__geom, impl.contact__worldid, valid, 1)[0]
            atoms = predicates.atoms(table, 0, d.xpos[0], d.site_xpos[0], d.site_xmat[0], d.qpos[0], pairs)
            return {"eef": d.site_xpos[0, site], "eef_rot": d.site_xmat[0, site].reshape(3, 3),
                    "objects": d.xpos[0, obj_ids], "pairs": pairs, "atoms": atoms, "qpos": d.qpos[0]}

        self._reset, self._read = jax.jit(reset), jax.jit(read)
        self._step = jax.jit(jax.vmap(env.physics_step))

    def init_state(self, init_index: int) -> np.ndarray:
        return np.asarray(self.env.init_states[self.pos, init_index], np.float64)

    def start(self, flat_state: np.ndarray, init_index: int = 0):
        """The settled state (LIBERO's protocol) and its readout."""
        state = self._reset(jnp.asarray(flat_state, jnp.float32), init_index)
        return state, self._host(self._read(state))

    def run(self, flat_state: np.ndarray, source: ActionSource | Callable[..., ActionSource], steps: int,
            init_index: int = 0, after_success: int | None = None) -> tuple[Trace, np.ndarray]:
        """Settle, then up to `steps` actions from `source` (or from `source(runner, state, readout)`, a
        factory that sees the settled state, e.g. `make_probe`); with `after_success` = k, stop k steps
        after the first success (LIBERO's evaluation ends an episode there). Returns the trace and actions."""
        t0 = time.perf_counter()
        state, r = self.start(flat_state, init_index)
        if not hasattr(source, "name"):
            source = source(self, state, r)
        rows, actions = [r], []
        t_first, succeeded = None, (0 if r["atoms"].all() else None)
        for t in range(steps):
            a = np.asarray(source(t, self._view(state, r)), np.float64)
            check_actions(a[None])
            actions.append(a)
            state = self._step(state, jnp.asarray(a, jnp.float32)[None])
            r = self._host(self._read(state))
            rows.append(r)
            t_first = t_first or time.perf_counter() - t0
            if succeeded is None and r["atoms"].all():
                succeeded = t + 1
            if after_success is not None and succeeded is not None and t + 1 - succeeded >= after_success:
                break
        if bool(np.asarray(state.error).any()):
            raise ValueError("a non-finite action reached the MJX env")
        wall = time.perf_counter() - t0
        acts = np.array(actions).reshape(len(actions), ACTION_DIM)
        return _stack("mjx", rows, wall, first_step_s=t_first, source=source.name), acts

    def _host(self, r: dict) -> dict[str, np.ndarray]:
        r = jax.device_get(r)
        return {"eef": np.asarray(r["eef"], np.float64), "objects": np.asarray(r["objects"], np.float64),
                "contacts": self.readout.touching(np.asarray(r["pairs"])),
                "atoms": np.asarray(r["atoms"])[:self.readout.num_atoms], "qpos": np.asarray(r["qpos"], np.float64),
                "eef_rot": np.asarray(r["eef_rot"], np.float64)}

    def _view(self, state, r: dict) -> dict[str, Any]:
        return {"eef": r["eef"], "eef_rot": r["eef_rot"], "objects": dict(zip(self.objects, r["objects"])),
                "state": state, "qpos": r["qpos"]}


def run_cpu(model: mujoco.MjModel, robot: dict, spec: dict, objects: Sequence[str], flat_state: np.ndarray,
            actions: np.ndarray, sim: str = "cpu") -> Trace:
    """Replay in CpuOSCEnv (float64 CPU MuJoCo + our controller) on `model` with the task's fixture poses."""
    from mjx_tasks.cpu_reference import CpuOSCEnv

    actions = check_actions(actions)
    t0 = time.perf_counter()
    env = CpuOSCEnv(model, robot, spec.get("fixture_poses"))
    ro = Readout(env.model, spec, objects, robot["eef_site"])
    env.reset_to(flat_state)
    for _ in range(SETTLE_STEPS):
        env.step(np.asarray(SETTLE_ACTION))
    rows = [ro.read(env.data)]
    for a in actions:
        env.step(a)
        rows.append(ro.read(env.data))
    return _stack(sim, rows, time.perf_counter() - t0)


class ReferenceRunner:
    """The reference LIBERO `ControlEnv` of one task, reused across replays (each replay resets it)."""

    def __init__(self, suite: str, task: int):
        from mjx_tasks import reference

        self.suite, self.task = suite, task
        self.env, info = reference.make_env(suite, task)
        self.init_states = np.asarray(info["init_states"], np.float64)

    def close(self) -> None:
        self.env.close()

    def run(self, spec: dict, objects: Sequence[str], eef_site: str, flat_state: np.ndarray, actions: np.ndarray,
            expected_body_pose: tuple[np.ndarray, np.ndarray] | None = None) -> Trace:
        """LIBERO's protocol, then `actions`. `expected_body_pose` = (body_pos, body_quat) of our model with
        the task's fixture poses: the reference's must match (fixtures it drew elsewhere are overwritten with
        ours and listed in the trace's extra["fixtures_copied"]; any other body differing is an error)."""
        from mjx_tasks import reference

        actions = check_actions(actions)
        e = self.env.env
        t0 = time.perf_counter()
        with contextlib.redirect_stdout(io.StringIO()):
            self.env.seed(0)
            self.env.reset()
        m = e.sim.model._model
        copied, err = [], 0.0
        if expected_body_pose is not None:
            copied, err = _match_bodies(m, *expected_body_pose, spec.get("fixture_poses", {}))
        ro = Readout(m, spec, objects, eef_site)
        goal = e.parsed_problem["goal_state"]
        with contextlib.redirect_stdout(io.StringIO()):
            reference.set_state(self.env, flat_state)
            for _ in range(SETTLE_STEPS):
                self.env.step(np.asarray(SETTLE_ACTION))
        rows, ours, success = [], [], []

        def record():
            r = ro.read(e.sim.data._data)
            ours.append(r["atoms"])
            r["atoms"] = np.array([bool(e._eval_predicate(atom)) for atom in goal])  # LIBERO's verdict
            rows.append(r)
            success.append(bool(e._check_success()))

        record()
        for a in actions:
            self.env.step(a)
            record()
        return _stack("reference", rows, time.perf_counter() - t0, success=success, fixtures_copied=copied,
                      fixture_pose_err=err, our_atoms=np.array(ours, bool))


def _match_bodies(m: mujoco.MjModel, pos: np.ndarray, quat: np.ndarray, fixtures: dict) -> tuple[list[str], float]:
    if pos.shape != m.body_pos.shape:
        raise ValueError(f"the reference model has {m.nbody} bodies, ours {len(pos)}: not the same scene")
    diff = np.maximum(np.abs(m.body_pos - pos).max(1), np.abs(m.body_quat - quat).max(1))
    moved = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, int(b)) for b in np.flatnonzero(diff > 1e-9)]
    stray = [n for n in moved if n not in fixtures]
    if stray:
        raise ValueError(f"bodies {stray} sit elsewhere in the reference than in our scene model (not fixtures "
                         "the reference places at reset): the scene cache is stale")
    for n in moved:  # the reference drew other fixture poses than the seed-0 ones in the cache: use ours
        b = _id(m, mujoco.mjtObj.mjOBJ_BODY, n)
        m.body_pos[b], m.body_quat[b] = pos[b], quat[b]
    return moved, float(diff.max(initial=0.0))


@functools.lru_cache(maxsize=2)
def raw_model(scene_id: str) -> mujoco.MjModel | None:
    """The scene compiled from its exported XML without our edits (None where only the bundle travelled)."""
    from mjx_tasks import scene

    xml = paths.scene_dir() / scene_id / "scene.xml"
    return scene.build_model(xml.read_text(), scene.RAW) if xml.exists() else None


def body_pose_with_fixtures(m: mujoco.MjModel, fixtures: dict) -> tuple[np.ndarray, np.ndarray]:
    pos, quat = m.body_pos.copy(), m.body_quat.copy()
    for name, pose in fixtures.items():
        b = _id(m, mujoco.mjtObj.mjOBJ_BODY, name)
        pos[b], quat[b] = pose["pos"], pose["quat"]
    return pos, quat


# ---------------------------------------------------------------------------------------------
# Comparison
# ---------------------------------------------------------------------------------------------

def _first(mask: np.ndarray) -> int | None:
    i = np.flatnonzero(mask)
    return int(i[0]) if len(i) else None


def compare(a: Trace, b: Trace, objects: Sequence[str], eef_tol: float = EEF_TOL_M,
            obj_tol: float = OBJ_TOL_M) -> dict[str, Any]:
    """Per-step and summary differences of two traces of the same action sequence."""
    if a.eef.shape != b.eef.shape or a.objects.shape != b.objects.shape or a.atoms.shape != b.atoms.shape:
        raise ValueError(f"traces differ in shape: {a.sim} {a.objects.shape} vs {b.sim} {b.objects.shape}")
    eef = np.linalg.norm(a.eef - b.eef, axis=-1)
    obj = np.linalg.norm(a.objects - b.objects, axis=-1)                    # [S+1, O]
    obj_max = obj.max(axis=1) if obj.size else np.zeros(len(eef))
    contact_ok = (a.contacts == b.contacts).all(axis=1)
    atoms_ok = (a.atoms == b.atoms).all(axis=1)
    success_ok = a.success == b.success
    div = {"eef": _first(eef > eef_tol), "objects": _first(obj_max > obj_tol),
           "contacts": _first(~contact_ok), "atoms": _first(~atoms_ok)}
    firsts = [v for v in div.values() if v is not None]
    sa, sb = _first(a.success), _first(b.success)
    end = obj[-1] if obj.size else np.zeros(0)
    return {
        "pair": f"{a.sim}-{b.sim}", "steps": a.steps,
        "eef_err_step0_m": float(eef[0]), "eef_err_max_m": float(eef.max()), "eef_err_end_m": float(eef[-1]),
        "obj_err_step0_m": float(obj_max[0]), "obj_err_max_m": float(obj_max.max()),
        "obj_err_end_m": float(obj_max[-1]),
        "obj_err_end_median_m": float(np.median(end)) if end.size else 0.0,
        "obj_err_end_per_object_m": {n: float(x) for n, x in zip(objects, end)},
        "worst_object": objects[int(np.argmax(end))] if end.size else None,
        "contact_agree": float(contact_ok.mean()), "atoms_agree": float(atoms_ok.mean()),
        "success_step_agree": float(success_ok.mean()),
        # LIBERO's evaluation ends an episode at its first success: compare that, not the last step.
        "success": [sa is not None, sb is not None], "first_success_step": [sa, sb],
        "success_agree": (sa is not None) == (sb is not None),
        "first_divergence_step": min(firsts) if firsts else None, "divergence": div,
        "per_step": {"eef_err_m": _round(eef), "obj_err_m": _round(obj_max),
                     "contact_agree": contact_ok.astype(int).tolist(), "success": [a.success.astype(int).tolist(),
                                                                                   b.success.astype(int).tolist()]},
    }


def _round(x: np.ndarray) -> list[float]:
    return [float(f"{v:.3g}") for v in np.asarray(x, float)]


# ---------------------------------------------------------------------------------------------
# One episode, end to end
# ---------------------------------------------------------------------------------------------

def episode(runner: MjxRunner, ref: ReferenceRunner | None, init_index: int, steps: int,
            source: ActionSource | Callable[..., ActionSource] | None = None, *, cpu: bool = True,
            flat_state: np.ndarray | None = None, ref_state: np.ndarray | None = None,
            after_success: int | None = None, eef_tol: float = EEF_TOL_M, obj_tol: float = OBJ_TOL_M
            ) -> dict[str, Any]:
    """Record `source`'s actions in MJX (default: the probe), replay them in the reference and in CpuOSCEnv,
    and compare. `ref_state` replaces the reference's start state (to check that a wrong replay is caught);
    `after_success`: see MjxRunner.run."""
    env = runner.env
    flat = runner.init_state(init_index) if flat_state is None else np.asarray(flat_state, np.float64)
    source = probe_factory() if source is None else source
    mjx_trace, actions = runner.run(flat, source, steps, init_index, after_success)
    ours = Ours(env.config.suite, int(env.task_ids[runner.pos]), env.scene_id, env.mj_model, env.robot, runner.spec,
                list(runner.objects))
    out = replay_against(ours, init_index, flat, actions, mjx_trace, ref, cpu=cpu, ref_state=ref_state,
                         check_init=flat_state is None, eef_tol=eef_tol, obj_tol=obj_tol)
    out["steps_requested"] = steps
    return out


@dataclass(frozen=True)
class Ours:
    """Our side of one task, as a replay needs it: the scene model the MJX env ran, its robot and goal spec,
    and the free bodies compared (in the recording's order)."""
    suite: str
    task: int
    scene_id: str
    model: mujoco.MjModel
    robot: dict
    spec: dict
    objects: list[str]


def replay_against(ours: Ours, init_index: int, flat: np.ndarray, actions: np.ndarray, mjx_trace: Trace,
                   ref: ReferenceRunner | None, *, cpu: bool = True, ref_state: np.ndarray | None = None,
                   check_init: bool = True, eef_tol: float = EEF_TOL_M, obj_tol: float = OBJ_TOL_M,
                   jitter: int = 0, jitter_sigma: float = fidelity_floor.JITTER_SIGMA_M) -> dict[str, Any]:
    """Replay the MJX run's actions open loop in the reference and in CpuOSCEnv (edited and raw scene) and
    compare every pair. `ref_state` replaces the reference's start state (to check that a wrong replay is
    caught); `check_init`: the reference's own init state must equal `flat`. `jitter` > 0 (with `cpu`):
    that many more CPU replays from the init state with the free objects' x, y moved by N(0,
    `jitter_sigma`), summarized in out["jitter"] (mjx_tasks.fidelity_floor)."""
    spec, objects = ours.spec, ours.objects
    if ref is not None and check_init and not np.array_equal(ref.init_states[init_index], flat):
        raise ValueError(f"init state {init_index} of the cache differs from LIBERO's: re-export the task")
    traces = {"mjx": mjx_trace}
    if cpu:
        traces["cpu"] = run_cpu(ours.model, ours.robot, spec, objects, flat, actions)
        raw = raw_model(ours.scene_id)
        if raw is not None:  # the unedited scene: separates our scene edits from our controller
            traces["cpu_raw"] = run_cpu(raw, ours.robot, spec, objects, flat, actions, sim="cpu_raw")
        # The sensitivity floor: the same float64 replay from the init state rounded to float32, as MJX
        # loads it. Contact-rich episodes amplify a 1e-8 m change into mm; MJX errors of that size are not
        # attributable to MJX-warp's physics.
        traces["cpu_f32"] = run_cpu(ours.model, ours.robot, spec, objects, flat.astype(np.float32).astype(np.float64),
                                    actions, sim="cpu_f32")
    floor = None
    if cpu and jitter > 0:
        floor = fidelity_floor.jitter_floor(
            lambda f: run_cpu(ours.model, ours.robot, spec, objects, f, actions, sim="cpu_jitter"), ours.model,
            flat, traces["cpu"], mjx_trace, jitter, jitter_sigma)
    if ref is not None:
        expected = body_pose_with_fixtures(ours.model, spec.get("fixture_poses", {}))
        traces["reference"] = ref.run(spec, objects, ours.robot["eef_site"], flat if ref_state is None else ref_state,
                                      actions, expected)
    if len(traces) < 2:
        raise ValueError("nothing to compare the MJX run with: enable the CPU or the reference replay")
    # mjx-cpu: MJX-warp physics; cpu-cpu_raw: our scene edits; cpu_raw-reference: our controller;
    # cpu_f32-cpu: how far float32 rounding of the init state alone carries the same replay.
    pairs = [("mjx", "reference"), ("cpu", "reference"), ("cpu_raw", "reference"), ("mjx", "cpu"), ("cpu", "cpu_raw"),
             ("cpu_f32", "cpu")]
    comps = {f"{x}-{y}": compare(traces[x], traces[y], objects, eef_tol, obj_tol)
             for x, y in pairs if x in traces and y in traces}
    out: dict[str, Any] = {"suite": ours.suite, "task": ours.task, "init_index": int(init_index),
                           "steps": len(actions), "steps_requested": len(actions),
                           "source": mjx_trace.extra.get("source", "recorded"), "objects": list(objects),
                           "comparisons": comps, "wall_s": {k: round(t.wall_s, 2) for k, t in traces.items()},
                           "mjx_first_step_s": mjx_trace.extra.get("first_step_s")}
    if "reference" in traces:
        r = traces["reference"]
        out["fixtures_copied"] = r.extra["fixtures_copied"]
        out["ref_fixture_pose_err"] = r.extra["fixture_pose_err"]
        # Our predicates on the reference's own state vs LIBERO's verdict: isolates the predicate code.
        out["predicates_agree_on_reference"] = float((r.extra["our_atoms"] == r.atoms).all(axis=1).mean())
    headline = comps.get("mjx-reference") or comps.get("mjx-cpu")
    out.update({k: headline[k] for k in ("success_agree", "eef_err_max_m", "obj_err_end_m", "obj_err_end_median_m",
                                         "obj_err_end_per_object_m", "first_divergence_step")})
    out["reference_sim"] = "reference" if "mjx-reference" in comps else "cpu"
    if floor is not None:
        out["jitter"] = floor
    out["traces"], out["actions"] = traces, actions  # dropped from JSON records; kept for callers
    return out


# ---------------------------------------------------------------------------------------------
# Replaying recordings made elsewhere (fidelity_record: MJX on the GPU machine, which has no LIBERO)
# ---------------------------------------------------------------------------------------------

@functools.lru_cache(maxsize=8)
def ours_for(suite: str, task: int, scene_id: str) -> Ours:
    """Our scene model (with the env's default edits), robot and goal spec of a task, from the cache."""
    from mjx_tasks import scene
    from mjx_tasks.env import _load_task

    spec = _load_task(suite, task)
    if spec["scene"] != scene_id:
        raise ValueError(f"{suite} task {task} uses scene {spec['scene']} in this cache, the recording {scene_id}")
    model = scene.load_model(scene_id)
    return Ours(suite, task, scene_id, model, scene.robot_spec(scene_id), spec, free_bodies(model))


def recorded_trace(ep: Episode, ours: Ours) -> Trace:
    """The MJX trajectory of a recording as a Trace over the task's own atoms and contact terms."""
    if list(ep.object_names) != ours.objects:
        raise ValueError(f"the recording's free bodies {ep.object_names} are not this scene's {ours.objects}")
    ro = Readout(ours.model, ours.spec, ours.objects, ours.robot["eef_site"])
    atoms = np.asarray(ep.atoms[:, :ro.num_atoms], bool)
    return Trace(sim="mjx", eef=ep.eef, objects=ep.objects, contacts=np.asarray(ep.contacts[:, ro.contact_atoms], bool),
                 atoms=atoms, success=atoms.all(axis=1), wall_s=float(ep.meta.get("batch_wall_s", 0.0)),
                 extra={"source": ep.source})


def replay_recordings(files: Sequence[str | Path], out: str | Path, *, cpu: bool = True, reference: bool = True,
                      argv: Sequence[str] = (), eef_tol: float = EEF_TOL_M, obj_tol: float = OBJ_TOL_M,
                      log: Callable[[str], None] = print, jitter: int = 0,
                      only: Callable[[Episode], bool] | None = None) -> list[dict]:
    """Replay every episode of the recordings; one JSON line per episode is appended to `out` as it
    finishes. A record's `device` is where MJX ran; `replay_device` where the replays ran. `jitter`: see
    replay_against; `only`: replay just the episodes it accepts."""
    from mjx_tasks import fidelity_record

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    records: list[dict] = []
    ref: ReferenceRunner | None = None
    try:
        for f in files:
            episodes, header = fidelity_record.load(f)
            for ep in episodes:
                if only is not None and not only(ep):
                    continue
                ours = ours_for(ep.suite, ep.task, ep.scene)
                if reference and (ref is None or (ref.suite, ref.task) != (ep.suite, ep.task)):
                    if ref is not None:
                        ref.close()
                    ref = ReferenceRunner(ep.suite, ep.task)
                res = replay_against(ours, ep.init_index, ep.flat_state, ep.actions, recorded_trace(ep, ours),
                                     ref if reference else None, cpu=cpu, eef_tol=eef_tol, obj_tol=obj_tol,
                                     jitter=jitter)
                res["mjx_first_success_step"] = ep.first_success_step
                log(format_table(res))
                rec = to_record(res, argv)
                rec.update(device=ep.meta.get("device", "unknown"), replay_device="cpu (" + _device() + ")",
                           date=ep.meta.get("date", rec["date"]), replay_date=rec["date"],
                           # The GPU machine's copy of the tree may have no .git: then the replay's commit.
                           git_commit=header.get("git_commit") if header.get("git_commit", "unknown") != "unknown"
                           else rec["git_commit"], replay_git_commit=rec["git_commit"],
                           command=header.get("command", ""), replay_command=rec["command"],
                           mjx_batch={k: ep.meta.get(k) for k in ("batch_worlds", "batch_wall_s",
                                                                  "batch_first_block_s", "steps_cap", "after_success")},
                           recording=str(f))
                records.append(rec)
                with out.open("a") as fh:  # one line per finished episode
                    fh.write(json.dumps(rec) + "\n")
    finally:
        if ref is not None:
            ref.close()
    log(f"{len(records)} record(s) appended to {out}")
    return records


def summarize(records: Sequence[dict]) -> dict[str, Any]:
    """The issue's headline numbers over records: success agreement and end-of-episode object error."""
    if not records:
        raise ValueError("no fidelity records to summarize")
    end = np.array([r["obj_err_end_m"] for r in records])
    by_suite = {}
    for s in sorted({r["suite"] for r in records}):
        rs = [r for r in records if r["suite"] == s]
        by_suite[s] = {"episodes": len(rs), "success_agree": float(np.mean([r["success_agree"] for r in rs])),
                       "obj_err_end_median_m": float(np.median([r["obj_err_end_m"] for r in rs])),
                       "obj_err_end_max_m": float(np.max([r["obj_err_end_m"] for r in rs]))}
    return {"episodes": len(records), "success_agree": float(np.mean([r["success_agree"] for r in records])),
            "obj_err_end_median_m": float(np.median(end)), "obj_err_end_max_m": float(end.max()),
            "eef_err_max_median_m": float(np.median([r["eef_err_max_m"] for r in records])),
            # Over the records that replayed the reference (None where none did, e.g. --no-reference).
            "reference_success_rate": (float(np.mean(ref_ok)) if (ref_ok := [
                r["comparisons"]["mjx-reference"]["success"][1] for r in records
                if "mjx-reference" in r["comparisons"]]) else None),
            "mjx_success_rate": float(np.mean([r["comparisons"][next(iter(r["comparisons"]))]["success"][0]
                                               for r in records])),
            "by_suite": by_suite, "jitter_floor": fidelity_floor.summarize_floor(list(records)),
            # Context for the MJX numbers: the same statistic for other pairs, where the records have them.
            "pairs_obj_err_end_median_m": {p: float(np.median(v)) for p, v in _pair_values(records, "obj_err_end_m").items()}}


def _pair_values(records: Sequence[dict], key: str) -> dict[str, list[float]]:
    out: dict[str, list[float]] = {}
    for r in records:
        for p, c in r["comparisons"].items():
            out.setdefault(p, []).append(c[key])
    return out


# ---------------------------------------------------------------------------------------------
# Command line: python eval.py fidelity ...
# ---------------------------------------------------------------------------------------------

def parse_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="eval.py fidelity", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suite", default="libero_spatial")
    p.add_argument("--task", type=int, default=0)
    p.add_argument("--init", default="0", help="init-state indices, e.g. '0' or '0,3-5'")
    p.add_argument("--steps", type=int, default=None, help="control steps after settling (default: 60, or all "
                   "of --actions)")
    p.add_argument("--actions", default=None, help="a recorded [steps, 7] .npy to replay instead of the probe")
    p.add_argument("--source", default="probe", choices=["probe", "expert"], help="closed-loop action source in MJX")
    p.add_argument("--target", default=None, help="free body the probe grasps (default: the goal's first item)")
    p.add_argument("--no-cpu", action="store_true", help="skip the CpuOSCEnv replay")
    p.add_argument("--no-reference", action="store_true", help="skip the LIBERO replay (MJX vs CpuOSCEnv only)")
    p.add_argument("--after-success", type=int, default=5,
                   help="stop this many steps after the MJX run first succeeds, as LIBERO's evaluation ends an "
                        "episode at success (-1: run all --steps)")
    p.add_argument("--eef-tol", type=float, default=EEF_TOL_M)
    p.add_argument("--obj-tol", type=float, default=OBJ_TOL_M)
    p.add_argument("--save-actions", default=None,
                   help="directory for the recorded actions (<suite>_<task>_<init>.npy)")
    p.add_argument("--out", default="runs/fidelity.jsonl", help="JSON-lines file the records are appended to")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> list[dict] | dict:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in SUBCOMMANDS:
        return SUBCOMMANDS[argv[0]](argv)
    a = parse_args(argv)
    suite = get_suite(a.suite)
    parse_tasks(str(a.task), suite)
    actions = None if a.actions is None else check_actions(np.load(a.actions))
    steps = a.steps if a.steps is not None else (len(actions) if actions is not None else 60)
    if steps < 0 or (actions is not None and steps > len(actions)):
        raise SystemExit(f"--steps must be in 0..{len(actions) if actions is not None else 'any'}, got {steps}")
    runner = runner_for(a.suite, a.task)
    inits = parse_tasks(a.init, dataclasses.replace(suite, num_tasks=runner.env.num_init_states))
    ref = None if a.no_reference else ReferenceRunner(a.suite, a.task)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    records = []
    try:
        for k in inits:
            if actions is not None:
                source = Recorded(actions[:steps])
            else:
                source = _expert_source(runner) if a.source == "expert" else probe_factory(a.target)
            res = episode(runner, ref, k, steps, source, cpu=not a.no_cpu, eef_tol=a.eef_tol, obj_tol=a.obj_tol,
                          after_success=None if a.after_success < 0 else a.after_success)
            if a.save_actions:
                d = Path(a.save_actions)
                d.mkdir(parents=True, exist_ok=True)
                np.save(d / f"{a.suite}_{a.task:02d}_{k:02d}.npy", res["actions"])
            print(format_table(res))
            records.append(to_record(res, argv))
            with out.open("a") as f:  # one line per finished episode
                f.write(json.dumps(records[-1]) + "\n")
    finally:
        if ref is not None:
            ref.close()
    print(f"{len(records)} record(s) appended to {out}")
    return records


def record_main(argv: list[str]) -> list[dict]:
    """`fidelity record`: the MJX half, batched per scene (GPU or CPU; needs no LIBERO packages)."""
    from mjx_tasks import fidelity_record

    p = argparse.ArgumentParser(prog="eval.py fidelity record", description=fidelity_record.__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suite", default="libero_spatial")
    p.add_argument("--tasks", default="0-4", help="task indices, e.g. '0-4' (each with every --init)")
    p.add_argument("--init", default="0", help="init-state indices, e.g. '0' or '0-4'")
    p.add_argument("--steps", type=int, default=None, help="cap on control steps after settling (default: horizon)")
    p.add_argument("--after-success", type=int, default=5, help="steps recorded after an episode's first success")
    p.add_argument("--source", default="expert", choices=["expert", "zero", "random"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="the .npz (default runs/fidelity/<suite>.npz)")
    a = p.parse_args(argv[1:])
    suite = get_suite(a.suite)
    tasks = parse_tasks(a.tasks, suite)
    inits = [int(i) for i in parse_tasks(a.init, dataclasses.replace(suite, num_tasks=10 ** 6))]
    if a.steps is not None and a.steps < 1:
        raise SystemExit(f"--steps must be >= 1, got {a.steps}")
    out = Path(a.out or f"runs/fidelity/{a.suite}.npz")
    eps = fidelity_record.record(a.suite, [(t, i) for t in tasks for i in inits], out, steps=a.steps,
                                 after_success=a.after_success, source=a.source, seed=a.seed,
                                 command="python eval.py fidelity " + " ".join(argv), git_commit=paths.git_commit())
    print(f"{len(eps)} episode(s) written to {out}")
    return [{"task": e.task, "init_index": e.init_index, "steps": e.steps, "first_success_step": e.first_success_step}
            for e in eps]


def replay_main(argv: list[str]) -> list[dict]:
    """`fidelity replay`: the CPU half, reading recordings; appends one record per episode."""
    p = argparse.ArgumentParser(prog="eval.py fidelity replay")
    p.add_argument("recordings", nargs="+", help=".npz files written by `fidelity record`")
    p.add_argument("--out", default="bench/results/fidelity.jsonl")
    p.add_argument("--no-cpu", action="store_true", help="skip the CpuOSCEnv replays (reference only)")
    p.add_argument("--no-reference", action="store_true", help="skip the LIBERO replay (MJX vs CpuOSCEnv only)")
    p.add_argument("--eef-tol", type=float, default=EEF_TOL_M)
    p.add_argument("--obj-tol", type=float, default=OBJ_TOL_M)
    p.add_argument("--jitter", type=int, default=0, help="N more CPU replays per episode from the init state with "
                   "the free objects' x, y moved by N(0, 10 um): tells chaotic episodes from systematic errors")
    p.add_argument("--tasks", default=None, help="replay only these task indices of the recordings, e.g. '4,5'")
    a = p.parse_args(argv[1:])
    if a.jitter < 0 or (a.jitter and a.no_cpu):
        raise SystemExit("--jitter needs the CPU replays (no --no-cpu) and a count >= 0")
    tasks = None if a.tasks is None else {int(t) for t in parse_tasks(a.tasks, dataclasses.replace(
        get_suite("libero_spatial"), num_tasks=10 ** 6))}
    missing = [f for f in a.recordings if not Path(f).exists()]
    if missing:
        raise SystemExit(f"no such recording: {missing[0]}")
    recs = replay_recordings(a.recordings, a.out, cpu=not a.no_cpu, reference=not a.no_reference, argv=argv,
                             eef_tol=a.eef_tol, obj_tol=a.obj_tol, jitter=a.jitter,
                             only=None if tasks is None else (lambda ep: ep.task in tasks))
    print(format_summary(summarize(recs)))
    return recs


def report_main(argv: list[str]) -> dict:
    """`fidelity report`: the headline numbers over the records of a JSON-lines file (optionally filtered)."""
    p = argparse.ArgumentParser(prog="eval.py fidelity report")
    p.add_argument("records", nargs="?", default="bench/results/fidelity.jsonl")
    p.add_argument("--device", default=None, help="only records whose MJX device contains this (e.g. H100)")
    p.add_argument("--source", default=None, help="only records of this action source (e.g. expert)")
    a = p.parse_args(argv[1:])
    recs = [json.loads(line) for line in Path(a.records).read_text().splitlines() if line.strip()]
    recs = [r for r in recs if "success_agree" in r and (a.device is None or a.device in r.get("device", ""))
            and (a.source is None or r.get("source") == a.source)]
    summary = summarize(recs)
    print(format_summary(summary))
    return summary


def format_summary(s: dict[str, Any]) -> str:
    lines = [f"{'suite':<16}{'episodes':>9}{'success agree':>15}{'obj end median':>16}{'obj end max':>13}"]
    rows = [*s["by_suite"].items(), ("all", s)]
    for name, r in rows:
        lines.append(f"{name:<16}{r['episodes']:>9}{r['success_agree']:>15.0%}{1000 * r['obj_err_end_median_m']:>13.2f} mm"
                     f"{1000 * r['obj_err_end_max_m']:>10.2f} mm")
    ref = s["reference_success_rate"]
    lines.append(f"success rate: MJX {s['mjx_success_rate']:.0%}, reference "
                 f"{'- (not replayed)' if ref is None else f'{ref:.0%}'}")
    lines.append("median object error at the end, by pair: " + ", ".join(
        f"{p} {1000 * v:.2f} mm" for p, v in s["pairs_obj_err_end_median_m"].items()))
    f = s.get("jitter_floor")
    if f:
        lines.append(f"jitter floor: {f['chaotic']}/{f['episodes']} episodes chaotic (jittered CPU replays disagree on "
                     f"success); {f['success_disagree_within_floor']}/{f['success_disagree']} success disagreements of "
                     "MJX (with the reference, or the CPU replay without it) are reached by a jittered CPU replay")
    return "\n".join(lines)


SUBCOMMANDS: dict[str, Callable[[list[str]], Any]] = {"record": record_main, "replay": replay_main,
                                                     "report": report_main}


def probe_factory(target: str | None = None) -> Callable[..., Probe]:
    """A source factory for `MjxRunner.run`: the probe, planned on the settled MJX state."""
    return lambda runner, state, r: make_probe(runner.env.mj_model, r["qpos"], runner.spec, runner.env.robot, target)


@functools.lru_cache(maxsize=4)
def runner_for(suite: str, task: int) -> MjxRunner:
    """A one-world MJX runner of a task, kept per process: its jitted functions compile once."""
    from mjx_tasks.env import EnvConfig, LiberoEnv

    return MjxRunner(LiberoEnv(EnvConfig(suite=suite, tasks=(task,)), num_worlds=1), task)


def _expert_source(runner: MjxRunner) -> ActionSource:
    try:
        return ExpertSource(runner)
    except ImportError as e:
        raise SystemExit(f"--source expert needs mjx_tasks.expert ({e})") from None


class ExpertSource:
    """The scripted expert (mjx_tasks.expert) as a closed-loop source: its policy state lives here, its
    privileged observation is built from the MJX state, as the batched rollout would build it."""
    name = "expert"

    def __init__(self, runner: MjxRunner, seed: int = 0):
        self._act, self._init = _expert_fns(runner)
        self._key, self._pstate = jax.random.PRNGKey(seed), None

    def __call__(self, t: int, view: dict[str, Any]) -> np.ndarray:
        state = view["state"]
        if t == 0 or self._pstate is None:
            self._pstate = self._init(state.obs)
        self._key, k = jax.random.split(self._key)
        a, self._pstate = self._act(state, self._pstate, k)
        return np.asarray(a, np.float64)


@functools.lru_cache(maxsize=4)
def _expert_fns(runner: MjxRunner):
    from mjx_tasks import expert

    env = runner.env
    spec, goals = expert.expert_policy(env), env.goals

    def privileged(state) -> dict[str, jax.Array]:
        d, impl = state.data, state.data._impl
        n = d.qpos.shape[0]
        valid = jnp.arange(impl.contact__geom.shape[0]) < impl.nacon[0]
        pairs = predicates.batched_contact_pairs(goals, impl.contact__geom, impl.contact__worldid, valid, n)
        atoms = jax.vmap(lambda t, xp, sp, sm, q, p: predicates.atoms(goals, t, xp, sp, sm, q, p))(
            state.task, d.xpos, d.site_xpos, d.site_xmat, d.qpos, pairs)
        mat = lambda x: x.reshape(n, -1, 3, 3)  # noqa: E731
        obs = {"xpos": d.xpos, "xmat": mat(d.xmat), "site_xpos": d.site_xpos, "site_xmat": mat(d.site_xmat),
               "geom_xpos": d.geom_xpos, "geom_xmat": mat(d.geom_xmat), "qpos": d.qpos, "atoms": atoms,
               "task": state.task}
        missing = set(expert.PRIVILEGED_KEYS) - set(obs)
        if missing:
            raise ValueError(f"the expert reads privileged keys {sorted(missing)} that the fidelity tool does not build")
        return obs

    def act(state, pstate, key):
        actions, pstate = spec.fn(spec.params, {**state.obs, "privileged": privileged(state)}, pstate, key)
        return actions[0, 0], pstate

    return jax.jit(act), spec.init


def to_record(res: dict, argv: Sequence[str]) -> dict:
    rec = {k: v for k, v in res.items() if k not in ("traces", "actions")}
    # Per-step series only for the headline pair (MJX vs the reference): keeps a 500-step record small.
    head = "mjx-reference" if "mjx-reference" in rec["comparisons"] else "mjx-cpu"
    rec["comparisons"] = {k: (c if k == head else {n: v for n, v in c.items() if n != "per_step"})
                          for k, c in rec["comparisons"].items()}
    rec.update(device=_device(), date=datetime.date.today().isoformat(), git_commit=paths.git_commit(),
               command="python eval.py fidelity " + " ".join(argv))
    return rec


def format_table(res: dict) -> str:
    head = (f"{res['suite']} task {res['task']} init {res['init_index']}: {res['steps']} steps of {res['source']} "
            f"actions (wall {', '.join(f'{k} {v:.1f}s' for k, v in res['wall_s'].items())})")
    cols = f"{'pair':<18}{'eef@0':>9}{'eef max':>9}{'obj@0':>9}{'obj end':>9}{'obj max':>9}  {'contact':>7}" \
           f"{'success':>13}{'diverge@':>9}  worst object"
    lines = [head, cols, "-" * len(cols)]
    mm = lambda x: f"{1000 * x:9.3g}"  # noqa: E731
    for c in res["comparisons"].values():
        s = "/".join("-" if v is None else str(v) for v in c["first_success_step"])
        d = c["first_divergence_step"]
        lines.append(f"{c['pair']:<18}{mm(c['eef_err_step0_m'])}{mm(c['eef_err_max_m'])}{mm(c['obj_err_step0_m'])}"
                     f"{mm(c['obj_err_end_m'])}{mm(c['obj_err_max_m'])}  {c['contact_agree']:>6.0%} "
                     f"{s:>12}{'-' if d is None else d:>9}  {c['worst_object']}")
    lines.append("errors in mm; success = first success step of each run (- = none); diverge@ = first step where "
                 "eef/object/contact/atom tolerances are exceeded")
    lines.append("attribution: mjx-cpu = MJX-warp physics, cpu-cpu_raw = our scene edits, cpu_raw-reference = our "
                 "controller; cpu_f32-cpu = sensitivity floor (init state rounded to float32, CPU replay)")
    if res.get("jitter"):
        lines.append(fidelity_floor.format_floor(res["jitter"]))
    if "predicates_agree_on_reference" in res:
        lines.append(f"our predicates vs LIBERO's on the reference state: {res['predicates_agree_on_reference']:.0%} "
                     f"of steps agree; fixtures copied into the reference: {res['fixtures_copied'] or 'none'}")
    return "\n".join(lines)


def _device() -> str:
    return jax.devices()[0].device_kind


if __name__ == "__main__":
    main()
