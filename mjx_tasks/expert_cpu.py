"""The expert on plain CPU MuJoCo (mjx_tasks.cpu_reference.CpuOSCEnv): fast iteration and success tables.

The same jitted expert step (one world, no vmap) reads the privileged state from `mujoco.MjData`
(float32, as on the device) and the goal atoms from mjx_tasks.predicates over MuJoCo's own contacts;
CpuOSCEnv runs robosuite's controller in float64. A plan that succeeds here succeeds in the MJX env
up to float32 round-off (same model, controller and step sequence).

    python -m mjx_tasks.expert_cpu --suite libero_spatial --tasks 0-9 --episodes 10
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mjx_tasks import cpu_reference, expert, expert_plan, expert_primitives, paths, predicates, scene
from mjx_tasks.env import _load_task
from mjx_tasks.suites import SETTLE_ACTION, SETTLE_STEPS, get_suite, parse_tasks


class CpuExpert:
    """One task of a scene: plan tables, a CpuOSCEnv with the task's fixtures, jitted expert and goal steps."""

    def __init__(self, suite: str, task: int):
        self.spec = _load_task(suite, task)
        self.suite, self.task = suite, task
        self.model = scene.load_model(self.spec["scene"])
        self.robot = scene.robot_spec(self.spec["scene"])
        self.init_states = np.load(paths.task_dir(suite) / f"{task:02d}_init.npy")
        self.plan = expert_plan.build_plan(self.model, self.robot, [self.spec], self.init_states[:1])
        self.tables = expert_primitives.tables(self.plan)
        self.env = cpu_reference.CpuOSCEnv(self.model, self.robot, self.spec.get("fixture_poses"))
        self.goals = predicates.build_table(self.env.model, [self.spec["predicates"]])
        self.horizon = get_suite(suite).horizon
        tb, goals = self.tables, self.goals
        self._step = jax.jit(lambda ps, ob: expert.world_step_verbose(tb, ps, ob))
        self._atoms = jax.jit(lambda xpos, sx, sm, q, geom, valid: predicates.atoms(
            goals, 0, xpos, sx, sm, q, predicates.contact_pairs(goals, geom, valid)))

    def atoms(self) -> np.ndarray:
        d = self.env.data
        n = 256 * max(1, -(-d.ncon // 256))  # padded: fewer recompiles
        geom = np.zeros((n, 2), np.int32)
        geom[: d.ncon] = d.contact.geom[: d.ncon]
        valid = np.arange(n) < d.ncon
        return np.asarray(self._atoms(d.xpos.astype(np.float32), d.site_xpos.astype(np.float32),
                                      d.site_xmat.astype(np.float32), d.qpos.astype(np.float32), geom, valid))

    def run(self, init_index: int, max_steps: int | None = None, trace: bool = False) -> dict:
        env = self.env
        env.reset_to(self.init_states[init_index])
        for _ in range(SETTLE_STEPS):
            env.step(np.asarray(SETTLE_ACTION))
        ps = jax.tree_util.tree_map(lambda x: x[0], expert.initial_state(1))
        horizon = self.horizon if max_steps is None else min(max_steps, self.horizon)
        log, success, t = [], False, 0
        for t in range(1, horizon + 1):
            atoms = self.atoms()
            ob = expert.numpy_obs(env.data, 0, atoms)
            sub, phase = int(ps.sub), int(ps.phase)
            action, ps, cmd = self._step(ps, ob)
            a = np.asarray(action, np.float64)
            if trace:
                R = env.data.site_xmat[self.plan.eef_site].reshape(3, 3)
                rot_err = float(np.linalg.norm(np.asarray(expert_primitives.G.axis_angle(np.asarray(cmd.rot) @ R.T))))
                log.append({"t": t, "sub": sub, "phase": phase, "eef": env.eef_pos.round(4).tolist(),
                            "target": np.asarray(cmd.pos).round(4).tolist(), "rot_err": round(rot_err, 3),
                            "gap": float(ob["qpos"][self.plan.finger_qadr[0]] - ob["qpos"][self.plan.finger_qadr[1]]),
                            "action": a.round(3).tolist(), "atoms": atoms.tolist(),
                            "item": env.data.xpos[self.plan.body[0, min(sub, self.plan.kind.shape[1] - 1)]].round(4).tolist()})
            env.step(a)
            if self.atoms().all():
                success = True
                break
        out = {"suite": self.suite, "task": self.task, "init_index": init_index, "success": success, "steps": t,
               "sub": int(ps.sub), "phase": int(ps.phase), "tries": int(ps.tries)}
        if trace:
            out["trace"] = log
        return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suite", default="libero_spatial")
    p.add_argument("--tasks", default=None)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--first", type=int, default=0, help="first init index")
    p.add_argument("--out", default=None, help="append one JSON line per episode here")
    a = p.parse_args(argv)
    tasks = parse_tasks(a.tasks, get_suite(a.suite))
    out = Path(a.out) if a.out else None
    table = {}
    for task in tasks:
        t0 = time.perf_counter()
        ex = CpuExpert(a.suite, task)
        recs = []
        for i in range(a.first, a.first + a.episodes):
            r = ex.run(i)
            recs.append(r)
            if out:
                with out.open("a") as f:
                    f.write(json.dumps(r) + "\n")
        n = sum(r["success"] for r in recs)
        table[task] = n
        print(f"{a.suite} task {task}: {n}/{len(recs)} ({time.perf_counter() - t0:.0f} s) "
              f"plan {' -> '.join(ex.plan.subgoal_names(0))}; failures "
              f"{[(r['init_index'], r['sub'], r['phase']) for r in recs if not r['success']]}", flush=True)
    print(json.dumps(table), file=sys.stderr)


if __name__ == "__main__":
    main()
