"""The scripted expert: a plan per task (plan.py, geometry.py), jittable primitives (primitives.py,
geom_jax.py), the batched expert policy (expert.py), the same expert on CPU MuJoCo (cpu.py), and demo
generation (demos.py). Imports only mjx_tasks.assets and mjx_tasks.sim."""
