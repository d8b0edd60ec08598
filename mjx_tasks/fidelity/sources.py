"""Closed-loop action sources for a fidelity episode in MJX (what they emit is replayed open loop elsewhere):
a recorded sequence, a reach-grasp-lift probe, and the scripted expert."""
from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjx_tasks.expert import expert
from mjx_tasks.fidelity.record import free_bodies
from mjx_tasks.fidelity.trace import ACTION_DIM, ActionSource, check_actions, named_id
from mjx_tasks.sim import predicates

if TYPE_CHECKING:  # the runner calls the sources, the sources only name it
    from mjx_tasks.fidelity.sims import MjxRunner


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
    site = named_id(m, mujoco.mjtObj.mjOBJ_SITE, robot["eef_site"])
    eef, rot = d.site_xpos[site].copy(), d.site_xmat[site].reshape(3, 3).copy()
    names = free_bodies(m)
    if target is None:
        items = [p["item"] for p in spec["predicates"] if p.get("item") in names]
        if items:
            target = items[0]
        else:
            ids = [named_id(m, mujoco.mjtObj.mjOBJ_BODY, n) for n in names]
            target = names[int(np.argmin(np.linalg.norm(d.xpos[ids] - eef, axis=1)))]
    if target not in names:
        raise ValueError(f"probe target {target!r} is not a free body; free bodies: {names}")
    b = named_id(m, mujoco.mjtObj.mjOBJ_BODY, target)
    geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] == b and (m.geom_contype[g] or m.geom_conaffinity[g])]
    geoms = geoms or [g for g in range(m.ngeom) if m.geom_bodyid[g] == b]
    signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
    pts = np.concatenate([d.geom_xpos[g] + (m.geom_aabb[g, :3] + signs * m.geom_aabb[g, 3:])
                          @ d.geom_xmat[g].reshape(3, 3).T for g in geoms])  # corners of each geom's box
    axis = d.xaxis[named_id(m, mujoco.mjtObj.mjOBJ_JOINT, robot["gripper_joints"][0])].copy()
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


def probe_factory(target: str | None = None) -> Callable[..., Probe]:
    """A source factory for `MjxRunner.run`: the probe, planned on the settled MJX state."""
    return lambda runner, state, r: make_probe(runner.env.mj_model, r["qpos"], runner.spec, runner.env.robot, target)


def expert_source(runner: MjxRunner) -> ActionSource:
    try:
        return ExpertSource(runner)
    except ImportError as e:
        raise SystemExit(f"--source expert needs mjx_tasks.expert.expert ({e})") from None


class ExpertSource:
    """The scripted expert (mjx_tasks.expert.expert) as a closed-loop source: its policy state lives here, its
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
