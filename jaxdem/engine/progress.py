"""Progress of a run on stderr, measured in what the run is heading for.

A run with a fixed number of steps shows steps (``run: 4000/20000 steps``). A run that
ends on a goal (a lab stage) shows the goal: the caller's ``progress_fn(first_row,
last_row) -> (text, fraction)`` words where the run stands (``p 41.2 → 76.0 kPa``) and
how much of the way it has come, and the bar and its ETA follow that fraction, not the
stage's step cap. Progress is updated between chunks, from the rows recorded so far.

A goal's ETA is the rate of progress since the bar's first update, not since the bar
was made: the first chunk holds the compile, and a resumed run starts part of the way
along (its bar would otherwise credit this process with the way already done).
"""
from __future__ import annotations

import sys
import time

from tqdm import tqdm

#: Resolution of a goal's progress bar (units of the whole way).
GOAL_UNITS = 1000


class _GoalBar(tqdm):
    """tqdm, with its rate (and ETA) measured from ``origin = (n, time)`` on when one is set."""

    origin: tuple[int, float] | None = None

    @property
    def format_dict(self):
        d = super().format_dict
        if self.origin is not None:
            n0, t0 = self.origin
            dt = time.time() - t0
            d["rate"] = (self.n - n0) / dt if dt > 0 and self.n > n0 else None
            d["initial"] = n0            # tqdm's fallback rate, (n - initial) / elapsed, is then 0: ETA "?"
        return d


class Progress:
    """A tqdm bar in steps, or in the fraction of a goal when ``progress_fn`` is given."""

    def __init__(self, label: str, total_steps: int, done_steps: int, progress_fn=None):
        self.label = label
        self.progress_fn = progress_fn
        if progress_fn is None:
            self.bar = tqdm(total=total_steps, initial=done_steps, unit="step", desc=label, file=sys.stderr,
                            dynamic_ncols=True, mininterval=1.0, leave=False)
        else:
            # smoothing=0: the ETA is the mean rate of progress since the first update, not of the last one
            self.bar = _GoalBar(total=GOAL_UNITS, desc=label, file=sys.stderr, dynamic_ncols=True, mininterval=1.0,
                                leave=False, smoothing=0.0,
                                bar_format="{desc} |{bar}| {percentage:3.0f}% [{elapsed}<{remaining}]")

    def update(self, steps_done: int, time_s: float, history_parts: list[dict]) -> None:
        """After a chunk: ``steps_done`` steps of this run, simulated time ``time_s``, the rows so far."""
        if self.progress_fn is None:
            self.bar.update(steps_done - self.bar.n)
            self.bar.set_postfix_str(f"t={time_s:.3e} s", refresh=False)
            return
        if not history_parts or not len(next(iter(history_parts[-1].values()))):
            return
        first = {k: v[0] for k, v in history_parts[0].items()}
        last = {k: v[-1] for k, v in history_parts[-1].items()}
        text, fraction = self.progress_fn(first, last)
        self.update_fraction(text, fraction)

    def update_fraction(self, text: str, fraction: float) -> None:
        """Set the bar of a goal directly: ``text`` beside the label, ``fraction`` of the way."""
        self.bar.set_description_str(f"{self.label}: {text}", refresh=False)
        step = round(GOAL_UNITS * min(max(fraction, 0.0), 1.0)) - self.bar.n
        if self.bar.origin is None:                 # the rate counts from here
            self.bar.n += step
            self.bar.origin = (self.bar.n, time.time())
            self.bar.refresh()
            return
        self.bar.update(step)
        if step == 0:   # tqdm redraws only on progress: a stalled stage (a silo that has stopped) still shows its text
            self.bar.refresh()

    def close(self) -> None:
        self.bar.close()
