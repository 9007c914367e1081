r"""A neighbor build whose memory is O(N): particles sorted into cells, candidates in chunks.

jax-md's cell-list build forms every particle's candidates from its 3^d cells at once:
``N × 3^d × cell capacity`` ids and as many displacement vectors, 22 GB at N = 10⁶ in 3D
(see ``docs/performance.md``). This build bins the particles the way LAMMPS and LIGGGHTS
do, and visits the candidates in bounded chunks:

1. Each particle gets a cell, ``floor(u · G) mod G`` per axis (u fractional in a periodic
   cell, u = x / extent in free space; the wrap makes every position valid, also of a grain
   far outside the domain). One stable sort of the row-major cell ids lays the particles
   out row by row (a row: the cells along the last axis), each row's section with copies
   of its last cell before it and of its first cell after it (:func:`sort_into_runs`), so
   that the three cells around any cell of a row, periodic neighbours included, are one
   contiguous *run* of the array.
2. The particles are visited in cell order, a chunk of ``chunk`` particles at a time
   (``lax.fori_loop``): each reads its run in its own row (the partners after it) and in
   half of the neighbouring rows (4 of 8 in 3D, 1 of 2 in 2D: every pair of rows once),
   ``run_capacity`` entries each, and keeps the partners closer than R_i + R_j + skin,
   written as (min, max) into the next free slots of the ``(2, capacity)`` pair list.
   Positions and radii are laid out as the runs once per build, so a run's candidates
   are read from contiguous memory. Peak memory is the list, the laid-out particles and
   one chunk. A run of three cells
   holds on average three cells' particles, where a per-cell table pads every cell to the
   fullest one: on the benchmark lattice a particle reads 5 runs of 24 entries instead of
   14 cells of 12.

On the CPU the same search runs as one compiled loop on the host
(:mod:`jaxdem.space.binned_host`), which stops at each run's end instead of reading the
padding, and gives this program's list entry for entry.

The list it gives has the layout of :class:`jaxdem.space.neighbors.PairList` (pairs i < j
in the first slots, padding ``n`` after them), ordered by cell: partners that are close in
space are close in the list, whatever the order the particles were given in.

Cells must be at least as wide as the list radius r_list across (the perpendicular width,
for a sheared cell). An axis too short for three such cells is one cell (all its particles
are candidates along it). The cells are fixed in fractional coordinates at allocation, for
the most compressed box expected; when the box becomes too narrow for them, the update sets
jax-md's ``CELL_SIZE_TOO_SMALL`` bit, and a run holding more than ``run_capacity`` particles
sets ``CELL_LIST_OVERFLOW``: the runner then reallocates, as for jax-md's list.
"""
from __future__ import annotations

import itertools
import math
from typing import NamedTuple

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
    ``max_occupancy`` (the run capacity: the most particles a run of three cells may hold),
    ``cell_size`` (per axis: fractional in a periodic cell, metres in free space),
    ``cell_list_capacity`` (None: there is no separate cell list)."""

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


def sort_by_owner(owner, n: int, packed: bool | None = None):
    """Stable sort of int32 particle ids ``owner`` (values 0..n): ``(sorted ids, positions)``.

    Packed: one sort of integer keys id × m + position (m = len(owner)), 6× faster on
    the CPU than a stable ``argsort``; it needs (n + 1) m < 2⁶³ with 64-bit integers, or
    < 2³¹ when jax runs without x64 (float32 scenes), and falls back to a stable
    two-operand ``lax.sort`` otherwise (``packed`` forces either path, for tests).
    """
    m = owner.shape[0]
    wide = jax.dtypes.canonicalize_dtype(jnp.int64) == np.dtype(np.int64)
    if packed is None:
        packed = (n + 1) * m < (2**62 if wide else 2**31 - 1)
    if packed:
        dt = jnp.int64 if wide else jnp.int32
        key = jnp.sort(owner.astype(dt) * m + jnp.arange(m, dtype=dt))
        return (key // m).astype(jnp.int32), (key % m).astype(jnp.int32)
    s, order = lax.sort((owner.astype(jnp.int32), jnp.arange(m, dtype=jnp.int32)), num_keys=1, is_stable=True)
    return s, order


class Runs(NamedTuple):
    """Particles sorted by cell and laid out row by row (:func:`sort_into_runs`)."""

    ext: jnp.ndarray        # (E + pad,) ids along the rows, ghost copies at both ends of a row; padding n
    own: jnp.ndarray        # (n,) extended index of each particle's own entry, in sort order
    cell: jnp.ndarray       # (n, d) cell coordinates, in sort order
    order: jnp.ndarray      # (n,) the particles in sort order
    sec: jnp.ndarray        # (rows + 1,) where each row's section starts
    base: jnp.ndarray       # (rows,) extended index of a row's cell k = base + start[cell id]
    start: jnp.ndarray      # (cells + 1,) where each cell starts in sort order


def sort_into_runs(position, cells: tuple[int, ...], scale, pad: int = 0) -> Runs:
    """Particles sorted by cell, laid out row by row with ghost copies at both ends of each row.

    A row is a line of cells along the last axis (the contiguous one of the row-major cell
    id). With at least 3 cells along it, row r's section of the extended array is ``[the
    particles of its last cell][the row's particles, in cell order][those of its first cell]``,
    so the three cells around any cell of a row (periodic neighbours included) are one
    contiguous range of it (:func:`run_bounds`); with one cell along it a section is the row.
    ``pad`` padding entries follow, so a gather of ``pad`` entries from any run start is in
    range."""
    n, d = position.shape
    g_last = cells[-1]
    rows = int(np.prod(cells[:-1]))
    ghosts = g_last >= 3
    c, cid = _cell_ids(position, cells, scale)
    scid, order = sort_by_owner(cid, rows * g_last)
    start = jnp.searchsorted(scid, jnp.arange(rows * g_last + 1, dtype=jnp.int32), side="left").astype(jnp.int32)
    row_start = start[::g_last]
    row_len = row_start[1:] - row_start[:-1]
    if ghosts:
        left = start[g_last::g_last] - start[g_last - 1:-1:g_last]   # the row's last cell, copied before it
        right = start[1::g_last] - start[:-1:g_last]                 # its first cell, copied after it
    else:
        left = right = jnp.zeros((rows,), jnp.int32)
    sec = jnp.concatenate([jnp.zeros((1,), jnp.int32), jnp.cumsum(left + row_len + right, dtype=jnp.int32)])
    base = sec[:-1] + left - row_start[:-1]
    size = n + (n if ghosts else 0)
    q = jnp.arange(n, dtype=jnp.int32)
    r = scid // g_last
    cl = scid % g_last
    own = base[r] + q
    ext = jnp.full((size + pad,), n, jnp.int32).at[own].set(order)
    if ghosts:
        after = jnp.where(cl == 0, own + row_len[r], size + pad)
        before = jnp.where(cl == g_last - 1, sec[r] + q - start[scid], size + pad)
        ext = ext.at[after].set(order, mode="drop").at[before].set(order, mode="drop")
    return Runs(ext, own, c[order], order, sec, base, start)


def run_bounds(runs: Runs, row, cl, g_last: int):
    """``(begin, end)`` in ``runs.ext`` of the three cells ``cl - 1 .. cl + 1`` (with periodic
    neighbours) of row ``row``; with one cell along the last axis, the whole row."""
    if g_last < 3:
        return runs.sec[row], runs.sec[row + 1]
    cell0 = row * g_last
    b = runs.base[row]
    begin = jnp.where(cl == 0, runs.sec[row], b + runs.start[jnp.maximum(cell0 + cl - 1, 0)])
    end = jnp.where(cl == g_last - 1, runs.sec[row + 1], b + runs.start[jnp.minimum(cell0 + cl + 2, cell0 + g_last)])
    return begin, end


def longest_run(position, cells: tuple[int, ...], scale):
    """The most particles in any three neighbouring cells along the last axis (any row)."""
    runs = sort_into_runs(position, cells, scale)
    g_last = cells[-1]
    rows = int(np.prod(cells[:-1]))
    row = jnp.repeat(jnp.arange(rows, dtype=jnp.int32), g_last)
    cl = jnp.tile(jnp.arange(g_last, dtype=jnp.int32), rows)
    begin, end = run_bounds(runs, row, cl, g_last)
    return jnp.max(end - begin, initial=0)


def row_stencil(cells: tuple[int, ...]) -> np.ndarray:
    """Row offsets ``(S, d - 1)`` over the axes but the last: the own row first, then one of each
    pair ±h of neighbouring rows (:func:`half_stencil` of those axes)."""
    return half_stencil(cells[:-1])


def binned_pairs(displacement, position, box, radius, skin: float, cells: tuple[int, ...], scale,
                 run_capacity: int, capacity: int, row_capacity: int = 0, count_only: bool = False):
    """The pairs closer than R_i + R_j + skin, packed in ``(2, capacity)`` slots (padding n, the
    last slot always padding), their count, the longest run met (above ``run_capacity``: some
    candidates were missed), whether a chunk found more pairs than its ``chunk × row_capacity``
    buffer (``row_capacity``: at least the most pairs found from one particle, e.g. the slot
    map's width; 0: the chunk's candidates, never too few) and the most pairs found from one
    particle (``count_only`` gives it for the allocation's ``row_capacity``).

    Each particle's candidates are its runs (:func:`sort_into_runs`): three cells along the last
    axis in its own row (the partners after it only) and in half of the neighbouring rows (every
    pair of rows once), each gathered as ``run_capacity`` entries. Each chunk's kept candidates
    are compacted by a binary search of their running count (a gather per kept pair) and
    written as one block: on the CPU a scatter of every candidate costs five times the whole
    search.

    ``displacement(a, b, box)`` is the scene's (minimum image in a periodic cell)."""
    n, d = position.shape
    L = int(run_capacity)
    runs = sort_into_runs(position, cells, scale, pad=L)
    lead = np.asarray(cells[:-1], np.int32)
    stencil = row_stencil(cells)
    s = stencil.shape[0]
    lead_strides = _strides(cells[:-1])
    g_last = cells[-1]
    width = s * L
    chunk = int(max(1, min(max(n, 1), CHUNK_CANDIDATES // width)))
    pieces = -(-n // chunk)
    block = chunk * width if row_capacity <= 0 else min(chunk * width, chunk * int(row_capacity))
    t = jnp.arange(L, dtype=jnp.int32)
    own_row = (jnp.arange(s) == 0)[None, :, None]
    disp = jax.vmap(displacement, (0, 0, None))
    top = runs.ext.shape[0] - 1
    # positions and radii laid out as the runs: a run's candidates are read from contiguous memory
    ext_real = runs.ext < n
    ext_at = jnp.where(ext_real, runs.ext, 0)
    ext_pos, ext_rad = position[ext_at], radius[ext_at]

    def body(k, carry):
        idx, total, spill, row_max, most = carry
        p = k * chunk + jnp.arange(chunk, dtype=jnp.int32)
        live = p < n
        q = jnp.minimum(p, n - 1)
        i = runs.order[q]
        cq = runs.cell[q]
        rows = jnp.sum(((cq[:, None, :-1] + jnp.asarray(stencil)[None]) % jnp.asarray(lead)) * jnp.asarray(lead_strides),
                       axis=-1)                                                 # (chunk, s)
        begin, end = run_bounds(runs, rows, cq[:, -1:], g_last)
        most = jnp.maximum(most, jnp.max(jnp.where(live[:, None], end - begin, 0)))
        at = jnp.minimum(begin[..., None] + t, top)                             # (chunk, s, L)
        inside = (begin[..., None] + t < end[..., None]) & jnp.where(own_row, at > runs.own[q][:, None, None], True)
        cand = jnp.where(inside, runs.ext[at], n).reshape(chunk, width)
        real = cand < n
        at = at.reshape(-1)
        dr = disp(ext_pos[at], jnp.repeat(position[i], width, axis=0), box)
        reach = (radius[i][:, None] + ext_rad[at].reshape(chunk, width) + skin).reshape(-1)
        near = (jnp.sum(dr * dr, axis=-1) < reach * reach).reshape(chunk, width)
        keep = live[:, None] & real & near
        row_max = jnp.maximum(row_max, jnp.max(jnp.sum(keep, axis=1, dtype=jnp.int32)))
        keep = keep.reshape(-1)
        if count_only:
            return idx, total + jnp.sum(keep, dtype=jnp.int32), spill, row_max, most
        running = jnp.cumsum(keep, dtype=jnp.int32)
        kept = running[-1]
        tb = jnp.arange(block, dtype=jnp.int32)
        src = jnp.minimum(jnp.searchsorted(running, tb + 1, side="left"), chunk * width - 1)
        a, b = i[src // width], cand.reshape(-1)[src]
        pair = jnp.where(tb < kept, jnp.stack([jnp.minimum(a, b), jnp.maximum(a, b)]), n)
        idx = lax.dynamic_update_slice(idx, pair.astype(jnp.int32), (jnp.int32(0), jnp.minimum(total, jnp.int32(capacity))))
        return idx, total + kept, spill | (kept > block), row_max, most

    width_buf = 1 if count_only else capacity + block
    idx0 = jnp.full((2, width_buf), n, jnp.int32)
    zero = jnp.zeros((), jnp.int32)
    idx, total, spill, row_max, most = lax.fori_loop(0, pieces, body, (idx0, zero, jnp.asarray(False), zero, zero))
    if not count_only:   # the slots from the pair count on (and always the last) are padding
        slot = jnp.arange(capacity, dtype=jnp.int32)
        idx = jnp.where(slot < jnp.minimum(total, capacity - 1), idx[:, :capacity], n)
    return idx, total, most, spill, row_max


_binned_jit = jax.jit(binned_pairs, static_argnames=("displacement", "skin", "cells", "run_capacity", "capacity",
                                                     "row_capacity", "count_only"))
_longest_run_jit = jax.jit(longest_run, static_argnums=(1,))
