"""LIBERO-Plus as the reference defines it: its fixed task list, imported from a local checkout.

    python -m perturbations.reference import /path/to/LIBERO-plus        # once; writes the cache table
    table = load_table()                                                 # ReferenceTable of 10,030 Tasks
    scores = weighted_total({task: success for task, success in ...})   # per suite / axis / level, Total
    batches = plan(table)                                                # per (suite, scene, axis): one env each
    ws = worlds(batch, scene_info, table); pert = stack(ws)              # per-world perturbations, instructions

names.py decodes task names, bddl.py reads BDDL files, robots.py the robot variants, importer.py builds
the table, table.py loads it, scoring.py scores results, protocol.py turns tasks into our env's
per-world perturbations. The reference's files are read, never imported.
"""
from perturbations.reference.importer import build, import_checkout
from perturbations.reference.protocol import Batch, World, instruction, plan, stack, world_perturbation, worlds
from perturbations.reference.scoring import Rate, Scores, suite_weights, weighted_mean, weighted_total
from perturbations.reference.table import (IMPORT_COMMAND, AddedObject, BaseTask, CameraView, Layout, ReferenceTable,
                                           TableMissing, Task, default_path, load_table)

__all__ = ["AddedObject", "BaseTask", "Batch", "CameraView", "IMPORT_COMMAND", "Layout", "Rate", "ReferenceTable",
           "Scores", "TableMissing", "Task", "World", "build", "default_path", "import_checkout", "instruction",
           "load_table", "plan", "stack", "suite_weights", "weighted_mean", "weighted_total", "world_perturbation",
           "worlds"]
