"""Batched episode rollouts: a policy emits action chunks, the env executes them open-loop.

A policy is a `mjx_tasks.sim.policy.PolicySpec` (a pure function over the batched observation dict,
jitted together with the simulator). Images are rendered once per query, and only when the policy reads
them. One jitted call runs `queries` policy queries (each followed by `chunk` env steps), so closed-loop
policies with chunk 1 do not pay a host round-trip per step.

`batch_program` is the evaluation engine's form: reset and the whole episode (until every world is done
or the step cap) in one program, optionally recording a few worlds' per-step trace for video / rerun;
`over_devices` splits its worlds across local devices.
"""
from __future__ import annotations

import dataclasses
import math
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from mjx_tasks.assets.progress import Progress
from mjx_tasks.sim.batched import BatchedEnv
from mjx_tasks.sim.env import ACTION_DIM, EnvConfig, State, overflow_message
from mjx_tasks.sim.policy import PolicySpec, policy_obs, query


def chunk_runner(benv: BatchedEnv, policy: PolicySpec, queries: int = 1) -> Callable[..., tuple[State, Any]]:
    """jit(state, pstate, key) -> (state, pstate) after `queries` x (render -> policy -> `chunk` env steps).
    `pstate` is None for stateless policies."""
    def one(carry, key):
        state, pstate = carry
        state, obs = policy_obs(benv, policy, state)
        actions, pstate = query(policy, obs, pstate, key, benv.num_worlds)

        def body(s, a):
            return benv.step(s, a, render=False), None

        state, _ = jax.lax.scan(body, state, jnp.swapaxes(actions[:, :policy.steps_per_query], 0, 1))
        return (state, pstate), None

    def run(state: State, pstate: Any, key: jax.Array) -> tuple[State, Any]:
        (state, pstate), _ = jax.lax.scan(one, (state, pstate), jax.random.split(key, queries))
        return state, pstate

    return jax.jit(run)


def queries_per_call(chunk: int, horizon: int, target: int = 8) -> int:
    """Policy queries per jitted call: about `target` env steps per call, dividing the horizon when possible
    (so a capped run does not step past its cap)."""
    best = max(1, target // chunk)
    for q in range(best, 0, -1):
        if horizon % (chunk * q) == 0:
            return q
    return best


def run_episodes(benv: BatchedEnv, policy: PolicySpec, jobs: list[tuple[int, int]], seed: int = 0,
                 max_steps: int | None = None, show_progress: bool = True) -> tuple[list[dict], dict]:
    """Run (task position, init index) episodes in batches of `benv.num_worlds`.

    Returns one record per episode and timing stats. Episodes of a batch start together; a batch ends
    when every world is done or after the horizon (or `max_steps`)."""
    n = benv.num_worlds
    horizon = benv.env.horizon if max_steps is None else min(max_steps, benv.env.horizon)
    queries = queries_per_call(policy.steps_per_query, horizon)
    per_call = policy.steps_per_query * queries
    chunks = math.ceil(horizon / per_call)
    reset = jax.jit(lambda k, t, i: benv.reset(k, t, i, render=False))
    init = None if policy.init is None else jax.jit(lambda s: policy.init(policy_obs(benv, policy, s)[1]))
    run = chunk_runner(benv, policy, queries)
    key = jax.random.PRNGKey(seed)
    records, steps, t_first = [], 0, None
    batches = [jobs[i:i + n] for i in range(0, len(jobs), n)]
    t0 = time.perf_counter()
    bar = Progress(len(batches) * chunks, desc=f"{policy.name} rollouts", unit="chunk") if show_progress else None
    for b, batch in enumerate(batches):
        pad = batch + [batch[-1]] * (n - len(batch))  # a short last batch repeats its last job
        tasks = jnp.asarray([j[0] for j in pad], jnp.int32)
        inits = jnp.asarray([j[1] for j in pad], jnp.int32)
        key, k_reset = jax.random.split(key)
        state = reset(k_reset, tasks, inits)
        pstate = None if init is None else init(state)
        for c in range(chunks):
            key, k = jax.random.split(key)
            state, pstate = run(state, pstate, k)
            done = np.asarray(state.done)
            steps += n * per_call
            if t_first is None:
                t_first = time.perf_counter() - t0  # includes compilation
            if bar:
                bar.update(1, postfix=f"batch {b + 1}/{len(batches)} success {np.asarray(state.success).mean():.2f}")
            if done.all() or (c + 1) * per_call >= horizon:
                if bar:
                    bar.update(chunks - c - 1)
                break
        check_batch({"overflow": state.metrics["overflow"], "error": state.error}, policy.name, benv.env.config)
        success, t = np.asarray(state.success), np.asarray(state.t)
        for w, (task, init) in enumerate(batch):
            records.append({"task": int(benv.env.task_ids[task]), "init_index": int(init),
                            "success": bool(success[w]), "steps": int(t[w])})
    if bar:
        bar.close()
    wall = time.perf_counter() - t0
    return records, {"wall_s": wall, "env_steps": steps, "env_steps_per_s": steps / wall,
                     "first_chunk_s": t_first}


# -- the evaluation engine: one jitted program per batch ----------------------------------------------

TRACE_KEYS = ("action", "eef_pos", "xpos", "xquat", "success", "done")


def batch_program(benv: BatchedEnv, policy: PolicySpec, max_steps: int,
                  record: tuple[int, ...] = ()) -> Callable[..., tuple[dict, dict | None]]:
    """The whole episode batch as one pure function (jit it, or map it over devices with `over_devices`):

        (params, key, tasks [N], init_index [N], perturbation Perturbation [N, ...], extra {.. [N, ...]})
            -> (summary {success, t, error, overflow, eef_pos: [N, ...]}, trace or None)

    reset -> lax.scan over policy queries: render -> (noise) -> policy -> `steps_per_query` x (controller ->
    physics -> predicates). Finished worlds are frozen by BatchedEnv (success latched); an episode also ends
    at `max_steps`; once every world is done the remaining queries are skipped (lax.cond). `record`: world
    positions whose per-step trace (camera images, action, eef position, body poses, success) is returned,
    [steps, R, ...]; recording renders every step."""
    n, steps = benv.num_worlds, policy.steps_per_query
    n_queries = math.ceil(max_steps / steps)
    rec = jnp.asarray(record, jnp.int32) if record else None
    cams = benv.render_config_cameras() if record else ()
    if record and not cams:
        raise ValueError("recording episodes needs a BatchedEnv with a renderer")

    def trace(s: State, a: jax.Array) -> dict:
        out = {"action": a[rec], "eef_pos": s.obs["eef_pos"][rec], "xpos": s.data.xpos[rec],
               "xquat": s.data.xquat[rec], "success": s.success[rec], "done": s.done[rec]}
        return {**out, **{c: s.obs[c][rec] for c in cams}}

    def run(params, key, tasks, init_index, perturbation, extra):
        pol = dataclasses.replace(policy, params=params)
        k_reset, k_run = jax.random.split(key)
        # Images in the state from the start whenever anything renders (the scan carry keeps one structure).
        state = benv.reset(k_reset, tasks, init_index, render=bool(record) or policy.needs_images,
                           perturbation=perturbation)
        pstate = None if pol.init is None else pol.init(policy_obs(benv, pol, state, extra)[1])

        def one(carry, k):
            def active(c):
                s, ps = c
                s, obs = policy_obs(benv, pol, s, extra)
                actions, ps = query(pol, obs, ps, k, n)

                def body(s, a):
                    s = dataclasses.replace(s, done=s.done | (s.t >= max_steps))  # the step cap ends episodes
                    s = benv.step(s, a, render=bool(record))
                    return s, (trace(s, a) if record else None)

                s, tr = jax.lax.scan(body, s, jnp.swapaxes(actions[:, :steps], 0, 1))
                return (s, ps), tr

            def idle(c):
                if not record:
                    return c, None
                tr = trace(c[0], jnp.zeros((n, ACTION_DIM)))
                return c, jax.tree.map(lambda x: jnp.broadcast_to(x, (steps,) + x.shape), tr)

            return jax.lax.cond(jnp.all(carry[0].done), idle, active, carry)

        (state, _), tr = jax.lax.scan(one, (state, pstate), jax.random.split(k_run, n_queries))
        if tr is not None:
            tr = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:])[:max_steps], tr)
        summary = {"success": state.success, "t": state.t, "error": state.error,
                   "overflow": state.metrics["overflow"], "eef_pos": state.obs["eef_pos"]}
        return summary, tr

    return run


def over_devices(program: Callable, devices: list) -> Callable:
    """Data parallel: `program` (from batch_program, built for N/D worlds) on each of D devices, worlds
    split across them (jax.sharding mesh axis "worlds"); inputs and outputs keep a flat world axis
    [N = D * N/D, ...]. Params and key are replicated (each device folds in its index). One device: jit."""
    if len(devices) == 1:
        return jax.jit(program)
    from jax.sharding import Mesh, PartitionSpec as P

    mesh = Mesh(np.asarray(devices), ("worlds",))

    def per_device(params, key, tasks, init_index, perturbation, extra):
        key = jax.random.fold_in(key, jax.lax.axis_index("worlds"))
        return program(params, key, tasks, init_index, perturbation, extra)

    # Each device's trace has its own leading step axis: out_specs split the recorded-world axis instead.
    sharded = jax.shard_map(per_device, mesh=mesh, in_specs=(P(), P(), P("worlds"), P("worlds"), P("worlds"),
                                                              P("worlds")),
                            out_specs=(P("worlds"), P(None, "worlds")), check_vma=False)
    return jax.jit(sharded)   # worlds must split evenly: N = D * (worlds per device)


def check_batch(summary: dict, name: str, config: EnvConfig) -> None:
    """Host checks after a batch: lost contacts / constraints and non-finite actions raise, naming worlds."""
    overflow = np.asarray(summary["overflow"])
    if overflow.any():
        raise RuntimeError(overflow_message(overflow, config))
    err = np.asarray(summary["error"])
    if err.any():
        raise ValueError(f"policy {name!r} sent non-finite actions to world(s) {np.flatnonzero(err)[:10].tolist()}")
