"""Evaluate a policy on LIBERO / LIBERO-Plus in the batched MJX-warp simulator.

    python eval.py                                        # LIBERO-Plus: 4 suites x 7 axes x 5 levels x 70 episodes (GPU)
    python eval.py --grid libero                          # plain LIBERO: 4 suites x 10 tasks x 50 init states
    python eval.py --policy expert --suite libero_10 --episodes 50      # one suite, unperturbed, 50 per task
    python eval.py --policy effvla:sim --suites libero_spatial --axes camera,noise --levels 1,3,5
    python eval.py --policy ckpt:runs/effvla_sim --video 1 --rerun runs/x.rrd   # a train.py run (its final/)
    python eval.py --policy mypkg.policy:MyPolicy --obs-format libero  # any numpy policy (host callback)
    python eval.py latency --substrate effvla --scale l/l/l --dtype bf16
    python eval.py fidelity --suite libero_spatial --task 0

Policies: expert (privileged scripted expert), zero, random, ckpt:PATH (an effvla_jax checkpoint),
SUBSTRATE:SCALE (a randomly initialised effvla_jax substrate, e.g. effvla:sim, for timing a model in the
loop), package.module:callable (numpy in / numpy out, see mjx_tasks/eval/external_policy.py).
Observation conventions: --obs-format (mjx_tasks/sim/obs_format.py: orientation, size, proprio layout).

Results go to runs/<name>/ (default name from grid, policy and seed): config.json, cells.jsonl (one line
per finished cell; re-running the same command resumes and skips finished cells), tables.md (per suite
and per axis, pooled, binomial SE), table_*.csv, table_axis.png, summary.json, videos/.
On a CPU-only machine the defaults shrink to a smoke run (libero_spatial tasks 0,1 x 1 full episode,
2 worlds); pass grid flags to change it.
Across hosts: the same command on each with --coordinator HOST0:PORT --num-processes N --process-id I
(docs/multihost.md): each process runs a share of the unfinished cells on its local devices.
"""
from __future__ import annotations

import argparse
import datetime
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).parent


def parse_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    g = p.add_argument_group("grid")
    g.add_argument("--grid", default="libero-plus", choices=["libero-plus", "libero"],
                   help="default cell set: libero-plus (7 axes x levels 1-5, 70 episodes per cell) or libero "
                        "(unperturbed, 50 init states per task)")
    g.add_argument("--protocol", default="bands", choices=["bands", "libero-plus"],
                   help="bands: our grid (levels = perturbation size, --episodes-per-cell per cell); libero-plus: "
                        "the reference's task list (python -m perturbations.reference import PATH first), each "
                        "task once from init state 0, Total weighted by task count")
    g.add_argument("--instructions", default="reference", choices=["reference", "clean"],
                   help="--protocol libero-plus: the reference's instructions (name suffixes, rewrites) or LIBERO's")
    g.add_argument("--table", default=None, help="--protocol libero-plus: the imported task table (default: the cache's)")
    g.add_argument("--max-tasks", type=int, default=None, metavar="N",
                   help="--protocol libero-plus: only the first N reference tasks of each (suite, axis), in the "
                        "table's order (a rehearsal; its Total is not the benchmark's)")
    g.add_argument("--suites", default=None, help="comma list or 'all' (default: the 4 LIBERO eval suites)")
    g.add_argument("--suite", default=None, help="one suite (same as --suites SUITE)")
    g.add_argument("--axes", default=None,
                   help="comma list of camera,init,noise,light,background,layout,language, 'none' (unperturbed) "
                        "or 'all'")
    g.add_argument("--levels", default="1-5", help="perturbation levels, e.g. '1-5' or '1,3,5'")
    g.add_argument("--modes", default="", help="axis variants, e.g. 'init=reference,layout=shift'")
    g.add_argument("--init-mode", default=None, choices=["true", "reference"],
                   help="robot-init axis: 'true' start pose (default) or 'reference' (LIBERO-Plus's eval loop: "
                        "stored arm qpos, only the OSC nullspace target perturbed); same as --modes init=MODE")
    g.add_argument("--episodes-per-cell", type=int, default=None,
                   help="episodes per (suite, axis, level) cell, spread over the tasks (default 70; unperturbed: "
                        "50 per task)")
    g.add_argument("--episodes", type=int, default=None, help="episodes per task (sets --episodes-per-cell)")
    g.add_argument("--tasks", default=None, help="task indices, e.g. '0,2,5-9' (default: all); with --protocol "
                   "libero-plus the reference tasks whose base is one of these LIBERO tasks")
    g.add_argument("--max-steps", type=int, default=None, help="cap on control steps (default: suite horizon)")
    pp = p.add_argument_group("policy")
    pp.add_argument("--policy", default="expert",
                    help="expert | zero | random | ckpt:PATH | SUBSTRATE:SCALE (e.g. effvla:sim) | module:callable")
    pp.add_argument("--obs-format", default=None,
                    help="image orientation / size / proprio the policy expects (mjx_tasks/sim/obs_format.py): "
                         "effvla (default for our models), libero (rot180-224-eef8, default for module:callable), "
                         "libero-256, robosuite, or ORIENT-SIZE[-PROPRIO]")
    pp.add_argument("--replan", type=int, default=None, help="execute this many actions of each chunk, then re-plan")
    pp.add_argument("--render-size", type=int, default=None, help="render resolution (default: the obs format's)")
    r = p.add_argument_group("run")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--union-scenes", action="store_true",
                   help="run tasks that have a union scene in it (all of libero_object's, libero_10's 0,1,4,7 and "
                        "2,8): one batch and one program per union instead of one per task "
                        "(mjx_tasks.assets.scene_union)")
    r.add_argument("--max-worlds", type=int, default=None, help="worlds per batch (default 4096 on GPU, 2 on CPU)")
    r.add_argument("--contacts-per-world", type=int, default=None, metavar="N",
                   help="MJX-warp contact buffer per world, pooled over a batch (default 256 on GPU; 512 on CPU, "
                        "where the scenes built for layout peak above 256 while they settle)")
    r.add_argument("--worlds", type=int, default=None, help=argparse.SUPPRESS)   # old name of --max-worlds
    r.add_argument("--devices", type=int, default=None, help="local devices to split worlds over (default: all)")
    r.add_argument("--name", default=None, help="run directory runs/<name> (default from grid, policy and seed)")
    r.add_argument("--runs-dir", default="runs")
    r.add_argument("--out", default=None, help="also write the summary JSON here")
    r.add_argument("--video", type=int, default=0, metavar="N", help="mp4s of N episodes per cell (runs/<name>/videos)")
    r.add_argument("--rerun", default=None, metavar="PATH.rrd", help="log the sampled episodes (--video N, or 1) to rerun")
    r.add_argument("--record", default=None, help="append one JSON line per task of unperturbed cells (bench records)")
    r.add_argument("--bench-record", default=None,
                   help="append one summary record (policy, episodes, wall_s, env_steps_per_s, gpu_mem_gb) here")
    r.add_argument("--time-budget", type=float, default=None, metavar="S",
                   help="start no new batch after S seconds; the same command again resumes (device calls)")
    r.add_argument("--no-prefetch", action="store_true",
                   help="build and compile each batch only when it is due (default: the next batch compiles on a "
                        "worker thread while the current one runs; same results)")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.add_argument("--verbose", action="store_true", help="also Warp's kernel-module load messages")
    from effvla_jax import multihost

    multihost.add_flags(p)   # --coordinator, --num-processes, --process-id: the cells split over processes
    return p.parse_args(argv)


def resolve_grid(a: argparse.Namespace, gpu: bool) -> dict:
    """The grid from the flags, validated (ValueError with a clear message on bad input)."""
    from mjx_tasks.eval import grid
    from mjx_tasks.assets.suites import EVAL_SUITES, get_suite, parse_tasks
    from perturbations import cells as pcells

    explicit = any(x is not None for x in (a.suites, a.suite, a.axes, a.tasks, a.episodes, a.episodes_per_cell))
    smoke = not gpu and not explicit and a.grid in ("libero-plus", "libero")
    if a.suites and a.suite:
        raise ValueError("give --suites or --suite, not both")
    for flag, v in (("--suites", a.suites), ("--suite", a.suite)):
        if v is not None and not v.strip(", "):
            raise ValueError(f"{flag} is empty; name one or more of {', '.join(EVAL_SUITES)} (or libero_90)")
    for flag, v in (("--max-worlds", a.max_worlds), ("--worlds", a.worlds), ("--devices", a.devices)):
        if v is not None and v < 1:
            raise ValueError(f"{flag} must be >= 1, got {v}")
    if a.replan is not None and a.replan < 1:
        raise ValueError(f"--replan must be >= 1 (actions executed per chunk), got {a.replan}")
    suites = grid.parse_suites(a.suites or a.suite or ("libero_spatial" if smoke else ",".join(EVAL_SUITES)))
    legacy = (a.suite is not None or a.episodes is not None or a.tasks is not None) and a.axes is None
    if a.axes is not None:
        names = [t.strip() for t in a.axes.split(",") if t.strip()]
        if not names:
            raise ValueError("--axes is empty")
        others = [n for n in names if n != grid.NONE_AXIS]
        axes = ([grid.NONE_AXIS] if grid.NONE_AXIS in names else []) + (pcells.parse_axes(others) if others else [])
    elif a.grid == "libero" or legacy or smoke:
        axes = [grid.NONE_AXIS]
    else:
        axes = list(grid.PLUS_AXES)
    levels = pcells.parse_levels(a.levels)
    if any(ax != grid.NONE_AXIS for ax in axes) and 0 in levels:
        levels = [lv for lv in levels if lv != 0]   # level 0 of every axis is the unperturbed cell: use 'none'
        if not levels:
            raise ValueError("level 0 is the unperturbed cell: pass --axes none instead")
    tasks = None
    if a.tasks is not None or smoke:
        tasks = parse_tasks(a.tasks or "0,1", get_suite(suites[0]))
        for s in suites[1:]:
            parse_tasks(a.tasks or "0,1", get_suite(s))
    n_tasks = len(tasks) if tasks is not None else 10
    if a.episodes is not None and a.episodes_per_cell is not None:
        raise ValueError("give --episodes (per task) or --episodes-per-cell, not both")
    if a.episodes is not None:
        if a.episodes < 1:
            raise ValueError("--episodes must be >= 1")
        per_cell = a.episodes * n_tasks
    elif a.episodes_per_cell is not None:
        per_cell = a.episodes_per_cell
    elif smoke:
        per_cell = n_tasks
    else:
        per_cell = grid.LIBERO_EPISODES_PER_TASK * n_tasks if axes == [grid.NONE_AXIS] else grid.PLUS_EPISODES_PER_CELL
    if per_cell < 1:
        raise ValueError(f"--episodes-per-cell must be >= 1, got {per_cell}")
    modes = {}
    for part in filter(None, (x.strip() for x in a.modes.split(","))):
        k, sep, v = part.partition("=")
        if not sep:
            raise ValueError(f"bad --modes entry {part!r}: use AXIS=MODE, e.g. init=reference")
        modes[k] = v
    if a.init_mode is not None:
        if modes.get("init", a.init_mode) != a.init_mode:
            raise ValueError(f"--init-mode {a.init_mode} contradicts --modes init={modes['init']}")
        modes["init"] = a.init_mode
    if modes:
        pcells.env_requirements([x for x in axes if x != grid.NONE_AXIS], modes)   # validates names and modes
    max_steps = a.max_steps   # None: the suite's horizon (the CPU smoke run too: full episodes, ~1.5 min)
    if max_steps is not None and max_steps < 1:
        raise ValueError("--max-steps must be >= 1")
    cells = grid.make_cells(suites, axes, levels, per_cell, tasks)
    max_worlds = a.max_worlds or a.worlds or (4096 if gpu else 2)
    return {"cells": cells, "suites": suites, "axes": axes, "levels": levels, "episodes_per_cell": per_cell,
            "tasks": tasks, "max_steps": max_steps, "max_worlds": max_worlds, "modes": modes, "smoke": smoke}


def default_run_name(g: dict, policy: str, seed: int) -> str:
    """runs/<name> of a grid: its kind, suites and (perturbed) axes and levels, the policy and seed, so
    that two different grids never meet in one directory and the same command finds its own again."""
    from mjx_tasks.eval import grid
    from mjx_tasks.eval.cli_support import label

    kind = "smoke" if g["smoke"] else ("libero" if g["axes"] == [grid.NONE_AXIS] else "plus")
    suites = "_".join(s.removeprefix("libero_") for s in g["suites"])
    parts = [kind, suites]
    if kind == "plus":
        axes = [x for x in g["axes"] if x != grid.NONE_AXIS]
        parts.append("all" if set(axes) == set(grid.PLUS_AXES) else "_".join(axes))
        if g["levels"] != [1, 2, 3, 4, 5]:
            parts.append("L" + "".join(map(str, g["levels"])))
    if g["tasks"] is not None:
        parts.append("t" + "_".join(map(str, g["tasks"])))
    return label("-".join(parts + [policy, f"s{seed}"]))


def main(argv: list[str] | None = None, runtimes: dict | None = None) -> dict:
    """`runtimes`: cache of scene envs / compiled programs reused across calls in one process (tests)."""
    argv = sys.argv[1:] if argv is None else argv
    from mjx_tasks.assets.paths import enable_jax_cache

    enable_jax_cache()
    if argv and argv[0] == "latency":
        from effvla_jax import latency

        return latency.main(argv[1:])
    if argv and argv[0] == "fidelity":
        from mjx_tasks.fidelity import cli as fidelity

        return fidelity.main(argv[1:])
    a = parse_args(argv)
    if a.verbose:
        import mjx_tasks

        mjx_tasks.set_warp_logging(True)
    from effvla_jax import multihost

    multihost.setup(a, "eval.py")   # before anything touches a JAX backend
    if a.protocol != "libero-plus" and a.max_tasks is not None:
        raise SystemExit("eval.py: --max-tasks belongs to --protocol libero-plus (bands: --tasks, --episodes)")
    if a.protocol == "libero-plus":
        if a.union_scenes:
            raise SystemExit("eval.py: --union-scenes is for --protocol bands (the reference protocol runs each "
                             "task's own scene)")
        from mjx_tasks.eval import reference_cli

        return reference_cli.reference_protocol(a, argv, runtimes)
    t_start = time.perf_counter()
    # Here, not at the top: `import eval` and `eval.py latency` stay free of the simulator.
    from mjx_tasks.eval import cli_support as cs

    gpu = cs.on_gpu()
    try:
        g = resolve_grid(a, gpu)
        contacts = cs.contacts_per_world(a, gpu)
        factory, fmt = cs.policy_factory(a.policy, a.obs_format, a.replan, a.seed)
    except (ValueError, KeyError, FileNotFoundError) as e:
        raise SystemExit(f"eval.py: {e}") from None
    if g["smoke"]:
        print("[eval] no GPU: this is the CPU smoke run (libero_spatial tasks 0,1 x 1 full episode, 2 worlds, "
              "~1.5 min); on a GPU the same command runs the LIBERO-Plus grid (4 suites x 7 axes x 5 levels x 70 "
              "episodes). Pass --suites/--axes/--tasks/--episodes/--max-steps to choose the grid.", file=sys.stderr)
    for flag, v in (("--video", a.video), ("--render-size", a.render_size or 8)):
        if v < 0 or (flag == "--render-size" and v < 8):
            raise SystemExit(f"eval.py: bad {flag} {v}")
    if a.rerun is not None and not a.rerun.endswith(".rrd"):
        raise SystemExit(f"eval.py: --rerun wants a PATH.rrd, got {a.rerun!r}")
    from mjx_tasks.assets.paths import git_commit
    from mjx_tasks.eval import bench_records, engine, grid, tables

    name = a.name or default_run_name(g, a.policy, a.seed)
    proc, n_proc = _process()
    store = grid.ResultStore(Path(a.runs_dir) / name, process=proc)
    result_config = {"cells": [grid.cell_dict(c) for c in g["cells"]], "policy": a.policy, "seed": a.seed,
                     "max_steps": g["max_steps"], "modes": g["modes"], "replan": a.replan,
                     "obs_format": fmt.name if fmt else None, "render_size": a.render_size or (fmt.size if fmt else 128),
                     "max_worlds": g["max_worlds"], "devices": a.devices}
    if a.union_scenes:   # only when set: the run directories of earlier runs keep their config hash
        result_config["union_scenes"] = True
    try:
        multihost.check_same("grid flags", json.dumps(result_config, sort_keys=True, default=str))
    except ValueError as e:
        raise SystemExit(f"eval.py: {e}") from None
    config = {"result_config": result_config, "command": "python eval.py " + " ".join(argv),
              "git_commit": git_commit(), "device": cs.device_name(), "date": datetime.date.today().isoformat(),
              "processes": n_proc}
    store.open(config)
    rr = None
    if a.rerun:
        from mjx_tasks.eval import rerun_log

        rr = rerun_log.open_recording(_process_path(Path(a.rerun), proc))
    cfg = engine.EngineConfig(cells=g["cells"], seed=a.seed, max_steps=g["max_steps"], max_worlds=g["max_worlds"],
                              devices=a.devices, render_size=result_config["render_size"], modes=g["modes"],
                              record=max(a.video, 1 if a.rerun else 0),
                              video_dir=store.root / "videos" if a.video else None, rerun=rr,
                              show_progress=not a.quiet, time_budget=a.time_budget,
                              prefetch=not a.no_prefetch, process_id=proc, num_processes=n_proc,
                              union_scenes=a.union_scenes, contacts_per_world=contacts)
    extra = {"policy": a.policy, "seed": a.seed, "config_hash": grid.config_hash(result_config),
             "device": config["device"], "git_commit": config["git_commit"], "date": config["date"],
             "process": proc, "processes": n_proc}
    try:
        out = engine.run(cfg, factory, store, extra, runtimes)
    except KeyboardInterrupt:
        n = len(store.finished())
        raise SystemExit(f"\neval.py: interrupted; {n} cell(s) saved in {store.root}; run the same command "
                         "to resume") from None
    if rr is not None:
        rr.flush()
    records, stats = gather_processes(store, g["cells"], out)
    if proc != 0:   # process 0 writes the tables and the summary of the whole grid
        print(f"[eval] process {proc} of {n_proc}: {cs.run_line(out['stats'], len(out['records']))}; "
              f"cells in {store.cells_path}", file=sys.stderr)
        return {"run_dir": str(store.root), "process": proc, "processes": n_proc, **out["stats"]}
    paths = tables.write(records, store.root, grid.PLUS_AXES)
    ts = tables.per_suite(records, grid.PLUS_AXES)
    pooled = ts.cells[(tables.TOTAL, tables.TOTAL)]
    print(tables.markdown(ts))
    if len({r["level"] for r in records}) > 1 or any(r["axis"] != grid.NONE_AXIS for r in records):
        print(tables.markdown(tables.per_axis(records, grid.PLUS_AXES)))
    print(per_task_table(records))
    wall = time.perf_counter() - t_start
    summary = {"run_dir": str(store.root), "policy": a.policy, "seed": a.seed, "episodes": pooled.episodes,
               "successes": pooled.successes, "success_rate": pooled.rate, "se": pooled.se,
               "cells": len(records), **{k: v for k, v in stats.items()},
               "env_steps_per_s": stats["env_steps"] / stats["rollout_s"] if stats["rollout_s"] else None,
               "total_wall_s": wall, "gpu_mem_gb": cs.gpu_mem_gb(),
               # over every finished cell, this invocation's and earlier (resumed) ones: rollout time, episode steps
               "grid_rollout_s": sum(r["wall_s"] for r in records), "grid_env_steps": sum(r["env_steps"] for r in records),
               "grid_compile_s": sum(r["compile_s"] for r in records), "grid_cells": len(g["cells"]),
               "tables": {k: str(v) for k, v in paths.items()},
               **{k: config[k] for k in ("command", "git_commit", "device", "date")}}
    cs.write_json(store.root / "summary.json", summary)
    if a.out:
        cs.write_json(Path(a.out), summary)
    over = f" over {n_proc} processes" if n_proc > 1 else ""
    print(f"{pooled.successes}/{pooled.episodes} = {100 * pooled.rate:.1f} ± {100 * pooled.se:.1f} %  "
          f"({cs.run_line(stats, len(records))}{over}); results in {store.root}")
    if a.record:
        bench_records.append_records(Path(a.record), records, summary, g["max_steps"])
    if a.bench_record:
        bench_records.append_bench(Path(a.bench_record), summary, g)
    return summary


def _process() -> tuple[int, int]:
    """(this process's index, process count) of the jax.distributed run; (0, 1) for a single process."""
    import jax

    return jax.process_index(), jax.process_count()


def _process_path(path: Path, proc: int) -> Path:
    """A file every process writes for itself: process 0 the path as given, process I > 0 NAME.p{I}.EXT."""
    return path if proc == 0 else path.with_name(f"{path.stem}.p{proc}{path.suffix}")


# Engine stats summed over processes, except those where the processes run side by side (the longest).
_SUMMED_STATS = ("batches_run", "batches_total", "env_steps", "sim_steps")
_TIMED_STATS = ("compile_s", "compile_overlapped_s", "rollout_s", "wall_s")


def gather_processes(store, cells: list, out: dict) -> tuple[list[dict], dict]:
    """The whole run's records (grid order) and stats, once every process has finished its share. The
    stats' all-gather is also the barrier: after it, every process's cells are written (fsynced), and
    process 0 reads them from the run directory. Counts are summed, seconds the longest process's (so
    env_steps / rollout_s is the run's rate); the per-process figures are kept under "per_process"."""
    import jax
    import numpy as np
    from effvla_jax import multihost

    if jax.process_count() == 1:
        return out["records"], out["stats"]
    st = out["stats"]
    counts = multihost.allgather(np.asarray([int(st[k]) for k in _SUMMED_STATS] + [int(st["stopped_early"])],
                                            np.int32))
    times = multihost.allgather(np.asarray([float(st[k]) for k in _TIMED_STATS], np.float32))
    stats = dict(st)
    for j, k in enumerate(_SUMMED_STATS):
        stats[k] = int(counts[:, j].sum())
    for j, k in enumerate(_TIMED_STATS):
        stats[k] = float(times[:, j].max())
    stats["stopped_early"] = bool(counts[:, -1].any())
    stats["per_process"] = [{**{k: int(c[j]) for j, k in enumerate(_SUMMED_STATS)},
                             **{k: float(t[j]) for j, k in enumerate(_TIMED_STATS)}} for c, t in zip(counts, times)]
    stats["processes"] = jax.process_count()
    done = store.finished()
    return [done[c.id] for c in cells if c.id in done], stats


def per_task_table(records: list[dict]) -> str:
    """Per-task success of the unperturbed cells (plain LIBERO), if any."""
    plain = [r for r in records if r["axis"] == "none"]
    if not plain:
        return ""
    lines = [f"{'suite':<16} {'task':>4}  success", "-" * 34]
    for r in plain:
        for t, (n, s) in sorted(r["per_task"].items(), key=lambda x: int(x[0])):
            lines.append(f"{r['suite']:<16} {t:>4}  {s:>3}/{n:<3} {100 * s / max(1, n):5.1f}%")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
