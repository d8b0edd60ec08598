"""The simulator: a LIBERO scene as a pure, batched MJX-warp environment (env, batched env, OSC controller,
arm, goal predicates, renderer, precision), the policy interface its rollouts call (policy.py), what a
policy sees of an observation (obs_format.py), and the CPU MuJoCo twin (cpu_reference.py). Imports only
mjx_tasks.assets."""
