"""python -m mjx_tasks.fidelity [record | replay | report] ...: the same CLI as `python eval.py fidelity`."""
from mjx_tasks.fidelity.cli import main

main()
