r"""Numbering particles so that neighbours get nearby ids (memory locality).

The contact pass gathers the data of both ends of every pair. When particle ids follow
space, the two ends of a pair sit close in memory and, on a CPU, the pairs a thread takes
touch mostly the particles it sums onto: on the dense random packing of the peer benchmark
(8,000 spheres, 2 threads), the fused contact pass timed alone took 0.83–0.90 ms in the
numbering its compaction left and 0.57–0.62 ms numbered along a Z-order curve (README,
"Spatial numbering").
LAMMPS and LIGGGHTS sort their atoms in memory the same way (``atom_modify sort``); here
the numbering is the particles' ids, so it is chosen once where ids are arbitrary anyway:
a generated sample (:func:`jaxdem.lab.sample.generate_sample`) is numbered this way, and
:func:`spatial_order` is public for samples built elsewhere.

A scene given in the user's numbering (an explicit ``[particles]`` table, or
:func:`jaxdem.engine.make_scene` with ``order="space"``) is renumbered inside the engine:
the scene keeps the permutation (:attr:`jaxdem.engine.scene.Scene.order`) and every
output maps back to the user's ids (``neighbors.order``, :func:`resolve_order`).

The curve is the Morton (Z-order) curve of a grid of cells of side about ``cell_size``:
the bits of the cell's integer coordinates are interleaved, so ids run through one
small block of cells before the next.
"""
from __future__ import annotations

import numpy as np

#: Bits per axis of the Morton key (3 × 21 = 63 bits fit an int64).
_BITS = 21

#: ``neighbors.order = "auto"`` renumbers a user's scene along space from this many particles on:
#: below it the particle data fit the CPU's caches whatever the numbering.
ORDER_FROM = 1000

ORDERS = ("auto", "space", "input")


def resolve_order(order: str, n: int) -> str:
    """``"space"`` or ``"input"`` for a scene of ``n`` particles in the user's numbering
    (``order``: either, or ``"auto"``: ``"space"`` from :data:`ORDER_FROM` particles on)."""
    if order not in ORDERS:
        raise ValueError(f"neighbors.order must be one of {ORDERS}, got {order!r}")
    if order == "auto":
        return "space" if n >= ORDER_FROM else "input"
    return order


def morton_key(cells: np.ndarray) -> np.ndarray:
    """Morton key of integer cell coordinates ``cells`` (n, d), each in [0, 2²¹)."""
    cells = np.asarray(cells, np.int64)
    if cells.size and (cells.min() < 0 or cells.max() >= 1 << _BITS):
        raise ValueError(f"morton_key: cell coordinates must lie in [0, 2^{_BITS}), got "
                         f"[{cells.min()}, {cells.max()}]")
    n, d = cells.shape
    key = np.zeros(n, np.int64)
    for bit in range(_BITS):
        for axis in range(d):
            key |= ((cells[:, axis] >> bit) & 1) << (d * bit + axis)
    return key


def spatial_order(position, cell_size: float, box_rows=None) -> np.ndarray:
    """The permutation that numbers particles along a Z-order curve of cells.

    Args:
        position: ``(n, d)`` real positions (m).
        cell_size: side of the grid's cells (m), e.g. the largest diameter; at least one
            cell per axis.
        box_rows: ``(d, d)`` periodic cell, rows are the cell vectors: cells are laid out
            in fractional coordinates, wrapped into [0, 1). ``None``: the bounding box of
            the positions.

    Returns:
        ``order`` (n,) int64 such that ``position[order]`` is the new numbering. It depends
        only on the positions as a set, not on their input numbering (in one cell, by the
        coordinates).
    """
    x = np.asarray(position, float)
    if x.ndim != 2 or x.shape[1] not in (2, 3):
        raise ValueError(f"spatial_order: position must be (n, 2) or (n, 3), got {x.shape}")
    if not np.isfinite(cell_size) or cell_size <= 0:
        raise ValueError(f"spatial_order: cell_size must be a positive length, got {cell_size}")
    if box_rows is None:
        lo = x.min(axis=0) if len(x) else np.zeros(x.shape[1])
        extent = np.maximum(np.ptp(x, axis=0) if len(x) else 0.0, cell_size)
        frac = (x - lo) / extent
        frac = np.minimum(frac, np.nextafter(1.0, 0.0))
    else:
        box = np.asarray(box_rows, float)
        frac = np.mod(np.linalg.solve(box.T, x.T).T, 1.0)
        extent = np.linalg.norm(box, axis=1)
    counts = np.clip((extent // cell_size).astype(np.int64), 1, 1 << _BITS)
    cells = np.minimum((frac * counts).astype(np.int64), counts - 1)
    # ties (one cell) broken by the coordinates, so the order is the positions' alone
    return np.lexsort((*x.T[::-1], morton_key(cells)))
