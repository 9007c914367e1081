r"""Neighbor lists (``jax_md.partition``) that never lose a contact silently.

jax-md's own rebuild test measures motion in fractional coordinates and so never
fires under pure cell deformation (see ``shared/JAXMD-NOTES.md``). We build the list
with ``dr_threshold = 0`` (jax-md then rebuilds on every ``update`` call) and call
``update`` only when our own criterion says so. The list holds every pair closer
than r_list = r_c + skin, r_c = 2 R_max. Since the last build, a pair vector
changes by at most ‖F − I‖ r_list + 2 max|Δx| (F = B B_ref⁻¹, Δx the particle
displacement relative to the cell), so a pair missing from the list stays farther
than r_c while

    2 max|Δx| + ‖F − I‖_F (r_c + skin) < skin.

We rebuild as soon as this fails. The overflow, cell-list overflow and
cell-size-too-small error bits are checked by the runner after every chunk; any set
bit discards the chunk, reallocates (larger capacity, cells sized for a more
compressed box) and reruns it. jax-md's MALFORMED_BOX bit reads inverted and is
ignored (boxes are validated when configs load).

The step works on a :class:`PairList`: jax-md's list (one cutoff for every pair,
2 R_max + skin) pruned at each rebuild to the pairs closer than R_i + R_j + skin. With
the paper's 0.4–0.6 mm polydispersity this drops a third of the 3D pairs, and every
step's cost is proportional to the number of slots. The rebuild bound above holds for
every pair cutoff R_i + R_j + skin ≤ r_c + skin, so pruning loses nothing.

Tangential history lives per pair slot (OrderedSparse: each pair once, i < j)
and is remapped by partner id on every rebuild (:func:`remap_pair_history`).
"""
from __future__ import annotations

import contextlib
import dataclasses as std_dataclasses
import functools
import math
import warnings
from dataclasses import dataclass

import numpy as np

import jax
import jax.numpy as jnp
from jax import lax
from jaxdem.jaxmd import dataclasses, partition

from jaxdem.physics.vector import safe_norm
from jaxdem.space import binned, binned_host
from jaxdem.space.binned import sort_by_owner
from jaxdem.space.cell import small_inverse

#: Our own error bit, beside jax-md's: the pruned pair list (or its slot map) overflowed.
PAIR_LIST_OVERFLOW = 16

#: Error bits that mean contacts may have been missed.
LOSSY_BITS = (int(partition.PartitionErrorCode.NEIGHBOR_LIST_OVERFLOW)
              | int(partition.PartitionErrorCode.CELL_LIST_OVERFLOW)
              | int(partition.PartitionErrorCode.CELL_SIZE_TOO_SMALL)
              | PAIR_LIST_OVERFLOW)


@dataclass(frozen=True)
class NeighborSetup:
    """Static description of a scene's neighbor list.

    Attributes:
        r_contact: largest possible contact distance 2 R_max (m).
        skin: extra list radius (m).
        capacity_multiplier: head-room factor on allocation.
        periodic: fractional coordinates in a periodic cell.
        use_cell_list: False gives O(N²) candidates (small or free scenes).
        build: ``"jax_md"`` (jax-md's cell list, pruned per pair) or ``"binned"``
            (:mod:`jaxdem.space.binned`: particles sorted into cells, O(N) memory).
    """

    r_contact: float
    skin: float
    capacity_multiplier: float
    periodic: bool
    use_cell_list: bool
    build: str = "jax_md"

    @property
    def r_list(self) -> float:
        return self.r_contact + self.skin

    def make(self, displacement, box):
        """The jax-md ``NeighborListFns`` (always rebuilding on ``update``)."""
        return partition.neighbor_list(
            displacement, jnp.asarray(box), self.r_list, dr_threshold=0.0,
            capacity_multiplier=self.capacity_multiplier,
            fractional_coordinates=self.periodic,
            disable_cell_list=not self.use_cell_list,
            format=partition.OrderedSparse)

    def make_pair_list(self, space, box, radius, extent=None) -> "PairListFns | BinnedPairListFns":
        """Functions of the scene's :class:`PairList` (jax-md's list, pruned per pair, or the
        binned build; ``extent``: the free-space domain's side lengths, if known)."""
        if self.build == "binned":
            return BinnedPairListFns(space.displacement, np.asarray(radius, float), self.skin, self.r_list,
                                     self.capacity_multiplier, self.periodic, extent)
        return PairListFns(self.make(space.jax_md_displacement, box), space.displacement,
                           np.asarray(radius, float), self.skin, self.capacity_multiplier, self.periodic,
                           grid_setup=_GridSetup(self.r_list, None if self.periodic else np.asarray(box, np.float32),
                                                 self.use_cell_list))


@dataclasses.dataclass
class PairList:
    """Candidate contact pairs: those closer than R_i + R_j + skin at the last build.

    Attributes:
        idx: ``(2, capacity)`` int32 pairs (i < j, sorted by j: jax-md's sparse list runs
            over its receivers j in order) in the first slots; padding slots after them hold
            n, and the last slot is always padding (``tests/test_physics_neighbors.py``
            checks this layout).
        slots: ``(n, width)`` int32, for each particle the slots it takes part in
            (:func:`slot_map`): per-slot results are summed onto particles by a gather
            and a row sum instead of a scatter-add.
        grid: the jax-md OrderedSparse list (global cutoff) the pairs are pruned from.
        overflow: more than ``capacity − 1`` pairs, or a particle in more than
            ``width`` pairs, at the last build (some were dropped).

    It reads like a jax-md ``NeighborList`` where the runner and checkpoints look at
    one: ``error`` (the grid's error bits, plus overflow of ``idx``), the static
    allocation fields.
    """

    idx: jnp.ndarray
    slots: jnp.ndarray
    grid: object
    overflow: jnp.ndarray

    @property
    def error(self):
        return self.grid.error.update(PAIR_LIST_OVERFLOW, self.overflow)

    @property
    def max_occupancy(self):
        return self.grid.max_occupancy

    @property
    def cell_list_capacity(self):
        return self.grid.cell_list_capacity

    @property
    def cell_size(self):
        return self.grid.cell_size

    @property
    def format(self):
        return self.grid.format


class _ValueArray(np.ndarray):
    """A numpy array that compares and hashes by value (usable as static pytree metadata)."""

    def __new__(cls, a):
        return np.asarray(a).view(cls)

    def __eq__(self, other):
        return isinstance(other, np.ndarray) and self.shape == other.shape and bool(
            np.array_equal(np.asarray(self), np.asarray(other)))

    def __ne__(self, other):
        return not self.__eq__(other)

    def __hash__(self):
        return hash((self.shape, np.asarray(self).tobytes()))


def candidates_in_reach(displacement, grid_idx, position, box, radius, skin):
    """Which candidate pairs ``grid_idx`` (jax-md's list, padding ``n``) are closer than
    ``radius_i + radius_j + skin``."""
    n = position.shape[0]
    i, j = grid_idx[0], grid_idx[1]
    valid = i < n
    ic, jc = jnp.where(valid, i, 0), jnp.where(valid, j, 0)
    d = jax.vmap(displacement, (0, 0, None))(position[jc], position[ic], box)
    reach = radius[ic] + radius[jc] + skin
    return valid & (jnp.sum(d * d, axis=-1) < reach * reach)


_in_reach_jit = jax.jit(candidates_in_reach, static_argnames=("displacement",))


def pack_kept(grid_idx: np.ndarray, keep: np.ndarray, n: int, capacity: int) -> np.ndarray:
    """:func:`prune_candidates`' packing on the host: the kept pairs in order in the first
    ``capacity − 1`` slots (the rest dropped), padding ``n`` after them."""
    kept = np.flatnonzero(keep)[:capacity - 1]
    idx = np.full((2, capacity), n, np.int32)
    idx[:, :len(kept)] = grid_idx[:, kept]
    return idx


def prune_candidates(displacement, grid_idx, position, box, radius, skin, capacity: int):
    """The candidate pairs ``grid_idx`` (jax-md's list) within ``radius_i + radius_j + skin``,
    packed into ``(2, capacity)`` slots (padding ``n``), and their count."""
    n = position.shape[0]
    keep = candidates_in_reach(displacement, grid_idx, position, box, radius, skin)
    slot = jnp.cumsum(keep) - 1
    # slot `capacity` = dropped; the last slot stays padding even on overflow (see slot_map)
    slot = jnp.where(keep & (slot < capacity - 1), slot, capacity)
    idx = jnp.full((2, capacity), n, jnp.int32).at[:, slot].set(grid_idx, mode="drop")
    count = jnp.sum(keep)
    return idx, count


def max_degree(idx: np.ndarray, n: int) -> int:
    """The most slots one particle takes part in (host side)."""
    return int(np.bincount(np.asarray(idx).reshape(-1), minlength=n + 1)[:n].max()) if n else 0


#: (space, cell size, multiplier) → (the functions that made it, jax-md's cell-list functions); see
#: :meth:`PairListFns._cell_list_fn_for`
_CELL_LIST_FNS: dict = {}


@dataclass(frozen=True)
class _GridSetup:
    """What jax-md's list functions were made with: the cutoff (r_list), the box in free space
    (float32, as jax-md keeps it) and whether it uses cells."""

    cutoff: float
    box: np.ndarray | None
    use_cell_list: bool


_fractional_cell_size_jit = jax.jit(partition._fractional_cell_size, static_argnums=1)


@functools.partial(jax.jit, static_argnums=0)
def _update_jit(update, position, pairs, **kw):
    """A list's ``update`` as one compiled program (allocation and resizing run on the host)."""
    return update(position, pairs, **kw)


def _max_cell_filling(position: np.ndarray, box_size, cell_size) -> int:
    """The most particles in one cell, as ``partition.count_cell_filling`` counts them for
    ``partition.cell_list(box_size, cell_size)``, in NumPy."""
    dim = position.shape[1]
    if isinstance(box_size, np.ndarray):   # as cell_list converts its arguments
        box_size = box_size.reshape(1, -1) if box_size.ndim == 1 else box_size
    _, size, per_side, count = partition._cell_dimensions(dim, box_size, cell_size)
    per_side = np.asarray(per_side, np.int32)
    index = np.mod(np.asarray(position / size).astype(np.int32), per_side)
    if per_side.size == 1:
        mult = np.asarray([[int(per_side) ** d for d in range(dim)]], np.int32)
    else:
        mult = np.cumprod(np.concatenate(([1], per_side.reshape(-1)[:-1]))).astype(np.int32)
    hashes = np.sum(index * mult, axis=1)
    return int(np.bincount(hashes, minlength=count).max()) if len(hashes) else 0


class PairListFns:
    """``allocate``/``update`` of a :class:`PairList`, with jax-md's calling convention.

    The radii are fixed when the scene is built (they never change during a run).
    """

    def __init__(self, grid_fns, displacement, radius, skin: float, capacity_multiplier: float,
                 periodic: bool, grid_setup: _GridSetup):
        self.grid_fns = grid_fns
        self.displacement = displacement
        self.radius = radius
        self.skin = skin
        self.capacity_multiplier = capacity_multiplier
        self.periodic = periodic
        self.grid_setup = grid_setup   # what ``grid_fns`` were made with (see :meth:`_allocate_grid`)

    def _prune(self, grid_idx, position, box, capacity: int, radius=None):
        radius = jnp.asarray(self.radius if radius is None else radius, position.dtype)
        return prune_candidates(self.displacement, grid_idx, position, box, radius, self.skin, capacity)

    def _cells_key(self, cell_size):
        cells = tuple(float(c) for c in np.ravel(np.asarray(cell_size)))
        space = "periodic" if self.periodic else ("free", id(self.grid_fns))
        return space, cells, self.capacity_multiplier

    def _allocate_grid(self, position, box, extra_capacity: int, min_occupancy: int = 0):
        """jax-md's list as its ``allocate`` makes it, with its sizes found on the host and the
        list built by one compiled program: its ``update`` on a list of those sizes.

        jax-md's ``allocate`` runs eagerly, about 75 small XLA programs compiled one by one (some
        5 s of a small scene's start); here it is the cell size (one small program), the cell
        capacity (counted with NumPy as ``partition.count_cell_filling`` counts), and ``update``,
        which the persistent compilation cache keeps. The list is the same list
        (``tests/test_physics_neighbors.py`` compares the two), but holds at least
        ``min_occupancy`` candidates (padding): the pruned list's ``min_capacity`` is then not
        capped by a candidate list sized for a looser state than the one expected."""
        g = self.grid_setup
        n, dim = position.shape
        cm = self.capacity_multiplier
        cell_size, cell_fn, cell_capacity = None, None, None
        if g.use_cell_list:
            if self.periodic:
                cell_size = np.asarray(_fractional_cell_size_jit(jnp.asarray(box), g.cutoff))
                unit = 1.0
            else:   # jax-md's cutoff is an array: a 0-d float64 array here too (the same rounding)
                cell_size, unit = np.asarray(g.cutoff), g.box
            if np.all(cell_size < np.asarray(unit) / 3.0):
                cell_capacity = int(_max_cell_filling(np.asarray(position), unit, cell_size) * cm) + int(extra_capacity)
                cell_fn = self._cell_list_fn_for(unit, cell_size)
        # the candidates at full width (every slot of the cells around each particle, or every
        # particle), then cut to jax-md's capacity
        per_row = 3 ** dim * cell_capacity if cell_fn is not None else n
        full = max(1, min(n * per_row, n * (n - 1) // 2))
        # the cell size is static metadata of the list: compared by value (jax-md keeps a jax
        # array, and jax then cannot compare the tree structures of two scenes with equal shapes
        # in one process, a parameter sweep: "exception raised while checking equality of
        # metadata fields")
        cell_size = None if cell_size is None else _ValueArray(np.asarray(cell_size))
        template = partition.NeighborList(jnp.zeros((2, full), jnp.int32), position,
                                          partition.PartitionError(jnp.zeros((), jnp.uint8)), cell_capacity, full,
                                          partition.OrderedSparse, cell_size, cell_fn, self.grid_fns.update)
        kw = {} if box is None else {"box": box}
        with quiet_scatter_warning():
            grid = _update_jit(self.grid_fns.update, position, template, **kw)
        idx = np.asarray(grid.idx)
        occupancy = int(np.sum(idx[0] < n))
        max_occupancy = min(max(int(occupancy * cm + n * int(extra_capacity)), int(min_occupancy)), idx.shape[1],
                            n * (n - 1) // 2)
        over = occupancy > max_occupancy
        return std_dataclasses.replace(grid, idx=jnp.asarray(idx[:, :max_occupancy]), max_occupancy=max_occupancy,
                                       error=grid.error.update(partition.PartitionErrorCode.NEIGHBOR_LIST_OVERFLOW,
                                                               jnp.asarray(over)))

    def _cell_list_fn_for(self, unit, cell_size):
        """jax-md's cell-list functions for cells of ``cell_size`` dividing ``unit``, one per cell
        size. jax-md makes new closures at every allocation and keeps them in the list's static
        fields, which compiled programs are keyed on: a reallocated list, even with the same
        shapes and cells, compiled every program anew. The closures depend only on the cell size
        and the box the cells divide, which is the unit cell in a periodic space (fractional
        coordinates) and the box these functions were made with in free space, so one per cell
        size (per these functions in free space) serves."""
        key = self._cells_key(cell_size)
        if key not in _CELL_LIST_FNS:
            _CELL_LIST_FNS[key] = (self.grid_fns, partition.cell_list(unit, cell_size, self.capacity_multiplier))
        return _CELL_LIST_FNS[key][1]

    def allocate(self, position, box=None, extra_capacity: int = 0, count_box=None, min_capacity: int = 0,
                 min_width: int = 0) -> PairList:
        """A new list. ``box`` sizes jax-md's cells (and grid capacity, ``extra_capacity``
        per particle and per cell); the pair capacity and the slot-map width are
        ``capacity_multiplier`` times the pairs and the largest particle degree counted in
        ``count_box`` (default ``box``), and at least ``min_capacity``/``min_width``."""
        grid = self._allocate_grid(position, box, extra_capacity, min_occupancy=min_capacity)
        box_now = jnp.asarray(np.eye(position.shape[1]), position.dtype) if box is None else box
        count_at = box_now if count_box is None else jnp.asarray(count_box, position.dtype)
        radius = jnp.asarray(self.radius, position.dtype)
        # host side: the distances in one compiled program, the packing and the slot map in NumPy
        keep = np.asarray(_in_reach_jit(self.displacement, grid.idx, position, count_at, radius, self.skin))
        count = int(keep.sum())
        n = position.shape[0]
        # one slot more than the pairs, always: the last slot stays padding (see slot_map)
        capacity = max(min(max(int(count * self.capacity_multiplier), int(min_capacity)), grid.idx.shape[1]),
                       count + 1)
        idx = pack_kept(np.asarray(grid.idx), keep, n, capacity)
        degree = max_degree(idx, n)
        width = max(1, min(max(math.ceil(degree * self.capacity_multiplier), int(min_width)), 2 * capacity))
        slots, _ = slot_map_host(idx, n, width)
        return PairList(jnp.asarray(idx), jnp.asarray(slots), grid, jnp.asarray(False))

    def update(self, position, pairs: PairList, box=None, radius=None) -> PairList:
        """The list rebuilt at ``position`` with ``pairs``' shapes. ``radius`` (traced, default the
        radii the list was made with) prunes the pairs: an ensemble's members share one compiled
        update but each has its own radii."""
        kw = {} if box is None else {"box": box}
        grid = self.grid_fns.update(position, pairs.grid, **kw)
        box_now = jnp.eye(position.shape[1], dtype=position.dtype) if box is None else box
        capacity = pairs.idx.shape[1]
        idx, count = self._prune(grid.idx, position, box_now, capacity, radius)
        n = position.shape[0]
        slots, too_many = slot_map(idx, n, pairs.slots.shape[1])
        # sticky, as jax-md's own bits: a list that overflowed at one rebuild and fits at the next
        # still missed pairs in between, and the runner looks only at records
        return PairList(idx, slots, grid, pairs.overflow | (count >= capacity) | too_many)  # last slot: padding


#: ``neighbors.build = "auto"`` bins particles from this many on (below it jax-md's list is as fast and
#: its memory small; see docs/performance.md for the measurements)
BINNED_FROM = 20_000


def resolve_neighbor_build(build: str, n: int) -> str:
    """``"jax_md"`` or ``"binned"`` for a scene of ``n`` particles (``build``: either, or ``"auto"``)."""
    if build not in ("auto", "jax_md", "binned"):
        raise ValueError(f"neighbors.build must be 'auto', 'jax_md' or 'binned', got {build!r}")
    if build == "auto":
        return "binned" if n >= BINNED_FROM else "jax_md"
    return build


class BinnedPairListFns:
    """``allocate``/``update`` of a :class:`PairList` built by :mod:`jaxdem.space.binned`, with the
    calling convention of :class:`PairListFns` (and of jax-md's lists).

    Its ``grid`` is a :class:`jaxdem.space.binned.BinnedGrid`: the cells per axis, the run
    capacity (``max_occupancy``: the most particles three neighbouring cells of a row may hold)
    and the cell size, fixed at allocation.

    ``host``: search on the host CPU (:mod:`jaxdem.space.binned_host`: the same pairs and slot
    map as the XLA program, without its padding) rather than with the XLA program; None: on the
    host when jax runs on the CPU and Numba is installed."""

    def __init__(self, displacement, radius, skin: float, r_list: float, capacity_multiplier: float,
                 periodic: bool, extent=None, host: bool | None = None):
        self.displacement = displacement
        self.radius = radius
        self.skin = skin
        self.r_list = r_list
        self.capacity_multiplier = capacity_multiplier
        self.periodic = periodic
        self.extent = None if extent is None else np.asarray(extent, float).reshape(-1)
        if host is None:
            host = jax.default_backend() == "cpu" and binned_host.available()
        if host and not binned_host.available():
            raise ValueError("the host neighbor build needs numba (pip install numba)")
        self.host = bool(host)

    def _host_search(self, position, box, radius, cells, cell_size, run_capacity, capacity, width):
        """:func:`jaxdem.space.binned_host.search` from inside a traced program (``pure_callback``;
        under ``vmap`` one call per member). Returns ``(idx, slots, count, longest run, too_many)``."""
        n = position.shape[0]
        scale = 1.0 / np.asarray(cell_size, float)
        stencil = binned.row_stencil(cells)

        def on_host(pos, box_, rad):
            idx, slots, count, most, _, too_many = binned_host.search(
                pos, box_, rad, self.skin, cells, scale, self.periodic, stencil, run_capacity, capacity, width)
            return idx, slots, count, most, too_many

        shapes = (jax.ShapeDtypeStruct((2, capacity), jnp.int32), jax.ShapeDtypeStruct((n, width), jnp.int32),
                  jax.ShapeDtypeStruct((), jnp.int32), jax.ShapeDtypeStruct((), jnp.int32),
                  jax.ShapeDtypeStruct((), jnp.bool_))
        stop = lax.stop_gradient
        return jax.pure_callback(on_host, shapes, stop(position), stop(box), stop(radius), vmap_method="sequential")

    def _cells(self, position, box):
        n, d = position.shape
        if self.periodic:
            widths = np.asarray(binned.perpendicular_widths(jnp.asarray(box)), float)
            cells = binned.cells_for(widths, self.r_list, n)
            return cells, tuple(1.0 / g for g in cells)
        if self.extent is not None:
            extent = self.extent
        else:   # no domain given: the particles' own extent (positions outside it wrap into its cells)
            x = np.asarray(position, float)
            extent = np.maximum(np.ptp(x, axis=0) if n else np.zeros(d), 0.0) + self.r_list
        cells = binned.cells_for(extent, self.r_list, n)
        return cells, tuple(float(e) / g for e, g in zip(extent, cells))

    def _build(self, position, box, radius, cells, cell_size, run_capacity, capacity, row_capacity=0,
               count_only=False, jit=True):
        scale = 1.0 / jnp.asarray(cell_size, position.dtype)
        fn = binned._binned_jit if jit else binned.binned_pairs
        return fn(self.displacement, position, box, radius, self.skin, cells, scale, run_capacity, capacity,
                  row_capacity, count_only)

    def allocate(self, position, box=None, extra_capacity: int = 0, count_box=None, min_capacity: int = 0,
                 min_width: int = 0) -> PairList:
        """A new list; the arguments as for :meth:`PairListFns.allocate` (``box`` sizes the
        cells; ``extra_capacity`` is added to the run capacity)."""
        n, d = position.shape
        box_now = jnp.eye(d, dtype=position.dtype) if box is None else jnp.asarray(box, position.dtype)
        cells, cell_size = self._cells(position, box_now)
        scale = 1.0 / jnp.asarray(cell_size, position.dtype)
        most = binned._longest_run_jit(position, cells, scale)
        run_capacity = max(1, math.ceil(int(most) * self.capacity_multiplier)) + int(extra_capacity)
        count_at = box_now if count_box is None else jnp.asarray(count_box, position.dtype)
        radius = jnp.asarray(self.radius, position.dtype)
        if self.host:   # the counting and filling passes on the host (the same list)
            args = (np.asarray(position), np.asarray(count_at), np.asarray(radius), self.skin, cells,
                    1.0 / np.asarray(cell_size, float), self.periodic, binned.row_stencil(cells), run_capacity)
            count = binned_host.search(*args, 0, 0)[2]
            capacity = max(int(int(count) * self.capacity_multiplier), int(min_capacity), int(count) + 1)
            idx = jnp.asarray(binned_host.search(*args, capacity, 1)[0])
        else:
            _, count, _, _, row_max = self._build(position, count_at, radius, cells, cell_size, run_capacity, 1,
                                                  count_only=True)
            capacity = max(int(int(count) * self.capacity_multiplier), int(min_capacity), int(count) + 1)
            # each chunk's block holds its particles' rows at the longest row: no spill, and a small block
            idx, _, _, _, _ = self._build(position, count_at, radius, cells, cell_size, run_capacity, capacity,
                                          row_capacity=max(1, int(row_max)))
        degree = max_degree(idx, n)
        width = max(1, min(max(math.ceil(degree * self.capacity_multiplier), int(min_width)), 2 * capacity))
        slots = jnp.asarray(slot_map_host(np.asarray(idx), n, width)[0])
        grid = binned.BinnedGrid(partition.PartitionError(jnp.zeros((), jnp.uint8)), cells, run_capacity,
                                 _ValueArray(np.asarray(cell_size, float)), None, partition.OrderedSparse)
        return PairList(idx, slots, grid, jnp.asarray(False))

    def update(self, position, pairs: PairList, box=None, radius=None) -> PairList:
        """The list rebuilt at ``position`` on ``pairs``' cells and shapes (traced; see
        :meth:`PairListFns.update` for ``radius``)."""
        grid = pairs.grid
        n, d = position.shape
        box_now = jnp.eye(d, dtype=position.dtype) if box is None else box
        radius = jnp.asarray(self.radius if radius is None else radius, position.dtype)
        capacity = pairs.idx.shape[1]
        width = pairs.slots.shape[1]
        if self.host:   # the same list as the XLA program's; a particle's pairs never spill a block here
            idx, slots, count, most, too_many = self._host_search(position, box_now, radius, grid.cells,
                                                                  tuple(grid.cell_size), grid.max_occupancy,
                                                                  capacity, width)
            spill = jnp.asarray(False)
        else:
            idx, count, most, spill, _ = self._build(position, box_now, radius, grid.cells, tuple(grid.cell_size),
                                                     grid.max_occupancy, capacity, row_capacity=width, jit=False)
            slots, too_many = slot_map(idx, n, width)
        pec = partition.PartitionErrorCode
        error = pairs.grid.error.update(pec.CELL_LIST_OVERFLOW, most > grid.max_occupancy)   # sticky
        if self.periodic:   # cells narrower than r_list across (the box was compressed or sheared)
            across = binned.perpendicular_widths(box_now) * jnp.asarray(np.asarray(grid.cell_size), box_now.dtype)
            split = jnp.asarray(np.asarray(grid.cells) >= 3)
            error = error.update(pec.CELL_SIZE_TOO_SMALL, jnp.any(split & (across < self.r_list)))
        grid = std_dataclasses.replace(grid, error=error)
        # a chunk's block spills only if some particle has more than `width` pairs: too_many then too
        return PairList(idx, slots, grid, pairs.overflow | (count >= capacity) | too_many | spill)


def slot_map(idx, n: int, width: int):
    """For each particle, the neighbor slots it takes part in, as ``(n, width)`` codes.

    Code ``s`` ≥ 0 means "particle i of slot s", ``~s = −s − 1`` "particle j of slot s";
    an empty entry holds ``C − 1`` (C = capacity), the last slot, which the list keeps
    padding (it overflows when a pair would need it), so empty entries gather the zero
    results of a padded slot and every code decodes to an index in range.
    Built once per rebuild: a sort of the 2C slot ends by particle, and each entry's rank
    within its particle. The step then sums per-slot forces onto particles with one
    gather and a row sum (:func:`jaxdem.engine.forces.sum_onto_particles`), which on the
    CPU costs a fraction of a scatter-add. Returns the codes and whether a particle has
    more than ``width`` slots (its extra slots are dropped: the caller must reallocate).
    """
    c = idx.shape[1]
    sorted_owner, order = sort_by_owner(idx.reshape(-1), n)   # ends i of every slot, then ends j; padding = n
    start = jnp.searchsorted(sorted_owner, jnp.arange(n + 1, dtype=jnp.int32), side="left")
    rank = jnp.arange(2 * c, dtype=jnp.int32) - start[sorted_owner]
    code = jnp.where(order < c, order, ~(order - c))
    slots = jnp.full((n + 1, width), c - 1, jnp.int32).at[sorted_owner, rank].set(code, mode="drop")
    degree = start[1:] - start[:-1]
    return slots[:n], jnp.max(degree, initial=0) > width


def slot_map_host(idx: np.ndarray, n: int, width: int):
    """:func:`slot_map` in NumPy (the same codes: a stable sort of the slot ends by particle),
    for allocations on the host."""
    c = idx.shape[1]
    owner = np.asarray(idx, np.int32).reshape(-1)
    order = np.argsort(owner, kind="stable").astype(np.int32)
    sorted_owner = owner[order]
    start = np.searchsorted(sorted_owner, np.arange(n + 1, dtype=np.int32), side="left").astype(np.int32)
    rank = np.arange(2 * c, dtype=np.int32) - start[sorted_owner]
    code = np.where(order < c, order, ~(order - c)).astype(np.int32)
    slots = np.full((n + 1, width), c - 1, np.int32)
    fits = rank < width
    slots[sorted_owner[fits], rank[fits]] = code[fits]
    degree = start[1:] - start[:-1]
    return slots[:n], bool(degree.max(initial=0) > width)


@contextlib.contextmanager
def quiet_scatter_warning():
    """Silence, within the block only, jax-md's FutureWarning about an int64 → int32 scatter in
    64-bit mode (harmless: the indices fit int32); tracing the list's build or update emits it."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="scatter inputs have incompatible types", category=FutureWarning)
        yield


def allocate(fns, position, box, periodic: bool, extra_capacity: int = 0, count_box=None, min_capacity: int = 0,
             min_width: int = 0, exact: dict | None = None):
    """Allocate a list (host side, not jittable). ``box`` sizes the cells: pass the
    most compressed box expected before the next reallocation; ``count_box`` (default
    ``box``) is the box whose pairs size the capacity (see :meth:`PairListFns.allocate`).
    ``exact``: the list built with these :func:`sizes` instead (a checkpoint's list)."""
    kw = dict(extra_capacity=extra_capacity, count_box=count_box, min_capacity=min_capacity, min_width=min_width)
    with quiet_scatter_warning():
        if periodic:
            pairs = fns.allocate(position, box=jnp.asarray(box), **kw)
        else:
            pairs = fns.allocate(position, **kw)
    if exact is None:
        return pairs
    return resize(fns, pairs, position, (box if count_box is None else count_box) if periodic else None, **exact)


def ladder_size(n: int) -> int:
    """The smallest size m·2^e (8 ≤ m ≤ 16, e ≥ 0) at or above ``n``: sizes at most 1/8 apart.

    Capacities chosen while a run goes (reallocations, the lists an ensemble's members share)
    are rounded up to these sizes, so that runs which differ only in how many pairs they
    reached compile the same programs. A calibration evaluates the same packings at many
    trial points: with exact capacities nearly every evaluation compiled new programs, and
    each program maps about 10³ memory regions of the 65,530 a Linux process may hold
    (``vm.max_map_count``), which ended long calibrations in LLVM's "Cannot allocate memory".
    """
    n = int(n)
    if n <= 16:
        return max(n, 0)
    e = n.bit_length() - 4          # n / 2^e in [8, 16)
    return -(-n // (1 << e)) << e


def sizes(pairs: PairList) -> dict:
    """The static sizes of a list: pair capacity, slot-map width, candidate capacity
    (``max_occupancy``) and cell-list capacity (None without a cell list)."""
    return {"capacity": int(pairs.idx.shape[1]), "width": int(pairs.slots.shape[1]),
            "max_occupancy": int(pairs.grid.max_occupancy),
            "cell_list_capacity": None if pairs.grid.cell_list_capacity is None else int(pairs.grid.cell_list_capacity)}


def resize(fns, pairs: PairList, position, box=None, **new) -> PairList:
    """``pairs`` rebuilt (at ``position``, in ``box`` when periodic) on its cells with the
    sizes of :func:`sizes` given in ``new`` (the others as they are); the same list when
    nothing changes. Only the list's update runs, not an allocation."""
    old = sizes(pairs)
    want = {**old, **{k: v for k, v in new.items() if v is not None}}
    if want == old:
        return pairs
    fields = {"max_occupancy": want["max_occupancy"]}
    if old["cell_list_capacity"] is not None:
        fields["cell_list_capacity"] = want["cell_list_capacity"]
    n = position.shape[0]
    shell = PairList(jnp.full((2, want["capacity"]), n, jnp.int32), jnp.zeros((n, want["width"]), jnp.int32),
                     std_dataclasses.replace(pairs.grid, **fields), jnp.asarray(False))
    with quiet_scatter_warning():   # one compiled program, not the update's ops one by one
        return _update_jit(fns.update, position, shell, **({} if box is None else {"box": jnp.asarray(box)}))



def on_ladder_sizes(sizes_: dict) -> dict:
    """Every size of a :func:`sizes` dict rounded up to :func:`ladder_size`."""
    return {k: None if v is None else ladder_size(v) for k, v in sizes_.items()}


def error_bits(nbrs) -> int:
    """Error bits that signal lost contacts (host side)."""
    return int(nbrs.error.code) & LOSSY_BITS


def describe_error(code: int) -> str:
    """Human-readable list of the set error bits."""
    names = []
    pec = partition.PartitionErrorCode
    for bit, name in ((pec.NEIGHBOR_LIST_OVERFLOW, "neighbor-list capacity overflow"),
                      (PAIR_LIST_OVERFLOW, "pair-list capacity overflow"),
                      (pec.CELL_LIST_OVERFLOW, "cell-list capacity overflow"),
                      (pec.CELL_SIZE_TOO_SMALL, "cells too small for the compressed box")):
        if code & int(bit):
            names.append(name)
    return ", ".join(names) or "none"


def needs_rebuild(space, position, ref_position, box, ref_box, r_contact, skin):
    """Our rebuild criterion (see the module docstring). Returns a traced bool."""
    dx = jax.vmap(space.displacement, (0, 0, None))(position, ref_position, box)
    max_disp = jnp.max(safe_norm(dx))
    if not space.periodic:
        return 2.0 * max_disp >= skin
    f_minus_i = box @ small_inverse(ref_box) - jnp.eye(box.shape[0], dtype=box.dtype)
    strain = safe_norm(f_minus_i.reshape(-1))
    return 2.0 * max_disp + strain * (r_contact + skin) >= skin


def remap_pair_history(old_idx, old_history, new_idx, n: int):
    """Carry per-pair history from one neighbor list to a rebuilt one, by partner id.

    Pairs are matched exactly on (i, j): old pairs are sorted lexicographically,
    each new pair finds the range of its i by ``searchsorted`` and its j inside that
    range by a fixed-length binary search. No integer key i·N + j is formed, so this
    is exact for any N in int32. Unmatched (new) pairs and padded slots get zeros.

    Args:
        old_idx, new_idx: ``(2, capacity)`` int32 OrderedSparse indices (padding = n).
        old_history: ``(capacity_old, ...)`` per-slot history.
    """
    oi, oj = old_idx[0], old_idx[1]
    order = jnp.lexsort((oj, oi))
    si, sj, sh = oi[order], oj[order], old_history[order]
    m = si.shape[0]
    ni, nj = new_idx[0], new_idx[1]
    lo = jnp.searchsorted(si, ni, side="left")
    hi = jnp.searchsorted(si, ni, side="right")

    def body(_, bounds):
        lo, hi = bounds
        open_ = lo < hi
        mid = (lo + hi) // 2
        right = sj[jnp.clip(mid, 0, m - 1)] < nj
        return jnp.where(open_ & right, mid + 1, lo), jnp.where(open_ & ~right, mid, hi)

    lo, _ = lax.fori_loop(0, max(1, math.ceil(math.log2(m + 1))), body, (lo, hi))
    at = jnp.clip(lo, 0, m - 1)
    found = (lo < m) & (si[at] == ni) & (sj[at] == nj) & (ni < n)
    shape = (-1,) + (1,) * (old_history.ndim - 1)
    return jnp.where(found.reshape(shape), sh[at], 0.0)
