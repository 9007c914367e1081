r"""Sphere–plane contact geometry (an infinite plane; a line in 2D).

A plane is a point p and a unit normal n̂ pointing into the particles' side. A sphere of
centre x and radius R is at the signed distance h = (x − p)·n̂ from it; the overlap is
δ = R − h (a contact when δ > 0), the contact normal (from the sphere to the wall) is
−n̂, the contact point x − h n̂, and the sphere is wholly behind the plane when
h < −R. Written with array methods only, so numpy and ``jax.numpy`` inputs both work
(the host-side guards call it with numpy arrays).
"""
from __future__ import annotations

from typing import NamedTuple


class SpherePlane(NamedTuple):
    """Geometry of every (sphere, plane) combination, arrays of shape ``(n, W)``."""

    height: object   # (n, W) signed distance h of the centre from the plane (m)
    overlap: object  # (n, W) R − h (m); > 0 in contact
    depth: object    # (n, W) −(h + R): > 0 when the whole sphere is behind the plane


def sphere_plane(position, radius, point, normal) -> SpherePlane:
    """Geometry of spheres ``position`` ``(n, dim)`` (real coordinates), ``radius`` ``(n,)``
    against planes ``point``, ``normal`` ``(W, dim)`` (unit normals)."""
    h = ((position[:, None, :] - point[None]) * normal[None]).sum(-1)
    r = radius[:, None]
    return SpherePlane(h, r - h, -(h + r))
