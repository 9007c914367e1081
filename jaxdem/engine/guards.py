"""Runtime guards: a run never blows up silently.

Per record, inside the compiled chunk, :func:`guard_fields` computes what the host
needs to judge a record (non-finite values, the kinetic energy's largest carrier,
spheres behind a wall, travel per step against the radius, coincident centres, the
neighbor list's error bits). Between chunks :func:`first_failure` finds the first bad
record and words the message (step, particle, quantity, the time step against the
critical one); the runner raises :class:`SimulationError` with the last good state.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxdem.engine.record import kinetic_energy
from jaxdem.engine.scene import Scene
from jaxdem.engine.state import State
from jaxdem.geometry import sphere_pairs, sphere_plane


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


#: Memory maps a new compiled program may take (measured: 1,000-3,000 per chunk program on the CPU).
MAPS_PER_PROGRAM = 4000


def memory_maps() -> tuple[int, int] | None:
    """The memory regions this process maps and the kernel's limit (``vm.max_map_count``), on
    Linux; None elsewhere."""
    try:
        with open("/proc/self/maps", "rb") as f:
            used = sum(1 for _ in f)
        with open("/proc/sys/vm/max_map_count") as f:
            return used, int(f.read())
    except OSError:
        return None


def check_memory_maps(what: str) -> None:
    """Refuse to compile ``what`` when the process is within :data:`MAPS_PER_PROGRAM` of the
    kernel's limit of memory maps: LLVM would fail inside XLA with "Cannot allocate memory"
    and end the process's run with no hint of the cause. Every distinct shape of a chunk
    compiles a program, and a program's maps are not returned while the process lives."""
    maps = memory_maps()
    if maps is not None and maps[0] + MAPS_PER_PROGRAM > maps[1]:
        raise SimulationError(
            f"compiling {what} would exceed the kernel's limit of memory maps per process: this process holds "
            f"{maps[0]:,} of vm.max_map_count = {maps[1]:,} (each compiled program takes 1,000-3,000). Raise the "
            f"limit (as root: sysctl -w vm.max_map_count=262144) or run the work in several processes",
            quantity="memory_maps", value=maps[0])


QUANTITIES = ("position", "velocity", "angular_velocity")
#: A guard fires when a sphere travels more than this fraction of its radius in one step.
MAX_TRAVEL = 0.5
#: Centres closer than this fraction of R_i + R_j count as coincident (no contact normal).
COINCIDENT = 1.0e-9


def guard_fields(features, space, params, state) -> dict:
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
        depth = sphere_plane(xr, params.radius, params.wall_point, params.wall_normal).depth  # > 0: behind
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
    dist = sphere_pairs(space.displacement, x, state.box, params.radius, i, j).distance
    close = valid & (dist <= COINCIDENT * (params.radius[i] + params.radius[j]))
    k = jnp.argmax(close)
    g["_coincident"] = jnp.sum(close).astype(jnp.int32)
    g["_coincident_pair"] = jnp.stack([i[k], j[k]]).astype(jnp.int32)
    g["_nbr_error"] = state.neighbors.error.code.astype(jnp.int32)
    g["_step"] = state.step
    g["_kinetic_energy"] = kinetic_energy(params, state)
    if features.n_segments:   # candidates found beyond the segment list's capacity were dropped
        g["_segment_excess"] = (state.segments.count - features.segment_capacity).astype(jnp.int32)
    return g


def critical_note(scene: Scene) -> str:
    crit = scene.info.get("critical_dt")
    dt = float(scene.params.dt)
    if crit:
        return f"dt = {dt:.3e} s = {dt / crit:.3g} x the critical time step {crit:.3e} s"
    return f"dt = {dt:.3e} s"


def checks(rows: dict, ke_limit, xp=np) -> dict:
    """Each guard's verdict per record, the one rule for the host's rows (``xp`` numpy, after a
    chunk) and for one row inside the compiled chunk (``xp`` jax.numpy, which ends the chunk at
    the first record that fails): ``bad`` (non-finite), ``over`` (kinetic energy above
    ``ke_limit``; None: no limit), ``through``, ``fast``, ``coincide``, ``excess``, and ``any``."""
    ke = xp.asarray(rows["_kinetic_energy"] if "_kinetic_energy" in rows else rows["kinetic_energy"])
    none = xp.zeros(ke.shape, bool)
    finite = xp.asarray(rows["_finite"]) if "_finite" in rows else ~none
    c = dict(ke=ke, finite=finite, bad=~xp.isfinite(ke) | ~finite,
             over=none if ke_limit is None else (ke > ke_limit),
             through=xp.asarray(rows["_wall_depth"]) > 0 if "_wall_depth" in rows else none,
             fast=xp.asarray(rows["_travel"]) > MAX_TRAVEL if "_travel" in rows else none,
             coincide=xp.asarray(rows["_coincident"]) > 0 if "_coincident" in rows else none,
             excess=xp.asarray(rows["_segment_excess"]) > 0 if "_segment_excess" in rows else none)
    c["any"] = c["bad"] | c["over"] | c["through"] | c["fast"] | c["coincide"] | c["excess"]
    return c


def first_failure(scene: Scene, rows: dict, ke_limit: float | None):
    """The first record of ``rows`` that fails a runtime guard, as
    ``(index, message, details)``, or None. ``details`` has step, particle, quantity, value;
    particles are named by the caller's ids (:meth:`Scene.user_id`). The step and the kinetic
    energy are the guard fields' (``_step``, ``_kinetic_energy``) where the rows have them: those
    of the state the guards judged, which the single runner's chunk replaces by the last good
    one in the row of a failed record."""
    if np.asarray(rows["kinetic_energy"]).shape[0] == 0:
        return None
    steps = np.asarray(rows["_step"] if "_step" in rows else rows["step"])
    c = checks(rows, ke_limit)
    ke, finite, bad, over, through, fast, coincide, excess, any_bad = (
        c[k] for k in ("ke", "finite", "bad", "over", "through", "fast", "coincide", "excess", "any"))
    if not any_bad.any():
        return None
    j = int(np.argmax(any_bad))
    step = int(steps[j])
    last = f"; last good state at step {int(steps[j - 1])}" if j > 0 else ""
    if bad[j]:
        if not finite[j]:
            p = scene.user_id(int(rows["_bad_particle"][j]))
            q = QUANTITIES[int(rows["_bad_quantity"][j])]
        else:
            p, q = None, "kinetic_energy"
        who = ""
        if p is not None:
            count = int(rows["_bad_count"][j]) if "_bad_count" in rows else 1
            who = f" of particle {p}" + (f" (and of {count - 1} more)" if count > 1 else "")
        msg = (f"non-finite {q.replace('_', ' ')}{who} at step {step}{last}: the run blew up "
               f"({critical_note(scene)}; time step too large?)")
        return j, msg, {"step": step, "particle": p, "quantity": q, "value": float("nan")}
    if coincide[j]:
        pi, pj = (scene.user_id(int(a)) for a in rows["_coincident_pair"][j])
        count = int(rows["_coincident"][j])
        more = f" (and {count - 1} more pairs)" if count > 1 else ""
        msg = (f"particles {pi} and {pj} have coincident centres at step {step}{more}{last}: their contact "
               f"normal is undefined and no force can separate them (overlapping input positions?)")
        return j, msg, {"step": step, "particle": pi, "quantity": "position", "value": 0.0, "partner": pj}
    if excess[j]:
        e = int(rows["_segment_excess"][j])
        msg = (f"the segment walls' candidate list overflowed at step {step} ({e} sphere-segment candidates more "
               f"than its {scene.features.segment_capacity} slots){last}: raise neighbors.capacity_multiplier")
        return j, msg, {"step": step, "particle": None, "quantity": "segments", "value": float(e)}
    if through[j]:
        p = scene.user_id(int(rows["_wall_particle"][j]))
        w = int(rows["_wall_index"][j])
        d = float(rows["_wall_depth"][j])
        msg = (f"particle {p} passed through wall {w} at step {step} (its surface is {d:.3e} m behind the "
               f"wall plane){last}: time step too large or impact too fast ({critical_note(scene)})")
        return j, msg, {"step": step, "particle": p, "quantity": "wall", "value": d, "wall": w}
    if fast[j]:
        p = scene.user_id(int(rows["_travel_particle"][j]))
        t = float(rows["_travel"][j])
        msg = (f"particle {p} moves {t:.2f} of its radius per step at step {step} (limit {MAX_TRAVEL}){last}: "
               f"too fast for the time step, it could pass through a partner before the contact acts "
               f"({critical_note(scene)}; reduce the time step or the speeds)")
        return j, msg, {"step": step, "particle": p, "quantity": "velocity", "value": t}
    p = scene.user_id(int(rows["_ke_particle"][j])) if "_ke_particle" in rows else None
    pv = float(rows["_ke_particle_value"][j]) if "_ke_particle_value" in rows else float("nan")
    who = f" (particle {p} carries the most, {pv:.3e} J)" if p is not None else ""
    msg = (f"kinetic energy blew up to {ke[j]:.3e} J (limit {ke_limit:.3e} J) at step {step}{who}{last}: "
           f"the time step is too large for these contacts ({critical_note(scene)})")
    return j, msg, {"step": step, "particle": p, "quantity": "kinetic_energy", "value": float(ke[j])}


def check_state(scene: Scene, state: State, rows: dict, ke_limit: float | None):
    """Runtime guards after a chunk; raise SimulationError naming step, particle and quantity."""
    if "_finite" not in rows:  # rows without guard fields: check the final state
        for name in QUANTITIES:
            arr = np.asarray(getattr(state, name))
            bad = ~np.isfinite(arr.reshape(arr.shape[0], -1)).all(axis=-1)
            if bad.any():
                p = scene.user_id(int(np.argmax(bad)))
                raise SimulationError(
                    f"non-finite {name.replace('_', ' ')} of particle {p} by step {int(state.step)} "
                    f"({critical_note(scene)}; time step too large?)", step=int(state.step), particle=p,
                    quantity=name)
    fail = first_failure(scene, rows, ke_limit)
    if fail is not None:
        _, msg, d = fail
        raise SimulationError(msg, step=d["step"], particle=d["particle"], quantity=d["quantity"], value=d["value"])
    if "_wall_depth" not in rows and scene.features.n_walls and not scene.space.periodic:
        x = np.asarray(scene.space.real_position(state.position, state.box))
        p = scene.params
        through = sphere_plane(x, np.asarray(p.radius), np.asarray(p.wall_point), np.asarray(p.wall_normal)).depth > 0
        if through.any():
            p, w = np.argwhere(through)[0]
            p = scene.user_id(int(p))
            raise SimulationError(f"particle {p} passed through wall {w} by step {int(state.step)} "
                                  f"(time step too large or impact too fast)", step=int(state.step),
                                  particle=int(p), quantity="wall")
