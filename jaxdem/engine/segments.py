r"""Finite walls (segments in 2D, triangles in 3D): their candidate list and their force pass.

Both kinds share everything here; only their geometry differs (:mod:`jaxdem.geometry.segments`,
:mod:`jaxdem.geometry.triangles`: the closest point and the rule that keeps one contact where
neighbouring walls meet), chosen by :func:`wall_contacts` and :func:`wall_distances` from the
scene's parameters. A scene with finite walls keeps a short list of (sphere, segment) candidates, rebuilt with the
neighbor list: every combination whose centre–segment distance is below R_i + skin (plus the
rupture distance of a liquid bridge when capillary forces are compiled in). Between rebuilds no
sphere moves more than half the skin, so every contact is in the list, and the force pass runs
over the list's few slots (the spheres near a wall) instead of every sphere × every wall. The
list is built by one dense distance pass over spheres × segments, at rebuilds only.

Slots are ordered by the key ``i · W + w`` (``jnp.nonzero`` keeps the order), so a contact's
history (tangential force, liquid bridge) is carried over a rebuild by a binary search of its
key among the old slots. Padding slots hold ``i = n`` and ``w = W``. ``count`` is the largest number
of candidates found at a build so far: more than the capacity means some were dropped, which the
runtime guards report (:func:`jaxdem.engine.guards.guard_fields`).
"""
from __future__ import annotations

from dataclasses import replace

import jax.numpy as jnp
from jaxdem.jaxmd import dataclasses

from jaxdem.geometry.segments import segment_distances, sphere_segments
from jaxdem.geometry.triangles import compacted, sphere_triangles, triangle_distances
from jaxdem.physics import capillary
from jaxdem.physics.contact import (elastic_tangent_stiffness, normal_force, normal_stiffness, rolling_moment,
                                    rolling_stiffness, tangential_force)
from jaxdem.physics.vector import moment, omega_cross


@dataclasses.dataclass
class SegmentList:
    """Candidate (sphere, segment) contacts: ``i``, ``w`` ``(C,)`` int32 and the count found."""

    i: jnp.ndarray
    w: jnp.ndarray
    count: jnp.ndarray


def n_walls(params) -> int:
    """Number of finite walls of the scene."""
    return params.segment_on.shape[0]


def wall_distances(params, position):
    """``(n, W)`` distance of every centre to every finite wall."""
    if params.triangle_vertices is not None:
        return triangle_distances(position, params.triangle_vertices, params.triangle_vertex_id)
    return segment_distances(position, params.segment_start, params.segment_end)


def wall_contacts(params, position, i, w):
    """``(geometry, active)`` of the candidates ``(i, w)`` (padding ``w == W``): the segment or
    triangle geometry, and which candidates are contacts that count."""
    if params.triangle_vertices is not None:
        return sphere_triangles(position, params.radius, params.triangle_vertices, params.triangle_vertex_id,
                                params.segment_on, params.triangle_neighbors, i, w)
    return sphere_segments(position, params.radius, params.segment_start, params.segment_end, params.segment_on,
                           params.segment_start_partner, params.segment_end_partner, i, w)


def handover(params, lst: SegmentList, active, *histories):
    """Histories of the candidate slots with a contact that moved onto a neighbouring triangle.

    A sphere rolling or sliding over a mesh passes from one triangle to the next: the contact is
    the same, but its slot is not. A slot whose contact is new this step (active, history zero)
    takes the history of a slot of the same sphere and a triangle sharing a vertex with its own
    (``Params.triangle_neighbors``) whose contact has just ended (inactive, history non-zero): the
    first such slot in the neighbour list. Only the new contacts are searched
    (:func:`jaxdem.geometry.triangles.compacted`). Triangle walls only; segments keep theirs per slot."""
    n_seg = n_walls(params)
    adjacent = params.triangle_neighbors[:, :3, :].reshape(n_seg, -1)        # (W, 3M): sharing a vertex
    valid = lst.w < n_seg
    keys = lst.i * n_seg + lst.w
    held = jnp.any(histories[0] != 0, axis=-1)

    def donor_slot(i, w):
        """For slots (i, w): the slot that hands over its history, and whether there is one."""
        nb = adjacent[jnp.where(w < n_seg, w, 0)]                              # (k, 3M)
        want = i[:, None] * n_seg + nb
        pos = jnp.clip(jnp.searchsorted(keys, want), 0, keys.shape[0] - 1)
        donor = (nb < n_seg) & (keys[pos] == want) & ~active[pos] & held[pos]
        take = jnp.take_along_axis(pos, jnp.argmax(donor, axis=1)[:, None], axis=1)[:, 0]
        return jnp.where(jnp.any(donor, axis=1), take + 1, 0)                 # 0: none; else slot + 1

    take = compacted(valid & active & ~held, donor_slot, lst.i, lst.w)
    fresh, take = take > 0, jnp.maximum(take - 1, 0)
    return tuple(None if h is None else jnp.where(fresh.reshape((-1,) + (1,) * (h.ndim - 1)), h[take], h)
                 for h in histories)


def build(params, position, capacity: int) -> SegmentList:
    """The candidate list at ``position`` (real coordinates), ``capacity`` slots."""
    n = position.shape[0]
    n_seg = n_walls(params)
    dist = wall_distances(params, position)   # (n, W)
    near = dist < (params.radius + params.segment_reach)[:, None]
    flat = near.reshape(-1)
    (k,) = jnp.nonzero(flat, size=capacity, fill_value=n * n_seg)
    valid = k < n * n_seg
    return SegmentList(jnp.where(valid, k // n_seg, n).astype(jnp.int32),
                       jnp.where(valid, k % n_seg, n_seg).astype(jnp.int32), jnp.sum(flat).astype(jnp.int32))


def remap(old: SegmentList, history, new: SegmentList, n_seg: int):
    """History ``(C, k)`` of ``old``'s slots carried to ``new``'s (zeros for new candidates)."""
    if history is None:
        return None
    key_old = old.i * n_seg + old.w
    key_new = new.i * n_seg + new.w
    pos = jnp.clip(jnp.searchsorted(key_old, key_new), 0, key_old.shape[0] - 1)
    found = (key_old[pos] == key_new) & (new.w < n_seg)
    return jnp.where(found[:, None], history[pos], 0.0)


def capacity_for(lengths, d_min: float, multiplier: float, areas=None) -> int:
    """Slots for spheres of diameter ≥ ``d_min`` along finite walls, with head-room ``multiplier``
    (a list that overflows is reported by the guards). Segments of ``lengths``: one row of spheres
    within reach, at most ``length / d_min`` of them and two more at its ends. Triangles of
    ``areas`` and perimeters ``lengths``: one layer of spheres, at most 1.16 ``area / d_min²`` of
    them (hexagonal packing), one row along its perimeter and three at its corners."""
    import math
    if areas is None:
        return int(math.ceil(multiplier * sum(float(length) / d_min + 2.0 for length in lengths))) + 1
    return int(math.ceil(multiplier * sum(1.16 * float(a) / d_min ** 2 + float(p) / d_min + 3.0
                                          for a, p in zip(areas, lengths)))) + 1


def segment_contacts(features, space, params, state):
    """Forces of the segment walls on their candidate spheres.

    Returns ``(force (n, dim), torque, new tangential history (C, dim), new bridges (C, 1) or None,
    new rolling moments (C, a) or None, F_n (C,))``. With capillary forces a wall bridge uses
    R = R_i and the sphere's own share of liquid (:mod:`jaxdem.physics.capillary`); with rolling
    resistance the wall is a partner of R* = R_i at rest, as for the plane walls."""
    n, dim = state.position.shape
    lst = state.segments
    x = space.real_position(state.position, state.box)
    n_seg = n_walls(params)
    valid = lst.w < n_seg
    i = jnp.where(valid, lst.i, 0)
    w = jnp.where(valid, lst.w, 0)
    geom, active = wall_contacts(params, x, i, jnp.where(valid, lst.w, n_seg))
    normal = geom.normal
    r = params.radius[i]
    s = params.species[i]
    wt = params.segment_pairs
    v = state.velocity[i]
    rate = jnp.sum(v * normal, axis=-1)
    k = normal_stiffness(features.law, wt.effective_young[s, w], r, params.linear_stiffness)
    m = params.mass[i]
    fn, _ = normal_force(features.law, geom.overlap, rate, k, m, wt.damping[s, w], features.normal_damping)
    fn = jnp.where(active, fn, 0.0)
    ft, mr = jnp.zeros_like(normal), None
    history, rolling_history = state.segment_history, state.segment_rolling
    if features.tangential and params.triangle_vertices is not None:
        history, rolling_history = handover(params, lst, active, history, rolling_history)
    if features.tangential:
        v_c = v
        if features.rotation:
            om = state.angular_velocity[i]
            spin = om * r if om.ndim == 1 else om * r[:, None]
            v_c = v_c + omega_cross(spin, normal)
        k_tangent = elastic_tangent_stiffness(features.law, geom.overlap, k)
        k_t = wt.stiffness_ratio[s, w] * k_tangent
        ft, _ = tangential_force(history, normal, v_c, params.dt, k_t, wt.friction[s, w], fn, active)
        if features.rolling:
            mu_r = wt.rolling_friction[s, w]
            w_i = state.angular_velocity[i].reshape(state.segment_rolling.shape)
            mr = rolling_moment(rolling_history, normal, w_i, params.dt, rolling_stiffness(mu_r, r, k_tangent),
                                mu_r * r * fn, active)
    net = fn
    bridges = None
    if features.capillary:
        on = valid & (params.segment_on[w] > 0)
        f_cap, exists = capillary.bridge(features.capillary, -geom.overlap, r, params.bridge_share[i],
                                         params.gamma_cos, params.contact_angle,
                                         (state.segment_bridge[:, 0] > 0) & on)
        exists = exists & on
        net = fn - jnp.where(exists, f_cap, 0.0)
        bridges = exists.astype(state.segment_bridge.dtype)[:, None]
    f_i = -net[:, None] * normal + ft
    force = jnp.zeros((n, dim), f_i.dtype).at[i].add(jnp.where(valid[:, None], f_i, 0.0))
    torque = None
    if features.rotation:
        t = moment(r[:, None] * normal, ft)
        if mr is not None:
            t = t + mr.reshape(t.shape)
        torque = jnp.zeros((n,) + t.shape[1:], t.dtype).at[i].add(
            jnp.where(valid.reshape((-1,) + (1,) * (t.ndim - 1)), t, 0.0))
    return force, torque, ft, bridges, mr, net


def refresh(features, space, params, state):
    """``state`` with its candidate list rebuilt at its positions and its history carried over."""
    old = state.segments
    lst = build(params, space.real_position(state.position, state.box), features.segment_capacity)
    lst = replace(lst, count=jnp.maximum(lst.count, old.count))   # sticky: the guards look only at records
    n_seg = n_walls(params)
    return replace(state, segments=lst, segment_history=remap(old, state.segment_history, lst, n_seg),
                   segment_bridge=remap(old, state.segment_bridge, lst, n_seg),
                   segment_rolling=remap(old, state.segment_rolling, lst, n_seg))
