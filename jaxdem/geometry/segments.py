r"""Sphere–segment contact geometry (finite walls: a line segment in 2D).

A segment runs from its start a to its end b. A sphere of centre x and radius R touches it at
the closest point c = a + t (b − a), t = clamp((x − a)·(b − a) / |b − a|², 0, 1); the contact
normal (from the sphere to the wall) is (c − x)/|c − x| and the overlap δ = R − |c − x|. A
contact is *interior* when 0 < t < 1 and at an *end point* otherwise; a segment acts on both
of its faces.

Corners. Where two segments share an end point (a polyline), a sphere near the vertex may find
the vertex as the closest point of both, or the vertex of one and an interior point of the
other: one contact, not two. Each segment knows its partner at each end
(``start_partner``, ``end_partner``; the number of segments W for a free end); an end-point
contact at a shared vertex is dropped when the partner segment is switched on and also
touches the sphere, interior or at the vertex with a lower index (:func:`sphere_segments`). An
interior contact is never dropped, so a sphere in a concave corner (inside a box) keeps one
contact per side.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from jaxdem.physics.vector import safe_norm


class SphereSegment(NamedTuple):
    """Geometry of ``m`` (sphere, segment) combinations, arrays of leading length ``m``."""

    normal: object   # (m, dim) unit vector from the centre to the closest point (0 at distance 0)
    distance: object  # (m,) |c − x| (m)
    overlap: object  # (m,) R − distance; > 0 in contact
    t: object        # (m,) unclamped position of the foot along the segment (0 at a, 1 at b)


def closest(position, a, b):
    """``(c − x, t)``: vector from ``position`` to the closest point of the segments [a, b]
    (broadcasting arrays of ``dim`` vectors) and the unclamped parameter t."""
    e = b - a
    t = jnp.sum((position - a) * e, axis=-1) / jnp.maximum(jnp.sum(e * e, axis=-1), 1e-300)
    c = a + jnp.clip(t, 0.0, 1.0)[..., None] * e
    return c - position, t


def _geometry(position, radius, a, b) -> SphereSegment:
    d, t = closest(position, a, b)
    dist = safe_norm(d)
    normal = d / jnp.where(dist > 0, dist, 1.0)[..., None]
    return SphereSegment(normal, dist, radius - dist, t)


def sphere_segments(position, radius, start, end, on, start_partner, end_partner, i, w) -> tuple:
    """Geometry of the sphere–segment candidates ``(i[k], w[k])`` and whether each is a contact.

    Args:
        position: ``(n, dim)`` centres; radius ``(n,)``.
        start, end: ``(W, dim)`` segment ends; on: ``(W,)`` 1.0 for a segment switched on.
        start_partner, end_partner: ``(W,)`` int, the segment sharing each end (W: none).
        i, w: ``(m,)`` candidate sphere and segment indices (padding: ``w == W``).

    Returns:
        ``(SphereSegment, active)``: ``active`` (m,) bool, a contact that counts (valid candidate,
        segment on, overlap > 0, not a duplicate at a shared vertex).
    """
    n_seg = start.shape[0]
    valid = w < n_seg
    wc = jnp.where(valid, w, 0)
    x, r = position[i], radius[i]
    g = _geometry(x, r, start[wc], end[wc])
    at_start, at_end = g.t <= 0.0, g.t >= 1.0
    partner = jnp.where(at_start, start_partner[wc], jnp.where(at_end, end_partner[wc], n_seg))
    has_partner = partner < n_seg
    pc = jnp.where(has_partner, partner, 0)
    p_geom = _geometry(x, r, start[pc], end[pc])
    p_interior = (p_geom.t > 0.0) & (p_geom.t < 1.0)
    duplicate = has_partner & (on[pc] > 0) & (p_geom.overlap > 0) & (p_interior | (pc < wc))
    active = valid & (on[wc] > 0) & (g.overlap > 0) & ~duplicate
    return g, active


def segment_distances(position, start, end):
    """``(n, W)`` distance of every centre to every segment (numpy or ``jax.numpy`` inputs)."""
    d, _ = closest(position[:, None, :], start[None], end[None])
    return (d * d).sum(-1) ** 0.5
