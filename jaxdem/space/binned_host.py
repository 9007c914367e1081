r"""The binned neighbor build as one compiled loop on the host CPU (Numba).

:func:`jaxdem.space.binned.binned_pairs` is an XLA program: to stay vectorised it reads every
run at the run capacity, padding included (on the benchmark lattice 120 candidates per
particle, of which about 20 are particles). This module walks the same runs in the same
order with loops that stop at a run's end, and builds the slot map in the same pass, so it
returns **the same pair list and slot map, entry for entry**, as the XLA program and
:func:`jaxdem.space.neighbors.slot_map` (tested), at a fraction of the cost.

It is called from inside the compiled step through ``jax.pure_callback`` (on the CPU the
arrays are the host's), so it runs inside ``lax.scan`` and under ``vmap`` (one call per
member). :class:`jaxdem.space.neighbors.BinnedPairListFns` uses it when jax runs on the CPU
and Numba is installed (``host=None``), the XLA program otherwise.
"""
from __future__ import annotations

import numpy as np

try:
    from numba import njit
    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - numba is a dependency; the XLA program remains
    HAVE_NUMBA = False


def available() -> bool:
    """Whether the host build can run here (Numba importable)."""
    return HAVE_NUMBA


if HAVE_NUMBA:

    @njit(cache=True, boundscheck=False, nogil=True)
    def _search(pos, box, radius, skin, cells, scale, periodic, stencil, run_capacity, capacity, width):
        """Pairs and slot map of the binned build (see the module docstring): ``(idx (2, capacity),
        slots (n, width), pair count, longest run, most pairs found from one particle, whether a
        particle takes part in more than ``width`` pairs)``. ``capacity`` 0: count only."""
        n, d = pos.shape
        g_last = cells[d - 1]
        rows = 1
        for k in range(d - 1):
            rows *= cells[k]
        ncell = rows * g_last
        ghosts = g_last >= 3
        # cell coordinates (wrapped) and row-major cell ids, as space.binned._cell_ids
        coord = np.empty((n, d), np.int64)
        cid = np.empty(n, np.int64)
        for p in range(n):
            flat = 0
            for k in range(d):
                u = np.floor(pos[p, k] * scale[k])
                u = min(max(u, -2.0 ** 30), 2.0 ** 30)
                c = int(u) % cells[k]
                coord[p, k] = c
                flat = flat * cells[k] + c
            cid[p] = flat
        # stable counting sort by cell id
        start = np.zeros(ncell + 1, np.int64)
        for p in range(n):
            start[cid[p] + 1] += 1
        for c in range(ncell):
            start[c + 1] += start[c]
        fill = start[:-1].copy()
        order = np.empty(n, np.int64)
        for p in range(n):
            order[fill[cid[p]]] = p
            fill[cid[p]] += 1
        # rows laid out with ghost copies of their end cells (space.binned.sort_into_runs)
        sec = np.zeros(rows + 1, np.int64)
        base = np.empty(rows, np.int64)
        for r in range(rows):
            r0, r1 = start[r * g_last], start[(r + 1) * g_last]
            left = start[r * g_last + g_last] - start[r * g_last + g_last - 1] if ghosts else 0
            right = start[r * g_last + 1] - start[r * g_last] if ghosts else 0
            sec[r + 1] = sec[r] + left + (r1 - r0) + right
            base[r] = sec[r] + left - r0
        ext = np.full(sec[rows], n, np.int64)
        own = np.empty(n, np.int64)
        for q in range(n):
            r = cid[order[q]] // g_last
            cl = cid[order[q]] % g_last
            own[q] = base[r] + q
            ext[own[q]] = order[q]
            if ghosts and cl == 0:
                ext[own[q] + start[(r + 1) * g_last] - start[r * g_last]] = order[q]
            if ghosts and cl == g_last - 1:
                ext[sec[r] + q - start[cid[order[q]]]] = order[q]
        counting = capacity == 0
        idx = np.full((2, max(capacity, 1)), n, np.int32)
        total = 0
        most = 0
        row_max = 0
        s_rows = stencil.shape[0]
        for q in range(n):
            i = order[q]
            kept_here = 0
            for s in range(s_rows):
                row = 0
                for k in range(d - 1):
                    row = row * cells[k] + (coord[i, k] + stencil[s, k]) % cells[k]
                cl = coord[i, d - 1]
                if ghosts:
                    begin = sec[row] if cl == 0 else base[row] + start[row * g_last + cl - 1]
                    end = sec[row + 1] if cl == g_last - 1 else base[row] + start[row * g_last + cl + 2]
                else:
                    begin, end = sec[row], sec[row + 1]
                most = max(most, end - begin)
                stop = min(end, begin + run_capacity)   # the XLA program reads run_capacity entries
                for e in range(begin, stop):
                    if s == 0 and e <= own[q]:
                        continue
                    j = ext[e]
                    dist2 = 0.0
                    if periodic:
                        for a in range(d):
                            b = 0.0
                            for m in range(d):
                                f = pos[j, m] - pos[i, m]
                                f = f - np.rint(f)   # minimum image, as space.cell's displacement
                                b += f * box[a, m]
                            dist2 += b * b
                    else:
                        for a in range(d):
                            f = pos[j, a] - pos[i, a]
                            dist2 += f * f
                    reach = radius[i] + radius[j] + skin
                    if dist2 < reach * reach:
                        if not counting and total < capacity - 1:
                            idx[0, total] = min(i, j)
                            idx[1, total] = max(i, j)
                        total += 1
                        kept_here += 1
            row_max = max(row_max, kept_here)
        slots = np.full((n, max(width, 1)), max(capacity, 1) - 1, np.int32)
        degree = np.zeros(n, np.int64)
        if not counting:   # the slot map (space.neighbors.slot_map): i ends in slot order, then j ends
            for end_ in range(2):
                for t in range(capacity):
                    p = idx[end_, t]
                    if p < n:
                        if degree[p] < width:
                            slots[p, degree[p]] = t if end_ == 0 else -t - 1
                        degree[p] += 1
        too_many = False
        for p in range(n):
            if degree[p] > width:
                too_many = True
        return idx, slots, total, most, row_max, too_many


def search(pos, box, radius, skin: float, cells, scale, periodic: bool, stencil, run_capacity: int,
           capacity: int, width: int):
    """Numpy front of the compiled search: ``(idx, slots, count, longest run, row max, too_many)``
    with the dtypes of the XLA program's results."""
    pos = np.ascontiguousarray(pos, np.float64)
    idx, slots, total, most, row_max, too_many = _search(
        pos, np.ascontiguousarray(box, np.float64), np.ascontiguousarray(radius, np.float64).reshape(-1),
        float(skin), np.asarray(cells, np.int64), np.asarray(scale, np.float64).reshape(-1), bool(periodic),
        np.asarray(stencil, np.int64).reshape(-1, max(len(cells) - 1, 1)), int(run_capacity), int(capacity),
        int(width))
    return idx, slots, np.int32(total), np.int32(most), np.int32(row_max), np.bool_(too_many)
