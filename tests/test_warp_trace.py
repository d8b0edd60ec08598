"""bench/warp_trace.py on warp's CPU backend: the CPU expert's states along its episodes, tiled over the worlds
of the traced Data (--expert-inits), and the record of one traced substep."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

import warp_trace  # noqa: E402


def test_expert_states_tile_over_the_worlds_and_are_traced(tmp_path):
    from mujoco.mjx.third_party import mujoco_warp as mjw

    m, d = warp_trace.held_state("libero_spatial", 0, settle_substeps=10)
    states = warp_trace.expert_states("libero_spatial", 0, [0, 1], m.nq, max_steps=3)
    assert {k: v.shape[0] for k, v in states.items()} == {k: 6 for k in warp_trace.STATE_FIELDS}
    assert np.abs(states["qpos"][2] - states["qpos"][0]).max() > 0          # the arm moved between them
    dx = mjw.put_data(m, d, nworld=8, nconmax=256, njmax=768)
    warp_trace.put_states(dx, states, 8)
    for k in warp_trace.STATE_FIELDS:
        got = getattr(dx, k).numpy()
        np.testing.assert_array_equal(got, states[k][np.arange(8) % 6].astype(np.float32), err_msg=k)

    out = tmp_path / "trace.jsonl"
    warp_trace.main(["--worlds", "2", "--steps", "1", "--expert-inits", "0", "--expert-max-steps", "2",
                     "--out", str(out)])
    (rec,) = [json.loads(x) for x in out.read_text().splitlines()]
    assert rec["state"] == "expert:0 (2 samples)" and rec["worlds"] == 2
    assert rec["solver_niter_max"] >= 1 and rec["ms_per_substep"] > 0 and rec["contacts_per_world"] > 0
