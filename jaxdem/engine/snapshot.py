"""What a run needs to continue: the snapshot the runner hands to its checkpoint callback.

Written to and read from disk by :mod:`jaxdem.io.checkpoint`.
"""
from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class RunSnapshot:
    """Everything a run needs to continue (what a checkpoint stores).

    Attributes:
        scene: the scene with the state (and params) at the snapshot.
        history: rows recorded so far (numpy arrays, one row per record).
        trajectory: frames so far (``time``, ``position``, ``velocity``,
            ``angular_velocity``) or None.
        records_done: records taken since the start of the run.
        origin_step: the state's step at the start of the run.
        steps: the run's target number of steps.
        record_every, trajectory_every: as given to the runner.
        reallocations: neighbor-list reallocations so far.
        wall_time_s, compile_time_s: accumulated over the sessions so far.
        reason: "periodic", "interrupted" or "failed".
        stopped: the stop predicate held.
        meta: the caller's JSON-able metadata, kept in the checkpoint and restored
            (a lab protocol: the running stage, the finished stages' summaries, ...).
        arrays: the caller's arrays, a nested dict of numpy arrays, kept and restored
            likewise (a lab protocol: the running stage's goal, the finished stages' rows, ...).
    """

    scene: object
    history: dict
    trajectory: dict | None
    records_done: int
    origin_step: int
    steps: int
    record_every: int
    trajectory_every: int = 0
    reallocations: int = 0
    wall_time_s: float = 0.0
    compile_time_s: float = 0.0
    reason: str = "periodic"
    stopped: bool = False
    meta: dict = field(default_factory=dict)
    arrays: dict = field(default_factory=dict)

    @property
    def step(self) -> int:
        return int(self.scene.state.step)
