"""Reference-side helpers for the predicate tests: LIBERO's verdicts, ours, and constructed states.

A state is the reference sim's qpos with some edits applied (a free body teleported, an articulated
joint set), followed by `sim.forward()`, so both evaluators read the same CPU-MuJoCo Data, contacts
included. Edits are generated from each compiled goal spec: around its target (touching, hovering,
beside, at the edges of the region box or window) and around its joint thresholds.
"""
from __future__ import annotations

import contextlib
import json
from dataclasses import dataclass
from typing import Any, Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjx_tasks.assets import paths, reference
from mjx_tasks.sim import predicates

# One edit: (qpos address, values written there) pairs, applied over a base qpos.
Edit = tuple[tuple[int, tuple[float, ...]], ...]
CONTACT_SLOTS = 256  # contact buffers are padded to a multiple of this (fewer recompiles)


def load_task(suite: str, index: int) -> dict[str, Any]:
    path = paths.task_dir(suite) / f"{index:02d}.json"
    if not path.exists():
        raise FileNotFoundError(f"{path} missing: run `python -m mjx_tasks.assets.export` first")
    return json.loads(path.read_text())


def label(spec: dict[str, Any]) -> str:
    """The predicate a spec implements: its kind, or the joint predicate (open / close / turnon ...)."""
    return spec["predicate"] if spec["kind"] == "joints" else spec["kind"]


@dataclass
class RefScene:
    env: Any                          # reference ControlEnv of tasks[0]
    suite: str
    tasks: list[int]                  # tasks sharing this scene model; tasks[0] is the env's own task
    specs: list[list[dict[str, Any]]]  # compiled goal specs per task, from the cache
    goals: list[list[list[str]]]      # BDDL goal atoms per task, as LIBERO parsed them
    table: predicates.GoalTable
    qpos0: np.ndarray
    evaluate: Callable[..., jax.Array]  # jitted: (geom, valid, xpos, site_xpos, site_xmat, qpos) -> [T, A]

    @property
    def model(self) -> mujoco.MjModel:
        return self.env.env.sim.model._model

    @property
    def data(self) -> mujoco.MjData:
        return self.env.env.sim.data._data


def open_scene(suite: str, tasks: list[int], init: int = 0) -> RefScene:
    """The reference env of `tasks[0]` at init state `init`, with one goal table over all `tasks`."""
    jsons = [load_task(suite, t) for t in tasks]
    if len({j["scene"] for j in jsons}) != 1:
        raise ValueError(f"{suite} tasks {tasks} do not share one scene model")
    env, info = reference.make_env(suite, tasks[0])
    reference.set_state(env, info["init_states"][init])
    own = [list(a) for a in env.env.parsed_problem["goal_state"]]
    if own != jsons[0]["goal"]:
        raise ValueError(f"cached goal of {suite} task {tasks[0]} differs from LIBERO's: {jsons[0]['goal']} vs {own}")
    specs = [j["predicates"] for j in jsons]
    table = predicates.build_table(env.env.sim.model._model, specs)
    return RefScene(env=env, suite=suite, tasks=list(tasks), specs=specs, goals=[j["goal"] for j in jsons],
                    table=table, qpos0=env.env.sim.data.qpos.copy(), evaluate=make_evaluator(table))


def make_evaluator(table: predicates.GoalTable) -> Callable[..., jax.Array]:
    T = table.kind.shape[0]

    @jax.jit
    def run(geom, valid, xpos, site_xpos, site_xmat, qpos):
        pairs = predicates.contact_pairs(table, geom, valid)
        return jnp.stack([predicates.atoms(table, t, xpos, site_xpos, site_xmat, qpos, pairs) for t in range(T)])

    return run


# ---------------------------------------------------------------------------------------------
# The two verdicts on the current sim state
# ---------------------------------------------------------------------------------------------

def libero_verdict(scene: RefScene) -> tuple[list[list[bool]], bool]:
    """LIBERO's answer per goal atom of every task, and `_check_success()` of the env's own task."""
    e = scene.env.env
    per_task = [[bool(e._eval_predicate(atom)) for atom in goal] for goal in scene.goals]
    return per_task, bool(e._check_success())


def contact_buffer(scene: RefScene, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The reference contacts padded with decoys: pairs of goal geoms that would count if not masked."""
    d = scene.data
    n = int(d.ncon)
    size = CONTACT_SLOTS * max(1, -(-n // CONTACT_SLOTS))
    tracked = np.flatnonzero(scene.table.geom_group >= 0)
    if len(tracked) == 0:  # a goal without contact terms: any geoms will do
        tracked = np.arange(scene.model.ngeom)
    geom = rng.choice(tracked, size=(size, 2)).astype(np.int32)
    geom[:n] = d.contact.geom[:n]
    return geom, np.arange(size) < n


def our_verdict(scene: RefScene, rng: np.random.Generator) -> tuple[list[list[bool]], list[bool]]:
    """Ours per goal atom of every task, and per task the AND over the whole padded atom row."""
    d = scene.data
    geom, valid = contact_buffer(scene, rng)
    out = np.asarray(scene.evaluate(geom, valid, d.xpos, d.site_xpos, d.site_xmat, d.qpos))
    return [[bool(x) for x in out[t, :len(s)]] for t, s in enumerate(scene.specs)], \
        [bool(np.all(row)) for row in out]


# ---------------------------------------------------------------------------------------------
# State construction
# ---------------------------------------------------------------------------------------------

def apply(q: np.ndarray, *edits: Edit) -> np.ndarray:
    q = q.copy()
    for edit in edits:
        for adr, vals in edit:
            q[adr:adr + len(vals)] = vals
    return q


def set_qpos(scene: RefScene, q: np.ndarray) -> None:
    d = scene.env.env.sim.data
    d.qpos[:] = q
    d.qvel[:] = 0.0
    scene.env.env.sim.forward()


def free_adr(m: mujoco.MjModel, body: str) -> int:
    """qpos address of the free joint that carries `body`."""
    b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body)
    if b < 0 or m.body_jntnum[b] != 1 or m.jnt_type[m.body_jntadr[b]] != mujoco.mjtJoint.mjJNT_FREE:
        raise ValueError(f"body {body!r} is not a free body")
    return int(m.jnt_qposadr[m.body_jntadr[b]])


def _move(adr: int, p) -> Edit:
    return ((adr, tuple(float(x) for x in p)),)


def contact_height(scene: RefScene, q: np.ndarray, adr: int, xy, item: str, other: str,
                   top: float, bottom: float, step: float = 0.002) -> float | None:
    """Lower the free body at `adr` over `xy` from `top`: the height where LIBERO first sees `item`
    touch `other` (bisected to 0.1 mm), or None if they never touch above `bottom`."""
    e = scene.env.env
    a, b = e.get_object(item), e.get_object(other)

    def touching(z):
        set_qpos(scene, apply(q, _move(adr, (xy[0], xy[1], z))))
        return e.check_contact(a, b)

    if touching(top):
        return None
    hi, z = top, top - step
    while z > bottom and not touching(z):
        hi, z = z, z - step
    if z <= bottom:
        return None
    lo = z
    while hi - lo > 1e-4:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if touching(mid) else (lo, mid)
    return lo


def _site(scene: RefScene, q: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray]:
    set_qpos(scene, q)
    i = mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_SITE, name)
    return scene.data.site_xpos[i].copy(), scene.data.site_xmat[i].reshape(3, 3).copy()


@contextlib.contextmanager
def rotated_site(scene: RefScene, site: str, angle: float, axis=(0.0, 0.0, 1.0)):
    """Temporarily turn a region site in its body frame (LIBERO reads the site frame from Data, as we do),
    so the region's matrix is not symmetric and R @ x and R.T @ x differ."""
    m = scene.model
    i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, site)
    if i < 0:
        raise ValueError(f"no site {site!r}")
    old, same = m.site_quat[i].copy(), int(m.site_sameframe[i])
    turn, new = np.zeros(4), np.zeros(4)
    mujoco.mju_axisAngle2Quat(turn, np.asarray(axis, float) / np.linalg.norm(axis), angle)
    mujoco.mju_mulQuat(new, turn, old)
    m.site_quat[i] = new
    m.site_sameframe[i] = 0  # else kinematics copies the body frame and ignores site_quat
    try:
        yield
    finally:
        m.site_quat[i], m.site_sameframe[i] = old, same
        scene.env.env.sim.forward()


def _touch_and_hover(scene, q, adr, xy, item, other, z_ref) -> list[Edit]:
    z = contact_height(scene, q, adr, xy, item, other, z_ref + 0.30, z_ref - 0.15)
    if z is None:
        return []
    return [_move(adr, (xy[0], xy[1], z - 0.001)), _move(adr, (xy[0], xy[1], z + 0.004))]


def variations(scene: RefScene, spec: dict[str, Any], q: np.ndarray) -> list[Edit]:
    """Edits that move the subject of one goal atom around its threshold, computed on base qpos `q`."""
    m = scene.model
    kind = spec["kind"]
    if kind == "joints":
        out = []
        for j in spec["joints"]:
            jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j["joint"])
            adr, t = int(m.jnt_qposadr[jid]), j["threshold"]
            values = [t + dt for dt in (-0.02, -1e-5, 0.0, 1e-5, 0.02)] + list(m.jnt_range[jid])
            out += [((adr, (v,)),) for v in values]
        return out
    adr = free_adr(m, spec["item"])
    out: list[Edit] = [()]  # the base itself: the item wherever it is
    if kind == "on_object":
        set_qpos(scene, q)
        ps = scene.data.xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, spec["support"])].copy()
        tol = spec["xy_tol"]
        for dxy in [(0, 0), (0.5 * tol, 0), (0, -(tol - 0.002)), (tol + 0.002, 0), (0, 2 * tol)]:
            out += _touch_and_hover(scene, q, adr, ps[:2] + dxy, spec["args"][0], spec["args"][1], ps[2])
        out.append(_move(adr, ps + (0, 0, -0.004)))  # item origin just below the support's
        return out
    s, R = _site(scene, q, spec["site"])
    size = np.asarray(spec["size"])
    if kind == "on_site":
        # LIBERO's window on d = R @ (item - site): size_z - 5 mm < d_z < size_z + 10 cm, |d_xy| < size_xy.
        sx, sy, sz = size
        for dd in [(0, 0, sz - 0.004), (0, 0, sz - 0.006), (0, 0, sz + 0.098), (0, 0, sz + 0.102),
                   (sx - 0.002, 0, sz + 0.02), (sx + 0.002, 0, sz + 0.02),
                   (0, -(sy - 0.002), sz + 0.02), (0, -(sy + 0.002), sz + 0.02)]:
            out.append(_move(adr, s + R.T @ np.asarray(dd)))
        if spec["parent_geoms"] is not None:
            parent = scene.env.env.object_states_dict[spec["args"][1]].parent_name
            for dxy in [(0, 0), (0.5 * sx, 0), (0, 0.5 * sy), (sx + 0.01, 0)]:
                xy = (s + R.T @ np.array([dxy[0], dxy[1], 0.0]))[:2]
                out += _touch_and_hover(scene, q, adr, xy, spec["args"][0], parent, s[2])
        return out
    if kind == "in_site":
        # LIBERO's box: site +- |R @ size| per world axis, floor lowered by 1 cm.
        half = np.abs(R @ size)
        out.append(_move(adr, s))
        for ax in range(3):
            for sign in (1, -1):
                extra = 0.01 if (ax == 2 and sign < 0) else 0.0
                for delta in (-0.002, 0.002):
                    p = s.copy()
                    p[ax] += sign * (half[ax] + extra + delta)
                    out.append(_move(adr, p))
        return out
    raise ValueError(f"no state construction for predicate kind {kind!r}")


def constructed_states(scene: RefScene) -> list[tuple[str, np.ndarray]]:
    """Named qpos vectors covering every goal atom of every task of the scene.

    Single edits around each atom on the init state; then, for tasks with several atoms, a base
    where LIBERO holds every atom (joint atoms set first, since they move the regions they carry)
    and each atom's edits applied over it, so the AND sees both outcomes."""
    q0 = scene.qpos0
    states: list[tuple[str, np.ndarray]] = []
    first_true: dict[tuple[int, int], Edit] = {}

    def holds(t, a, q):
        set_qpos(scene, q)
        return bool(scene.env.env._eval_predicate(scene.goals[t][a]))

    for t, specs in enumerate(scene.specs):
        for a, spec in enumerate(specs):
            for k, edit in enumerate(variations(scene, spec, q0)):
                q = apply(q0, edit)
                states.append((f"task {scene.tasks[t]} atom {a} ({label(spec)}) edit {k}", q))
                if (t, a) not in first_true and holds(t, a, q):
                    first_true[(t, a)] = edit
    for t, specs in enumerate(scene.specs):
        if len(specs) < 2:
            continue
        order = sorted(range(len(specs)), key=lambda a: specs[a]["kind"] != "joints")
        base = q0
        for a in order:
            edits = variations(scene, specs[a], base)
            good = next((e for e in edits if holds(t, a, apply(base, e))), None)
            if good is None:
                raise AssertionError(f"{scene.suite} task {scene.tasks[t]}: no constructed state satisfies "
                                     f"atom {scene.goals[t][a]}")
            base = apply(base, good)
        states.append((f"task {scene.tasks[t]} all atoms hold", base))
        for a in order:
            for k, edit in enumerate(variations(scene, specs[a], base)):
                states.append((f"task {scene.tasks[t]} all-but-atom {a} ({label(specs[a])}) edit {k}",
                               apply(base, edit)))
    return states
