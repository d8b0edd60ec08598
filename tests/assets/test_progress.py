"""The progress bar: one final line on a pipe (no duplicate), the last state drawn at close."""
from __future__ import annotations

import io

from mjx_tasks.assets.progress import Progress


def test_final_state_is_written_once():
    out = io.StringIO()
    bar = Progress(3, desc="x", unit="b", stream=out, min_interval=1e9)
    bar.update(1)                      # throttled: not drawn
    bar.update(2, postfix="done")      # reaches the total: drawn
    bar.close()
    frames = out.getvalue().split("\r")[1:]
    assert len(frames) == 1 and frames[0].startswith("x [") and "3/3 b" in frames[0] and frames[0].endswith("done\n")


def test_close_draws_an_undrawn_state():
    out = io.StringIO()
    bar = Progress(10, desc="y", stream=out, min_interval=1e9)
    bar.update(4)                      # throttled, below the total: nothing written yet
    bar.update(2)
    assert out.getvalue() == ""
    bar.close()
    frames = out.getvalue().split("\r")[1:]
    assert [f.split("]")[1].split()[0] for f in frames] == ["6/10"]
