"""Rendered observations: shape, dtype, content, and orientation against the reference env's own camera."""
from __future__ import annotations

import numpy as np
import pytest

from mjx_tasks.assets.suites import SETTLE_ACTION
from mjx_tasks.sim.render import to_reference_orientation


def test_images_shape_dtype_content(spatial_reset):
    obs = spatial_reset.obs
    for cam in ("agentview", "wrist"):
        img = np.asarray(obs[cam])
        assert img.shape == (2, 128, 128, 3) and img.dtype == np.uint8
        assert img.std() > 10, f"{cam} looks constant"
    ag, wr = np.asarray(obs["agentview"]), np.asarray(obs["wrist"])
    assert np.abs(ag.astype(int) - wr.astype(int)).mean() > 20          # two different cameras
    assert np.abs(ag[0].astype(int) - ag[1].astype(int)).mean() > 1     # two worlds, two layouts


def _reference_images():
    from mjx_tasks.assets import reference

    try:
        env, info = reference.make_env("libero_spatial", 0, render=True, resolution=128)
    except Exception as e:  # no OpenGL for the reference renderer (install.sh installs OSMesa)
        pytest.skip(f"reference renderer unavailable: {e}")
    try:
        env.seed(0)
        env.reset()
        reference.set_state(env, info["init_states"][0])
        for _ in range(10):
            obs, _, _, _ = env.step(np.asarray(SETTLE_ACTION))
        return obs["agentview_image"].copy(), obs["robot0_eye_in_hand_image"].copy()
    finally:
        env.close()


def test_orientation_matches_reference(spatial_reset):
    """robosuite's `agentview_image` is our image flipped vertically; no other flip fits as well."""
    ref_ag, ref_wr = _reference_images()
    for ours, ref in ((np.asarray(spatial_reset.obs["agentview"][0]), ref_ag),
                      (np.asarray(spatial_reset.obs["wrist"][0]), ref_wr)):
        candidates = {"as is": ours, "flip vertical": ours[::-1], "flip horizontal": ours[:, ::-1],
                      "rotate 180": ours[::-1, ::-1]}
        err = {k: np.abs(v.astype(int) - ref.astype(int)).mean() for k, v in candidates.items()}
        assert min(err, key=err.get) == "flip vertical", err
        assert err["flip vertical"] < 0.5 * min(v for k, v in err.items() if k != "flip vertical"), err
        np.testing.assert_array_equal(to_reference_orientation(ours), ours[::-1])
