r"""A neighbor build whose memory is O(N): particles sorted into cells, candidates in chunks.

jax-md's cell-list build forms every particle's candidates from its 3^d cells at once:
``N × 3^d × cell capacity`` ids and as many displacement vectors, 22 GB at N = 10⁶ in 3D
(see ``docs/performance.md``). This build bins the particles the way LAMMPS and LIGGGHTS
do, and visits the candidates in bounded chunks:

1. Each particle gets a cell, ``floor(u · G) mod G`` per axis (u fractional in a periodic
   cell, u = x / extent in free space; the wrap makes every position valid, also of a grain
   far outside the domain). One stable sort of the cell ids gives each cell's particles as
   a ``(cells, K)`` table (K, the cell capacity, is static).
2. The particles are visited in cell order, a chunk of ``chunk`` particles at a time
   (``lax.fori_loop``): each looks at its own cell and half of the neighbouring ones
   (13 of 26 in 3D, 4 of 8 in 2D: every pair of cells is seen once) and keeps the
   partners closer than R_i + R_j + skin, written as (min, max) into the next free slots
   of the ``(2, capacity)`` pair list. Peak memory is the list, the table and one chunk.

The list it gives has the layout of :class:`jaxdem.space.neighbors.PairList` (pairs i < j
in the first slots, padding ``n`` after them), ordered by cell: partners that are close in
space are close in the list, whatever the order the particles were given in.

Cells must be at least as wide as the list radius r_list across (the perpendicular width,
for a sheared cell). An axis too short for three such cells is one cell (all its particles
are candidates along it). The cells are fixed in fractional coordinates at allocation, for
the most compressed box expected; when the box becomes too narrow for them, the update sets
jax-md's ``CELL_SIZE_TOO_SMALL`` bit, and a cell holding more than K particles sets
``CELL_LIST_OVERFLOW``: the runner then reallocates, as for jax-md's list.
"""
from __future__ import annotations

import itertools
import math

import numpy as np

import jax
import jax.numpy as jnp
from jax import lax
from jaxdem.jaxmd import dataclasses, partition

#: candidates per chunk (particles × stencil cells × cell capacity): about 40 MB of work arrays in 3D
CHUNK_CANDIDATES = 1 << 18


def half_stencil(cells: tuple[int, ...]) -> np.ndarray:
    """Cell offsets ``(S, d)``: the cell itself first, then one of each pair ±h of neighbour
    offsets (the first nonzero component positive). An axis of one cell contributes 0 only."""
    axes = [(-1, 0, 1) if g >= 3 else (0,) for g in cells]
    offs = [o for o in itertools.product(*axes) if any(o)]
    half = [o for o in offs if next(v for v in o if v) > 0]
    return np.array([(0,) * len(cells)] + half, np.int32).reshape(-1, len(cells))


def cells_for(widths, r_list: float, n: int) -> tuple[int, ...]:
    """Cells per axis: as many as fit ``widths`` (perpendicular widths of the box, or free-space
    extents) at ``r_list`` each, an axis with fewer than 3 being one cell, and no more cells in
    all than ``max(4 n, 27)`` (a sparse free-space domain gets coarser cells)."""
    g = [int(max(1, math.floor(float(w) / r_list))) for w in widths]
    total_cap = max(4 * n, 27)
    while np.prod(g) > total_cap:
        g = [max(1, x // 2) if x >= 6 else x for x in g]
        if all(x < 6 for x in g):
            break
    return tuple(x if x >= 3 else 1 for x in g)


def perpendicular_widths(box) -> jnp.ndarray:
    """Widths of a periodic cell ``box`` (columns: the lattice vectors) across each pair of faces."""
    inv = jnp.linalg.inv(box)
    return 1.0 / jnp.sqrt(jnp.sum(inv * inv, axis=1))


@dataclasses.dataclass
class BinnedGrid:
    """The static cell structure of a binned list, in the fields the runner, the ensembles and
    the checkpoints read from a jax-md ``NeighborList``: ``error`` (jax-md's bits),
    ``max_occupancy`` (the cell capacity K), ``cell_size`` (per axis: fractional in a periodic
    cell, metres in free space), ``cell_list_capacity`` (None: there is no separate cell list)."""

    error: partition.PartitionError
    cells: tuple = dataclasses.static_field()
    max_occupancy: int = dataclasses.static_field()
    cell_size: object = dataclasses.static_field()
    cell_list_capacity: object = dataclasses.static_field()
    format: object = dataclasses.static_field()


def _strides(cells: tuple[int, ...]) -> np.ndarray:
    """Row-major strides of the cell grid (flat id = Σ c_k · stride_k)."""
    return np.cumprod((1,) + tuple(cells[:0:-1]))[::-1].astype(np.int32)


def _cell_ids(position, cells: tuple[int, ...], scale):
    """Cell coordinates and flat cell id of every particle (``scale``: cells per unit of
    ``position`` along each axis; coordinates wrap, so every position has a cell)."""
    u = jnp.clip(jnp.floor(position * scale), -2.0**30, 2.0**30).astype(jnp.int32)
    c = u % jnp.asarray(cells, jnp.int32)
    return c, jnp.sum(c * jnp.asarray(_strides(cells)), axis=1)


def bin_particles(position, cells: tuple[int, ...], scale, capacity_k: int):
    """Particles sorted into cells: ``(cell coords (n, d), sort order, (cells, K) table of ids
    (padding n), largest cell count)``."""
    n = position.shape[0]
    ncell = int(np.prod(cells))
    c, cid = _cell_ids(position, cells, scale)
    order = jnp.argsort(cid, stable=True).astype(jnp.int32)
    start = jnp.searchsorted(cid[order], jnp.arange(ncell + 1, dtype=jnp.int32), side="left").astype(jnp.int32)
    count = start[1:] - start[:-1]
    k = jnp.arange(capacity_k, dtype=jnp.int32)
    at = start[:-1, None] + k[None, :]
    table = jnp.where(k[None, :] < count[:, None], order[jnp.minimum(at, max(n - 1, 0))], n)
    return c, order, table, jnp.max(count, initial=0)


def binned_pairs(displacement, position, box, radius, skin: float, cells: tuple[int, ...], scale,
                 capacity_k: int, capacity: int, row_capacity: int = 0, count_only: bool = False):
    """The pairs closer than R_i + R_j + skin, packed in ``(2, capacity)`` slots (padding n, the
    last slot always padding), their count, the largest cell count (above ``capacity_k``: some
    were missed), whether a chunk found more pairs than its ``chunk × row_capacity`` buffer
    (``row_capacity``: at least the most pairs found from one particle, e.g. the slot map's
    width; 0: the chunk's candidates, never too few) and the most pairs found from one particle
    (``count_only`` gives it for the allocation's ``row_capacity``).

    Each chunk's kept candidates are compacted by a binary search of their running count
    (a gather per kept pair) and written as one block: on the CPU a scatter of every candidate
    costs five times the whole search.

    ``displacement(a, b, box)`` is the scene's (minimum image in a periodic cell)."""
    n, d = position.shape
    c, order, table, max_count = bin_particles(position, cells, scale, capacity_k)
    stencil = half_stencil(cells)
    s = stencil.shape[0]
    g = jnp.asarray(cells, jnp.int32)
    strides = _strides(cells)
    width = s * capacity_k
    chunk = int(max(1, min(max(n, 1), CHUNK_CANDIDATES // width)))
    pieces = -(-n // chunk)
    block = chunk * width if row_capacity <= 0 else min(chunk * width, chunk * int(row_capacity))
    self_cell = jnp.arange(width) < capacity_k          # candidates from the particle's own cell
    disp = jax.vmap(displacement, (0, 0, None))

    def body(k, carry):
        idx, total, spill, row_max = carry
        p = k * chunk + jnp.arange(chunk, dtype=jnp.int32)
        live = p < n
        i = order[jnp.minimum(p, n - 1)]
        nc = (c[i][:, None, :] + jnp.asarray(stencil)[None]) % g
        cell = jnp.sum(nc * jnp.asarray(strides), axis=-1)
        cand = table[cell].reshape(chunk, width)
        real = cand < n
        cc = jnp.where(real, cand, 0)
        dr = disp(position[cc].reshape(-1, d), jnp.repeat(position[i], width, axis=0), box)
        reach = (radius[i][:, None] + radius[cc] + skin).reshape(-1)
        near = (jnp.sum(dr * dr, axis=-1) < reach * reach).reshape(chunk, width)
        keep = live[:, None] & real & near & jnp.where(self_cell[None, :], cand > i[:, None], cand != i[:, None])
        row_max = jnp.maximum(row_max, jnp.max(jnp.sum(keep, axis=1, dtype=jnp.int32)))
        keep = keep.reshape(-1)
        if count_only:
            return idx, total + jnp.sum(keep, dtype=jnp.int32), spill, row_max
        running = jnp.cumsum(keep, dtype=jnp.int32)
        kept = running[-1]
        t = jnp.arange(block, dtype=jnp.int32)
        src = jnp.minimum(jnp.searchsorted(running, t + 1, side="left"), chunk * width - 1)
        a, b = i[src // width], cand.reshape(-1)[src]
        pair = jnp.where(t < kept, jnp.stack([jnp.minimum(a, b), jnp.maximum(a, b)]), n)
        idx = lax.dynamic_update_slice(idx, pair.astype(jnp.int32), (jnp.int32(0), jnp.minimum(total, jnp.int32(capacity))))
        return idx, total + kept, spill | (kept > block), row_max

    width_buf = 1 if count_only else capacity + block
    idx0 = jnp.full((2, width_buf), n, jnp.int32)
    zero = jnp.zeros((), jnp.int32)
    idx, total, spill, row_max = lax.fori_loop(0, pieces, body, (idx0, zero, jnp.asarray(False), zero))
    if not count_only:   # the slots from the pair count on (and always the last) are padding
        slot = jnp.arange(capacity, dtype=jnp.int32)
        idx = jnp.where(slot < jnp.minimum(total, capacity - 1), idx[:, :capacity], n)
    return idx, total, max_count, spill, row_max


_binned_jit = jax.jit(binned_pairs, static_argnames=("displacement", "skin", "cells", "capacity_k", "capacity",
                                                     "row_capacity", "count_only"))
_bin_jit = jax.jit(bin_particles, static_argnums=(1, 3))
