r"""Assemble contact forces: geometry (Ig2) → pair parameters (Ip2) → law (Law2) → sums.

The law of :mod:`jaxdem.physics.contact` is applied to every neighbor slot at once
(array-wise, which is what ``vmap`` of the one-contact law produces) and the
results are summed onto particles through the list's slot map: one gather of the
slots each particle takes part in and a row sum (:func:`sum_onto_particles`), which
on the CPU costs a fraction of a scatter-add. Padded slots carry zero forces.
Sign conventions: **n** points from i to j,
the branch vector is x_j − x_i (minimum image), the stored tangential force acts on
i; the force on j is the opposite of the force on i. With rolling resistance each
contact also carries its rolling moment on i (``State.pair_rolling``, ``wall_rolling``),
and j takes the opposite moment.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from jaxdem.engine import fused
from jaxdem.engine.segments import segment_contacts
from jaxdem.engine.state import Features, Params, State
from jaxdem.geometry import ContactSet, levers, sphere_pairs, sphere_plane
from jaxdem.measure.contacts import contact_virial
from jaxdem.physics import capillary
from jaxdem.physics.contact import (elastic_tangent_stiffness, normal_force, normal_stiffness, rolling_moment,
                                    rolling_stiffness, tangential_force)
from jaxdem.physics.vector import matvec, moment, omega_cross, safe_norm, zeros_angular


class Contacts(NamedTuple):
    """Everything one force evaluation produces (``pairs`` and ``virial`` only when asked for)."""

    pairs: ContactSet | None  # sphere–sphere contacts, one per neighbor slot
    virial: jnp.ndarray | None  # (dim, dim) Σ f ⊗ l over the sphere–sphere contacts (N m)
    force: jnp.ndarray       # (n, dim) net contact force on each particle
    torque: jnp.ndarray      # (n,) or (n, 3) net contact moment
    pair_history: jnp.ndarray  # (capacity, dim) new tangential forces
    wall_history: jnp.ndarray  # (n, W, dim)
    wall_normal_force: jnp.ndarray  # (n, W)
    pair_rolling: jnp.ndarray | None = None  # (capacity, a) new rolling moments, with Features.rolling
    wall_rolling: jnp.ndarray | None = None  # (n, W, a)
    segment_history: jnp.ndarray | None = None  # (C, dim) new tangential forces of the segment candidates
    segment_normal_force: jnp.ndarray | None = None  # (C,) net normal force (capillary attraction negative)
    pair_bridge: jnp.ndarray | None = None   # (capacity, 1) liquid bridges, with Features.capillary
    segment_bridge: jnp.ndarray | None = None  # (C, 1)
    segment_rolling: jnp.ndarray | None = None  # (C, a) rolling moments on the segment candidates


def sum_onto_particles(slots, columns, j_signs):
    """Σ over the slots of each particle of per-slot quantities, ``(S, k)`` → ``(n, k)``.

    ``slots`` are the codes of :func:`jaxdem.space.neighbors.slot_map`: ``s`` for end i of
    slot s, ``~s`` for end j. Column ``c`` of a slot counts once for its particle i and
    ``j_signs[c]`` times for its particle j (−1 for the force on j, +1 for a quantity
    shared by both ends). Empty entries point at a padded slot, whose columns are zero.
    ``columns`` may cover only the first S slots of the list when slot S − 1 is padding:
    indices are clamped, so entries beyond it read that padded slot.

    The gather and sum run inside a ``lax.cond`` on a predicate that always holds but
    that XLA cannot know (codes are below the int32 maximum). XLA does not fuse across
    it, so the columns are computed once and then gathered; without it, XLA:CPU fuses the
    whole contact law into the gather and recomputes it for every gathered entry
    (1.2 ms instead of 0.2–0.3 ms per step on 8,000 spheres). ``lax.optimization_barrier``
    does not do this on the CPU (its pipeline drops it).
    """
    def gather_and_sum(columns):
        on_j = slots < 0
        gathered = columns.at[jnp.where(on_j, ~slots, slots)].get(mode="clip")   # (n, width, k)
        sign = jnp.where(on_j[..., None], jnp.asarray(j_signs, columns.dtype), 1.0)
        return jnp.sum(sign * gathered, axis=1)

    def never(columns):
        return jnp.zeros((slots.shape[0], columns.shape[1]), columns.dtype)

    return lax.cond(slots[0, 0] < jnp.iinfo(jnp.int32).max, gather_and_sum, never, columns)


def pair_contacts(features: Features, space, params: Params, state: State, idx, history, rolling=None,
                  bridge=None):
    """Sphere–sphere contacts of the neighbor slots ``idx`` (``(2, S)``, a prefix of the
    list) with their tangential ``history`` and, with ``features.rolling``, their rolling
    moments ``rolling`` (``(S, a)``), with ``features.capillary`` their liquid bridges ``bridge``
    (``(S, 1)``). Returns ``(contact set, new tangential forces, new rolling moments or None,
    new bridges or None)``; with liquid bridges the contact set's normal force is the net one
    (contact force minus the capillary attraction)."""
    n = params.radius.shape[0]
    valid = idx[0] < n
    i = jnp.where(valid, idx[0], 0)
    j = jnp.where(valid, idx[1], 0)
    branch, _, normal, overlap = sphere_pairs(space.displacement, state.position, state.box, params.radius, i, j)
    ri, rj = params.radius[i], params.radius[j]
    active = valid & (overlap > 0)

    mi, mj = params.mass[i], params.mass[j]
    r_star = ri * rj / (ri + rj)
    m_star = mi * mj / (mi + mj)
    si, sj = params.species[i], params.species[j]
    pt = params.pairs

    v_rel = state.velocity[i] - state.velocity[j]
    if features.deforming:
        v_rel = v_rel - matvec(state.strain_rate, branch)  # homogeneous part: L (x_i − x_j)
    rate = jnp.sum(v_rel * normal, axis=-1)
    k = normal_stiffness(features.law, pt.effective_young[si, sj], r_star, params.linear_stiffness)
    fn, _ = normal_force(features.law, overlap, rate, k, m_star, pt.damping[si, sj], features.normal_damping)
    fn = jnp.where(active, fn, 0.0)
    mu = pt.friction[si, sj]

    ft, mr = jnp.zeros_like(branch), None
    if features.tangential:
        v_c = v_rel
        if features.rotation:
            w = state.angular_velocity
            li, lj = levers(ri, rj, overlap)
            spin = li[:, None] * w[i] + lj[:, None] * w[j] if w.ndim == 2 else li * w[i] + lj * w[j]
            v_c = v_rel + omega_cross(spin, normal)
        k_tangent = elastic_tangent_stiffness(features.law, overlap, k)
        k_t = pt.stiffness_ratio[si, sj] * k_tangent
        ft, _ = tangential_force(history, normal, v_c, params.dt, k_t, mu, fn, active)
        if features.rolling:
            mu_r = pt.rolling_friction[si, sj]
            w_rel = (w[i] - w[j]).reshape(rolling.shape)
            mr = rolling_moment(rolling, normal, w_rel, params.dt, rolling_stiffness(mu_r, r_star, k_tangent),
                                mu_r * r_star * fn, active)
    net, new_bridge = fn, None
    if features.capillary:
        f_cap, exists = capillary.bridge(features.capillary, -overlap, 2.0 * r_star, params.bridge_share[i]
                                         + params.bridge_share[j], params.gamma_cos, params.contact_angle,
                                         valid & (bridge[:, 0] > 0))
        exists = exists & valid
        net = fn - jnp.where(exists, f_cap, 0.0)
        new_bridge = exists.astype(bridge.dtype)[:, None]
    contacts = ContactSet(i=jnp.where(valid, idx[0], n), j=jnp.where(valid, idx[1], n), active=active,
                          branch=branch, normal=normal, normal_force=net, tangential_force=ft, friction=mu)
    return contacts, ft, mr, new_bridge


def wall_contacts(features: Features, space, params: Params, state: State):
    """Sphere–plane contacts, dense over (particle, wall): ``(force, torque, new tangential
    forces, new rolling moments (``state.wall_rolling`` without rolling), F_n)``."""
    x = space.real_position(state.position, state.box)
    overlap = sphere_plane(x, params.radius, params.wall_point, params.wall_normal).overlap   # (n, W)
    r = params.radius[:, None]
    active = overlap > 0
    normal = -jnp.broadcast_to(params.wall_normal[None], x.shape[:1] + params.wall_normal.shape)
    s = params.species
    wt = params.walls
    v = state.velocity[:, None, :]
    rate = jnp.sum(v * normal, axis=-1)
    k = normal_stiffness(features.law, wt.effective_young[s], r, params.linear_stiffness)
    m = params.mass[:, None]
    fn, _ = normal_force(features.law, overlap, rate, k, m, wt.damping[s], features.normal_damping)
    fn = jnp.where(active, fn, 0.0)
    ft, mr = jnp.zeros_like(normal), state.wall_rolling
    if features.tangential:
        v_c = jnp.broadcast_to(v, normal.shape)
        if features.rotation:
            w = state.angular_velocity[:, None] * r if state.angular_velocity.ndim == 1 else \
                state.angular_velocity[:, None, :] * r[..., None]
            v_c = v_c + omega_cross(w, normal)
        k_tangent = elastic_tangent_stiffness(features.law, overlap, k)
        k_t = wt.stiffness_ratio[s] * k_tangent
        ft, _ = tangential_force(state.wall_history, normal, v_c, params.dt, k_t, wt.friction[s], fn, active)
    torque = jnp.sum(moment(r[..., None] * normal, ft), axis=1)
    if features.rolling:   # R* = R, ω_j = 0
        mu_r = wt.rolling_friction[s]
        w_i = state.angular_velocity.reshape(r.shape[0], 1, -1)
        mr = rolling_moment(state.wall_rolling, normal, w_i, params.dt, rolling_stiffness(mu_r, r, k_tangent),
                            mu_r * r * fn, active)
        torque = torque + jnp.sum(mr, axis=1).reshape(torque.shape)
    force = jnp.sum(-fn[..., None] * normal + ft, axis=1)
    return force, torque, ft, mr, fn


#: Lists with at least this many slots evaluate the contact law on a prefix of their slots
#: (see :func:`evaluate`); smaller ones always on all (a compile-time choice).
PREFIX_MIN_SLOTS = 16384
#: Prefix sizes, as fractions of the capacity, besides the whole list.
PREFIX_FRACTIONS = (0.7, 0.85)


def prefix_sizes(capacity: int) -> tuple[int, ...]:
    """Slot counts the contact law may run on, smallest first; the last is the capacity."""
    if capacity < PREFIX_MIN_SLOTS:
        return (capacity,)
    return tuple(sorted({math.ceil(f * capacity) for f in PREFIX_FRACTIONS} - {capacity}) + [capacity])


def _pad(x, capacity: int, fill):
    extra = capacity - x.shape[0]
    if extra == 0:
        return x
    return jnp.concatenate([x, jnp.full((extra,) + x.shape[1:], fill, x.dtype)])


def _pair_sums(features: Features, space, params: Params, state: State, size: int):
    """Contacts of the first ``size`` slots, their sums onto particles, and the contact set
    and new history padded back to the capacity: the tangential forces, or with
    ``features.rolling`` or ``features.capillary`` the triple (tangential forces, rolling moments
    or None, liquid bridges or None)."""
    n, dim = state.position.shape
    capacity = state.neighbors.idx.shape[1]
    rolling = state.pair_rolling[:size] if features.rolling else None
    bridge = state.pair_bridge[:size] if features.capillary else None
    pairs, ft, mr, new_bridge = pair_contacts(features, space, params, state, state.neighbors.idx[:, :size],
                                              state.pair_history[:size], rolling, bridge)
    slots = state.neighbors.slots
    f_i = -pairs.normal_force[:, None] * pairs.normal + ft
    torque = zeros_angular(n, dim, f_i.dtype)
    if features.rotation and features.tangential:
        # the moment on either end is (R_p − δ/2) n × F_t (:func:`jaxdem.geometry.levers`): sum
        # n × F_t and (δ/2) n × F_t, then scale the first by R_p; the rolling moment M_r is
        # +M_r on i and −M_r on j
        ri = params.radius[jnp.minimum(pairs.i, n - 1)]
        rj = params.radius[jnp.minimum(pairs.j, n - 1)]
        half = 0.5 * jnp.maximum(ri + rj - safe_norm(pairs.branch), 0.0)
        n_x_ft = moment(pairs.normal, ft).reshape(size, -1)
        a = n_x_ft.shape[1]
        sums = sum_onto_particles(slots, jnp.concatenate([f_i, n_x_ft, half[:, None] * n_x_ft], axis=1),
                                  [-1.0] * dim + [1.0] * (2 * a))
        force = sums[:, :dim]
        moments = params.radius[:, None] * sums[:, dim:dim + a] - sums[:, dim + a:]
        if features.rolling:
            # a sum of its own: more columns in the one above change XLA's reduction order, and
            # μ_r = 0 would no longer give bitwise the forces without rolling
            moments = moments + sum_onto_particles(slots, mr, [-1.0] * a)
        torque = moments.reshape(torque.shape)
    else:
        force = sum_onto_particles(slots, f_i, [-1.0] * dim)
    if size < capacity:
        fill = {"i": n, "j": n, "active": False}   # padded slots: particle index n, inactive, zeros
        pairs = ContactSet(**{f.name: _pad(getattr(pairs, f.name), capacity, fill.get(f.name, 0.0))
                              for f in dataclasses.fields(pairs)})
        ft = _pad(ft, capacity, 0.0)
        mr = None if mr is None else _pad(mr, capacity, 0.0)
        new_bridge = None if new_bridge is None else _pad(new_bridge, capacity, 0.0)
    extra = features.rolling or bool(features.capillary)
    return pairs, force, torque, ((ft, mr, new_bridge) if extra else ft)


def _reference_sums(features: Features, space, contact_set: bool, virial: bool, params: Params, state: State,
                    size: int | None = None):
    """:func:`_pair_sums` (of the first ``size`` slots, default all) as ``(contact set or
    None, virial or None, force, torque, new history)``."""
    size = state.neighbors.idx.shape[1] if size is None else size
    pairs, force, torque, ft = _pair_sums(features, space, params, state, size)
    w = None
    if virial:   # the contacts, and with liquid bridges every slot a bridge holds (stretched ones pull)
        w = contact_virial(pairs, (pairs.active | (ft[2][:, 0] > 0)) if features.capillary else None)
    return (pairs if contact_set else None), w, force, torque, ft


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1, 2, 3))
def _fused_sums(features: Features, space, contact_set: bool, virial: bool, params: Params, state: State):
    """:func:`_reference_sums` over the whole list, computed by the compiled CPU loops of
    :mod:`jaxdem.engine.fused`; its derivatives are those of :func:`_reference_sums`
    (forward mode, hence also reverse)."""
    return fused.fused_pair_sums(features, params, state, contact_set, virial)


@_fused_sums.defjvp
def _fused_sums_jvp(features, space, contact_set, virial, primals, tangents):
    reference = functools.partial(_reference_sums, features, space, contact_set, virial)
    _, tangent_out = jax.jvp(reference, primals, tangents)
    return _fused_sums(features, space, contact_set, virial, *primals), tangent_out


def evaluate(features: Features, space, params: Params, state: State, contact_set: bool = True,
             virial: bool = False) -> Contacts:
    """All contact forces and moments at the current positions (velocities at t − ½).

    ``contact_set``: also return the per-slot contact set (``Contacts.pairs``), which
    records and fabric measures read; a time step asks only for the sums, and for the
    ``virial`` when the cell is stress-controlled. (The ``jax.numpy`` pass computes the
    set either way and XLA drops what is not used; the fused pass then skips writing it.)

    The pairs of the list fill its first slots and the rest is padding (up to a third
    of the list, from its head-room). A large list (:data:`PREFIX_MIN_SLOTS`) runs the
    contact law on the shortest prefix of :func:`prefix_sizes` whose last slot is
    padding, chosen at run time by ``lax.switch``: the forces are those of the whole list
    (to round-off: XLA fuses another array length differently), the padded slots cost
    nothing, and each prefix size is one more compiled branch.
    """
    n = state.position.shape[0]
    sizes = prefix_sizes(state.neighbors.idx.shape[1])
    if features.fused_pairs:   # its loops skip the padded slots themselves
        pairs, w, force, torque, ft = _fused_sums(features, space, contact_set, virial, params, state)
    elif len(sizes) == 1:
        pairs, w, force, torque, ft = _reference_sums(features, space, contact_set, virial, params, state)
    else:
        first = state.neighbors.idx[0]
        fits = jnp.stack([first[s - 1] >= n for s in sizes[:-1]] + [jnp.asarray(True)])
        pairs, w, force, torque, ft = lax.switch(
            jnp.argmax(fits), [functools.partial(_reference_sums, features, space, contact_set, virial, size=s)
                               for s in sizes], params, state)
    pair_rolling, pair_bridge = state.pair_rolling, state.pair_bridge
    if features.rolling or features.capillary:
        ft, mr, new_bridge = ft
        pair_rolling = mr if features.rolling else pair_rolling
        pair_bridge = new_bridge if features.capillary else pair_bridge
    wall_history, wall_rolling = state.wall_history, state.wall_rolling
    wall_fn = jnp.zeros((n, features.n_walls), force.dtype)
    if features.n_walls:
        fw, tw, wall_history, wall_rolling, wall_fn = wall_contacts(features, space, params, state)
        force = force + fw
        if features.rotation:
            torque = torque + tw
    seg_history, seg_fn, seg_bridge, seg_rolling = state.segment_history, None, state.segment_bridge, \
        state.segment_rolling
    if features.n_segments:
        fs, ts, seg_history, new_seg_bridge, new_seg_rolling, seg_fn = segment_contacts(features, space, params, state)
        force = force + fs
        if features.rotation:
            torque = torque + ts.reshape(torque.shape)
        seg_bridge = new_seg_bridge if features.capillary else seg_bridge
        seg_rolling = new_seg_rolling if features.rolling else seg_rolling
    return Contacts(pairs, w, force, torque, ft, wall_history, wall_fn, pair_rolling, wall_rolling,
                    seg_history, seg_fn, pair_bridge, seg_bridge, seg_rolling)
