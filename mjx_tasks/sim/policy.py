"""The policy interface of the simulator's rollouts (mjx_tasks.eval.rollout, demo generation, fidelity records).

A policy is a pure function over the batched observation dict, jitted together with the simulator:
- stateless: `fn(params, obs, key) -> actions [N, chunk, 7]`;
- stateful (`init` given): `init(obs) -> pstate` once per batch of episodes, then
  `fn(params, obs, pstate, key) -> (actions [N, chunk, 7], pstate)`; the policy state is any pytree
  and is carried through the jitted rollout (no host round-trips).
With `privileged=True`, `obs["privileged"]` holds simulator state that a deployed policy cannot see
(`privileged_obs`: body / site / geom poses, qpos, qvel, the goal atoms, the world's task index); the
scripted expert (mjx_tasks.expert.expert) reads it.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from mjx_tasks.sim.batched import BatchedEnv
from mjx_tasks.sim.env import ACTION_DIM, State

Policy = Callable[..., Any]


@dataclass(frozen=True)
class PolicySpec:
    fn: Policy
    params: Any = None
    chunk: int = 8
    needs_images: bool = False
    name: str = "policy"
    init: Callable[[dict], Any] | None = None   # stateful policies: obs -> initial policy state
    privileged: bool = False                   # obs["privileged"] = privileged_obs(state)
    # Execute the first `replan` actions of every chunk, then query again (None = the whole chunk).
    replan: int | None = None
    # Instructions (one per world, host side) -> per-world arrays merged into every obs (e.g. tokens).
    encode: Callable[[list[str]], dict[str, np.ndarray]] | None = None
    host_callback: bool = False                # calls host code (numpy policies): one device only

    def __post_init__(self) -> None:
        if self.chunk < 1:
            raise ValueError(f"policy {self.name!r}: chunk must be >= 1, got {self.chunk}")
        if self.replan is not None and not 1 <= self.replan <= self.chunk:
            raise ValueError(f"policy {self.name!r}: replan must be in 1..chunk={self.chunk}, got {self.replan}")

    @property
    def steps_per_query(self) -> int:
        return self.chunk if self.replan is None else self.replan


def privileged_obs(state: State) -> dict[str, jax.Array]:
    """Batched simulator state for privileged policies: poses from the last physics forward, the goal
    atoms of the last step (all False right after a reset) and each world's task index."""
    d = state.data
    n = d.qpos.shape[0]
    mat = lambda x: x.reshape(n, -1, 3, 3)  # noqa: E731
    return {"xpos": d.xpos, "xmat": mat(d.xmat), "xquat": d.xquat, "site_xpos": d.site_xpos,
            "site_xmat": mat(d.site_xmat), "geom_xpos": d.geom_xpos, "geom_xmat": mat(d.geom_xmat),
            "qpos": d.qpos, "qvel": d.qvel, "atoms": state.metrics["atoms"], "task": state.task}


def policy_obs(benv: BatchedEnv, policy: PolicySpec, state: State,
               extra: dict | None = None) -> tuple[State, dict]:
    """(state with fresh images if the policy reads them, the observation dict the policy gets).
    `extra`: per-world arrays constant over the episode (instruction tokens), merged into obs."""
    if policy.needs_images:
        state = benv.with_images(state)
    obs = {**state.obs, **(extra or {})}
    if policy.privileged:
        obs["privileged"] = privileged_obs(state)
    return state, obs


def query(policy: PolicySpec, obs: dict, pstate: Any, key: jax.Array, num_worlds: int) -> tuple[jax.Array, Any]:
    """One policy query: (actions [N, chunk, 7], next policy state) for stateless and stateful policies."""
    if policy.init is None:
        actions = policy.fn(policy.params, obs, key)
    else:
        actions, pstate = policy.fn(policy.params, obs, pstate, key)
    if actions.shape != (num_worlds, policy.chunk, ACTION_DIM):
        raise ValueError(f"policy {policy.name!r} returned actions of shape {actions.shape}, expected "
                         f"{(num_worlds, policy.chunk, ACTION_DIM)}")
    return actions, pstate


def zero_policy(chunk: int = 8) -> PolicySpec:
    def fn(params, obs, key):
        n = obs["eef_pos"].shape[0]
        return jnp.zeros((n, chunk, ACTION_DIM))
    return PolicySpec(fn, chunk=chunk, name="zero")


def random_policy(chunk: int = 8) -> PolicySpec:
    def fn(params, obs, key):
        n = obs["eef_pos"].shape[0]
        return jax.random.uniform(key, (n, chunk, ACTION_DIM), minval=-1.0, maxval=1.0)
    return PolicySpec(fn, chunk=chunk, name="random")
