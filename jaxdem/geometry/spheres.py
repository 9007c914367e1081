r"""Sphere–sphere contact geometry.

For spheres i and j with centres x_i, x_j and radii R_i, R_j the branch vector is
l = x_j − x_i (minimum image in a periodic cell, given by the space's displacement),
the distance d = |l|, the unit normal n = l / d (from i to j) and the overlap
δ = R_i + R_j − d (a contact when δ > 0). The contact point lies on the normal at
R_i − δ/2 from the centre of i and R_j − δ/2 from that of j (:func:`levers`).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxdem.physics.vector import safe_norm


class SpherePair(NamedTuple):
    """Geometry of ``m`` sphere pairs (arrays of leading length ``m``)."""

    branch: jax.Array    # (m, dim) x_j − x_i, minimum image (m)
    distance: jax.Array  # (m,) |branch| (m); 0 for coincident centres, never NaN in gradients
    normal: jax.Array    # (m, dim) unit vector from i to j (0 where the distance is 0)
    overlap: jax.Array   # (m,) R_i + R_j − distance (m); > 0 in contact


def sphere_pairs(displacement, position, box, radius, i, j) -> SpherePair:
    """Geometry of the pairs ``(i[k], j[k])``.

    Args:
        displacement: ``displacement(a, b, box) -> a − b`` of the space (minimum image
            when periodic; :func:`jaxdem.space.cell.make_space`).
        position: ``(n, dim)`` positions in the space's coordinates.
        box: ``(dim, dim)`` cell (columns are cell vectors), ignored in free space.
        radius: ``(n,)``.
        i, j: ``(m,)`` particle indices (valid ones: mask padding before or after).
    """
    branch = jax.vmap(displacement, (0, 0, None))(position[j], position[i], box)
    dist = safe_norm(branch)
    normal = branch / jnp.where(dist > 0, dist, 1.0)[:, None]
    return SpherePair(branch, dist, normal, radius[i] + radius[j] - dist)


def levers(ri, rj, overlap):
    """Lever arms from the centres to the contact point, R − δ/2 (YADE's choice): they add
    up to the centre distance, so contact moments conserve angular momentum exactly."""
    half = 0.5 * jnp.maximum(overlap, 0.0)
    return ri - half, rj - half
