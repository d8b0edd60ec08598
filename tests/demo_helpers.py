"""Constructed demo shards for tests (random frames and actions in the effvla-demos format): used by the
demo-format, training and backbone-init tests."""
from __future__ import annotations

import math

import numpy as np

from mjx_tasks.assets import demo_format


def constructed_episode(rng, task: int, T: int, R: int, K: int, cams=("agentview", "wrist")
                        ) -> demo_format.Episode:
    nf = math.ceil(T / K)
    return demo_format.Episode(task=task, init=int(rng.integers(50)), success=True,
                               proprio=rng.standard_normal((T, 8)).astype(np.float32),
                               actions=rng.uniform(-1, 1, (T, 7)).astype(np.float32),
                               images={c: rng.integers(0, 256, (nf, R, R, 3), np.uint8) for c in cams})


def write_constructed_demos(tmp_path, R=16, K=2, n=5, shard_episodes=2, seed=0):
    rng = np.random.default_rng(seed)
    w = demo_format.ShardWriter(tmp_path / "d", ("agentview", "wrist"), R, K, shard_episodes)
    t0 = w.task_index("libero_spatial", 3, "pick up the bowl")
    t1 = w.task_index("libero_object", 0, "pick up the soup")
    eps = [constructed_episode(rng, [t0, t1][i % 2], int(rng.integers(3, 12)), R, K) for i in range(n)]
    for e in eps:
        w.add(e, keep=True)
    w.add(constructed_episode(rng, t0, 4, R, K), keep=False)           # a failed episode: counted, not stored
    w.flush()
    return w, eps
