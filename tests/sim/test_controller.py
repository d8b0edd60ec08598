"""The OSC controller's small-matrix inverse: unrolled Cholesky against numpy's inv / pinv."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_tasks.sim.controller import spd_inverse


@pytest.mark.parametrize("n", [3, 6, 7])
def test_spd_inverse_matches_numpy(n):
    rng = np.random.default_rng(n)
    a = rng.normal(size=(16, n, n))
    a = a @ np.swapaxes(a, 1, 2) + 0.05 * np.eye(n)
    got = np.asarray(jax.jit(jax.vmap(spd_inverse))(jnp.asarray(a, jnp.float32)))
    want = np.linalg.inv(a)
    rel = np.abs(got - want).max(axis=(1, 2)) / np.abs(want).max(axis=(1, 2))
    assert rel.max() < 1e-4, rel.max()
    np.testing.assert_allclose(got, np.linalg.pinv(a), rtol=0, atol=1e-4 * np.abs(want).max())


def test_spd_inverse_of_a_singular_matrix_stays_finite():
    a = np.diag([1.0, 1.0, 0.0]).astype(np.float32)  # rank 2: pinv would cut the null direction
    got = np.asarray(spd_inverse(jnp.asarray(a)))
    assert np.isfinite(got).all()
    np.testing.assert_allclose(got[:2, :2], np.eye(2), atol=1e-6)
