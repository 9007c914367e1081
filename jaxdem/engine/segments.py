r"""Finite walls (segments): their candidate list and their force pass.

A scene with segment walls keeps a short list of (sphere, segment) candidates, rebuilt with the
neighbor list: every combination whose centre–segment distance is below R_i + skin (plus the
rupture distance of a liquid bridge when capillary forces are compiled in). Between rebuilds no
sphere moves more than half the skin, so every contact is in the list, and the force pass runs
over the list's few slots (the spheres near a wall) instead of every sphere × every wall. The
list is built by one dense distance pass over spheres × segments, at rebuilds only.

Slots are ordered by the key ``i · W + w`` (``jnp.nonzero`` keeps the order), so a contact's
history (tangential force, liquid bridge) is carried over a rebuild by a binary search of its
key among the old slots. Padding slots hold ``i = n`` and ``w = W``. ``count`` is the number of
candidates found at the last build: more than the capacity means some were dropped, which the
runtime guards report (:func:`jaxdem.engine.guards.guard_fields`).
"""
from __future__ import annotations

from dataclasses import replace

import jax.numpy as jnp
from jaxdem.jaxmd import dataclasses

from jaxdem.geometry.segments import segment_distances, sphere_segments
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


def build(params, position, capacity: int) -> SegmentList:
    """The candidate list at ``position`` (real coordinates), ``capacity`` slots."""
    n = position.shape[0]
    n_seg = params.segment_start.shape[0]
    dist = segment_distances(position, params.segment_start, params.segment_end)   # (n, W)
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


def capacity_for(lengths, d_min: float, multiplier: float) -> int:
    """Slots for spheres of diameter ≥ ``d_min`` along segments of ``lengths``: one row of spheres
    within reach of a segment, at most ``length / d_min`` of them and two more at its ends, with
    head-room ``multiplier`` (a list that overflows is reported by the guards)."""
    import math
    return int(math.ceil(multiplier * sum(float(length) / d_min + 2.0 for length in lengths))) + 1


def segment_contacts(features, space, params, state):
    """Forces of the segment walls on their candidate spheres.

    Returns ``(force (n, dim), torque, new tangential history (C, dim), new bridges (C, 1) or None,
    new rolling moments (C, a) or None, F_n (C,))``. With capillary forces a wall bridge uses
    R = R_i and the sphere's own share of liquid (:mod:`jaxdem.physics.capillary`); with rolling
    resistance the wall is a partner of R* = R_i at rest, as for the plane walls."""
    n, dim = state.position.shape
    lst = state.segments
    x = space.real_position(state.position, state.box)
    n_seg = params.segment_start.shape[0]
    valid = lst.w < n_seg
    i = jnp.where(valid, lst.i, 0)
    w = jnp.where(valid, lst.w, 0)
    geom, active = sphere_segments(x, params.radius, params.segment_start, params.segment_end, params.segment_on,
                                   params.segment_start_partner, params.segment_end_partner, i,
                                   jnp.where(valid, lst.w, n_seg))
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
    if features.tangential:
        v_c = v
        if features.rotation:
            om = state.angular_velocity[i]
            spin = om * r if om.ndim == 1 else om * r[:, None]
            v_c = v_c + omega_cross(spin, normal)
        k_tangent = elastic_tangent_stiffness(features.law, geom.overlap, k)
        k_t = wt.stiffness_ratio[s, w] * k_tangent
        ft, _ = tangential_force(state.segment_history, normal, v_c, params.dt, k_t, wt.friction[s, w], fn, active)
        if features.rolling:
            mu_r = wt.rolling_friction[s, w]
            w_i = state.angular_velocity[i].reshape(state.segment_rolling.shape)
            mr = rolling_moment(state.segment_rolling, normal, w_i, params.dt, rolling_stiffness(mu_r, r, k_tangent),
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
    n_seg = params.segment_start.shape[0]
    return replace(state, segments=lst, segment_history=remap(old, state.segment_history, lst, n_seg),
                   segment_bridge=remap(old, state.segment_bridge, lst, n_seg),
                   segment_rolling=remap(old, state.segment_rolling, lst, n_seg))
