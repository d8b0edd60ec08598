"""The expert on plain CPU MuJoCo (mjx_tasks.sim.cpu_reference.CpuOSCEnv): fast iteration and success tables.

The same jitted expert step (one world, no vmap) reads the privileged state from `mujoco.MjData`
(float32, as on the device) and the goal atoms from mjx_tasks.sim.predicates over MuJoCo's own contacts;
CpuOSCEnv runs robosuite's controller in float64. A plan that succeeds here succeeds in the MJX env
up to float32 round-off (same model, controller and step sequence).

    python -m mjx_tasks.expert.cpu --suite libero_spatial --tasks 0-9 --episodes 10
"""
from __future__ import annotations

import argparse
import datetime
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

from mjx_tasks.assets import paths, scene
from mjx_tasks.assets.suites import SETTLE_ACTION, SETTLE_STEPS, get_suite, parse_tasks
from mjx_tasks.assets.tasks import load_task
from mjx_tasks.expert import expert, plan as expert_plan, primitives as expert_primitives
from mjx_tasks.sim import cpu_reference, predicates


class CpuExpert:
    """One task of a scene: plan tables, a CpuOSCEnv with the task's fixtures, jitted expert and goal steps."""

    def __init__(self, suite: str, task: int):
        self.spec = load_task(suite, task)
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

    def reset(self, init_index: int, qpos_edit: dict[int, float] | None = None) -> None:
        """Load an init state (optionally with some qpos entries overwritten, e.g. a drawer opened) and settle."""
        state = np.array(self.init_states[init_index], np.float64)
        for adr, q in (qpos_edit or {}).items():
            state[1 + adr] = q
        self.env.reset_to(state)
        for _ in range(SETTLE_STEPS):
            self.env.step(np.asarray(SETTLE_ACTION))

    def steps(self, horizon: int, ps: expert.ExpertState | None = None):
        """Drive the expert from the env's current state: yields (t, expert state before the step, its
        command, the action, the goal atoms after the step, the expert state after it) for t = 1..horizon."""
        if ps is None:
            ps = jax.tree_util.tree_map(lambda x: x[0], expert.initial_state(1))
        for t in range(1, horizon + 1):
            ob = expert.numpy_obs(self.env.data, 0, self.atoms())
            action, nxt, cmd = self._step(ps, ob)
            self.env.step(np.asarray(action, np.float64))
            yield t, ps, cmd, np.asarray(action), self.atoms(), nxt
            ps = nxt

    def episode(self, init_index: int, max_steps: int | None = None):
        """`reset(init_index)`, then `steps` until the goal holds (that step included) or the horizon
        (`max_steps` if shorter): one evaluation episode, as LIBERO ends it at its first success."""
        self.reset(init_index)
        for item in self.steps(self.horizon if max_steps is None else min(max_steps, self.horizon)):
            yield item
            if item[4].all():
                return

    def run(self, init_index: int, max_steps: int | None = None, trace: bool = False) -> dict:
        log, success, t, ps = [], False, 0, None
        for t, before, cmd, a, atoms, ps in self.episode(init_index, max_steps):
            if trace:
                d = self.env.data
                sub = int(before.sub)
                log.append({"t": t, "sub": sub, "phase": int(before.phase), "eef": self.env.eef_pos.round(4).tolist(),
                            "target": np.asarray(cmd.pos).round(4).tolist(), "action": a.round(3).tolist(),
                            "atoms": atoms.tolist(),
                            "item": d.xpos[self.plan.body[0, min(sub, self.plan.kind.shape[1] - 1)]].round(4).tolist()})
            success = bool(atoms.all())
        out = {"suite": self.suite, "task": self.task, "init_index": init_index, "success": success, "steps": t,
               "sub": int(ps.sub), "phase": int(ps.phase), "tries": int(ps.tries)}
        if trace:
            out["trace"] = log
        return out


def _provenance(argv: list[str] | None) -> dict:
    commit = paths.git_commit()
    args = sys.argv[1:] if argv is None else argv
    return {"device": "cpu", "date": datetime.date.today().isoformat(), "git_commit": commit,
            "command": "python -m mjx_tasks.expert.cpu " + " ".join(args)}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suite", default="libero_spatial")
    p.add_argument("--tasks", default=None)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--first", type=int, default=0, help="first init index")
    p.add_argument("--out", default=None, help="append one JSON line per episode here")
    p.add_argument("--record", default=None,
                   help="append one JSON line per task (device 'cpu'), e.g. bench/results/expert_cpu.jsonl")
    p.add_argument("--note", default=None, help="a 'note' field for the --record lines")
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
        if a.record:
            paths.append_jsonl(a.record, {**_provenance(argv), "suite": a.suite, "task": task, "episodes": len(recs),
                                          "first_init": a.first, "success_rate": n / len(recs),
                                          "failures": [r["init_index"] for r in recs if not r["success"]],
                                          **({"note": a.note} if a.note else {})})
        print(f"{a.suite} task {task}: {n}/{len(recs)} ({time.perf_counter() - t0:.0f} s) "
              f"plan {' -> '.join(ex.plan.subgoal_names(0))}; failures "
              f"{[(r['init_index'], r['sub'], r['phase']) for r in recs if not r['success']]}", flush=True)
    print(json.dumps(table), file=sys.stderr)


if __name__ == "__main__":
    main()
