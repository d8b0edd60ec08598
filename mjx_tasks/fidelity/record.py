"""The MJX half of the fidelity check: record a policy's episodes in batches, save them as one `.npz`.

The GPU machine has no LIBERO / robosuite, so the fidelity check is split in two: this module runs the
policy (default: the scripted expert) closed loop in the batched MJX env, one batch per scene, and stores
per episode the actions it applied and what the comparison needs from every step (EEF position, free
objects' positions, goal atoms, the contact term of every goal atom); `python eval.py fidelity replay` then
replays the actions open loop in the reference LIBERO env on CPU and compares. Nothing here imports LIBERO.

Row 0 of every trajectory is the settled state (LIBERO's 10 no-op steps after loading the init state),
row t the state after action t, as in `fidelity_trace.Trace`. An episode ends `after_success` steps after its
first success (LIBERO's evaluation stops at success; a few more steps show that the outcome holds) or at
the horizon. Unlike `BatchedEnv.step` a succeeded world is not latched: it keeps following the policy
until the whole batch is through, and its trajectory is cut at its own end.

    python eval.py fidelity record --suite libero_spatial --tasks 0-4 --init 0 --out runs/fidelity/spatial.npz
"""
from __future__ import annotations

import dataclasses
import datetime
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjx_tasks.assets.tasks import load_task
from mjx_tasks.expert import expert
from mjx_tasks.sim import predicates
from mjx_tasks.sim.batched import BatchedEnv
from mjx_tasks.sim.env import EnvConfig, LiberoEnv, overflow_message
from mjx_tasks.sim.policy import policy_obs, query, random_policy, zero_policy

FORMAT = "effvla-fidelity-record/1"
BLOCK_STEPS = 8   # control steps per jitted call (one host sync per block)


@dataclass
class Episode:
    """One recorded MJX episode. Arrays: actions [S, 7]; eef [S+1, 3]; objects [S+1, O, 3] (free bodies, in
    the order of `object_names`); atoms / contacts [S+1, A] over the goal table's atom slots (padding atoms
    are True / False); `contacts[:, a]` is the contact term of atom a (two geom sets touching)."""
    suite: str
    task: int
    init_index: int
    scene: str
    source: str
    object_names: list[str]
    flat_state: np.ndarray
    actions: np.ndarray
    eef: np.ndarray
    objects: np.ndarray
    atoms: np.ndarray
    contacts: np.ndarray
    first_success_step: int | None
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def steps(self) -> int:
        return len(self.actions)


_ARRAYS = ("flat_state", "actions", "eef", "objects", "atoms", "contacts")


def free_bodies(m: mujoco.MjModel) -> list[str]:
    """Names of the bodies carried by a free joint (the movable objects), in body order."""
    ids = sorted({int(m.jnt_bodyid[j]) for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE})
    return [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in ids]


def contact_terms(table: predicates.GoalTable, task: jax.Array, pairs: jax.Array) -> jax.Array:
    """[A] bool: for every atom slot of `task`, does any contact join its item's geoms with its other geom
    set (support / region parent); False where the atom has no contact term."""
    ic, oc = jnp.asarray(table.item_cells)[task], jnp.asarray(table.other_cells)[task]
    hit = pairs[jnp.maximum(ic, 0)[:, :, None], jnp.maximum(oc, 0)[:, None, :]]
    return jnp.any(hit & (ic >= 0)[:, :, None] & (oc >= 0)[:, None, :], axis=(1, 2))


def make_readout(env) -> Callable[[Any], dict[str, jax.Array]]:
    """Batched state -> {eef [N, 3], objects [N, O, 3], atoms [N, A], contacts [N, A]}, read off the state
    itself (its contact buffer), so the settled state right after reset is read like every later one."""
    m = env.mj_model
    obj_ids = jnp.asarray([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in free_bodies(m)], jnp.int32)
    goals, site, n = env.goals, env.eef_site, env.num_worlds

    def read(state) -> dict[str, jax.Array]:
        d, impl = state.data, state.data._impl
        valid = jnp.arange(impl.contact__geom.shape[0]) < impl.nacon[0]
        pairs = predicates.batched_contact_pairs(goals, impl.contact__geom, impl.contact__worldid, valid, n)
        atoms = jax.vmap(lambda t, xp, sp, sm, q, p: predicates.atoms(goals, t, xp, sp, sm, q, p))(
            state.task, d.xpos, d.site_xpos, d.site_xmat, d.qpos, pairs)
        return {"eef": d.site_xpos[:, site], "objects": d.xpos[:, obj_ids], "atoms": atoms,
                "contacts": jax.vmap(lambda t, p: contact_terms(goals, t, p))(state.task, pairs),
                "error": state.error, "nan_qpos": state.metrics["nan_qpos"]}

    return read


def make_policy(name: str, env):
    """The policy whose actions are recorded: the scripted expert, or a zero / random baseline."""
    if name == "expert":
        return expert.expert_policy(env)
    if name in ("zero", "random"):
        return {"zero": zero_policy, "random": random_policy}[name]()
    raise ValueError(f"unknown policy {name!r}; choose expert, zero or random")


def block_runner(benv, policy, read, queries: int) -> Callable:
    """jit(state, pstate, key) -> (state, pstate, rows) after `queries` policy queries of `policy.chunk`
    steps each; rows = readout after every step plus the applied action, stacked [steps, N, ...]."""
    env, n = benv.env, benv.num_worlds

    def env_step(state, action):
        # BatchedEnv.step without its latching: a succeeded world keeps following the policy.
        stepped = jax.vmap(env.physics_step)(state, action)
        impl = stepped.data._impl
        valid = jnp.arange(impl.contact__geom.shape[0]) < impl.nacon[0]
        pairs = predicates.batched_contact_pairs(env.goals, impl.contact__geom, impl.contact__worldid, valid, n)
        return jax.vmap(env.finish_step)(stepped, pairs)

    def one_query(carry, key):
        state, pstate = carry
        state, obs = policy_obs(benv, policy, state)
        actions, pstate = query(policy, obs, pstate, key, n)

        def body(s, a):
            s = env_step(s, a)
            return s, {**read(s), "action": a}

        state, rows = jax.lax.scan(body, state, jnp.swapaxes(actions, 0, 1))
        return (state, pstate), rows

    def run(state, pstate, key):
        (state, pstate), rows = jax.lax.scan(one_query, (state, pstate), jax.random.split(key, queries))
        return state, pstate, jax.tree_util.tree_map(lambda x: x.reshape(-1, *x.shape[2:]), rows)

    return jax.jit(run)


def _log(msg: str) -> None:
    print(msg, flush=True)


def record_scene(suite: str, jobs: Sequence[tuple[int, int]], *, steps: int | None = None, after_success: int = 5,
                 source: str = "expert", seed: int = 0, log: Callable[[str], None] = _log, env=None) -> list[Episode]:
    """Episodes (task, init index) of one scene in one batch of len(jobs) worlds (`env`: a LiberoEnv of
    len(jobs) worlds holding these tasks, to reuse one already built)."""
    n = len(jobs)
    t0 = time.perf_counter()
    if env is None:
        env = LiberoEnv(EnvConfig(suite=suite, tasks=tuple(sorted({t for t, _ in jobs}))), num_worlds=n)
    task_ids = list(env.task_ids)
    if env.num_worlds != n or env.config.suite != suite or not {t for t, _ in jobs} <= set(task_ids):
        raise ValueError(f"the env ({env.config.suite} tasks {task_ids}, {env.num_worlds} worlds) cannot run "
                         f"{n} episodes of {suite} tasks {sorted({t for t, _ in jobs})}")
    bad = [i for _, i in jobs if not 0 <= i < env.num_init_states]
    if bad:
        raise ValueError(f"init index {bad[0]} out of range (0..{env.num_init_states - 1})")
    benv = BatchedEnv(env, render=None)
    policy = make_policy(source, env)
    read = make_readout(env)
    cap = env.horizon if steps is None else min(steps, env.horizon)
    queries = max(1, min(BLOCK_STEPS, cap) // policy.chunk)
    per_block = queries * policy.chunk
    run = block_runner(benv, policy, read, queries)
    pos = jnp.asarray([task_ids.index(t) for t, _ in jobs], jnp.int32)
    inits = jnp.asarray([i for _, i in jobs], jnp.int32)
    key, k_reset = jax.random.split(jax.random.PRNGKey(seed))
    state = jax.jit(lambda k: benv.reset(k, pos, inits, render=False))(k_reset)
    pstate = None if policy.init is None else jax.jit(lambda s: policy.init(policy_obs(benv, policy, s)[1]))(state)
    row0 = jax.device_get(jax.jit(read)(state))
    row0["action"] = np.zeros((n, 7), np.float32)  # placeholder, dropped: row 0 has no action
    rows = [{k: np.asarray(v)[None] for k, v in row0.items()}]
    first = np.where(np.asarray(row0["atoms"]).all(axis=-1), 0, -1)
    ends = np.where(first >= 0, np.minimum(first + after_success, cap), cap)
    done_steps, t_first = 0, None
    while done_steps < cap and not (ends <= done_steps).all():
        key, k = jax.random.split(key)
        state, pstate, block = run(state, pstate, k)
        block = jax.device_get(block)
        rows.append(block)
        if t_first is None:
            t_first = time.perf_counter() - t0
            log(f"[fidelity record] {suite}: first {per_block} steps of {n} world(s) after {t_first:.1f} s "
                "(includes compilation)")
        ok = np.asarray(block["atoms"]).all(axis=-1)                     # [per_block, N]
        for w in np.flatnonzero((first < 0) & ok.any(axis=0)):
            first[w] = done_steps + 1 + int(np.argmax(ok[:, w]))
        done_steps += per_block
        ends = np.where(first >= 0, np.minimum(first + after_success, cap), cap)
        if done_steps % (per_block * 8) == 0:
            log(f"[fidelity record] {suite}: step {done_steps}/{cap}, {int((first >= 0).sum())}/{n} succeeded, "
                f"{time.perf_counter() - t0:.0f} s")
    if np.asarray(state.metrics["overflow"]).any():
        raise RuntimeError(overflow_message(state.metrics["overflow"], benv.env.config))
    cat = {k: np.concatenate([np.asarray(r[k]) for r in rows]) for k in rows[0]}   # [1 + steps, N, ...]
    # A world sent a non-finite action at step r (row r): its episode keeps steps 1 .. r-1, flagged, and the
    # batch's other episodes are kept (replay skips flagged ones: their outcome is cut off).
    error_step = {}
    for w in np.flatnonzero(cat["error"].any(axis=0)):
        r = int(np.argmax(cat["error"][:, w]))
        if r <= ends[w]:
            error_step[w] = r
            ends[w] = r - 1
            nan_rows = np.flatnonzero(cat["nan_qpos"][:, w])
            task, init = jobs[w]
            log(f"[fidelity record] WARNING {suite} task {task} init {init}: policy {source!r} sent a non-finite "
                f"action at step {r} (qpos non-finite from step {int(nan_rows[0]) if len(nan_rows) else 'never'}); "
                f"episode kept up to step {r - 1} and flagged")
    wall = time.perf_counter() - t0
    names = free_bodies(env.mj_model)
    device = jax.devices()[0].device_kind
    out = []
    for w, (task, init) in enumerate(jobs):
        end = int(ends[w])
        out.append(Episode(
            suite=suite, task=int(task), init_index=int(init), scene=env.scene_id, source=source, object_names=names,
            flat_state=np.asarray(env.init_states[task_ids.index(task), init], np.float64),
            actions=np.asarray(cat["action"][1:end + 1, w], np.float64),
            eef=np.asarray(cat["eef"][:end + 1, w], np.float64), objects=np.asarray(cat["objects"][:end + 1, w], np.float64),
            atoms=np.asarray(cat["atoms"][:end + 1, w], bool), contacts=np.asarray(cat["contacts"][:end + 1, w], bool),
            first_success_step=int(first[w]) if 0 <= first[w] <= end else None,
            meta={"device": device, "batch_worlds": n, "batch_wall_s": round(wall, 2),
                  "batch_first_block_s": round(t_first or 0.0, 2), "steps_cap": cap, "after_success": after_success,
                  "date": datetime.date.today().isoformat(),
                  **({"error_step": error_step[w]} if w in error_step else {})}))
    log(f"[fidelity record] {suite} scene {env.scene_id}: {n} episode(s), {done_steps} steps in {wall:.1f} s "
        f"({device}); first success at {[None if f < 0 else int(f) for f in first]}")
    return out


def scene_groups(suite: str, jobs: Sequence[tuple[int, int]]) -> list[list[tuple[int, int]]]:
    """Jobs grouped by scene (an env holds one scene), in first-seen order."""
    groups: dict[str, list[tuple[int, int]]] = {}
    for job in jobs:
        groups.setdefault(load_task(suite, job[0])["scene"], []).append(job)
    return list(groups.values())


def save(path: str | Path, episodes: Sequence[Episode], header: dict[str, Any]) -> None:
    """One .npz: a JSON header + per-episode metadata under "meta", arrays under "<i>/<name>"."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, np.ndarray] = {}
    metas = []
    for i, ep in enumerate(episodes):
        for k in _ARRAYS:
            arrays[f"{i}/{k}"] = getattr(ep, k)
        metas.append({f.name: getattr(ep, f.name) for f in dataclasses.fields(ep) if f.name not in _ARRAYS})
    meta = json.dumps({"format": FORMAT, **header, "episodes": metas})
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, meta=np.array(meta), **arrays)
    tmp.replace(path)  # a run cut short leaves the last complete file, never a torn one


def load(path: str | Path) -> tuple[list[Episode], dict[str, Any]]:
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        if meta.get("format") != FORMAT:
            raise ValueError(f"{path} is not a fidelity recording (format {meta.get('format')!r}, want {FORMAT!r})")
        eps = [Episode(**m, **{k: z[f"{i}/{k}"] for k in _ARRAYS}) for i, m in enumerate(meta.pop("episodes"))]
    return eps, meta


def record(suite: str, jobs: Sequence[tuple[int, int]], out: str | Path, *, steps: int | None = None,
           after_success: int = 5, source: str = "expert", seed: int = 0, command: str = "",
           git_commit: str = "unknown") -> list[Episode]:
    """Every scene's jobs in one batch; the .npz is rewritten after each scene (a cut-off run keeps its
    finished scenes)."""
    header = {"suite": suite, "command": command, "git_commit": git_commit, "source": source}
    episodes: list[Episode] = []
    for group in scene_groups(suite, jobs):
        episodes += record_scene(suite, group, steps=steps, after_success=after_success, source=source, seed=seed)
        save(out, episodes, header)
    return episodes
