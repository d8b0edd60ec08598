"""MJX-warp overflow reporting: the sticky bits decode to the buffer that ran out and the EnvConfig field to raise."""
import numpy as np
import pytest

from mjx_tasks.eval.rollout import check_batch
from mjx_tasks.sim.env import OVERFLOW_MASK, EnvConfig, overflow_message


def test_constraint_overflow_names_constraints_per_world_and_worlds():
    bits = np.array([0, 1, 0, 1, 1], np.int32)           # NEFC in worlds 1, 3, 4
    msg = overflow_message(bits, EnvConfig(constraints_per_world=768))
    assert "NEFC" in msg and "constraints_per_world (now 768)" in msg
    assert "3 world(s), first [1, 3, 4]" in msg and "contacts_per_world" not in msg


def test_mixed_bits_name_both_buffers_once():
    msg = overflow_message(np.array([8, 1 | 2, 0], np.int32), EnvConfig())
    assert "NEFC" in msg and "NJMAX_NNZ" in msg and "NARROWPHASE" in msg
    assert msg.count("constraints_per_world") == 1 and "contacts_per_world (now 256)" in msg


def test_mask_keeps_only_buffer_bits():
    assert OVERFLOW_MASK == 1 | 2 | 4 | 8 | 16


def test_check_batch_raises_the_message_and_passes_clean_batches():
    clean = {"overflow": np.zeros(4, np.int32), "error": np.zeros(4, bool)}
    check_batch(clean, "p", EnvConfig())
    with pytest.raises(RuntimeError, match=r"NEFC.*constraints_per_world \(now 2048\)"):
        check_batch({**clean, "overflow": np.array([0, 0, 1, 0], np.int32)}, "p", EnvConfig())
    with pytest.raises(ValueError, match="non-finite"):
        check_batch({**clean, "error": np.array([0, 1, 0, 0], bool)}, "p", EnvConfig())
