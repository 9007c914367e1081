"""Random generation of a polydisperse sample in a periodic square or cube.

Paper section 3, step 1 ("random generation in the periodic square"): spheres
are placed by random sequential addition (RSA), largest first, without overlap
under the minimum-image convention, in a cell sized so that the solid fraction
is the requested one. The loose gas is then compacted by the engine.

RSA jams near a solid fraction of about 0.38 for spheres (3D) and 0.55 for
discs (2D); ask for less (typically 0.3 in 3D, 0.4 in 2D) and compact.

Overlap checks use a uniform grid of cells of side ``>= max diameter`` stored
as a dense ``(cells..., max_occupancy)`` table, so that a batch of candidate
positions for one particle is tested against its ``3^d`` neighbouring cells in
a few vectorised numpy operations.
"""

from __future__ import annotations

import math

import numpy as np

from jaxdem.space.order import spatial_order

__all__ = ["generate_sample", "cubic_lattice"]


def _counts_from_fractions(n_particles: int, fractions: np.ndarray) -> np.ndarray:
    """Largest-remainder rounding of ``n * fractions`` so the counts sum to ``n``."""
    exact = n_particles * fractions
    counts = np.floor(exact).astype(np.int64)
    short = n_particles - int(counts.sum())
    if short > 0:
        order = np.argsort(-(exact - counts), kind="stable")
        counts[order[:short]] += 1
    return counts


def _solids_volume(radius: np.ndarray, dim: int) -> float:
    if dim == 2:
        return float(np.sum(np.pi * radius**2))
    return float(np.sum(4.0 / 3.0 * np.pi * radius**3))


def _ball_volume(r: float, dim: int) -> float:
    return math.pi * r**2 if dim == 2 else 4.0 / 3.0 * math.pi * r**3


def generate_sample(
    n_particles: int,
    diameters,
    number_fractions,
    dim: int,
    solid_fraction: float,
    seed: int,
    *,
    max_tries_per_particle: int = 100_000,
):
    """Random non-overlapping polydisperse spheres in a periodic square/cube.

    Counts per size are ``round(n * fraction)`` by the largest-remainder rule,
    so they sum to ``n`` exactly (500/300/200 for the paper's 1000 with
    fractions 0.5/0.3/0.2). The radii are shuffled with
    ``np.random.default_rng(seed)``; the cell side ``L`` solves
    ``V_s / L^dim = solid_fraction`` with ``V_s = sum pi r^2`` (2D, discs through
    the centres) or ``sum 4/3 pi r^3`` (3D). Particles are then placed in
    decreasing size order at uniform random positions, rejecting any candidate
    that overlaps an already placed particle (minimum image). The particles are
    then numbered along a Z-order curve of cells of one largest diameter
    (:func:`jaxdem.space.order.spatial_order`), so that neighbours have nearby ids,
    which the contact pass runs faster on. The same seed gives the same sample.

    Args:
      n_particles: number of particles ``n``.
      diameters: ``(k,)`` particle diameters [m].
      number_fractions: ``(k,)`` number fractions (normalised to sum 1).
      dim: 2 or 3.
      solid_fraction: target solid fraction in ``(0, 1)``.
      seed: seed of ``np.random.default_rng``.
      max_tries_per_particle: candidate positions tried for one particle before
        giving up.

    Returns:
      Tuple ``(box, position, radius)`` of float64 numpy arrays:
      ``box (dim, dim)`` whose rows are the cell vectors (``diag(L)``),
      ``position (n, dim)`` in ``[0, L)``, ``radius (n,)``.

    Raises:
      ValueError: on invalid arguments, on a cell smaller than two diameters,
        or when a particle cannot be placed (lower ``solid_fraction``).
    """
    if dim not in (2, 3):
        raise ValueError(f"generate_sample: dim must be 2 or 3, got {dim}")
    if int(n_particles) != n_particles or n_particles < 1:
        raise ValueError(f"generate_sample: n_particles must be a positive integer, got {n_particles}")
    n_particles = int(n_particles)
    diameters = np.atleast_1d(np.asarray(diameters, dtype=np.float64))
    fractions = np.atleast_1d(np.asarray(number_fractions, dtype=np.float64))
    if diameters.ndim != 1 or diameters.shape != fractions.shape:
        raise ValueError(
            "generate_sample: diameters and number_fractions must be 1-D of equal length, "
            f"got {diameters.shape} and {fractions.shape}"
        )
    if np.any(~np.isfinite(diameters)) or np.any(diameters <= 0):
        raise ValueError(f"generate_sample: diameters must be positive, got {diameters}")
    if np.any(~np.isfinite(fractions)) or np.any(fractions < 0) or fractions.sum() <= 0:
        raise ValueError(f"generate_sample: number_fractions must be >= 0 with a positive sum, got {fractions}")
    if not 0.0 < solid_fraction < 1.0:
        raise ValueError(f"generate_sample: solid_fraction must lie in (0, 1), got {solid_fraction}")

    rng = np.random.default_rng(seed)
    counts = _counts_from_fractions(n_particles, fractions / fractions.sum())
    radius = np.repeat(diameters / 2.0, counts)
    rng.shuffle(radius)

    side = (_solids_volume(radius, dim) / solid_fraction) ** (1.0 / dim)
    d_max = 2.0 * float(radius.max())
    if side < 2.0 * d_max:
        raise ValueError(
            f"generate_sample: periodic cell side {side:.3g} m is smaller than two largest "
            f"diameters ({2 * d_max:.3g} m); use more particles or a lower solid_fraction"
        )

    position = _place(radius, side, dim, rng, max_tries_per_particle, solid_fraction)
    box = np.eye(dim) * side
    order = spatial_order(position, d_max, box)   # ids follow space (jaxdem.space.order)
    return box, position[order], radius[order]


def _place(radius, side, dim, rng, max_tries, solid_fraction):
    n = radius.shape[0]
    d_max = 2.0 * float(radius.max())
    n_cells = max(1, int(math.floor(side / d_max)))
    cell = side / n_cells
    r_min = float(radius.min())
    # Centres of disjoint balls of radius r_min in one cell lie in balls inside a
    # cube of side cell + 2 r_min: a bound on the occupancy of a cell.
    max_occ = int(math.ceil((cell + 2.0 * r_min) ** dim / _ball_volume(r_min, dim))) + 1
    max_occ = min(max_occ, n)
    table = np.full((n_cells,) * dim + (max_occ,), -1, dtype=np.int64)
    fill = np.zeros((n_cells,) * dim, dtype=np.int64)
    position = np.zeros((n, dim))

    offsets = np.stack(
        np.meshgrid(*([np.arange(-1, 2)] * dim), indexing="ij"), axis=-1
    ).reshape(-1, dim)

    order = np.argsort(-radius, kind="stable")
    top = 1  # highest occupancy of any cell so far: only table[..., :top] is scanned
    for n_done, p in enumerate(order):
        r_p = radius[p]
        tried = 0
        batch = 8
        placed = False
        while tried < max_tries:
            k = min(batch, max_tries - tried)
            cand = rng.uniform(0.0, side, size=(k, dim))
            c_idx = np.minimum((cand / cell).astype(np.int64), n_cells - 1)
            neigh = (c_idx[:, None, :] + offsets[None, :, :]) % n_cells  # (k, 3^d, d)
            occ = table[tuple(neigh[..., a] for a in range(dim))][..., :top]
            occ = occ.reshape(k, -1)  # (k, 3^d * top)
            valid = occ >= 0
            others = position[np.where(valid, occ, 0)]  # (k, q, d)
            delta = others - cand[:, None, :]
            delta -= side * np.round(delta / side)
            dist2 = np.sum(delta * delta, axis=-1)
            reach = r_p + radius[np.where(valid, occ, 0)]
            overlap = valid & (dist2 < reach * reach)
            free = ~np.any(overlap, axis=1)
            if np.any(free):
                x = cand[int(np.argmax(free))]
                position[p] = x
                ci = tuple(np.minimum((x / cell).astype(np.int64), n_cells - 1))
                table[ci + (fill[ci],)] = p
                fill[ci] += 1
                top = max(top, int(fill[ci]))
                placed = True
                break
            tried += k
            batch = min(2 * batch, 4096)
        if not placed:
            raise ValueError(
                f"generate_sample: could not place particle of radius {r_p:.3g} m after "
                f"{max_tries} tries ({n_done} of {n} placed); random sequential addition "
                f"jams near 0.38 (3D) / 0.55 (2D): lower solid_fraction (asked {solid_fraction})"
            )
    return position


def cubic_lattice(n_particles: int, diameter: float, dim: int, overlap: float = 1e-3):
    """Simple cubic (square in 2D) lattice in a periodic cell, neighbours overlapping.

    The benchmark scene of the peer comparison: k = round(n^(1/dim)) spheres per
    side, spacing a = d (1 − overlap), so each sphere touches its 2·dim lattice
    neighbours with an overlap of ``overlap`` × d.

    Returns:
        ``(box, position, radius)`` as :func:`generate_sample` (box rows are cell vectors).
    """
    k = max(2, int(round(n_particles ** (1.0 / dim))))
    a = diameter * (1.0 - overlap)
    grid = np.stack(np.meshgrid(*([np.arange(k)] * dim), indexing="ij"), axis=-1).reshape(-1, dim)
    position = (grid + 0.5) * a
    radius = np.full(len(position), 0.5 * diameter)
    return np.eye(dim) * (k * a), position, radius
