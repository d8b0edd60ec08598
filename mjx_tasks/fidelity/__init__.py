"""Fidelity of the MJX-warp env against the reference LIBERO env and CPU MuJoCo: record episodes in MJX
(record.py), replay them open loop in the reference and the CPU twin (sims.py), compare traces
(trace.py) against the float32 floor (floor.py), with recorded / probe / expert action sources
(sources.py); `python eval.py fidelity ...` (or `python -m mjx_tasks.fidelity ...`) runs cli.py.
Imports only mjx_tasks.assets, mjx_tasks.sim and mjx_tasks.expert."""
