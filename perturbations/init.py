"""LIBERO-Plus robot initial state: the arm starts r rad (joint-space norm) from its nominal pose.

The reference (sylvestf/LIBERO-plus) defines 500 robot variants `MountedPanda1..500`
(libero/libero/envs/robots/mounted_panda.py) whose `init_qpos` is the nominal
[0, -0.161, 0, -2.4446, 0, 2.2268, pi/4] plus r times a random unit vector, r = 0.1 for variants
1-100, 0.2 for 101-200, ... 0.5 for 401-500; a task name's `_initstate_<k>` selects variant k
(libero/libero/envs/env_wrapper.py). `env.reset()` puts the arm at that pose and builds robosuite's
OSC controller there: its nullspace posture target (`initial_joint`), its orientation goal
(`goal_ori`, kept while rotation commands are exactly zero) and its cached robot state (used for the
first control step after a state load) all belong to the perturbed pose. The evaluation loop then
calls `env.set_init_state(init_states[episode])`, and for these tasks
`Benchmark.get_task_init_states` loads the task's original init file (the name is cut at `_view_`),
whose states hold the usual near-nominal arm qpos: the arm is put back. So the reference perturbs
the controller, not the start pose: during the 10 settling steps (zero rotation) the arm is pulled
toward the perturbed pose's hand orientation and posture (on CPU with robosuite's loop: 0.3-0.4 rad,
5-7 cm at the hand for r = 0.5), and the nullspace target stays perturbed for the whole episode.

Two modes, both emitting `nullspace_target` and `reset_qpos` = nominal + r u (`reset_qpos` is the
pose robosuite's controller was built at; mjx_tasks.sim.env uses its nominal pose for that cache unless
the perturbation sets it):
- "true" (default): the arm really starts at nominal + r u (`qpos_delta` on the arm joints; objects
  keep the task's init state), as if the reload did not happen;
- "reference": the stored arm qpos, only the controller perturbed, as the reference evaluation runs.
The stored arm qpos differs from the nominal by a few hundredths of a rad per init state, so the true
start needs the world's init state: `resolve(pert, scene, task, init_state)` turns the sampled offset
into the exact `qpos_delta` (`sample` alone applies r u on top of the stored pose).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from mjx_tasks.sim.perturbation import Perturbation
from perturbations.base import SceneInfo, check_level

NAME = "init"
RADII = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5)   # rad, joint-space norm of the offset, per level
MODES = ("true", "reference")


@dataclass(frozen=True)
class RobotInit:
    mode: str = "true"
    NAME: ClassVar[str] = NAME

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"init mode must be one of {MODES}, got {self.mode!r}")

    def sample(self, key: jax.Array, level: int, scene: SceneInfo) -> Perturbation:
        """One world: a uniformly random direction in joint space, at the level's radius."""
        r = RADII[check_level(level)]
        u = jax.random.normal(key, (7,), jnp.float32)
        u = u / jnp.linalg.norm(u)
        return _perturbation(scene, r * u, self.mode)

    def identity(self, scene: SceneInfo) -> Perturbation:
        return _perturbation(scene, jnp.zeros(7, jnp.float32), self.mode)

    def resolve(self, pert: Perturbation, scene: SceneInfo, task: jax.Array, init_state: jax.Array) -> Perturbation:
        """True mode: set the arm joints' `qpos_delta` so that this world's arm starts exactly at the
        sampled pose (= its nullspace target), whatever arm qpos its init state stores. Unperturbed
        worlds (zero offset) and reference mode are returned unchanged."""
        if self.mode == "reference":
            return pert
        adr = np.asarray(scene.arm_qpos_adr)
        target = jnp.asarray(pert.nullspace_target, jnp.float32)
        offset = target - jnp.asarray(scene.nominal_arm_qpos, jnp.float32)
        stored = jnp.asarray(init_state, jnp.float32)[1 + adr]
        arm = jnp.where(jnp.any(offset != 0), target - stored, 0.0)
        return dataclasses.replace(pert, qpos_delta=jnp.asarray(pert.qpos_delta).at[adr].set(arm))


def _perturbation(scene: SceneInfo, offset: jax.Array, mode: str) -> Perturbation:
    nq = scene.mj_model.nq
    adr = np.asarray(scene.arm_qpos_adr)
    if adr.shape != (7,):
        raise ValueError(f"expected 7 arm joints, the scene has {adr.shape[0]}")
    target = jnp.asarray(scene.nominal_arm_qpos, jnp.float32) + offset
    delta = jnp.zeros(nq, jnp.float32)
    if mode == "true":
        delta = delta.at[adr].set(offset)
    return Perturbation(qpos_delta=delta, nullspace_target=target, reset_qpos=target)


_DEFAULT = RobotInit()
sample = _DEFAULT.sample
identity = _DEFAULT.identity
resolve = _DEFAULT.resolve


def axis(mode: str = "true") -> RobotInit:
    """The axis in `mode` ("true" or "reference"; eval.py's `--init-mode` / `--modes init=MODE`)."""
    return RobotInit(mode)
