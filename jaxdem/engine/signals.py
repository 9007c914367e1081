"""Interruptions: SIGINT/SIGTERM stop a run at the next chunk boundary, never mid-chunk.

:func:`catch_signals` turns the signals into a request that the time loop
(:mod:`jaxdem.engine.runner`) honours between chunks: it hands a snapshot of the last
completed chunk to its checkpoint callback and raises :class:`RunInterrupted`.
"""
from __future__ import annotations

import contextlib
import signal
import sys
import threading


class RunInterrupted(RuntimeError):
    """The run was stopped by a signal (or Ctrl-C) at a chunk boundary.

    Attributes:
        signum: ``signal.SIGINT`` or ``signal.SIGTERM``.
        snapshot: :class:`RunSnapshot` of the last completed chunk.
        step: its step.
        checkpoint: path of the checkpoint written from it (set by the caller that wrote it).
    """

    def __init__(self, message, signum=signal.SIGINT, snapshot=None):
        super().__init__(message)
        self.signum = int(signum)
        self.snapshot = snapshot
        self.step = None if snapshot is None else int(snapshot.scene.state.step)
        self.checkpoint = None
        self.result = None

    @property
    def exit_code(self) -> int:
        """128 + signal number: 130 for SIGINT, 143 for SIGTERM."""
        return 128 + self.signum


_INTERRUPT = {"signum": None}


def request_interrupt(signum: int = signal.SIGINT) -> None:
    """Ask the running loop to stop at the next chunk boundary (what the signal handler does)."""
    if _INTERRUPT["signum"] is None:
        _INTERRUPT["signum"] = int(signum)


def interrupt_requested():
    """The signal number of a pending interruption, or None."""
    return _INTERRUPT["signum"]


def clear_interrupt() -> None:
    _INTERRUPT["signum"] = None


@contextlib.contextmanager
def catch_signals(signals=(signal.SIGINT, signal.SIGTERM)):
    """Within the block, SIGINT/SIGTERM ask the run to stop at the next chunk boundary
    (checkpoint, partial result) instead of killing it; a second signal raises
    ``KeyboardInterrupt`` at once. Outside the main thread this does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    clear_interrupt()

    def handler(signum, frame):
        if _INTERRUPT["signum"] is not None:
            raise KeyboardInterrupt
        request_interrupt(signum)
        print(f"\n{signal.Signals(signum).name} received: finishing the current chunk, then stopping with a "
              f"checkpoint and a partial result (send it again to stop sooner)", file=sys.stderr, flush=True)

    previous = {}
    try:
        for s in signals:
            previous[s] = signal.signal(s, handler)
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        clear_interrupt()
