r"""The time loop (jax-cfd's ``trajectory``): compiled chunks, a host loop between.

Inside a chunk everything is compiled: a ``while_loop`` over records, each record
``record_every`` steps in a ``fori_loop`` followed by the measurements of
:mod:`jaxdem.engine.record`, written into a preallocated buffer of ``per_chunk`` rows.
The number of records of a chunk is a *traced* argument, so one compilation serves
every chunk (the last, shorter one included), and the compiled per-record body is the
same whatever ``chunk_steps`` is: the steps, and so the results, are bitwise
independent of the chunking. An optional traced ``stop`` predicate ends the chunk at
the first record where it holds, so stage targets are met to within one record.

Between chunks, on the host (all decisions are taken per *record*, never per chunk,
so that they too are independent of the chunking):

* neighbor-list error bits (capacity overflow, cells too small for the compressed
  box) are recorded per record; the first record with a set bit ends the chunk,
  which returns the state of the record before it; the list is reallocated there
  (more capacity, cells sized for a box compressed further), the tangential history
  is remapped and the run goes on, so no contact is ever lost silently;
* runtime guards (NaN/inf, runaway kinetic energy, particles through walls) are
  evaluated per record, inside the chunk (which ends at the first bad record and returns
  the state before it, the last good one) and again on the host, by the same rule
  (:func:`jaxdem.engine.guards.checks`), to word the failure: a checkpoint of the last
  good state is handed to ``on_checkpoint`` and :class:`SimulationError` is raised naming
  the step, the particle and the quantity;
* an interruption (SIGINT/SIGTERM caught by :func:`catch_signals`, or a
  ``KeyboardInterrupt``) is honoured at the next chunk boundary: a checkpoint of the
  last completed chunk goes to ``on_checkpoint`` and :class:`RunInterrupted` is
  raised, carrying the snapshot (history so far, state);
* every ``checkpoint_every`` steps (at the first chunk boundary after each multiple
  of the global step count) a snapshot goes to ``on_checkpoint``;
* progress is reported.

A run continues from a snapshot (:mod:`jaxdem.engine.checkpoint`) with
``run(snapshot.scene, steps, ..., resume=snapshot)``; the continuation is bitwise
identical to the uninterrupted run.
"""
from __future__ import annotations

import math
import signal
import time as _time
from dataclasses import dataclass, replace

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxdem.engine import reallocation
from jaxdem.engine.guards import SimulationError, check_memory_maps, checks, first_failure, guard_fields
from jaxdem.engine.memory import return_free_memory
from jaxdem.engine.progress import Progress
from jaxdem.engine.record import measure
from jaxdem.engine.scene import Scene
from jaxdem.engine.signals import RunInterrupted, catch_signals, clear_interrupt, interrupt_requested, request_interrupt
from jaxdem.engine.snapshot import RunSnapshot
from jaxdem.space.neighbors import LOSSY_BITS, describe_error, quiet_scatter_warning

__all__ = ["RunInterrupted", "RunOutput", "RunSnapshot", "SimulationError", "catch_signals", "clear_interrupt",
           "interrupt_requested", "request_interrupt", "run"]


#: Test hook: called as ``_chunk_hook(state)`` after every accepted chunk (may raise
#: ``KeyboardInterrupt`` or call :func:`request_interrupt`).
_chunk_hook = None


@dataclass
class RunOutput:
    """Result of :func:`run`: the final scene and the recorded rows (numpy).

    ``steps`` counts from the start of the run (before any resume); ``session_steps``
    only this call's; ``wall_time_s`` is this call's.
    """

    scene: Scene
    history: dict
    trajectory: dict | None
    wall_time_s: float
    steps: int
    stopped: bool
    compile_time_s: float = 0.0  # part of wall_time_s spent compiling
    session_steps: int | None = None
    records: int = 0

    @property
    def run_time_s(self) -> float:
        return self.wall_time_s - self.compile_time_s


TRAJECTORY_FIELDS = ("position", "velocity", "angular_velocity")


def _chunk_fn(scene: Scene, capacity: int, record_every: int, trajectory: bool, stop_fn):
    """``chunk(params, state, goal, n, ke_limit) -> (state, done, rows, m)``: up to ``n``
    (traced, ``<= capacity``) records; ``m`` rows were written (fewer when ``stop`` held, or
    when a record lost a neighbor-list entry or failed a guard: that record is the last row and
    the state returned is the one before it). The input state is donated: the chunk updates it
    in place, and the caller must not read it afterwards."""
    step = scene.step_fn()
    features, space = scene.features, scene.space

    def record(params, state):
        row = measure(features, space, params, state)
        if trajectory:
            row["position"] = space.real_position(state.position, state.box)
            row["velocity"] = state.velocity
            row["angular_velocity"] = state.angular_velocity
        return row

    def chunk(params, state, goal, n, ke_limit):
        shapes = jax.eval_shape(lambda p, s: {**record(p, s), **guard_fields(features, space, p, s)}, params, state)
        rows = jax.tree.map(lambda s: jnp.zeros((capacity,) + s.shape, s.dtype), shapes)

        def cond(carry):
            i, _, done, _, back = carry
            return (i < n) & ~done & ~back

        def body(carry):
            i, start, done, rows, _ = carry
            state = lax.fori_loop(0, record_every, lambda _, st: step(params, st), start)
            # the guards judge the new state; a record that lost a neighbor-list entry or
            # failed a guard ends the chunk with the state before it (the last good one), so
            # the host reallocates or reports there without a rerun. The choice is made before
            # the measurements, so that these never hold both states at once.
            guard = guard_fields(features, space, params, state)
            lost = (guard["_nbr_error"] & LOSSY_BITS) != 0
            back = lost | checks(guard, ke_limit, jnp)["any"]
            state = jax.tree.map(lambda a, b: jnp.where(back, b, a), state, start)
            row = {**record(params, state), **guard}
            rows = jax.tree.map(lambda buf, r: lax.dynamic_update_index_in_dim(buf, r, i, 0), rows, row)
            if stop_fn is not None:
                done = done | (stop_fn(goal, params, state, row) & ~back)
            return i + 1, state, done, rows, back

        m, state, done, rows, _ = lax.while_loop(
            cond, body, (jnp.asarray(0, jnp.int32), state, jnp.asarray(False), rows, jnp.asarray(False)))
        return state, done, rows, m

    return jax.jit(chunk, donate_argnums=(1,))


def _own(state, copy_all: bool = False):
    """``state`` with buffers of its own that a chunk may take (donate): every leaf copied
    (``copy_all``), or only a leaf that shares its buffer with another (one buffer cannot be
    donated twice)."""
    seen = set()

    def own(x):
        if not isinstance(x, jax.Array):
            return x
        if copy_all or id(x) in seen:
            x = jnp.array(x, copy=True)
        seen.add(id(x))
        return x
    return jax.tree.map(own, state)


_CACHE: dict = {}


def _compiled_chunk(scene: Scene, capacity, record_every, trajectory, stop_fn, args):
    """Compiled chunk, cached per (features, space, sizes, predicate, argument shapes), so
    consecutive stages of a protocol reuse one compilation. Returns (fn, seconds compiling)."""
    leaves, tree = jax.tree_util.tree_flatten(args)
    shapes = tuple((getattr(x, "shape", ()), str(getattr(x, "dtype", type(x)))) for x in leaves)
    key = (scene.features, id(scene.space), id(scene.neighbor_fns), capacity, record_every, trajectory, stop_fn,
           tree, shapes)
    if key in _CACHE:
        return _CACHE[key], 0.0
    t0 = _time.perf_counter()
    check_memory_maps("a run's chunk")
    fn = _chunk_fn(scene, capacity, record_every, trajectory, stop_fn)
    with quiet_scatter_warning():
        _CACHE[key] = fn.lower(*args).compile()
    return_free_memory()   # what the compiler freed, before the chunk's working set comes on top
    return _CACHE[key], _time.perf_counter() - t0


def run(scene: Scene, steps: int, record_every: int = 100, *, chunk_steps: int = 2000, trajectory_every: int = 0,
        progress: bool = True, stop=None, label: str = "run", ke_limit: float | None = None,
        max_reallocations: int = 20, checkpoint_every: int = 0, on_checkpoint=None,
        resume: RunSnapshot | None = None, progress_fn=None, donate: bool = False) -> RunOutput:
    """Advance ``scene`` by ``steps`` steps, recording every ``record_every``.

    ``ceil(steps / record_every)`` records are taken, so the run ends on a record.

    Args:
        stop: optional ``(predicate, goal)``: ``predicate(goal, params, state, row) -> bool``
            is traced (``goal`` is a pytree of traced targets, so a new goal does not
            recompile); the run ends at the first record where it holds.
        trajectory_every: record positions/velocities every this many steps
            (a multiple of ``record_every``; 0 = none).
        progress: show progress on stderr (:class:`jaxdem.engine.progress.Progress`).
        progress_fn: ``(first_row, last_row) -> (text, fraction)``: progress toward the
            goal of a run that ends on ``stop`` (None: progress in steps).
        ke_limit: kinetic energy (J) that signals an instability (None = no limit).
        max_reallocations: neighbor-list reallocations allowed in the whole run; one more
            raises :class:`SimulationError` (the list cannot grow).
        checkpoint_every: steps between checkpoints (0 = off): at the first chunk
            boundary after each multiple of it (of the global step count),
            ``on_checkpoint(snapshot)`` is called.
        on_checkpoint: callable receiving a :class:`RunSnapshot`; also called with the
            last good state before :class:`SimulationError` and with the last completed
            chunk before :class:`RunInterrupted` is raised.
        donate: hand the state of ``scene`` (or of ``resume``) to the run, whose chunks update
            it in place: one copy of the state less in memory, and ``scene.state`` must not be
            read afterwards. By default the run works on its own copy.
        resume: a :class:`RunSnapshot` (:func:`jaxdem.io.checkpoint.load_checkpoint`)
            to continue from; its ``scene`` replaces ``scene``, ``steps`` and
            ``record_every`` must be those of the original run. The result (history,
            trajectory, final state) is bitwise that of the uninterrupted run.

    Raises:
        SimulationError: a runtime guard fired or the neighbor list could not grow.
        RunInterrupted: an interruption was requested (see :func:`catch_signals`).
    """
    record_every = max(1, min(record_every, steps))
    n_records_total = math.ceil(steps / record_every)
    per_chunk = max(1, min(n_records_total, chunk_steps // record_every))
    traj = trajectory_every > 0
    stop_fn, goal = stop if stop is not None else (None, ())
    traj_stride = max(1, trajectory_every // record_every) if traj else 0

    hist_parts: list[dict] = []
    traj_parts: list[dict] = []
    records_done = 0
    reallocs = 0
    prior_wall = prior_compile = 0.0
    if resume is not None:
        if resume.record_every != record_every:
            raise ValueError(f"cannot resume: the checkpoint records every {resume.record_every} steps, "
                             f"this run every {record_every}")
        if resume.records_done > n_records_total:
            raise ValueError(f"cannot resume: the checkpoint has {resume.records_done} records, more than the "
                             f"{n_records_total} of this run")
        scene = resume.scene
        if resume.history:
            hist_parts.append(dict(resume.history))
        if traj and resume.trajectory:
            traj_parts.append({k: resume.trajectory[k] for k in ("time",) + TRAJECTORY_FIELDS
                               if k in resume.trajectory})
        records_done = resume.records_done
        reallocs = resume.reallocations
        origin = resume.origin_step
        prior_wall, prior_compile = resume.wall_time_s, resume.compile_time_s
    # the chunks update the state in place (donated buffers): the caller's scene keeps its own
    state = _own(scene.state, copy_all=not donate)
    if resume is None:
        origin = int(state.step)
    session_start = int(state.step)
    done = resume is not None and resume.stopped  # a snapshot taken as the stop predicate held: nothing left
    t0 = _time.perf_counter()
    bar = Progress(label, n_records_total * record_every, records_done * record_every, progress_fn) \
        if progress else None
    compile_time = 0.0
    next_ckpt = (int(state.step) // checkpoint_every + 1) * checkpoint_every if checkpoint_every > 0 else None

    def gather():
        h = {k: np.concatenate([p[k] for p in hist_parts]) for k in hist_parts[0]} if hist_parts else {}
        t = None
        if traj and traj_parts:
            t = {k: np.concatenate([p[k] for p in traj_parts]) for k in traj_parts[0]}
        return h, t

    def snapshot(reason, scene_now):
        h, t = gather()
        wall = _time.perf_counter() - t0
        return RunSnapshot(scene=scene_now, history=h, trajectory=t, records_done=records_done,
                           origin_step=origin, steps=steps, record_every=record_every,
                           trajectory_every=trajectory_every if traj else 0, reallocations=reallocs,
                           wall_time_s=prior_wall + wall, compile_time_s=prior_compile + compile_time,
                           reason=reason, stopped=bool(done))

    def accept(rows, m, new_state, new_done):
        """Store the first ``m`` rows of a chunk (numpy) and move to ``new_state``."""
        nonlocal committed
        rows = {k: np.asarray(v)[:m] for k, v in rows.items() if not k.startswith("_")}
        frames = None
        if traj:
            g = committed[2] + np.arange(m)
            sel = (g % traj_stride) == 0
            frames = {"time": rows["time"][sel]}
            for name in TRAJECTORY_FIELDS:
                frames[name] = rows.pop(name)[sel]
        del hist_parts[committed[3]:], traj_parts[committed[4]:]
        hist_parts.append(rows)
        if frames is not None:
            traj_parts.append(frames)
        # one store: a KeyboardInterrupt sees either the old or the new chunk, never half
        committed = (new_state, bool(new_done), committed[2] + m, len(hist_parts), len(traj_parts))

    def interrupted(signum):
        snap = snapshot("interrupted", replace(scene, state=state))
        if on_checkpoint is not None:
            on_checkpoint(snap)
        name = signal.Signals(signum).name
        return RunInterrupted(f"run interrupted by {name} at step {int(state.step)} "
                              f"({records_done}/{n_records_total} records)", signum, snap)

    def fail_with(message, **details):
        snap = snapshot("failed", replace(scene, state=state))
        if on_checkpoint is not None:
            on_checkpoint(snap)
        return SimulationError(message, state=state, snapshot=snap, **details)

    committed = (state, False, records_done, len(hist_parts), len(traj_parts))
    ke_arg = jnp.asarray(np.inf if ke_limit is None else ke_limit, state.position.dtype)

    def settle(out):
        """Commit what a chunk returned: its good rows and the state after them. Returns
        ``(cut, m, j_nbr, fail, codes, bad_step)``: ``cut < m`` (the rows returned) when its last
        row lost a neighbor-list entry (``j_nbr``) or failed a guard (``fail``, from
        :func:`first_failure`)."""
        new_state, new_done, rows, m = out
        rows = jax.device_get(rows)
        m = int(m)
        rows = {name: np.asarray(v)[:m] for name, v in rows.items()}
        codes = rows["_nbr_error"] & LOSSY_BITS
        j_nbr = int(np.argmax(codes != 0)) if (codes != 0).any() else None
        fail = first_failure(scene, rows, ke_limit)
        j_fail = fail[0] if fail is not None else None
        cut = min(j for j in (j_nbr, j_fail, m) if j is not None)
        if cut < m - 1:  # pragma: no cover - the chunk's own guard check and the host's disagree
            raise RuntimeError(f"a chunk went on past its record {cut}, which failed a check")
        bad_step = int(rows["_step"][cut]) if cut < m else None
        if cut > 0:
            accept(rows, cut, new_state, bool(new_done) if cut == m else False)
        else:   # nothing to keep but the state, which came back in new buffers
            nonlocal committed
            committed = (new_state,) + committed[1:]
        return cut, m, j_nbr, fail, codes, bad_step

    try:
        while records_done < n_records_total and not done:
            signum = interrupt_requested()
            if signum is not None:
                raise interrupted(signum)
            out = None
            try:
                k = min(per_chunk, n_records_total - records_done)
                n_arg = jnp.asarray(k, jnp.int32)
                fn, tc = _compiled_chunk(scene, per_chunk, record_every, traj, stop_fn,
                                         (scene.params, state, goal, n_arg, ke_arg))
                compile_time += tc
                # the chunk takes the state's buffers (donated): from here the state lives in `out`
                out = fn(scene.params, _own(state), goal, n_arg, ke_arg)
                cut, m, j_nbr, fail, codes, bad_step = settle(out)
                out = None
                state, done, records_done = committed[:3]
                if cut < m:
                    cap = int(state.neighbors.idx.shape[1])
                    if j_nbr is not None and j_nbr == cut:
                        code = int(codes[j_nbr])
                        reallocs += 1
                        if reallocs > max_reallocations:
                            raise fail_with(
                                f"neighbor list could not grow: {describe_error(code)} at step {bad_step} after "
                                f"{reallocs - 1} reallocations (capacity {cap} pairs, max_reallocations = "
                                f"{max_reallocations}); last good state at step {int(state.step)}",
                                step=bad_step, quantity="neighbors", value=cap)
                        scene, state = reallocation.reallocate(scene, state, code)
                        committed = (state,) + committed[1:]
                        continue
                    _, msg, d = fail
                    raise fail_with(msg, step=d["step"], particle=d["particle"], quantity=d["quantity"],
                                    value=d["value"])
                if bar is not None:
                    bar.update(records_done * record_every, float(state.time), hist_parts)
                if _chunk_hook is not None:
                    _chunk_hook(state)
            except KeyboardInterrupt:
                if out is not None and committed[0] is not out[0]:
                    # the chunk holds the only copy of the state: keep what it computed
                    settle(out)
                elif committed[0].position.is_deleted():  # pragma: no cover - between the call and `out`
                    raise RunInterrupted("run interrupted while its state was handed to a chunk: no snapshot "
                                         "(use catch_signals, or a checkpoint)") from None
                # back to the last committed chunk
                state, done, records_done = committed[:3]
                del hist_parts[committed[3]:], traj_parts[committed[4]:]
                raise interrupted(interrupt_requested() or signal.SIGINT) from None
            if (next_ckpt is not None and int(state.step) >= next_ckpt and records_done < n_records_total
                    and not done):
                if on_checkpoint is not None:
                    on_checkpoint(snapshot("periodic", replace(scene, state=state)))
                next_ckpt = (int(state.step) // checkpoint_every + 1) * checkpoint_every
    finally:
        if bar is not None:
            bar.close()
    wall = _time.perf_counter() - t0
    history, trajectory = gather()
    scene = replace(scene, state=state)
    return RunOutput(scene, history, trajectory, wall, int(state.step) - origin, bool(done), compile_time,
                     session_steps=int(state.step) - session_start, records=records_done)
