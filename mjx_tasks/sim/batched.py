"""Thin batching wrapper: N worlds of one LiberoEnv, rendered, with latched episode ends.

- physics: `jax.vmap` of the env's pure step;
- goals: one pass over MJX-warp's shared contact buffer for all worlds, then per-world predicates;
- episode end: once a world is done (success or horizon) its success / done / t are latched and it
  receives a hold action (no motion, gripper unchanged), so a finished episode is not undone;
- images: rendered only when asked (`render=True`), because a policy that plans chunks of 8 actions
  reads one image per chunk, not one per step.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from mjx_tasks.sim import predicates
from mjx_tasks.sim.env import ACTION_DIM, LiberoEnv, State
from mjx_tasks.sim.perturbation import Perturbation
from mjx_tasks.sim.precision import full_f32
from mjx_tasks.sim.render import Renderer

CAMERAS = {"agentview": "agentview", "wrist": "robot0_eye_in_hand"}


@dataclass(frozen=True)
class RenderConfig:
    cameras: tuple[str, ...] = ("agentview", "wrist")
    resolution: int = 128
    shadows: bool = False


class BatchedEnv:
    def __init__(self, env: LiberoEnv, render: RenderConfig | None = RenderConfig(),
                 image_transform=None):
        """`image_transform(agentview [N, H, W, 3] uint8, params) -> uint8`, applied after rendering with each
        world's `state.perturbation.image` when set (sensor-noise perturbations)."""
        self.env, self.num_worlds = env, env.num_worlds
        self.render_config = render
        self.image_transform = image_transform
        self.renderer = None
        if render is not None:
            unknown = [c for c in render.cameras if c not in CAMERAS]
            if unknown:
                raise ValueError(f"unknown camera(s) {unknown}; choose from {list(CAMERAS)}")
            self.renderer = Renderer(env.mj_model, env.num_worlds, tuple(CAMERAS[c] for c in render.cameras),
                                     render.resolution, shadows=render.shadows)

    @full_f32
    def reset(self, rng: jax.Array, tasks: jax.Array, init_index: jax.Array, render: bool = True,
              perturbation: Perturbation | None = None) -> State:
        """`perturbation`: per-world values (every leaf with a leading world axis), or None (unperturbed)."""
        n = self.num_worlds
        tasks, init_index = jnp.broadcast_to(tasks, (n,)), jnp.broadcast_to(init_index, (n,))
        keys = jax.random.split(rng, n)
        state = jax.vmap(self.env.reset)(keys, tasks, init_index, jnp.arange(n),
                                             Perturbation() if perturbation is None else perturbation)
        return self.with_images(state) if render else state

    @full_f32
    def step(self, state: State, action: jax.Array, render: bool = True) -> State:
        action = jnp.asarray(action)
        if action.shape != (self.num_worlds, ACTION_DIM):
            raise ValueError(f"action must have shape ({self.num_worlds}, {ACTION_DIM}), got {action.shape}")
        # A finished world holds still: zero motion, gripper kept as it is (sign of its current command).
        hold = jnp.concatenate([jnp.zeros((self.num_worlds, 6)), jnp.sign(state.osc.gripper[:, 1:2])], axis=1)
        action = jnp.where(state.done[:, None], hold, action)
        stepped = jax.vmap(self.env.physics_step)(state, action)
        impl = stepped.data._impl
        valid = jnp.arange(impl.contact__geom.shape[0]) < impl.nacon[0]
        pairs = predicates.batched_contact_pairs(self.env.goals, impl.contact__geom, impl.contact__worldid,
                                                 valid, self.num_worlds)
        new = jax.vmap(self.env.finish_step)(stepped, pairs)
        was = state.done
        new = dataclasses.replace(
            new, success=jnp.where(was, state.success, new.success), done=was | new.done,
            t=jnp.where(was, state.t, new.t), reward=jnp.where(was, 0.0, new.reward))
        if render:
            return self.with_images(new)
        # Keep the last images so the state's structure does not change between rendered and plain steps.
        images = {k: v for k, v in state.obs.items() if k in self.render_config_cameras()}
        return dataclasses.replace(new, obs={**new.obs, **images})

    def render_config_cameras(self) -> tuple[str, ...]:
        return self.render_config.cameras if self.render_config is not None else ()

    @full_f32
    def with_images(self, state: State) -> State:
        if self.renderer is None:
            raise ValueError("this BatchedEnv was built without a renderer (render=None)")
        model_fn = lambda args: self.env.world_model(*args)  # noqa: E731
        images, data = self.renderer(model_fn, (state.task, state.perturbation.model), state.data)
        obs = dict(state.obs)
        for i, name in enumerate(self.render_config.cameras):
            obs[name] = images[:, i]
        image = state.perturbation.image
        if self.image_transform is not None and image is not None and "agentview" in obs:
            # The frame (each world's step count) lets a transform draw anew per frame (noise's "redraw").
            obs["agentview"] = self.image_transform(obs["agentview"], {**image, "frame": state.t})
        return dataclasses.replace(state, data=data, obs=obs)


def check_actions(actions: np.ndarray, num_worlds: int) -> np.ndarray:
    """Host-side validation for actions coming from outside JAX (clear errors before any tracing)."""
    a = np.asarray(actions, dtype=np.float32)
    if a.shape != (num_worlds, ACTION_DIM):
        raise ValueError(f"action must have shape ({num_worlds}, {ACTION_DIM}), got {a.shape}")
    bad = ~np.isfinite(a).all(axis=1)
    if bad.any():
        raise ValueError(f"non-finite action for world(s) {np.flatnonzero(bad)[:10].tolist()}")
    return a
