"""The simulators a fidelity episode runs in: one MJX world stepped from the host (MjxRunner), our controller on
CPU MuJoCo (run_cpu, on the edited or the raw scene) and the reference LIBERO env (ReferenceRunner)."""
from __future__ import annotations

import contextlib
import copy
import functools
import io
import time
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjx_tasks.assets import paths
from mjx_tasks.assets import reference, scene
from mjx_tasks.assets.suites import SETTLE_ACTION, SETTLE_STEPS
from mjx_tasks.fidelity.record import free_bodies
from mjx_tasks.fidelity.trace import ACTION_DIM, ActionSource, Readout, Trace, check_actions, named_id, stack_rows
from mjx_tasks.sim import predicates
from mjx_tasks.sim.cpu_reference import CpuOSCEnv
from mjx_tasks.sim.env import EnvConfig, LiberoEnv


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
        return stack_rows("mjx", rows, wall, first_step_s=t_first, source=source.name), acts

    def _host(self, r: dict) -> dict[str, np.ndarray]:
        r = jax.device_get(r)
        return {"eef": np.asarray(r["eef"], np.float64), "objects": np.asarray(r["objects"], np.float64),
                "contacts": self.readout.touching(np.asarray(r["pairs"])),
                "atoms": np.asarray(r["atoms"])[:self.readout.num_atoms], "qpos": np.asarray(r["qpos"], np.float64),
                "eef_rot": np.asarray(r["eef_rot"], np.float64)}

    def _view(self, state, r: dict) -> dict[str, Any]:
        return {"eef": r["eef"], "eef_rot": r["eef_rot"], "objects": dict(zip(self.objects, r["objects"])),
                "state": state, "qpos": r["qpos"]}


def with_solver(model: mujoco.MjModel, solver: mujoco.mjtSolver) -> mujoco.MjModel:
    """A copy of `model` whose constraint solver is `solver` (the rest of its options unchanged)."""
    m = copy.copy(model)   # MjModel's copy is a full one
    m.opt.solver = solver
    return m


def run_cpu(model: mujoco.MjModel, robot: dict, spec: dict, objects: Sequence[str], flat_state: np.ndarray,
            actions: np.ndarray, sim: str = "cpu") -> Trace:
    """Replay in CpuOSCEnv (float64 CPU MuJoCo + our controller) on `model` with the task's fixture poses."""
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
    return stack_rows(sim, rows, time.perf_counter() - t0)


class ReferenceRunner:
    """The reference LIBERO `ControlEnv` of one task, reused across replays (each replay resets it)."""

    def __init__(self, suite: str, task: int):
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
        return stack_rows("reference", rows, time.perf_counter() - t0, success=success, fixtures_copied=copied,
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
        b = named_id(m, mujoco.mjtObj.mjOBJ_BODY, n)
        m.body_pos[b], m.body_quat[b] = pos[b], quat[b]
    return moved, float(diff.max(initial=0.0))


@functools.lru_cache(maxsize=2)
def raw_model(scene_id: str) -> mujoco.MjModel | None:
    """The scene compiled from its exported XML without our edits (None where only the bundle travelled)."""
    xml = paths.scene_dir() / scene_id / "scene.xml"
    return scene.build_model(xml.read_text(), scene.RAW) if xml.exists() else None


def body_pose_with_fixtures(m: mujoco.MjModel, fixtures: dict) -> tuple[np.ndarray, np.ndarray]:
    pos, quat = m.body_pos.copy(), m.body_quat.copy()
    for name, pose in fixtures.items():
        b = named_id(m, mujoco.mjtObj.mjOBJ_BODY, name)
        pos[b], quat[b] = pose["pos"], pose["quat"]
    return pos, quat


@functools.lru_cache(maxsize=4)
def runner_for(suite: str, task: int) -> MjxRunner:
    """A one-world MJX runner of a task, kept per process: its jitted functions compile once."""
    return MjxRunner(LiberoEnv(EnvConfig(suite=suite, tasks=(task,)), num_worlds=1), task)
