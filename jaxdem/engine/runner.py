r"""The time loop (jax-cfd's ``trajectory``): ``lax.scan`` in chunks, a host loop between.

Inside a chunk everything is compiled: ``record_every`` steps in a ``fori_loop``,
then the measurements of :mod:`jaxdem.engine.record`, scanned over the records of
the chunk. An optional traced ``stop`` predicate freezes the state once it holds
(the rest of the chunk is a no-op), so stage targets are met to within one record.

Between chunks, on the host: the neighbor-list error bits are checked — any set bit
(capacity overflow, cells too small for the compressed box) discards the chunk,
reallocates the list (more capacity, cells sized for a box compressed further),
remaps the tangential history and reruns the chunk, so no contact is ever lost
silently; runtime guards (NaN/inf, runaway kinetic energy, particles through walls)
raise :class:`SimulationError`; progress is reported.
"""
from __future__ import annotations

import math
import sys
import time as _time
from dataclasses import dataclass, replace

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxdem.engine.record import measure
from jaxdem.engine.scene import Scene
from jaxdem.engine.state import State
from jaxdem.space.neighbors import allocate, describe_error, error_bits, remap_pair_history


class SimulationError(RuntimeError):
    """A run that cannot continue safely; ``state`` is the last good state."""

    def __init__(self, message, state=None, step=None):
        super().__init__(message)
        self.state = state
        self.step = step


@dataclass
class RunOutput:
    """Result of :func:`run`: the final scene and the recorded rows (numpy)."""

    scene: Scene
    history: dict
    trajectory: dict | None
    wall_time_s: float
    steps: int
    stopped: bool
    compile_time_s: float = 0.0  # part of wall_time_s spent compiling

    @property
    def run_time_s(self) -> float:
        return self.wall_time_s - self.compile_time_s


def _chunk_fn(scene: Scene, n_records: int, record_every: int, trajectory: bool, stop):
    step = scene.step_fn()
    features, space = scene.features, scene.space

    stop_fn = stop[0] if stop is not None else None

    def one_record(carry, _):
        params, state, done, goal = carry

        def advance(s):
            return lax.fori_loop(0, record_every, lambda _, st: step(params, st), s)

        state = lax.cond(done, lambda s: s, advance, state)
        row = measure(features, space, params, state)
        if trajectory:
            row["position"] = space.real_position(state.position, state.box)
            row["velocity"] = state.velocity
            row["angular_velocity"] = state.angular_velocity
        row["done"] = done
        if stop_fn is not None:
            done = done | stop_fn(goal, params, state, row)
        return (params, state, done, goal), row

    def chunk(params, state, done, goal):
        (params, state, done, goal), rows = lax.scan(one_record, (params, state, done, goal), None,
                                                     length=n_records)
        return state, done, rows

    return jax.jit(chunk)


_CACHE: dict = {}


def _compiled_chunk(scene: Scene, n_records, record_every, trajectory, stop_fn, args):
    """Compiled chunk, cached per (features, space, sizes, predicate, argument shapes), so
    consecutive stages of a protocol reuse one compilation. Returns (fn, seconds compiling)."""
    leaves, tree = jax.tree_util.tree_flatten(args)
    shapes = tuple((getattr(x, "shape", ()), str(getattr(x, "dtype", type(x)))) for x in leaves)
    key = (scene.features, id(scene.space), id(scene.neighbor_fns), n_records, record_every, trajectory, stop_fn,
           tree, shapes)
    if key in _CACHE:
        return _CACHE[key], 0.0
    t0 = _time.perf_counter()
    fn = _chunk_fn(scene, n_records, record_every, trajectory, None if stop_fn is None else (stop_fn, None))
    _CACHE[key] = fn.lower(*args).compile()
    return _CACHE[key], _time.perf_counter() - t0


def _reallocate(scene: Scene, state: State, code: int) -> tuple[Scene, State]:
    """New neighbor list after an error: more capacity and/or coarser cells."""
    factor = scene.alloc_box_factor
    if code & 4:  # cells too small: size them for a box 15 % more compressed
        factor *= 0.85
    extra = 0
    nb = state.neighbors
    if code & 3:
        extra = max(16, int(0.5 * nb.idx.shape[1] / scene.n) + 1)
    new = allocate(scene.neighbor_fns, state.position, state.box * factor, scene.space.periodic,
                   extra_capacity=extra)
    history = remap_pair_history(nb.idx, state.pair_history, new.idx, scene.n)
    state = replace(state, neighbors=new, pair_history=history,
                    reference_position=state.position, reference_box=state.box)
    return replace(scene, alloc_box_factor=factor, state=state), state


def check_state(scene: Scene, state: State, rows: dict, ke_limit: float | None):
    """Runtime guards after a chunk; raise SimulationError naming step, particle and quantity."""
    for name in ("position", "velocity"):
        arr = np.asarray(getattr(state, name))
        bad = ~np.isfinite(arr).all(axis=-1)
        if bad.any():
            p = int(np.argmax(bad))
            raise SimulationError(
                f"non-finite {name} of particle {p} by step {int(state.step)} "
                f"(time step too large? dt = {float(scene.params.dt):.3e} s)", step=int(state.step))
    ke = np.asarray(rows["kinetic_energy"])
    if not np.isfinite(ke).all():
        raise SimulationError(f"non-finite kinetic energy by step {int(state.step)}", step=int(state.step))
    if ke_limit is not None and ke.size and ke.max() > ke_limit:
        k = int(np.argmax(ke > ke_limit))
        raise SimulationError(
            f"kinetic energy blew up to {ke.max():.3e} J (limit {ke_limit:.3e} J) at step {int(rows['step'][k])}: "
            f"the time step dt = {float(scene.params.dt):.3e} s is too large for these contacts",
            step=int(rows["step"][k]))
    if scene.features.n_walls and not scene.space.periodic:
        x = np.asarray(state.position)
        h = np.einsum("nwd,wd->nw", x[:, None, :] - np.asarray(scene.params.wall_point)[None],
                      np.asarray(scene.params.wall_normal))
        through = h < -np.asarray(scene.params.radius)[:, None]
        if through.any():
            p, w = np.argwhere(through)[0]
            raise SimulationError(f"particle {p} passed through wall {w} by step {int(state.step)} "
                                  f"(time step too large or impact too fast)", step=int(state.step))


def run(scene: Scene, steps: int, record_every: int = 100, *, chunk_steps: int = 2000, trajectory_every: int = 0,
        progress: bool = True, stop=None, label: str = "run", ke_limit: float | None = None,
        max_reallocations: int = 20) -> RunOutput:
    """Advance ``scene`` by ``steps`` steps, recording every ``record_every``.

    Args:
        stop: optional ``(predicate, goal)``: ``predicate(goal, params, state, row) -> bool``
            is traced (``goal`` is a pytree of traced targets, so a new goal does not
            recompile); the run ends at the first record where it holds.
        trajectory_every: record positions/velocities every this many steps
            (a multiple of ``record_every``; 0 = none).
        ke_limit: kinetic energy (J) that signals an instability.
    """
    record_every = max(1, min(record_every, steps))
    n_records_total = math.ceil(steps / record_every)
    per_chunk = max(1, min(n_records_total, chunk_steps // record_every))
    traj = trajectory_every > 0
    stop_fn, goal = stop if stop is not None else (None, ())
    traj_stride = max(1, trajectory_every // record_every) if traj else 0
    fn = None
    key = None
    rows_all: list[dict] = []
    state = scene.state
    first_step = int(state.step)
    done = jnp.asarray(False)
    t0 = _time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=n_records_total * record_every, unit="step", desc=label, file=sys.stderr,
                   dynamic_ncols=True, mininterval=1.0, leave=False)
    done_records = 0
    reallocs = 0
    compile_time = 0.0
    while done_records < n_records_total:
        k = min(per_chunk, n_records_total - done_records)
        cap = state.neighbors.idx.shape[1]
        if fn is None or key != (k, cap):
            fn, tc = _compiled_chunk(scene, k, record_every, traj, stop_fn, (scene.params, state, done, goal))
            compile_time += tc
            key = (k, cap)
        new_state, new_done, rows = fn(scene.params, state, done, goal)
        code = error_bits(new_state.neighbors)
        if code:
            reallocs += 1
            if reallocs > max_reallocations:
                raise SimulationError(f"neighbor list could not be reallocated after {reallocs - 1} tries "
                                      f"({describe_error(code)})", state=state, step=int(state.step))
            scene, state = _reallocate(scene, state, code)
            continue
        rows = jax.device_get(rows)
        check_state(scene, new_state, rows, ke_limit)
        keep = ~np.asarray(rows.pop("done"))
        rows = {name: np.asarray(v)[keep] for name, v in rows.items()}
        rows_all.append(rows)
        state, done = new_state, new_done
        done_records += k
        if bar is not None:
            bar.update(k * record_every)
            bar.set_postfix_str(f"t={float(state.time):.3e} s", refresh=False)
        if bool(done):
            break
    if bar is not None:
        bar.close()
    wall = _time.perf_counter() - t0
    history = {name: np.concatenate([r[name] for r in rows_all]) for name in rows_all[0]} if rows_all else {}
    trajectory = None
    if traj and history:
        sel = slice(None, None, traj_stride)
        trajectory = {"time": history["time"][sel]}
        for name in ("position", "velocity", "angular_velocity"):
            trajectory[name] = history.pop(name)[sel]
    scene = replace(scene, state=state)
    return RunOutput(scene, history, trajectory, wall, int(state.step) - first_step, bool(done), compile_time)
