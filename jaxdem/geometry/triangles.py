r"""Sphere–triangle contact geometry (finite walls in 3D: a triangle, or a planar polygon cut into them).

A triangle has its three corners a, b, c (its vertices 0, 1, 2) and acts on both of its faces. A
sphere of centre x and radius R touches it at the closest point q of the triangle; the contact
normal (from the sphere to the wall) is (q − x)/|q − x| and the overlap δ = R − |q − x|. Where q
lies tells the contact's *feature*: the face (q inside the triangle), one of its edges (edge k runs
from vertex k to vertex k + 1 mod 3) or one of its vertices:

- the foot of x on the triangle's plane is taken when its three barycentric coordinates all exceed
  a tolerance ε (10³ machine epsilons of the scene's precision): a *face* contact;
- otherwise q is the closest of the three edges' closest points, and a point within ε of an edge's
  end (in the edge's own parameter) is that vertex exactly.

Edges and vertices shared by neighbouring triangles of a mesh are computed bitwise alike in each of
them: a vertex is the stored corner itself (the scene merges corners that coincide, so neighbours
store the same numbers), and an edge's closest point is computed from its end with the lower vertex
id, whichever triangle asks.

Duplicates. A sphere near an edge or a vertex of a mesh finds it as the closest point of every
triangle around it, or the face of one and an edge of another: one contact, not several. Each
triangle lists, per feature, the other triangles sharing that feature's vertices (for an edge, the
fans of both its ends; ``neighbors`` below). An edge or vertex contact is dropped when one of those
triangles is switched on, touches the sphere, does not fold up in front of the contact point (the
point is not on the sphere's side of its plane, as in a flat or convex part of a mesh) and either
touches the sphere with its face, or is closer to the centre, or is as close with a lower index. A
face contact is never dropped, and neither is a contact on a concave fold, so a sphere in a concave
corner (inside a box) keeps one contact per face it presses, even where each face's closest point
is on the diagonal between its two triangles. Among triangles around one feature the closest one
keeps the contact, so at least one survives. This is the 2D rule of
:mod:`jaxdem.geometry.segments` carried to meshes (there a vertex has one partner). It assumes
what every mesh wall in DEM assumes: triangles wider than the contact's radius √(2Rδ), so that a
sphere's contact region never reaches past a triangle next to the one it presses.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from jaxdem.physics.vector import safe_norm

#: feature codes: 0–2 a vertex, 3–5 edge k (from vertex k to k + 1 mod 3), 6 the face
FACE = 6
N_FEATURES = 7


class SphereTriangle(NamedTuple):
    """Geometry of (sphere, triangle) combinations, arrays of the combinations' leading shape."""

    normal: object    # (..., 3) unit vector from the centre to the closest point (0 at distance 0)
    distance: object  # (...,) |q − x| (m)
    overlap: object   # (...,) R − distance; > 0 in contact
    feature: object   # (...,) int32 feature code of the closest point (FACE, 3 + edge, vertex)


def _dot(u, v):
    return jnp.sum(u * v, axis=-1)


def _edge_point(x, p, q, pid, qid, eps):
    """Closest point of x on the edge [p, q], computed from the end with the lower id, and where it is:
    0 at p, 1 at q, 2 inside."""
    flip = (qid < pid)[..., None]
    s, e = jnp.where(flip, q, p), jnp.where(flip, p, q)
    d = e - s
    t = _dot(x - s, d) / jnp.maximum(_dot(d, d), jnp.finfo(d.dtype).tiny)
    inside = s + t[..., None] * d
    at_s, at_e = t <= eps, t >= 1.0 - eps
    point = jnp.where(at_s[..., None], s, jnp.where(at_e[..., None], e, inside))
    at_p = jnp.where(flip[..., 0], at_e, at_s)
    at_q = jnp.where(flip[..., 0], at_s, at_e)
    return point, jnp.where(at_p, 0, jnp.where(at_q, 1, 2))


def closest(position, vertices, vertex_id):
    """``(q − x, feature)`` for centres ``position`` ``(..., 3)`` and triangles ``vertices``
    ``(..., 3, 3)`` (corners as rows) with their corners' ids ``vertex_id`` ``(..., 3)``."""
    eps = 1e3 * jnp.finfo(vertices.dtype).eps
    a, b, c = vertices[..., 0, :], vertices[..., 1, :], vertices[..., 2, :]
    n = jnp.cross(b - a, c - a)
    nn = jnp.maximum(_dot(n, n), jnp.finfo(n.dtype).tiny)
    lam_a = _dot(jnp.cross(c - b, position - b), n) / nn
    lam_b = _dot(jnp.cross(a - c, position - c), n) / nn
    lam_c = 1.0 - lam_a - lam_b
    face = (lam_a > eps) & (lam_b > eps) & (lam_c > eps)
    foot = position - (_dot(position - a, n) / nn)[..., None] * n
    best, best_d2, best_f = foot, jnp.full(lam_a.shape, jnp.inf, position.dtype), jnp.full(lam_a.shape, FACE)
    for k in range(3):
        k1 = (k + 1) % 3
        pt, where = _edge_point(position, vertices[..., k, :], vertices[..., k1, :], vertex_id[..., k],
                                vertex_id[..., k1], eps)
        d2 = _dot(pt - position, pt - position)
        feat = jnp.where(where == 0, k, jnp.where(where == 1, k1, 3 + k))
        better = d2 < best_d2
        best = jnp.where(better[..., None], pt, best)
        best_d2 = jnp.where(better, d2, best_d2)
        best_f = jnp.where(better, feat, best_f)
    q = jnp.where(face[..., None], foot, best)
    return q - position, jnp.where(face, FACE, best_f).astype(jnp.int32)


def geometry(position, radius, vertices, vertex_id) -> SphereTriangle:
    d, feature = closest(position, vertices, vertex_id)
    dist = safe_norm(d)
    normal = d / jnp.where(dist > 0, dist, 1.0)[..., None]
    return SphereTriangle(normal, dist, radius - dist, feature)


def _duplicates(x, r, g: SphereTriangle, wc, vertices, vertex_id, on, neighbors):
    """For contacts of centres ``x`` (m, 3), radii ``r`` with triangles ``wc`` at geometry ``g``:
    whether a triangle around the contact's feature takes it (the rule of the module docstring)."""
    n_tri = vertices.shape[0]
    nb = neighbors[wc, g.feature]                                   # (m, M)
    has = nb < n_tri
    pc = jnp.where(has, nb, 0)
    vp = vertices[pc]                                               # (m, M, 3, 3)
    gp = geometry(x[:, None, :], r[:, None], vp, vertex_id[pc])
    # a concave fold: our contact point lies in front of the neighbour's plane, on the sphere's side
    q = x + g.normal * g.distance[:, None]
    n_p = jnp.cross(vp[..., 1, :] - vp[..., 0, :], vp[..., 2, :] - vp[..., 0, :])
    n_p = n_p / jnp.maximum(safe_norm(n_p), jnp.finfo(n_p.dtype).tiny)[..., None]
    side = jnp.sign(_dot(x[:, None, :] - vp[..., 0, :], n_p))
    scale = jnp.max(jnp.abs(q), axis=-1)[:, None] + jnp.max(jnp.abs(vp), axis=(-1, -2))
    fold = side * _dot(q[:, None, :] - vp[..., 0, :], n_p) > 1e3 * jnp.finfo(q.dtype).eps * scale
    beats = has & (on[pc] > 0) & (gp.overlap > 0) & ~fold & (
        (gp.feature == FACE) | (gp.distance < g.distance[:, None])
        | ((gp.distance == g.distance[:, None]) & (pc < wc[:, None])))
    return jnp.any(beats, axis=1)


def compacted(need, fn, *args):
    """``fn(*args)`` (a boolean or array per row) where ``need`` holds and zeros elsewhere, computed
    on the few rows that need it: ``need``'s rows are gathered into a short block (an eighth of the
    rows, at least 16) when they fit, else every row is computed (``lax.cond``: one branch runs)."""
    import jax
    m = need.shape[0]
    k = min(m, max(16, m // 8))

    def full(_):
        out = fn(*args)
        return jnp.where(need.reshape((-1,) + (1,) * (out.ndim - 1)), out, jnp.zeros_like(out))

    if k >= m:
        return full(None)

    def few(_):
        (sel,) = jnp.nonzero(need, size=k, fill_value=m)
        at = jnp.minimum(sel, m - 1)
        out = fn(*jax.tree.map(lambda a: a[at], args))
        out = jnp.where((sel < m).reshape((-1,) + (1,) * (out.ndim - 1)), out, jnp.zeros_like(out))
        return jnp.zeros((m,) + out.shape[1:], out.dtype).at[sel].set(out, mode="drop")

    return jax.lax.cond(jnp.sum(need) <= k, few, full, None)


def sphere_triangles(position, radius, vertices, vertex_id, on, neighbors, i, w) -> tuple:
    """Geometry of the sphere–triangle candidates ``(i[k], w[k])`` and whether each is a contact.

    Args:
        position: ``(n, 3)`` centres; radius ``(n,)``.
        vertices: ``(W, 3, 3)`` corners; vertex_id ``(W, 3)`` int, the mesh's id of each corner.
        on: ``(W,)`` 1.0 for a triangle switched on.
        neighbors: ``(W, 7, M)`` int, per feature the other triangles sharing its vertices (W: none).
        i, w: ``(m,)`` candidate sphere and triangle indices (padding: ``w == W``).

    Returns:
        ``(SphereTriangle, active)``: ``active`` (m,) bool, a contact that counts (valid candidate,
        triangle on, overlap > 0, not a duplicate at a shared edge or vertex). The duplicate rule
        runs only on the edge and corner contacts (:func:`compacted`).
    """
    n_tri = vertices.shape[0]
    valid = w < n_tri
    wc = jnp.where(valid, w, 0)
    x, r = position[i], radius[i]
    g = geometry(x, r, vertices[wc], vertex_id[wc])
    touching = valid & (on[wc] > 0) & (g.overlap > 0)
    duplicate = compacted(touching & (g.feature != FACE),
                          lambda x, r, g, wc: _duplicates(x, r, g, wc, vertices, vertex_id, on, neighbors), x, r, g, wc)
    return g, touching & ~duplicate


def triangle_distances(position, vertices, vertex_id):
    """``(n, W)`` distance of every centre to every triangle."""
    d, _ = closest(position[:, None, :], vertices[None], vertex_id[None])
    return safe_norm(d)


def mesh_topology(corners, tol: float):
    """Host side (numpy): ``(vertices, vertex_id, neighbors)`` of triangles ``corners`` ``(W, 3, 3)``.

    Corners closer than ``tol`` are one vertex of the mesh: each triangle stores that vertex's
    coordinates (the first corner seen), so that neighbours compute shared features bitwise alike.
    ``neighbors[w, f]`` lists the other triangles sharing feature f's vertices (padded with W; none
    for the face). A triangle of zero area is an error."""
    import numpy as np

    corners = np.asarray(corners, float).reshape(-1, 3, 3)
    w = len(corners)
    area2 = np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    scale = np.linalg.norm(corners - corners.mean(axis=1, keepdims=True), axis=2).max(axis=1)
    bad = np.flatnonzero(area2 <= 1e-12 * np.maximum(scale, 1e-300) ** 2)
    if bad.size:
        raise ValueError(f"triangle walls {bad.tolist()} have zero area (collinear or repeated corners)")
    points, ids = [], np.zeros((w, 3), np.int32)
    for t in range(w):
        for k in range(3):
            p = corners[t, k]
            hit = next((j for j, q in enumerate(points) if np.linalg.norm(q - p) <= tol), None)
            if hit is None:
                points.append(p)
                hit = len(points) - 1
            ids[t, k] = hit
    if any(len(set(row)) < 3 for row in ids.tolist()):
        raise ValueError("a triangle wall has two corners closer than the merging tolerance")
    vertices = np.asarray(points)[ids]
    fan = {}
    for t in range(w):
        for v in ids[t]:
            fan.setdefault(int(v), set()).add(t)
    lists = [[[] for _ in range(N_FEATURES)] for _ in range(w)]
    for t in range(w):
        for k in range(3):
            lists[t][k] = sorted(fan[int(ids[t, k])] - {t})
            ends = fan[int(ids[t, k])] | fan[int(ids[t, (k + 1) % 3])]
            lists[t][3 + k] = sorted(ends - {t})
    m = max(1, max(len(lst) for row in lists for lst in row))
    neighbors = np.full((w, N_FEATURES, m), w, np.int32)
    for t in range(w):
        for f in range(N_FEATURES):
            neighbors[t, f, :len(lists[t][f])] = lists[t][f]
    return vertices, ids, neighbors


def polygon_triangles(vertices):
    """A planar convex polygon (corners in order, ``(k, 3)``, k ≥ 3) cut into k − 2 triangles
    fanning from its first corner (numpy). Raises ``ValueError`` for a polygon that is not planar or
    not convex (its corners must turn the same way), naming what is wrong."""
    import numpy as np

    p = np.asarray(vertices, float)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 3:
        raise ValueError(f"a polygon needs at least 3 corners of 3 coordinates, got shape {p.shape}")
    size = float(np.linalg.norm(p - p.mean(0), axis=1).max())
    turns = np.array([np.cross(p[(k + 1) % len(p)] - p[k], p[(k + 2) % len(p)] - p[(k + 1) % len(p)])
                      for k in range(len(p))])
    normal = turns.sum(0)
    if np.linalg.norm(normal) <= 1e-12 * size * size:
        raise ValueError("the polygon's corners are collinear")
    normal = normal / np.linalg.norm(normal)
    off = np.abs((p - p[0]) @ normal).max()
    if off > 1e-9 * size:
        raise ValueError(f"the polygon is not planar: a corner lies {off:.3g} m off the plane of the others")
    if np.any(turns @ normal < -1e-12 * size * size):
        raise ValueError("the polygon is not convex (or its corners are not in order around it)")
    return np.array([[p[0], p[k], p[k + 1]] for k in range(1, len(p) - 1)])
