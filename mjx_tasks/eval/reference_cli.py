"""`eval.py --protocol libero-plus`: the flags checked, the run directory and summary of a reference run
(the run itself: reference_run.py). eval.py imports this module inside main, so that `import eval` stays
free of the simulator."""
from __future__ import annotations

import argparse
import datetime
import time
from pathlib import Path

import jax

from mjx_tasks.assets.paths import git_commit
from mjx_tasks.assets.suites import EVAL_SUITES, get_suite, parse_tasks
from mjx_tasks.eval import bench_records, engine, grid, reference_run
from mjx_tasks.eval.cli_support import (contacts_per_world, device_name, gpu_mem_gb, label, on_gpu, policy_factory,
                                        run_line, write_json)
from perturbations.reference import load_table, scoring


def reference_protocol(a: argparse.Namespace, argv: list[str], runtimes: dict | None) -> dict:
    """`--protocol libero-plus`: every task of the imported reference table once (mjx_tasks/eval/reference_run)."""
    t_start = time.perf_counter()
    gpu = on_gpu()
    try:
        if jax.process_count() > 1:
            raise ValueError("--protocol libero-plus runs in one process (its chunks are not split across "
                             "processes yet); drop --num-processes")
        if a.episodes is not None or a.episodes_per_cell is not None or a.levels != "1-5":
            raise ValueError("--protocol libero-plus runs each reference task once: --episodes, --episodes-per-cell "
                             "and --levels belong to --protocol bands")
        if a.max_tasks is not None and a.max_tasks < 1:
            raise ValueError(f"--max-tasks must be >= 1, got {a.max_tasks}")
        table = load_table(a.table)
        suites = grid.parse_suites(a.suites or a.suite or ",".join(EVAL_SUITES))
        axes = [x.strip() for x in a.axes.split(",") if x.strip()] if a.axes and a.axes != "all" else None
        # --tasks: base tasks, the same indices in every suite (checked against each)
        bases = sorted({t for s in suites for t in parse_tasks(a.tasks, get_suite(s))}) if a.tasks else None
        factory, fmt = policy_factory(a.policy, a.obs_format, a.replan, a.seed)
        max_worlds = a.max_worlds or a.worlds or (4096 if gpu else 2)
        if max_worlds < 1:
            raise ValueError(f"--max-worlds must be >= 1, got {max_worlds}")
        contacts = contacts_per_world(a, gpu)
        plan, _ = reference_run.chunks(table, suites, axes, max_worlds, bases, a.max_tasks)
        if not plan:
            raise ValueError(f"no reference task of {', '.join(suites)} matches --axes/--tasks")
    except (ValueError, KeyError, FileNotFoundError) as e:
        raise SystemExit(f"eval.py: {e}") from None
    render = a.render_size or (fmt.size if fmt else 128)
    subset = (f"-t{a.tasks}" if bases else "") + (f"-n{a.max_tasks}" if a.max_tasks else "")
    name = a.name or label(f"ref-{'_'.join(s.removeprefix('libero_') for s in suites)}"
                            f"{'-' + '_'.join(axes) if axes else ''}{subset}-{a.instructions}-{a.policy}-s{a.seed}")
    store = grid.ResultStore(Path(a.runs_dir) / name)
    result_config = {"protocol": "libero-plus", "table": str(table.path), "table_source": table.source,
                     "suites": suites, "axes": axes, "policy": a.policy, "seed": a.seed, "max_steps": a.max_steps,
                     "instructions": a.instructions, "replan": a.replan, "render_size": render,
                     "obs_format": fmt.name if fmt else None, "max_worlds": max_worlds, "devices": a.devices}
    if bases or a.max_tasks:   # only when set: a full run's config (and run directory) stays as it was
        result_config.update(bases=bases, max_tasks=a.max_tasks)
    config = {"result_config": result_config, "command": "python eval.py " + " ".join(argv),
              "git_commit": git_commit(), "device": device_name(), "date": datetime.date.today().isoformat()}
    store.open(config)
    cfg = engine.EngineConfig(cells=[], seed=a.seed, max_steps=a.max_steps, max_worlds=max_worlds, devices=a.devices,
                              render_size=render, show_progress=not a.quiet, time_budget=a.time_budget,
                              contacts_per_world=contacts)
    extra = {"policy": a.policy, "seed": a.seed, "config_hash": grid.config_hash(result_config),
             **{k: config[k] for k in ("device", "git_commit", "date")}}
    try:
        out = reference_run.run(table, suites, axes, cfg, factory, store, extra, a.instructions, runtimes,
                                bases=bases, per_axis=a.max_tasks)
    except KeyboardInterrupt:
        raise SystemExit(f"\neval.py: interrupted; {len(store.finished())} batch(es) saved in {store.root}; run the "
                         "same command to resume") from None
    stats = out["stats"]
    if not out["tasks"]:
        raise SystemExit(f"eval.py: no reference task finished ({run_line(stats, 0)})")
    scores = scoring.weighted_total(out["tasks"])
    text = reference_run.markdown(scores, reference_run.sources_by_axis(out["records"]))
    (store.root / "tables.md").write_text(text + "\n")
    print(text)
    total = scores.total
    summary = {"run_dir": str(store.root), "protocol": "libero-plus", "policy": a.policy, "seed": a.seed,
               "tasks": total.tasks, "tasks_planned": sum(len(c.tasks) for c in plan), "successes": total.successes,
               "success_rate": total.rate, "by_suite": {k: v.rate for k, v in scores.by_suite.items()},
               "by_axis": {k: v.rate for k, v in scores.by_axis.items()},
               "by_axis_tasks": {k: v.tasks for k, v in scores.by_axis.items()}, **stats,
               "env_steps_per_s": stats["env_steps"] / stats["rollout_s"] if stats["rollout_s"] else None,
               "total_wall_s": time.perf_counter() - t_start, "gpu_mem_gb": gpu_mem_gb(), "suites": suites,
               "max_worlds": max_worlds, **({"bases": bases, "max_tasks": a.max_tasks} if subset else {}),
               # over every finished chunk, this invocation's and earlier (resumed) ones
               "grid_rollout_s": sum(r["wall_s"] for r in out["records"]),
               "grid_compile_s": sum(r["compile_s"] for r in out["records"]),
               "grid_env_steps": sum(r["env_steps"] for r in out["records"]),
               **{k: config[k] for k in ("command", "git_commit", "device", "date")}}
    write_json(store.root / "summary.json", summary)
    if a.out:
        write_json(Path(a.out), summary)
    print(f"{total.successes}/{total.tasks} reference tasks = {100 * total.rate:.1f} %  "
          f"({run_line(stats, len(out['records']))}); results in {store.root}")
    if a.bench_record:
        bench_records.append_reference(Path(a.bench_record), summary)
    return summary
