"""Progress bars of goal stages: the ETA follows the progress this process has made."""
from __future__ import annotations

import time

import pytest

from jaxdem.engine.progress import GOAL_UNITS, Progress


@pytest.fixture
def bar():
    p = Progress("stage 3 shear", 0, 0, progress_fn=lambda first, last: ("", 0.0))
    yield p
    p.close()


def test_a_resumed_goal_bar_takes_its_rate_from_the_progress_made_since_its_first_update(bar):
    bar.update_fraction("ε2 11.20 / 20.0 %", 0.56)         # a run resumed at 56 % of its goal
    assert bar.bar.n == 0.56 * GOAL_UNITS
    assert "<?]" in str(bar.bar)                           # no rate yet: nothing done by this process
    bar.bar.origin = (bar.bar.n, time.time() - 10.0)       # ... measured 10 s ago
    bar.update_fraction("ε2 12.80 / 20.0 %", 0.64)
    # 8 % in 10 s: the remaining 36 % in 45 s (counting from 0 %, it would be 5.6 s)
    assert bar.bar.format_dict["rate"] == pytest.approx(80 / 10.0, rel=1e-2)
    assert "<00:45]" in str(bar.bar) and "ε2 12.80 / 20.0 %" in str(bar.bar)


def test_a_stalled_goal_keeps_its_text_and_shows_no_rate(bar):
    bar.update_fraction("flow 0.0 g/s", 0.3)
    bar.update_fraction("flow 0.0 g/s, stopped", 0.3)
    assert "stopped" in str(bar.bar) and "<?]" in str(bar.bar)
