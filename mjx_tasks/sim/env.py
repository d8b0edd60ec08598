"""A LIBERO scene as an MJX-warp environment with brax's `Env` API.

`LiberoEnv.reset(rng, task, init_index) -> State` and `LiberoEnv.step(state, action) -> State` are pure
and unbatched; `jax.vmap` runs them over worlds (see `mjx_tasks.sim.batched` for the wrapper that also
renders, evaluates goals with one contact pass and handles episode ends). All worlds of an env share
one scene model, and each world may run any task of that scene (the 10 libero_spatial tasks share a
scene, as do the 10 libero_goal tasks).

Physics: `mujoco.mjx` with `impl="warp"`, the scene's own 2 ms timestep, 25 substeps per 20 Hz control
step, torque-controlled arm through robosuite's OSC_POSE (mjx_tasks.sim.controller) and the fingers'
position actuators. Action = [dx, dy, dz, rx, ry, rz, gripper] in [-1, 1] (gripper: -1 open, +1 close).
"""
from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from mjx_tasks.assets import scene, scene_union
from mjx_tasks.assets.suites import SETTLE_ACTION, SETTLE_STEPS, get_suite, parse_tasks
from mjx_tasks.assets.tasks import init_states, load_task, task_scene
from mjx_tasks.sim import arm as arm_lib
from mjx_tasks.sim import controller as osc
from mjx_tasks.sim import predicates
from mjx_tasks.sim.perturbation import Perturbation
from mjx_tasks.sim.precision import full_f32

ACTION_DIM = 7
# MuJoCo-Warp OverflowType bits that mean lost contacts or constraints, and the EnvConfig field that sizes
# each buffer (ITERATIONS / LS_ITERATIONS only say a solver limit was reached, so they are not kept).
OVERFLOW_BITS = {1: ("NEFC", "constraints_per_world"), 2: ("NJMAX_NNZ", "constraints_per_world"),
                 4: ("BROADPHASE", "contacts_per_world"), 8: ("NARROWPHASE", "contacts_per_world"),
                 16: ("CCD", "contacts_per_world")}
OVERFLOW_MASK = sum(OVERFLOW_BITS)


def overflow_message(overflow: np.ndarray, config: "EnvConfig") -> str:
    """One line for worlds whose sticky overflow bits are set: which buffer, which worlds, what to raise."""
    overflow = np.asarray(overflow)
    bad = np.flatnonzero(overflow)
    bits = int(np.bitwise_or.reduce(overflow[bad]))
    hit = [(name, field) for bit, (name, field) in OVERFLOW_BITS.items() if bits & bit]
    fields = sorted({f"{field} (now {getattr(config, field)})" for _, field in hit})
    return (f"MJX-warp buffer overflow ({', '.join(name for name, _ in hit)}) in {bad.size} world(s), first "
            f"{bad[:10].tolist()}: results would be wrong; raise EnvConfig.{' and '.join(fields)}")


@dataclass(frozen=True)
class EnvConfig:
    suite: str = "libero_spatial"
    tasks: tuple[int, ...] | None = None          # None = all tasks of the suite
    edits: scene.SceneEdits = scene.DEFAULT_EDITS
    settle_steps: int = SETTLE_STEPS
    # MJX-warp buffer sizes; overflows are detected (State.metrics["overflow"], overflow_message). The
    # contact buffer is pooled over worlds (naconmax = contacts_per_world * N), the constraint buffer is per
    # world, and the scenes' elliptic cones give each contact condim (3-4) rows: so one world with a pile of
    # contacts (a learned policy pressing into clutter) can run out of rows while the pool has room. njmax
    # leaves rows for twice the mean contact share at 4 rows each (the solver's cost follows nefc, not njmax).
    contacts_per_world: int = 256                 # naconmax / nworld
    constraints_per_world: int = 2048             # njmax
    # Reproduce robosuite's stale controller state on the first step after a state load (see
    # physics_step); False gives the controller the true state from the start.
    reference_first_step: bool = True
    # Speed settings of the MJX-warp model (the CPU model keeps the scene's); None = the default.
    # graph_mode: CUDA-graph capture of warp's FFI calls (mujoco.mjx.warp.types.GraphMode name; MJX's
    #   default is WARP on GPU).
    # solver_iterations: cap on the solver (the scene's is 100, LIBERO's; it exits early where CUDA
    #   graph conditionals are captured).
    # broadphase: mujoco_warp BroadphaseType name. NXN (the default below 250k candidate pairs) tests all
    #   14k filtered geom pairs of a LIBERO scene per world; SAP_TILE / SAP_SEGMENTED sweep and prune and
    #   find the same contacts.
    # solver: NEWTON (the scene's and LIBERO's) or CG. CG minimises the same convex problem to the same
    #   tolerance with cheaper iterations, so a substep is faster (bench/results/warp_trace.jsonl); not the
    #   default because replays with CG change episode outcomes where Newton agrees with CPU MuJoCo
    #   (`fidelity replay`'s cpu_cg-cpu, bench/results/fidelity_cg_replay.jsonl; docs/fidelity.md).
    graph_mode: str | None = None
    solver_iterations: int | None = None
    broadphase: str | None = None
    solver: str | None = None
    # box_box: how MJX-warp collides two boxes (the compound objects and fixtures of LIBERO are boxes).
    #   "primitive" = MuJoCo's own box-box routine, as CPU MuJoCo and the reference LIBERO env use: a
    #   contact manifold of several points per pair. "convex" = mujoco_warp's default, its GJK/EPA route
    #   with one point per pair: a bowl dropped on a ramekin (libero_spatial task 5, init 2) then got 50
    #   contacts where MuJoCo has 62 and landed 64 mm from MuJoCo's bowl (0.07 mm with "primitive").
    box_box: str = "primitive"
    # union_scene: tasks that have a union scene run in it (mjx_tasks.assets.scene_union: libero_object's 10
    #   scenes as one, libero_10's 0,1,4,7 and 2,8 as one each; each task's unused objects parked), so they
    #   share one batch and one program; the env's tasks must then share one scene.
    union_scene: bool = False


@jax.tree_util.register_dataclass
@dataclass
class State:
    """One world. `data` is the MJX-warp Data; the rest is the env's own bookkeeping."""
    data: mjx.Data
    osc: osc.OSCState
    nullspace_target: jax.Array   # [7] joint posture the OSC nullspace pulls toward
    obs: dict[str, jax.Array]
    reward: jax.Array
    done: jax.Array
    success: jax.Array
    task: jax.Array               # index into env.tasks
    init_index: jax.Array
    world: jax.Array              # index of this world in the batch (the contact buffer is shared)
    t: jax.Array                  # control steps since the end of settling
    error: jax.Array              # a NaN action was sent to this world
    osc_stale: jax.Array          # the controller still holds the state robosuite cached at env.reset()
    metrics: dict[str, jax.Array] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)
    # This world's perturbation (mjx_tasks.sim.perturbation; perturbations/ builds them, the env only
    # applies them); Perturbation() = the unperturbed env.
    perturbation: Perturbation = field(default_factory=Perturbation)


class LiberoEnv:
    def __init__(self, config: EnvConfig = EnvConfig(), num_worlds: int = 1):
        suite = get_suite(config.suite)
        self.config, self.num_worlds = config, num_worlds
        task_ids = list(config.tasks) if config.tasks is not None else parse_tasks(None, suite)
        parse_tasks(",".join(map(str, task_ids)), suite)  # validates the indices
        self.task_ids = tuple(task_ids)
        self.specs = [load_task(config.suite, t) for t in task_ids]
        # union_scene: tasks of a union (mjx_tasks.assets.scene_union) run in its scene, the others in their own.
        scenes = {task_scene(config.suite, t, config.union_scene) for t in task_ids}
        if len(scenes) != 1:
            raise ValueError(f"tasks {task_ids} of {config.suite} use {len(scenes)} different scenes; an env holds "
                             "one scene (libero_spatial and libero_goal share one across the suite, libero_object "
                             "and libero_10 have one per task; EnvConfig(union_scene=True) puts libero_object's "
                             "in one, and libero_10's tasks 0, 1, 4, 7 and 2, 8 in one each)")
        group = scene_union.group_of(config.suite, task_ids[0]) if config.union_scene else None
        union = scene_union.load(group) if group else None
        self.scene_id = scenes.pop()
        self.mj_model = scene.load_model(self.scene_id, config.edits)
        self.robot = scene.robot_spec(self.scene_id)
        m = self.mj_model
        self.instructions = tuple(s["language"] for s in self.specs)
        self.horizon = int(suite.horizon)
        # Ids cached once.
        jn = self.robot["arm_joints"] + self.robot["gripper_joints"]
        self.arm = arm_lib.build(m, jn, self.robot["eef_site"])
        act = self.robot["arm_actuators"] + self.robot["gripper_actuators"]
        act_ids = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, a) for a in act])
        if (act_ids < 0).any():
            raise ValueError(f"actuator {act[int(np.argmin(act_ids))]} not in the scene")
        self.arm_act, self.grip_act = act_ids[:7], act_ids[7:]
        self.osc = osc.OSCParams.from_spec(self.arm, self.robot, m.actuator_ctrlrange[self.grip_act])
        self.hand_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "robot0_right_hand")
        self.eef_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, self.robot["eef_site"])
        self.init_qpos_nominal = np.asarray(self.robot["init_qpos"])
        self.goals = predicates.build_table(m, [s["predicates"] for s in self.specs])
        # Stored states in the scene's layout: union addresses, parked distractors (layout perturbations).
        init = [init_states(config.suite, t, m) for t in task_ids]
        n = min(len(x) for x in init)
        self.init_states = np.stack([x[:n] for x in init])            # [T, 50, 1 + nq + nv]
        if self.init_states.shape[-1] != 1 + m.nq + m.nv:
            raise ValueError(f"init states have {self.init_states.shape[-1]} columns, the scene needs "
                             f"1 + nq + nv = {1 + m.nq + m.nv}")
        self.num_init_states = n
        self.mx = put_warp_model(m, config)
        # LIBERO places fixtures at reset by editing body_pos/body_quat, differently per task (export.py
        # records them): every world gets its task's fixture poses as per-world model fields.
        self._body_pos = np.tile(m.body_pos, (len(task_ids), 1, 1)).astype(np.float32)
        self._body_quat = np.tile(m.body_quat, (len(task_ids), 1, 1)).astype(np.float32)
        for ti, spec in enumerate(self.specs):
            for name, pose in spec.get("fixture_poses", {}).items():
                b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
                if b < 0:
                    raise ValueError(f"fixture body {name!r} of task {task_ids[ti]} not in the scene")
                self._body_pos[ti, b], self._body_quat[ti, b] = pose["pos"], pose["quat"]
        # In the union scene a world's task also decides which objects are parked (scene_union.task_fields).
        self._task_fields = {}
        if union is not None:
            per_task = [scene_union.task_fields(m, union, t) for t in task_ids]
            self._task_fields = {k: np.stack([f[k] for f in per_task]).astype(np.float32)
                                 for k in ("body_gravcomp", "body_invweight0", "dof_invweight0")}
        # MJX-warp computes the poses of geoms welded to the world once, when Data is made, and never
        # again; a fixture's static parts (a stove's burner plate, a cabinet's frame) would stay at the
        # template's pose. So every world starts from its task's static geom poses (computed here).
        self._geom_xpos, self._geom_xmat = _static_geom_poses(m, self._body_pos, self._body_quat)
        d = mujoco.MjData(m)  # no forward: at qpos0 the objects overlap and would fill the contact buffer
        # device: this process's first (MJX's default, jax.devices()[0], is process 0's in a multi-process run).
        self._template = mjx.put_data(m, d, impl="warp", naconmax=config.contacts_per_world * num_worlds,
                                      naccdmax=config.contacts_per_world * num_worlds,
                                      njmax=config.constraints_per_world, device=jax.local_devices()[0])
        # mjx.put_data leaves contact__geomcollisionid uninitialised (np.empty): the template is baked into
        # every jitted program as a constant, so garbage there made each process compile a different program
        # (no persistent-cache hits) for a field collision overwrites anyway.
        self._template = self._template.tree_replace(
            {"_impl.contact__geomcollisionid": jnp.zeros_like(self._template._impl.contact__geomcollisionid)})
        self.substeps = int(round(1.0 / self.robot["control_freq"] / m.opt.timestep))
        # The OSC orientation goal robosuite holds after env.reset(): the eef frame at the nominal pose.
        # robosuite's reset-time cache holds the fingers at qpos0 (checked against the reference).
        fingers = m.qpos0[self.arm.qpos_adr[7:]]
        self._q_nominal = np.concatenate([self.init_qpos_nominal, fingers])
        self._reset_goal_rot = np.asarray(arm_lib.site_frame(self.arm, jnp.asarray(self._q_nominal))[1])

    # -- brax Env API --------------------------------------------------------------------------

    @property
    def action_size(self) -> int:
        return ACTION_DIM

    @property
    def observation_size(self) -> dict[str, tuple[int, ...]]:
        return {"eef_pos": (3,), "eef_quat": (4,), "gripper_qpos": (2,), "joint_pos": (7,)}

    def reset(self, rng: jax.Array, task: jax.Array | int | None = None,
              init_index: jax.Array | int | None = None, world: jax.Array | int = 0,
              perturbation: Perturbation | None = None) -> State:
        """Load fixed init state `init_index` of `task` (drawn from `rng` when not given), then settle."""
        k1, k2 = jax.random.split(rng)
        task = jax.random.randint(k1, (), 0, len(self.task_ids)) if task is None else jnp.asarray(task, jnp.int32)
        init_index = (jax.random.randint(k2, (), 0, self.num_init_states) if init_index is None
                      else jnp.asarray(init_index, jnp.int32))
        state = self.reset_to(jnp.asarray(self.init_states)[task, init_index], task, init_index, world,
                              perturbation=perturbation)
        return self.settle(state)

    @full_f32
    def reset_to(self, flat_state: jax.Array, task, init_index, world=0,
                 nullspace_target: jax.Array | None = None, perturbation: Perturbation | None = None) -> State:
        """Load a flattened [time, qpos, qvel] MuJoCo state as LIBERO's `set_init_state` does (no settling).
        `nullspace_target`, when given, replaces the perturbation's."""
        m = self.mj_model
        pert = Perturbation() if perturbation is None else perturbation
        if not isinstance(pert, Perturbation):
            raise TypeError(f"perturbation must be a sim.perturbation.Perturbation, not {type(pert).__name__}")
        if nullspace_target is not None:
            pert = dataclasses.replace(pert, nullspace_target=nullspace_target)
        flat = jnp.asarray(flat_state, jnp.float32)
        qpos = flat[1:1 + m.nq]
        if pert.qpos_delta is not None:
            qpos = qpos + jnp.asarray(pert.qpos_delta, jnp.float32)
        data = self._template.replace(
            time=flat[0], qpos=qpos, qvel=flat[1 + m.nq:1 + m.nq + m.nv],
            ctrl=jnp.zeros(m.nu), act=jnp.zeros(m.na), qacc_warmstart=jnp.zeros(m.nv),
            qfrc_applied=jnp.zeros(m.nv), xfrc_applied=jnp.zeros((m.nbody, 6)),
            geom_xpos=jnp.asarray(self._geom_xpos)[task], geom_xmat=jnp.asarray(self._geom_xmat)[task])
        data = mjx.forward(self.world_model(jnp.asarray(task, jnp.int32), pert.model), data)
        q = data.qpos[self.arm.qpos_adr]
        cstate = osc.initial_state(self.osc, q)._replace(goal_rot=self._cache_goal_rot(pert))
        target = jnp.asarray(self.init_qpos_nominal if pert.nullspace_target is None else pert.nullspace_target,
                             jnp.float32)
        zero, false = jnp.zeros((), jnp.float32), jnp.zeros((), bool)
        metrics = {"atoms": jnp.zeros(self.goals.kind.shape[1], bool), "nan_qpos": false,
                   "overflow": jnp.zeros((), jnp.int32)}
        state = State(data=data, osc=cstate, nullspace_target=target, obs={}, reward=zero, done=false,
                      success=false, task=jnp.asarray(task, jnp.int32), init_index=jnp.asarray(init_index, jnp.int32),
                      world=jnp.asarray(world, jnp.int32), t=jnp.zeros((), jnp.int32), error=false,
                      osc_stale=jnp.asarray(self.config.reference_first_step), metrics=metrics,
                      perturbation=pert)
        return dataclasses.replace(state, obs=self.observe(state))

    @full_f32
    def settle(self, state: State) -> State:
        """LIBERO evaluation's wait after loading an init state: `settle_steps` no-op steps, gripper open."""
        action = jnp.asarray(SETTLE_ACTION, jnp.float32)

        def body(_, s):
            return self.physics_step(s, action)

        state = jax.lax.fori_loop(0, self.config.settle_steps, body, state)
        return dataclasses.replace(state, obs=self.observe(state))

    def step(self, state: State, action: jax.Array) -> State:
        """One 20 Hz control step; goal success from this world's own contacts."""
        state = self.physics_step(state, action)
        impl = state.data._impl
        valid = (jnp.arange(impl.contact__geom.shape[0]) < impl.nacon[0]) & (impl.contact__worldid == state.world)
        pairs = predicates.contact_pairs(self.goals, impl.contact__geom, valid)
        return self.finish_step(state, pairs)

    # -- pieces shared with the batched wrapper ---------------------------------------------------

    def world_model(self, task: jax.Array, overrides: dict[str, jax.Array] | None = None) -> mjx.Model:
        """The MJX model of a world running `task`, with a perturbation's model fields on top (under vmap,
        these per-world fields get a batch axis)."""
        fields = {"body_pos": jnp.asarray(self._body_pos)[task], "body_quat": jnp.asarray(self._body_quat)[task],
                  **{k: jnp.asarray(v)[task] for k, v in self._task_fields.items()}}
        fields.update(overrides or {})
        return self.mx.tree_replace(fields)

    def _cache_pose(self, pert: Perturbation) -> jax.Array:
        """Arm + finger pose robosuite's controller cached at env.reset(): the robot's init pose, which a
        robot-init perturbation moves (its `reset_qpos`, perturbations/init.py)."""
        q = jnp.asarray(self._q_nominal, jnp.float32)
        return q if pert.reset_qpos is None else q.at[:7].set(jnp.asarray(pert.reset_qpos, jnp.float32))

    def _cache_goal_rot(self, pert: Perturbation) -> jax.Array:
        """The OSC orientation goal at the cached pose (the precomputed nominal one where it is nominal, so
        an unmoved pose stays bit for bit the unperturbed env)."""
        nominal = jnp.asarray(self._reset_goal_rot, jnp.float32)
        if pert.reset_qpos is None:
            return nominal
        q = self._cache_pose(pert)
        moved = arm_lib.site_frame(self.arm, q)[1].astype(jnp.float32)
        return jnp.where(jnp.all(q == jnp.asarray(self._q_nominal, jnp.float32)), nominal, moved)

    @full_f32
    def physics_step(self, state: State, action: jax.Array) -> State:
        action = jnp.asarray(action)
        if action.shape != (ACTION_DIM,):
            raise ValueError(f"action must have shape ({ACTION_DIM},) per world, got {action.shape}")
        bad = ~jnp.all(jnp.isfinite(action))
        action = jnp.where(bad, 0.0, action).astype(jnp.float32)  # a NaN must not poison the physics
        # robosuite quirk, reproduced: its controller caches the robot state at env.reset() (the nominal
        # pose, at rest) and `set_init_state` does not refresh that cache, so the first control step
        # after loading a state sets its goal, and runs its first substep, from the cached state.
        q_nominal = self._cache_pose(state.perturbation)
        mx = self.world_model(state.task, state.perturbation.model)
        q = state.data.qpos[self.arm.qpos_adr]
        cstate = osc.set_goal(self.osc, state.osc, jnp.where(state.osc_stale, q_nominal, q), action)

        def substep(i, carry):
            data, cs = carry
            qq, qd = data.qpos[self.arm.qpos_adr], data.qvel[self.arm.dof_adr]
            bias = arm_lib.bias_force(self.arm, qq, qd)[:7]
            stale = state.osc_stale & (i == 0)
            seen_q, seen_qd = jnp.where(stale, q_nominal, qq), jnp.where(stale, 0.0, qd)
            tau = osc.arm_torques(self.osc, cs, seen_q, seen_qd, state.nullspace_target, bias)
            cs, grip = osc.gripper_ctrl(self.osc, cs, action[6])
            ctrl = data.ctrl.at[self.arm_act].set(tau).at[self.grip_act].set(grip)
            return mjx.step(mx, data.replace(ctrl=ctrl)), cs

        data, cstate = jax.lax.fori_loop(0, self.substeps, substep, (state.data, cstate))
        return dataclasses.replace(state, data=data, osc=cstate, error=state.error | bad,
                                   osc_stale=jnp.zeros((), bool))

    @full_f32
    def finish_step(self, state: State, pairs: jax.Array) -> State:
        d = state.data
        ok = predicates.atoms(self.goals, state.task, d.xpos, d.site_xpos, d.site_xmat, d.qpos, pairs)
        success = jnp.all(ok)
        t = state.t + 1
        done = success | (t >= self.horizon)
        # MuJoCo-Warp's per-world overflow bits for buffers that drop contacts / constraints (sticky).
        overflow = state.metrics.get("overflow", 0) | (d._impl.overflow.astype(jnp.int32) & OVERFLOW_MASK)
        metrics = {"atoms": ok, "nan_qpos": ~jnp.all(jnp.isfinite(d.qpos)), "overflow": overflow}
        return dataclasses.replace(state, obs=self.observe(state), reward=success.astype(jnp.float32),
                                   done=done, success=success, t=t, metrics=metrics)

    @full_f32
    def observe(self, state: State) -> dict[str, jax.Array]:
        """Proprio as LIBERO names it: eef pos (grip site), eef quat (hand body, xyzw), finger qpos.
        Frame poses come from the last physics forward, i.e. one substep before qpos, as robosuite's do."""
        d = state.data
        q = d.qpos[self.arm.qpos_adr]
        wxyz = d.xquat[self.hand_body]
        return {"eef_pos": d.site_xpos[self.eef_site], "eef_quat": jnp.concatenate([wxyz[1:], wxyz[:1]]),
                "gripper_qpos": q[7:9], "joint_pos": q[:7]}


def put_warp_model(m: mujoco.MjModel, config: EnvConfig) -> mjx.Model:
    """The MJX-warp model of `m` with the config's speed settings (`m` itself is left as it is)."""
    from mujoco.mjx.warp import types as mjxw_types

    graph_mode = None
    if config.graph_mode is not None:
        names = [g.name for g in mjxw_types.GraphMode]
        if config.graph_mode not in names:
            raise ValueError(f"graph_mode {config.graph_mode!r} is not one of {names}")
        graph_mode = mjxw_types.GraphMode[config.graph_mode]
    opt: dict[str, int] = {}   # option fields of the MJX model only, set on one copy of `m`
    if config.solver_iterations is not None:
        if config.solver_iterations < 1:
            raise ValueError(f"solver_iterations must be >= 1, got {config.solver_iterations}")
        opt["iterations"] = config.solver_iterations
    if config.solver is not None:
        if config.solver not in ("NEWTON", "CG"):
            raise ValueError(f"solver {config.solver!r} is not one of ['NEWTON', 'CG']")
        opt["solver"] = getattr(mujoco.mjtSolver, f"mjSOL_{config.solver}")
    if config.box_box not in ("primitive", "convex"):
        raise ValueError(f"box_box {config.box_box!r} is not one of ['primitive', 'convex']")
    if config.box_box == "primitive":
        # mujoco_warp reads MuJoCo's "native CCD off" flag as "box-box through the primitive routine" (and
        # ignores it otherwise); set on the copy only, CPU MuJoCo's own convex collisions stay native.
        opt["disableflags"] = m.opt.disableflags | int(mujoco.mjtDisableBit.mjDSBL_NATIVECCD)
    if opt:
        m = copy.copy(m)
        for name, value in opt.items():
            setattr(m.opt, name, value)
    mx = mjx.put_model(m, impl="warp", graph_mode=graph_mode, device=jax.local_devices()[0])   # this process's
    if config.broadphase is not None:
        from mujoco.mjx.third_party import mujoco_warp as mjw

        names = [b.name for b in mjw.BroadphaseType]
        if config.broadphase not in names:
            raise ValueError(f"broadphase {config.broadphase!r} is not one of {names}")
        mx = mx.tree_replace({"opt._impl.broadphase": int(mjw.BroadphaseType[config.broadphase])})
    return mx


def _static_geom_poses(m: mujoco.MjModel, body_pos: np.ndarray, body_quat: np.ndarray):
    """Per task: world poses of all geoms (only the world-welded ones are used) with that task's fixtures."""
    saved = m.body_pos.copy(), m.body_quat.copy()
    d = mujoco.MjData(m)
    xpos, xmat = [], []
    try:
        for bp, bq in zip(body_pos, body_quat):
            m.body_pos[:], m.body_quat[:] = bp, bq
            mujoco.mj_kinematics(m, d)
            xpos.append(d.geom_xpos.copy())
            xmat.append(d.geom_xmat.reshape(-1, 3, 3).copy())
    finally:
        m.body_pos[:], m.body_quat[:] = saved
    return np.stack(xpos).astype(np.float32), np.stack(xmat).astype(np.float32)
