"""The batched scripted expert: a jittable policy over privileged state that emits OSC_POSE actions.

Each world runs its task's ordered sub-goals (mjx_tasks.expert.plan), one manipulation primitive at a
time, as a small phase machine whose state (`ExpertState`: sub-goal, phase, timer, chosen grasp,
latched poses) is a pytree carried through the rollout. Every control step, per world:
  1. read the poses it needs from the privileged observation (keys `PRIVILEGED_KEYS`);
  2. compute the target pose and gripper command of the current phase of every primitive and select
     the world's own (expert_primitives), so one batch mixes tasks, sub-goals and phases;
  3. servo toward the target (expert_geom_jax.servo) -> action [7];
  4. advance the phase when its waypoint is reached or its timer runs out, restart the primitive when
     it fails (empty grasp, dropped object, slipped handle), and move on to the next sub-goal once the
     current one holds (its goal atom, or for a derived step such as opening a drawer, a joint test).
Closed loop (chunk = 1): grasps and pushes react to where objects actually are.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mjx_tasks.expert import geom_jax as G
from mjx_tasks.expert import plan as P
from mjx_tasks.expert import joint_primitives as jprim
from mjx_tasks.expert import primitives as prim
from mjx_tasks.sim.policy import PolicySpec
from mjx_tasks.sim.precision import full_f32

PRIVILEGED_KEYS = ("xpos", "xmat", "site_xpos", "site_xmat", "geom_xpos", "geom_xmat", "qpos", "atoms", "task")
NUM_PHASES = (1, len(prim.PICK_PHASES), len(prim.PULL_PHASES), len(prim.PUSH_PHASES), len(prim.TWIST_PHASES),
              len(prim.DOOR_PHASES), len(prim.INSERT_PHASES))


class ExpertState(NamedTuple):
    sub: jax.Array      # current sub-goal
    phase: jax.Array
    timer: jax.Array    # steps spent in the phase
    cand: jax.Array     # chosen grasp candidate
    tries: jax.Array    # restarts of the current sub-goal
    anchor: jax.Array   # [3] eef position latched at a phase entry
    offset: jax.Array   # [3] held object's origin minus eef, latched when lifting
    height: jax.Array   # carry height, latched when lifting
    rot: jax.Array      # [3, 3] eef rotation latched when grasping (held objects keep their yaw)
    prev: jax.Array     # [3] eef position one step ago (stall detection)
    goal: jax.Array     # [3] a target found by a search, latched at a phase entry (INSERT: place, push end)


def initial_state(num_worlds: int) -> ExpertState:
    z = jnp.zeros((num_worlds,), jnp.int32)
    v = jnp.zeros((num_worlds, 3), jnp.float32)
    eye = jnp.tile(jnp.eye(3, dtype=jnp.float32), (num_worlds, 1, 1))
    return ExpertState(z, z, z, z, z, v, v, jnp.zeros((num_worlds,), jnp.float32), eye, v, v)


def _check(row: dict, ob: prim.Obs) -> jax.Array:
    """Does a sub-goal hold: its goal atom, or its joint test."""
    atom = ob.atoms[jnp.maximum(row["check_atom"], 0)]
    q = ob.qpos[row["check_jadr"]]
    op, thr = row["check_op"], row["check_thr"]
    joint = jnp.select([op == 0, op == 1, op == 2], [q < thr, q <= thr, q > thr], q >= thr)
    return jnp.where(row["check_atom"] >= 0, atom, joint)


def world_step(tb: prim.Tables, ps: ExpertState, raw: dict[str, jax.Array]) -> tuple[jax.Array, ExpertState]:
    """One world: (action [7], next state)."""
    action, nxt, _ = world_step_verbose(tb, ps, raw)
    return action, nxt


def world_step_verbose(tb: prim.Tables, ps: ExpertState, raw: dict[str, jax.Array]):
    """`world_step` that also returns the selected primitive command (target pose, flags), for debugging."""
    ob = prim.observe(tb, raw)
    task = raw["task"]
    num_sub = tb.arrays["num_sub"][task]
    S = tb.arrays["kind"].shape[1]
    rows = [prim.row(tb, task, s) for s in range(S)]
    holds = jnp.stack([_check(r, ob) for r in rows]) & (jnp.arange(S) < num_sub)
    prereq = tb.arrays["prereq"][task]
    sub = jnp.minimum(ps.sub, S - 1)
    row = prim.row(tb, task, sub)
    idle = ps.sub >= num_sub
    holds_now = holds[sub]
    # The primitives in kind order (expert_plan.NONE, PICK, ...); INSERT, the one with heavy box queries,
    # only where the plan has such a row (a static choice: the tables are constants of the trace).
    kinds = (prim.pick, jprim.pull, jprim.push, jprim.twist, jprim.door) + ((prim.insert,) if tb.has_insert else ())
    cmds = [prim.idle(tb, ps, ob)] + [f(tb, row, ps, ob, holds_now) for f in kinds]
    cmds = [c if c.latch.goal is not None else c._replace(latch=c.latch._replace(goal=ps.goal)) for c in cmds]
    kind = jnp.where(idle, P.NONE, row["kind"])
    cmd = jax.tree_util.tree_map(lambda *xs: jnp.select([kind == k for k in range(len(xs))], list(xs)), *cmds)
    latch = cmd.latch
    action = G.servo(ob.eef, ob.R, cmd.pos, cmd.rot, cmd.grip, cmd.vmax)

    # Phase and sub-goal transitions.
    n_phase = jnp.asarray(NUM_PHASES)[kind]
    done_here = holds_now & ~idle
    skip = done_here & (ps.phase == 0)                       # already holds: nothing to do
    finished = cmd.advance & (ps.phase + 1 >= n_phase) & ~idle
    next_sub = jnp.where(skip | (finished & done_here), ps.sub + 1, ps.sub)
    retry = (finished & ~done_here) | (cmd.fail & ~idle)
    # Idle but the goal came undone (an object was knocked off): go back to the first goal atom that fails.
    undone = holds | prereq | (jnp.arange(S) >= num_sub)
    back = idle & ~jnp.all(undone)
    next_sub = jnp.where(back, jnp.argmin(undone).astype(jnp.int32), next_sub)
    new_sub = next_sub != ps.sub
    phase = jnp.where(new_sub | retry, 0, jnp.where(cmd.advance & ~idle, ps.phase + 1, ps.phase))
    changed = new_sub | retry | (phase != ps.phase)
    nxt = ExpertState(
        sub=next_sub.astype(jnp.int32), phase=phase.astype(jnp.int32),
        timer=jnp.where(changed, 0, ps.timer + 1).astype(jnp.int32),
        cand=latch.cand.astype(jnp.int32),
        tries=jnp.where(new_sub, 0, ps.tries + retry.astype(jnp.int32)).astype(jnp.int32),
        anchor=latch.anchor, offset=latch.offset, height=latch.height, rot=latch.rot, prev=ob.eef, goal=latch.goal)
    return action, nxt, cmd


def policy_step(tb: prim.Tables, ps: ExpertState, privileged: dict[str, jax.Array]) -> tuple[jax.Array, ExpertState]:
    """Batched: privileged arrays with a leading world axis -> (actions [N, 7], state)."""
    return jax.vmap(lambda p, o: world_step(tb, p, o))(ps, privileged)


def expert_policy(env, name: str = "expert"):
    """PolicySpec of the expert for a LiberoEnv (tables built from its tasks' first init states)."""
    plan = P.build_plan(env.mj_model, env.robot, env.specs, env.init_states[:, 0])
    tb = prim.tables(plan)

    def init(obs):
        return initial_state(obs["eef_pos"].shape[0])

    @full_f32
    def fn(params, obs, pstate, key):
        actions, pstate = policy_step(tb, pstate, obs["privileged"])
        return actions[:, None, :], pstate

    return PolicySpec(fn, params=None, chunk=1, needs_images=False, name=name, init=init, privileged=True)


def describe(plan: P.ExpertPlan, task_names: list[str] | None = None) -> str:
    lines = []
    for t in range(len(plan.num_sub)):
        label = task_names[t] if task_names else f"task {t}"
        lines.append(f"{label}: " + " -> ".join(plan.subgoal_names(t)))
    return "\n".join(lines)


def numpy_obs(data, task: int, atoms: np.ndarray) -> dict[str, np.ndarray]:
    """The privileged observation of one CPU MuJoCo world (mujoco.MjData), float32 as on the device."""
    f = lambda x, *shape: np.asarray(x, np.float32).reshape(*shape) if shape else np.asarray(x, np.float32)  # noqa: E731
    return {"xpos": f(data.xpos), "xmat": f(data.xmat, -1, 3, 3), "site_xpos": f(data.site_xpos),
            "site_xmat": f(data.site_xmat, -1, 3, 3), "geom_xpos": f(data.geom_xpos),
            "geom_xmat": f(data.geom_xmat, -1, 3, 3), "qpos": f(data.qpos), "atoms": np.asarray(atoms, bool),
            "task": np.int32(task)}
