r"""Ensembles: many scenes of one static structure advanced as one compiled program.

Members differ only in traced values (physical numbers, the sample of a seed, rotation
blocking): their params and states are stacked on a leading *member axis* and one
compiled chunk advances them all. The chunk is :mod:`jaxdem.engine.runner`'s, per member:

* each member has its own traced stop goal and its own number of records to take; a
  member whose goal holds (or whose records are done) is *inactive*: it keeps its state
  exactly (a select), while the others go on, so every member follows its own protocol
  as a single run would. The chunk ends when no member is active. Between chunks the
  batch is cut down to the members still running (padded to a power of two, one
  compilation per size), so that a straggler does not keep every finished member computing;
* the step is :func:`jaxdem.engine.step.make_batched_step`: the neighbor lists of the
  members that need a rebuild are rebuilt in a ``lax.cond`` on *any* member needing one,
  not on every step (a ``lax.cond`` under ``vmap`` becomes a select, which would rebuild
  every list every step). :attr:`BatchOutput.refresh_steps` counts the steps that ran the
  rebuild, against each member's own count in ``State.rebuilds``;
* the pair pass batches as it is: the ``jax.numpy`` pass by ``vmap``, the fused CPU pass
  (an XLA FFI call) by its batching rule (:mod:`jaxdem.engine.fused`);
* all members share one neighbor-list structure (capacity, slot-map width, cell grid):
  :func:`unify_lists` rebuilds every member's list at the largest of each, keeping its
  history; a member's list that overflows grows every member's.

Scale-out is JAX's own: with several devices, the chunk is a ``jax.shard_map`` over a
1-D ``Mesh`` of the member axis (members padded to a multiple of the device count with
inactive copies). Each device runs the same per-device program on its members, with its
own rebuild decision, and nothing is communicated within a chunk; across hosts the same
code runs after ``jax.distributed.initialize()`` (docs/architecture.md, "Ensembles").
"""
from __future__ import annotations

import dataclasses as std_dataclasses
import math
import signal
import time as _time
from dataclasses import dataclass, replace

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxdem.engine import reallocation
from jaxdem.engine.guards import SimulationError, check_memory_maps, first_failure, guard_fields
from jaxdem.engine.memory import return_free_memory
from jaxdem.engine.progress import Progress
from jaxdem.engine.record import measure
from jaxdem.engine.runner import RunOutput
from jaxdem.engine.scene import Scene
from jaxdem.engine.signals import RunInterrupted, interrupt_requested
from jaxdem.engine.step import make_batched_step
from jaxdem.space.neighbors import (LOSSY_BITS, PairList, describe_error, ladder_size, quiet_scatter_warning,
                                    remap_pair_history)
from jaxdem.space.neighbors import sizes as list_sizes

MEMBER_AXIS = "members"


# ----------------------------------------------------------------------------- stacking
def stack(trees):
    """Pytrees of one structure stacked on a new leading (member) axis."""
    return jax.tree.map(lambda *a: jnp.stack(a), *trees)


def _take(tree, k: int):
    return jax.tree.map(lambda a: a[k], tree)


def unify_lists(scenes: list[Scene]) -> list[Scene]:
    """The members' scenes with neighbor lists of one structure: every list rebuilt (at its
    member's positions, with its own radii) with the largest pair capacity, slot-map width,
    grid capacity and cell-list capacity of the members (each rounded up to
    :func:`~jaxdem.space.neighbors.ladder_size`), on the coarsest cell grid among them
    (cells at least as large as every member's own), tangential and rolling history remapped.

    A member's contacts are those of its own list (a list holds every pair closer than
    R_i + R_j + skin at its build, whatever its capacity), so its forces do not change; only
    the order of its slots may, and with it the rounding of the particle sums."""
    lists = [s.state.neighbors for s in scenes]
    if all(jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(lists[0])
           and a.idx.shape == lists[0].idx.shape and a.slots.shape == lists[0].slots.shape
           and jax.tree.map(jnp.shape, a.grid) == jax.tree.map(jnp.shape, lists[0].grid) for a in lists):
        return list(scenes)
    grids = [nb.grid for nb in lists]
    volumes = [None if g.cell_size is None else float(np.prod(np.asarray(g.cell_size))) for g in grids]
    coarse = 0 if volumes[0] is None else int(np.argmax(volumes))
    allocs = [s.info.get("neighbor_alloc", {}) for s in scenes]
    cell_box = allocs[coarse].get("box", scenes[coarse].info.get("cell_box"))
    extra = max(int(a.get("extra_capacity", 0)) for a in allocs)
    # 1. every member allocated on the coarsest member's cells (without a cell list: as it stands)
    allocated = []
    for s in scenes:
        st = s.state
        box = st.box if cell_box is None else jnp.asarray(cell_box, st.box.dtype)
        with quiet_scatter_warning():
            kw = {"box": box} if s.space.periodic else {}
            nb = s.neighbor_fns.allocate(st.position, extra_capacity=extra, count_box=st.box,
                                         min_capacity=st.neighbors.idx.shape[1],
                                         min_width=st.neighbors.slots.shape[1], **kw)
        allocated.append(nb)
    grid0 = allocated[coarse].grid
    # the maxima on the ladder of sizes: batches whose members reached slightly different pair counts
    # (a calibration's trial points) share their compiled programs
    fields = {"max_occupancy": ladder_size(max(a.grid.max_occupancy for a in allocated))}
    if grid0.cell_list_capacity is not None:
        fields["cell_list_capacity"] = ladder_size(max(a.grid.cell_list_capacity for a in allocated))
    grid = std_dataclasses.replace(grid0, **fields)
    capacity = ladder_size(max(a.idx.shape[1] for a in allocated))
    width = ladder_size(max(a.slots.shape[1] for a in allocated))
    n = scenes[0].n
    out = []
    # 2. every member's list rebuilt on that structure
    for s in scenes:
        st = s.state
        shell = PairList(jnp.full((2, capacity), n, jnp.int32), jnp.zeros((n, width), jnp.int32), grid,
                         jnp.asarray(False))
        with quiet_scatter_warning():
            kw = {"box": st.box} if s.space.periodic else {}
            new = s.neighbor_fns.update(st.position, shell, **kw)
        if int(new.error.code) & LOSSY_BITS:  # pragma: no cover - capacities are maxima of allocations
            raise RuntimeError(f"unify_lists: a member's list overflowed ({describe_error(int(new.error.code))})")
        remap = lambda h: None if h is None else remap_pair_history(st.neighbors.idx, h, new.idx, n)
        state = replace(st, neighbors=new, pair_history=remap(st.pair_history), pair_rolling=remap(st.pair_rolling),
                        reference_position=st.position, reference_box=st.box)
        info = dict(s.info)
        info["neighbor_alloc"] = {"position": np.asarray(st.position),
                                  "box": np.asarray(st.box if cell_box is None else cell_box),
                                  "extra_capacity": extra, "count_box": np.asarray(st.box),
                                  "min_capacity": capacity, "min_width": width, "sizes": list_sizes(new)}
        out.append(replace(s, state=state, info=info))
    return out


@dataclass
class Batch:
    """Members of one static structure, stacked: ``params`` and ``state`` have a leading member
    axis; ``scenes`` are the members' own scenes (their neighbor functions, info), and member 0's
    features, space and neighbor functions are what compiles (a rebuild prunes with each member's
    traced radii)."""

    scenes: list
    params: object
    state: object

    @property
    def scene(self) -> Scene:
        return self.scenes[0]

    @property
    def size(self) -> int:
        return len(self.scenes)

    @classmethod
    def of(cls, scenes: list[Scene]) -> "Batch":
        """Stack ``scenes`` (same features and shapes; their neighbor lists unified)."""
        if not scenes:
            raise ValueError("an ensemble needs at least one member")
        f0 = scenes[0].features
        for k, s in enumerate(scenes):
            if s.features != f0:
                raise ValueError(f"ensemble member {k} differs from member 0 in a static feature "
                                 f"({s.features} != {f0}): members may differ only in traced values")
            if s.n != scenes[0].n:
                raise ValueError(f"ensemble member {k} has {s.n} particles, member 0 {scenes[0].n}")
        scenes = unify_lists(scenes)
        return cls(list(scenes), stack([s.params for s in scenes]), stack([s.state for s in scenes]))

    def member(self, k: int) -> Scene:
        """Member ``k`` as a scene of its own."""
        return replace(self.scenes[k], params=_take(self.params, k), state=_take(self.state, k))

    def members(self) -> list[Scene]:
        return [self.member(k) for k in range(self.size)]


# ----------------------------------------------------------------------------- the chunk
def _chunk_fn(scene: Scene, capacity: int, record_every: int, stop_fn):
    """``chunk(params, state, goal, n) -> (state, done, rows, m, lost, refreshed)`` on a member
    axis: member k takes up to ``n[k]`` records (``m[k]`` written, the last one of a member whose
    list was lost included, its state returned being the one before it)."""
    step = make_batched_step(scene.features, scene.space, scene.neighbor_fns, scene.setup.r_contact,
                             scene.setup.skin)
    features, space = scene.features, scene.space

    measure_b = jax.vmap(lambda p, s: measure(features, space, p, s))
    guards_b = jax.vmap(lambda p, s: guard_fields(features, space, p, s))

    def chunk(params, state, goal, n):
        members = n.shape[0]
        one_member = lambda tree: jax.tree.map(lambda a: a[0], tree)
        shapes = jax.eval_shape(lambda p, s: {**measure(features, space, p, s), **guard_fields(features, space, p, s)},
                                one_member(params), one_member(state))
        rows = jax.tree.map(lambda s: jnp.zeros((members, capacity) + s.shape, s.dtype), shapes)
        zeros = jnp.zeros(members, bool)
        per_member = lambda flag, a: flag.reshape((-1,) + (1,) * (a.ndim - 1))

        def cond(carry):
            return jnp.any(carry[2])

        def body(carry):
            start, m, active, done, lost, rows, refreshed = carry

            def one(_, c):
                s, r = c
                s, any_r = step(params, s, active)
                return s, r + any_r.astype(r.dtype)

            state, refreshed = lax.fori_loop(0, record_every, one, (start, refreshed))
            # a member whose list lost an entry goes back to its state before the record, chosen
            # before the measurements (as the single runner does), so they never hold both states
            guard = guards_b(params, state)
            now_lost = active & ((guard["_nbr_error"] & LOSSY_BITS) != 0)
            state = jax.tree.map(lambda a, b: jnp.where(per_member(now_lost, a), b, a), state, start)
            row = {**measure_b(params, state), **guard}
            slot = jnp.where(active, m, capacity)   # out of range: dropped
            rows = jax.tree.map(lambda buf, r: jax.vmap(lambda b, x, i: b.at[i].set(x, mode="drop"))(buf, r, slot),
                                rows, row)
            if stop_fn is not None:
                done = done | (active & jax.vmap(stop_fn)(goal, params, state, row) & ~now_lost)
            m = m + active.astype(m.dtype)
            lost = lost | now_lost
            active = active & ~done & ~lost & (m < n)
            return state, m, active, done, lost, rows, refreshed

        init = (state, jnp.zeros(members, jnp.int32), n > 0, zeros, zeros, rows, jnp.zeros((), jnp.int32))
        state, m, _, done, lost, rows, refreshed = lax.while_loop(cond, body, init)
        return state, done, rows, m, lost, refreshed.reshape(1)

    return chunk


def _mesh(devices):
    from jax.sharding import Mesh
    return Mesh(np.asarray(devices), (MEMBER_AXIS,))


_CACHE: dict = {}


def _compiled_chunk(batch: Batch, capacity, record_every, stop_fn, args, devices):
    leaves, tree = jax.tree_util.tree_flatten(args)
    shapes = tuple((getattr(x, "shape", ()), str(getattr(x, "dtype", type(x)))) for x in leaves)
    key = (batch.scene.features, id(batch.scene.space), id(batch.scene.neighbor_fns), capacity, record_every,
           stop_fn, tree, shapes, tuple(d.id for d in devices))
    if key in _CACHE:
        return _CACHE[key], 0.0
    check_memory_maps("an ensemble's chunk")
    t0 = _time.perf_counter()
    chunk = _chunk_fn(batch.scene, capacity, record_every, stop_fn)
    if len(devices) > 1:
        from jax.sharding import PartitionSpec as P
        spec = P(MEMBER_AXIS)
        chunk = jax.shard_map(chunk, mesh=_mesh(devices), in_specs=(spec, spec, spec, spec),
                              out_specs=(spec, spec, spec, spec, spec, spec),
                              # every value inside is per device (nothing replicated is computed), so the
                              # replication types of the loops' carries need not be tracked
                              check_vma=False)
    with quiet_scatter_warning():
        # the members' states are a copy taken for this chunk (the running ones): updated in place
        _CACHE[key] = jax.jit(chunk, donate_argnums=(1,)).lower(*args).compile()
        return_free_memory()
    return _CACHE[key], _time.perf_counter() - t0


def _place(tree, devices):
    if len(devices) == 1:
        return jax.device_put(tree, devices[0])
    from jax.sharding import NamedSharding, PartitionSpec as P
    return jax.device_put(tree, NamedSharding(_mesh(devices), P(MEMBER_AXIS)))


# ----------------------------------------------------------------------------- the run
@dataclass
class BatchSnapshot:
    """What a batched run needs to continue from a chunk boundary (what an ensemble checkpoint
    stores of its running stage, :mod:`jaxdem.io.checkpoint`).

    Attributes:
        batch: every member's params and state (and scenes, with their neighbor allocations).
        parts: per member, the rows recorded so far in this run (a dict of arrays; empty if none).
        records, done, origin: per member, records taken, goal reached, step at the run's start.
        refresh_steps, reallocations: the run's counts so far.
        wall_time_s, compile_time_s: accumulated over the sessions so far.
        reason: "periodic" or "interrupted".
    """

    batch: Batch
    parts: list
    records: np.ndarray
    done: np.ndarray
    origin: np.ndarray
    refresh_steps: int = 0
    reallocations: int = 0
    wall_time_s: float = 0.0
    compile_time_s: float = 0.0
    reason: str = "periodic"


@dataclass
class BatchOutput:
    """Result of :func:`run_batch`: the batch after it and one :class:`RunOutput` per member
    (its scene, rows, steps, whether its goal was reached; the wall time is the batch's)."""

    batch: Batch
    members: list
    wall_time_s: float
    compile_time_s: float
    batch_steps: int          # steps the batch took (the most any member took)
    refresh_steps: int        # steps that ran the neighbor-list rebuild (some member needed it)
    reallocations: int


def run_batch(batch: Batch, steps: int, record_every: int = 100, *, chunk_steps: int = 2000, stop=None,
              progress: bool = True, progress_fn=None, label: str = "ensemble", ke_limit: float | None = None,
              max_reallocations: int = 20, devices=None, checkpoint_every: int = 0, on_checkpoint=None,
              resume: BatchSnapshot | None = None) -> BatchOutput:
    """Advance every member of ``batch`` by up to ``steps`` steps, as :func:`jaxdem.engine.runner.run`
    does one scene: records every ``record_every`` steps; ``stop = (predicate, goals)`` with
    ``goals`` stacked on the member axis ends each member at its first record where its goal holds.

    Args:
        progress_fn: ``(member, first_row, last_row) -> (text, fraction)``; the bar follows the
            least advanced member still running.
        ke_limit: kinetic energy (J) that signals an instability, one for all or a list per member.
        devices: devices to shard the member axis over (default: every local device).
        checkpoint_every: steps between checkpoints (0 = off): at the first chunk boundary after
            each multiple of the batch's step count, ``on_checkpoint(snapshot)`` is called with a
            :class:`BatchSnapshot`; it is also called before an interruption is raised.
        resume: a :class:`BatchSnapshot` to continue from (its batch replaces ``batch``); the
            continuation is bitwise the uninterrupted run.

    Raises:
        SimulationError: a runtime guard fired in a member (named), or a list could not grow.
        RunInterrupted: SIGINT/SIGTERM (:func:`jaxdem.engine.signals.catch_signals`), honoured at the
            next chunk boundary (after a checkpoint, when ``on_checkpoint`` is given).
    """
    devices = list(jax.local_devices() if devices is None else devices)
    record_every = max(1, min(record_every, steps))
    n_total = math.ceil(steps / record_every)
    per_chunk = max(1, min(n_total, chunk_steps // record_every))
    stop_fn, goal = stop if stop is not None else (None, None)
    if resume is not None:
        batch = resume.batch
    members = batch.size
    padded = len(devices) * math.ceil(members / len(devices))
    if goal is None:
        goal = jnp.zeros(members)
    scenes = batch.scenes
    parts: list[list[dict]] = [[] for _ in range(members)]
    records = np.zeros(members, int)
    done = np.zeros(members, bool)
    origin = np.asarray(batch.state.step).copy()
    reallocs = refresh = 0
    compile_time = prior_wall = prior_compile = 0.0
    if resume is not None:
        parts = [[dict(p)] if p else [] for p in resume.parts]
        records, done, origin = (np.array(a) for a in (resume.records, resume.done, resume.origin))
        reallocs, refresh = resume.reallocations, resume.refresh_steps
        prior_wall, prior_compile = resume.wall_time_s, resume.compile_time_s
    t0 = _time.perf_counter()
    bar = Progress(label, n_total * record_every, 0, progress_fn=(lambda a, b: ("", 0.0)) if progress_fn else None) \
        if progress else None
    params, state = batch.params, batch.state
    every = int(checkpoint_every) if on_checkpoint is not None else 0
    next_checkpoint = (int(np.max(np.asarray(state.step))) // every + 1) * every if every else None

    def snapshot(reason: str) -> BatchSnapshot:
        rows = [{name: np.concatenate([p[name] for p in parts[k]]) for name in parts[k][0]} if parts[k] else {}
                for k in range(members)]
        return BatchSnapshot(replace(batch, params=params, state=state), rows, records.copy(), done.copy(),
                             origin.copy(), refresh, reallocs, prior_wall + _time.perf_counter() - t0,
                             prior_compile + compile_time, reason)

    try:
        while True:
            signum = interrupt_requested()
            if signum is not None:
                if on_checkpoint is not None:
                    on_checkpoint(snapshot("interrupted"))
                raise RunInterrupted(f"ensemble interrupted by {signal.Signals(signum).name} in {label}"
                                     + ("" if on_checkpoint is not None else " (not checkpointed: run it again)"),
                                     signum)
            left = np.where(done, 0, np.minimum(per_chunk, n_total - records))
            active = np.nonzero(left)[0]
            if not active.size:
                break
            # the running members only, padded (with copies taking no records) to a power of two and a
            # multiple of the device count: members that are done cost nothing, at one compilation per size
            size = min(padded, len(devices) * math.ceil(2 ** math.ceil(math.log2(active.size)) / len(devices)))
            sel = np.concatenate([active, np.full(size - active.size, active[0])])
            n_arg = np.zeros(size, np.int32)
            n_arg[:active.size] = left[active]
            take = lambda tree: jax.tree.map(lambda a: a[sel], tree)
            args = _place((take(params), take(state), take(goal), jnp.asarray(n_arg)), devices)
            fn, tc = _compiled_chunk(batch, per_chunk, record_every, stop_fn, args, devices)
            compile_time += tc
            new_state, new_done, rows, m, lost, refreshed = jax.device_get(fn(*args))
            refresh += int(np.sum(refreshed))
            state = jax.tree.map(lambda a, b: a.at[active].set(jnp.asarray(b[:active.size])), state, new_state)
            grow = []
            for j, k in enumerate(active):
                mk = int(m[j])
                rk = {name: np.asarray(v[j])[:mk] for name, v in rows.items()}
                fail = first_failure(scenes[k], rk, ke_limit[k] if isinstance(ke_limit, (list, tuple)) else ke_limit)
                codes = rk["_nbr_error"] & LOSSY_BITS
                j_nbr = int(np.argmax(codes != 0)) if (codes != 0).any() else None
                if fail is not None and (j_nbr is None or fail[0] < j_nbr):
                    _, msg, d = fail
                    raise SimulationError(f"ensemble member {k}: {msg}", step=d["step"], particle=d["particle"],
                                          quantity=d["quantity"], value=d["value"])
                keep = mk - 1 if bool(lost[j]) else mk
                parts[k].append({name: v[:keep] for name, v in rk.items() if not name.startswith("_")})
                records[k] += keep
                done[k] = bool(new_done[j])
                if bool(lost[j]):
                    grow.append((k, int(codes[j_nbr])))
            if grow:
                reallocs += 1
                if reallocs > max_reallocations:
                    k, code = grow[0]
                    raise SimulationError(f"ensemble member {k}: neighbor list could not grow: {describe_error(code)} "
                                          f"after {reallocs - 1} reallocations", quantity="neighbors")
                scenes = replace(batch, params=params, state=state).members()
                for k, code in grow:
                    scenes[k] = reallocation.reallocate(scenes[k], scenes[k].state, code)[0]
                batch = Batch.of(scenes)
                params, state = batch.params, batch.state
            if bar is not None:
                running = [k for k in range(members) if not done[k] and records[k] < n_total]
                if progress_fn is not None and running:
                    fr = []
                    for k in running:
                        rows_k = [p for p in parts[k] if len(p["step"])]
                        if rows_k:
                            first = {a: v[0] for a, v in rows_k[0].items()}
                            last = {a: v[-1] for a, v in rows_k[-1].items()}
                            fr.append((progress_fn(k, first, last), k))
                    if fr:
                        (text, frac), k = min(fr, key=lambda t: t[0][1])
                        bar.update_fraction(f"{members - len(running)}/{members} done, slowest #{k} {text}", frac)
                else:
                    bar.update(int(np.max(np.asarray(state.step) - origin)), float(np.max(np.asarray(state.time))),
                               [])
            if next_checkpoint is not None and int(np.max(np.asarray(state.step))) >= next_checkpoint:
                on_checkpoint(snapshot("periodic"))
                next_checkpoint = (int(np.max(np.asarray(state.step))) // every + 1) * every
    finally:
        if bar is not None:
            bar.close()
    wall = prior_wall + _time.perf_counter() - t0
    compile_time += prior_compile
    batch = replace(batch, params=params, state=state)
    outs = []
    for k in range(members):
        h = {name: np.concatenate([p[name] for p in parts[k]]) for name in parts[k][0]} if parts[k] else {}
        s = batch.member(k)
        outs.append(RunOutput(s, h, None, wall, int(s.state.step) - int(origin[k]), bool(done[k]), compile_time,
                              records=int(records[k])))
    steps_taken = int(np.max(np.asarray(batch.state.step) - origin))
    return BatchOutput(batch, outs, wall, compile_time, steps_taken, refresh, reallocs)
