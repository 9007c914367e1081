"""Progress of a run on stderr, measured in what the run is heading for.

A run with a fixed number of steps shows steps (``run: 4000/20000 steps``). A run that
ends on a goal (a lab stage) shows the goal: the caller's ``progress_fn(first_row,
last_row) -> (text, fraction)`` words where the run stands (``p 41.2 → 76.0 kPa``) and
how much of the way it has come, and the bar and its ETA follow that fraction, not the
stage's step cap. Progress is updated between chunks, from the rows recorded so far.
"""
from __future__ import annotations

import sys

#: Resolution of a goal's progress bar (units of the whole way).
GOAL_UNITS = 1000


class Progress:
    """A tqdm bar in steps, or in the fraction of a goal when ``progress_fn`` is given."""

    def __init__(self, label: str, total_steps: int, done_steps: int, progress_fn=None):
        from tqdm import tqdm
        self.label = label
        self.progress_fn = progress_fn
        if progress_fn is None:
            self.bar = tqdm(total=total_steps, initial=done_steps, unit="step", desc=label, file=sys.stderr,
                            dynamic_ncols=True, mininterval=1.0, leave=False)
        else:
            # smoothing=0: the ETA is the mean rate of progress since the start, not of the last update
            self.bar = tqdm(total=GOAL_UNITS, desc=label, file=sys.stderr, dynamic_ncols=True, mininterval=1.0,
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
        self.bar.set_description_str(f"{self.label}: {text}", refresh=False)
        self.bar.update(round(GOAL_UNITS * min(max(fraction, 0.0), 1.0)) - self.bar.n)

    def update_fraction(self, text: str, fraction: float) -> None:
        """Set the bar of a goal directly: ``text`` beside the label, ``fraction`` of the way."""
        self.bar.set_description_str(f"{self.label}: {text}", refresh=False)
        step = round(GOAL_UNITS * min(max(fraction, 0.0), 1.0)) - self.bar.n
        self.bar.update(step)
        if step == 0:   # tqdm redraws only on progress: a stalled stage (a silo that has stopped) still shows its text
            self.bar.refresh()

    def close(self) -> None:
        self.bar.close()
