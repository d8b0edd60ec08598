"""Evaluation: the grid of cells (grid.py), the engine running them as one jitted program per batch
(engine.py, rollout.py), result tables (tables.py), videos and rerun logs (video.py, rerun_log.py), and the
policies it runs besides the scripted expert: the effvla_jax adapter (effvla_policy.py) and external
policies through an observation format (external_policy.py); eval.py's shared pieces (cli_support.py) and
its `--protocol libero-plus` path (reference_cli.py, running reference_run.py). The top of mjx_tasks: the
only package that imports perturbations (and effvla_jax).
"""
