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
  evaluated per record; at the first bad record the chunk is rerun up to the record
  before it (the last good state), a checkpoint of that state is handed to
  ``on_checkpoint`` and :class:`SimulationError` is raised naming the step, the
  particle and the quantity;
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

import contextlib
import math
import signal
import sys
import threading
import time as _time
from dataclasses import dataclass, replace

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxdem.engine.checkpoint import RunSnapshot
from jaxdem.engine.record import measure
from jaxdem.engine.scene import Scene
from jaxdem.engine.state import State
from jaxdem.space.neighbors import LOSSY_BITS, PAIR_LIST_OVERFLOW, allocate, describe_error, remap_pair_history


class SimulationError(RuntimeError):
    """A run that cannot continue safely.

    Attributes:
        state: the last good state (the last record that passed every guard).
        step: the step at which the problem was seen.
        particle: the particle concerned (None when not one particle's).
        quantity: what went wrong ("position", "velocity", "kinetic_energy", "wall", "neighbors", ...).
        value: the offending value, when there is one.
        snapshot: :class:`RunSnapshot` of the last good state (history up to it).
        checkpoint: path of the checkpoint written from it (set by the caller that wrote it).
    """

    def __init__(self, message, state=None, step=None, *, particle=None, quantity=None, value=None,
                 snapshot=None):
        super().__init__(message)
        self.state = state
        self.step = step
        self.particle = particle
        self.quantity = quantity
        self.value = value
        self.snapshot = snapshot
        self.checkpoint = None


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


# ----------------------------------------------------------------------------- interruption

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


#: Test hook: called as ``_chunk_hook(state)`` after every accepted chunk (may raise
#: ``KeyboardInterrupt`` or call :func:`request_interrupt`).
_chunk_hook = None


# ----------------------------------------------------------------------------- outputs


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
QUANTITIES = ("position", "velocity", "angular_velocity")
#: A guard fires when a sphere travels more than this fraction of its radius in one step.
MAX_TRAVEL = 0.5
#: Centres closer than this fraction of R_i + R_j count as coincident (no contact normal).
COINCIDENT = 1.0e-9


def _guard_fields(features, space, params, state) -> dict:
    """Per-record guard values (host-checked; names start with '_' and never reach /history)."""
    x, v, w = state.position, state.velocity, state.angular_velocity
    fin_x = jnp.all(jnp.isfinite(x), axis=-1)
    fin_v = jnp.all(jnp.isfinite(v), axis=-1)
    fin_w = jnp.isfinite(w) if w.ndim == 1 else jnp.all(jnp.isfinite(w), axis=-1)
    ok = fin_x & fin_v & fin_w
    p = jnp.argmin(ok)
    g = {"_finite": jnp.all(ok), "_bad_particle": p.astype(jnp.int32), "_bad_count": jnp.sum(~ok).astype(jnp.int32),
         "_bad_quantity": jnp.where(~fin_x[p], 0, jnp.where(~fin_v[p], 1, 2)).astype(jnp.int32)}
    w2 = w**2 if w.ndim == 1 else jnp.sum(w**2, axis=-1)
    ke = 0.5 * params.mass * jnp.sum(v**2, axis=-1) + 0.5 * w2 / params.inv_inertia
    g["_ke_particle"] = jnp.argmax(ke).astype(jnp.int32)
    g["_ke_particle_value"] = jnp.max(ke)
    if features.n_walls and not space.periodic:
        xr = space.real_position(x, state.box)
        h = jnp.sum((xr[:, None, :] - params.wall_point[None]) * params.wall_normal[None], axis=-1)
        depth = -(h + params.radius[:, None])  # > 0: the whole sphere is behind the wall
        k = jnp.argmax(depth.reshape(-1))
        nw = depth.shape[1]
        g["_wall_depth"] = depth.reshape(-1)[k]
        g["_wall_particle"] = (k // nw).astype(jnp.int32)
        g["_wall_index"] = (k % nw).astype(jnp.int32)
    # travel per step against the radius: a sphere that moves more than half its radius in
    # one step can pass through a partner before any contact force acts
    speed = jnp.sqrt(jnp.sum(v**2, axis=-1))
    travel = speed * params.dt / params.radius
    g["_travel"] = jnp.max(travel)
    g["_travel_particle"] = jnp.argmax(travel).astype(jnp.int32)
    # coincident centres: the contact normal is undefined (no force would ever separate them)
    n = x.shape[0]
    idx = state.neighbors.idx
    valid = idx[0] < n
    i, j = jnp.where(valid, idx[0], 0), jnp.where(valid, idx[1], 0)
    d = jax.vmap(space.displacement, (0, 0, None))(x[j], x[i], state.box)
    close = valid & (jnp.sum(d * d, axis=-1) <= (COINCIDENT * (params.radius[i] + params.radius[j]))**2)
    k = jnp.argmax(close)
    g["_coincident"] = jnp.sum(close).astype(jnp.int32)
    g["_coincident_pair"] = jnp.stack([i[k], j[k]]).astype(jnp.int32)
    g["_nbr_error"] = state.neighbors.error.code.astype(jnp.int32)
    return g


def _chunk_fn(scene: Scene, capacity: int, record_every: int, trajectory: bool, stop_fn):
    """``chunk(params, state, goal, n) -> (state, done, rows, m)``: up to ``n`` (traced,
    ``<= capacity``) records; ``m`` rows were written (fewer when ``stop`` held)."""
    step = scene.step_fn()
    features, space = scene.features, scene.space

    def record(params, state):
        row = measure(features, space, params, state)
        if trajectory:
            row["position"] = space.real_position(state.position, state.box)
            row["velocity"] = state.velocity
            row["angular_velocity"] = state.angular_velocity
        row.update(_guard_fields(features, space, params, state))
        return row

    def chunk(params, state, goal, n):
        shapes = jax.eval_shape(record, params, state)
        rows = jax.tree.map(lambda s: jnp.zeros((capacity,) + s.shape, s.dtype), shapes)

        def cond(carry):
            i, _, _, done, _, lost = carry
            return (i < n) & ~done & ~lost

        def body(carry):
            i, state, _, done, rows, _ = carry
            start = state
            state = lax.fori_loop(0, record_every, lambda _, st: step(params, st), state)
            row = record(params, state)
            rows = jax.tree.map(lambda buf, r: lax.dynamic_update_index_in_dim(buf, r, i, 0), rows, row)
            lost = (row["_nbr_error"] & LOSSY_BITS) != 0
            if stop_fn is not None:
                done = done | (stop_fn(goal, params, state, row) & ~lost)
            return i + 1, state, start, done, rows, lost

        m, state, start, done, rows, lost = lax.while_loop(
            cond, body, (jnp.asarray(0, jnp.int32), state, state, jnp.asarray(False), rows, jnp.asarray(False)))
        # a record with a neighbor-list error ends the chunk; the state returned is the one
        # before it (the last good one), so the host reallocates there without a rerun
        state = jax.tree.map(lambda a, b: jnp.where(lost, b, a), state, start)
        return state, done, rows, m

    return jax.jit(chunk)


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
    fn = _chunk_fn(scene, capacity, record_every, trajectory, stop_fn)
    _CACHE[key] = fn.lower(*args).compile()
    return _CACHE[key], _time.perf_counter() - t0


def _reallocate(scene: Scene, state: State, code: int) -> tuple[Scene, State]:
    """New neighbor list after an error: more capacity and/or coarser cells.

    Cells too small: cells sized for the current box compressed by 15 %; otherwise the
    cells stay as they were (sized for the box of the last allocation). jax-md's grid
    or cell list overflowed: the grid gets ``extra`` places per particle and per cell
    (16, then twice as many each time). Our pruned pair list overflowed: its capacity
    and slot-map width grow by half at least. Growth is never undone by a later
    reallocation. Either way the pair capacity is counted in the current box (not in the
    compressed one, whose extra pairs would only be padding that every step computes).
    The allocation inputs are kept in ``scene.info["neighbor_alloc"]`` so that a
    checkpoint can rebuild exactly this list (same static fields) on resume."""
    prev = scene.info.get("neighbor_alloc", {})
    last_cells = prev.get("box", scene.info.get("cell_box"))
    if code & 4 or last_cells is None:
        alloc_box = state.box * (0.85 if code & 4 else scene.alloc_box_factor)
    else:
        alloc_box = jnp.asarray(last_cells, state.box.dtype)
    nb = state.neighbors
    # growth is kept: without it the grid and the pair list took turns overflowing
    extra, min_capacity, min_width = (prev.get(k, 0) for k in ("extra_capacity", "min_capacity", "min_width"))
    if code & 3:
        extra = max(16, 2 * extra)
    if code & PAIR_LIST_OVERFLOW:
        min_capacity = max(min_capacity, int(1.5 * nb.idx.shape[1]) + 1)
        min_width = max(min_width, int(1.5 * nb.slots.shape[1]) + 1)
    new = allocate(scene.neighbor_fns, state.position, alloc_box, scene.space.periodic, extra_capacity=extra,
                   count_box=state.box, min_capacity=min_capacity, min_width=min_width)
    history = remap_pair_history(nb.idx, state.pair_history, new.idx, scene.n)
    state = replace(state, neighbors=new, pair_history=history,
                    reference_position=state.position, reference_box=state.box)
    info = dict(scene.info)
    info["neighbor_alloc"] = {"position": np.asarray(state.position), "box": np.asarray(alloc_box),
                              "extra_capacity": int(extra), "count_box": np.asarray(state.box),
                              "min_capacity": min_capacity, "min_width": min_width}
    return replace(scene, state=state, info=info), state


# ----------------------------------------------------------------------------- guards


def _critical_note(scene: Scene) -> str:
    crit = scene.info.get("critical_dt")
    dt = float(scene.params.dt)
    if crit:
        return f"dt = {dt:.3e} s = {dt / crit:.3g} x the critical time step {crit:.3e} s"
    return f"dt = {dt:.3e} s"


def first_failure(scene: Scene, rows: dict, ke_limit: float | None):
    """The first record of ``rows`` that fails a runtime guard, as
    ``(index, message, details)``, or None. ``details`` has step, particle, quantity, value."""
    ke = np.asarray(rows["kinetic_energy"])
    m = ke.shape[0]
    if m == 0:
        return None
    steps = np.asarray(rows["step"])
    bad = ~np.isfinite(ke)
    finite = np.asarray(rows["_finite"]) if "_finite" in rows else np.ones(m, bool)
    bad |= ~finite
    over = np.zeros(m, bool) if ke_limit is None else (ke > ke_limit)
    through = np.asarray(rows["_wall_depth"]) > 0 if "_wall_depth" in rows else np.zeros(m, bool)
    fast = np.asarray(rows["_travel"]) > MAX_TRAVEL if "_travel" in rows else np.zeros(m, bool)
    coincide = np.asarray(rows["_coincident"]) > 0 if "_coincident" in rows else np.zeros(m, bool)
    any_bad = bad | over | through | fast | coincide
    if not any_bad.any():
        return None
    j = int(np.argmax(any_bad))
    step = int(steps[j])
    last = f"; last good state at step {int(steps[j - 1])}" if j > 0 else ""
    if bad[j]:
        if not finite[j]:
            p = int(rows["_bad_particle"][j])
            q = QUANTITIES[int(rows["_bad_quantity"][j])]
        else:
            p, q = None, "kinetic_energy"
        who = ""
        if p is not None:
            count = int(rows["_bad_count"][j]) if "_bad_count" in rows else 1
            who = f" of particle {p}" + (f" (and of {count - 1} more)" if count > 1 else "")
        msg = (f"non-finite {q.replace('_', ' ')}{who} at step {step}{last}: the run blew up "
               f"({_critical_note(scene)}; time step too large?)")
        return j, msg, {"step": step, "particle": p, "quantity": q, "value": float("nan")}
    if coincide[j]:
        pi, pj = (int(a) for a in rows["_coincident_pair"][j])
        count = int(rows["_coincident"][j])
        more = f" (and {count - 1} more pairs)" if count > 1 else ""
        msg = (f"particles {pi} and {pj} have coincident centres at step {step}{more}{last}: their contact "
               f"normal is undefined and no force can separate them (overlapping input positions?)")
        return j, msg, {"step": step, "particle": pi, "quantity": "position", "value": 0.0, "partner": pj}
    if through[j]:
        p = int(rows["_wall_particle"][j])
        w = int(rows["_wall_index"][j])
        d = float(rows["_wall_depth"][j])
        msg = (f"particle {p} passed through wall {w} at step {step} (its surface is {d:.3e} m behind the "
               f"wall plane){last}: time step too large or impact too fast ({_critical_note(scene)})")
        return j, msg, {"step": step, "particle": p, "quantity": "wall", "value": d, "wall": w}
    if fast[j]:
        p = int(rows["_travel_particle"][j])
        t = float(rows["_travel"][j])
        msg = (f"particle {p} moves {t:.2f} of its radius per step at step {step} (limit {MAX_TRAVEL}){last}: "
               f"too fast for the time step, it could pass through a partner before the contact acts "
               f"({_critical_note(scene)}; reduce the time step or the speeds)")
        return j, msg, {"step": step, "particle": p, "quantity": "velocity", "value": t}
    p = int(rows["_ke_particle"][j]) if "_ke_particle" in rows else None
    pv = float(rows["_ke_particle_value"][j]) if "_ke_particle_value" in rows else float("nan")
    who = f" (particle {p} carries the most, {pv:.3e} J)" if p is not None else ""
    msg = (f"kinetic energy blew up to {ke[j]:.3e} J (limit {ke_limit:.3e} J) at step {step}{who}{last}: "
           f"the time step is too large for these contacts ({_critical_note(scene)})")
    return j, msg, {"step": step, "particle": p, "quantity": "kinetic_energy", "value": float(ke[j])}


def check_state(scene: Scene, state: State, rows: dict, ke_limit: float | None):
    """Runtime guards after a chunk; raise SimulationError naming step, particle and quantity."""
    if "_finite" not in rows:  # rows without guard fields: check the final state
        for name in QUANTITIES:
            arr = np.asarray(getattr(state, name))
            bad = ~np.isfinite(arr.reshape(arr.shape[0], -1)).all(axis=-1)
            if bad.any():
                p = int(np.argmax(bad))
                raise SimulationError(
                    f"non-finite {name.replace('_', ' ')} of particle {p} by step {int(state.step)} "
                    f"({_critical_note(scene)}; time step too large?)", step=int(state.step), particle=p,
                    quantity=name)
    fail = first_failure(scene, rows, ke_limit)
    if fail is not None:
        _, msg, d = fail
        raise SimulationError(msg, step=d["step"], particle=d["particle"], quantity=d["quantity"], value=d["value"])
    if "_wall_depth" not in rows and scene.features.n_walls and not scene.space.periodic:
        x = np.asarray(scene.space.real_position(state.position, state.box))
        h = np.einsum("nwd,wd->nw", x[:, None, :] - np.asarray(scene.params.wall_point)[None],
                      np.asarray(scene.params.wall_normal))
        through = h < -np.asarray(scene.params.radius)[:, None]
        if through.any():
            p, w = np.argwhere(through)[0]
            raise SimulationError(f"particle {p} passed through wall {w} by step {int(state.step)} "
                                  f"(time step too large or impact too fast)", step=int(state.step),
                                  particle=int(p), quantity="wall")


# ----------------------------------------------------------------------------- the loop


def run(scene: Scene, steps: int, record_every: int = 100, *, chunk_steps: int = 2000, trajectory_every: int = 0,
        progress: bool = True, stop=None, label: str = "run", ke_limit: float | None = None,
        max_reallocations: int = 20, checkpoint_every: int = 0, on_checkpoint=None,
        resume: RunSnapshot | None = None) -> RunOutput:
    """Advance ``scene`` by ``steps`` steps, recording every ``record_every``.

    ``ceil(steps / record_every)`` records are taken, so the run ends on a record.

    Args:
        stop: optional ``(predicate, goal)``: ``predicate(goal, params, state, row) -> bool``
            is traced (``goal`` is a pytree of traced targets, so a new goal does not
            recompile); the run ends at the first record where it holds.
        trajectory_every: record positions/velocities every this many steps
            (a multiple of ``record_every``; 0 = none).
        ke_limit: kinetic energy (J) that signals an instability (None = no limit).
        max_reallocations: neighbor-list reallocations allowed in the whole run; one more
            raises :class:`SimulationError` (the list cannot grow).
        checkpoint_every: steps between checkpoints (0 = off): at the first chunk
            boundary after each multiple of it (of the global step count),
            ``on_checkpoint(snapshot)`` is called.
        on_checkpoint: callable receiving a :class:`RunSnapshot`; also called with the
            last good state before :class:`SimulationError` and with the last completed
            chunk before :class:`RunInterrupted` is raised.
        resume: a :class:`RunSnapshot` (:func:`jaxdem.engine.checkpoint.load_checkpoint`)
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
    state = scene.state
    if resume is None:
        origin = int(state.step)
    session_start = int(state.step)
    done = resume is not None and resume.stopped  # a snapshot taken as the stop predicate held: nothing left
    t0 = _time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=n_records_total * record_every, initial=records_done * record_every, unit="step",
                   desc=label, file=sys.stderr, dynamic_ncols=True, mininterval=1.0, leave=False)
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
    try:
        while records_done < n_records_total and not done:
            signum = interrupt_requested()
            if signum is not None:
                raise interrupted(signum)
            try:
                k = min(per_chunk, n_records_total - records_done)
                n_arg = jnp.asarray(k, jnp.int32)
                fn, tc = _compiled_chunk(scene, per_chunk, record_every, traj, stop_fn,
                                         (scene.params, state, goal, n_arg))
                compile_time += tc
                new_state, new_done, rows, m = fn(scene.params, state, goal, n_arg)
                rows = jax.device_get(rows)
                m = int(m)
                rows = {name: np.asarray(v)[:m] for name, v in rows.items()}
                codes = rows["_nbr_error"] & LOSSY_BITS
                j_nbr = int(np.argmax(codes != 0)) if (codes != 0).any() else None
                fail = first_failure(scene, rows, ke_limit)
                j_fail = fail[0] if fail is not None else None
                cut = min(j for j in (j_nbr, j_fail, m) if j is not None)
                bad_step = int(rows["step"][cut]) if cut < m else None
                if cut == m:
                    accept(rows, m, new_state, new_done)
                elif cut == m - 1 and j_nbr == cut:
                    # the chunk stopped at its first record with a neighbor-list error and returned
                    # the state before it: the good rows are committed as they are
                    accept(rows, cut, new_state, False)
                else:
                    if cut > 0:
                        # rerun up to the last good record: same compiled function, same inputs
                        new_state, new_done, rows, m2 = fn(scene.params, state, goal, jnp.asarray(cut, jnp.int32))
                        rows = jax.device_get(rows)
                        if int(m2) != cut:  # pragma: no cover - determinism violated
                            raise RuntimeError("rerun of a chunk did not reproduce it")
                        accept(rows, cut, new_state, new_done)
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
                        scene, state = _reallocate(scene, state, code)
                        committed = (state,) + committed[1:]
                        continue
                    _, msg, d = fail
                    raise fail_with(msg, step=d["step"], particle=d["particle"], quantity=d["quantity"],
                                    value=d["value"])
                if bar is not None:
                    bar.update(records_done * record_every - bar.n)
                    bar.set_postfix_str(f"t={float(state.time):.3e} s", refresh=False)
                if _chunk_hook is not None:
                    _chunk_hook(state)
            except KeyboardInterrupt:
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
