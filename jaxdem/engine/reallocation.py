"""Neighbor-list reallocation after an error bit: more capacity or coarser cells, history kept
(tangential forces and, with rolling resistance, rolling moments, remapped by partner id)."""
from __future__ import annotations

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np

from jaxdem.engine import segments
from jaxdem.engine.scene import Scene
from jaxdem.engine.state import State
from jaxdem.jaxmd import partition
from jaxdem.space.neighbors import (PAIR_LIST_OVERFLOW, allocate, error_bits, ladder_size, on_ladder_sizes,
                                    remap_pair_history, resize, sizes)

_PEC = partition.PartitionErrorCode
# a reallocation runs on the host between chunks: each piece one compiled program (kept by the
# persistent compilation cache), not its operations compiled and run one by one
_remap_jit = jax.jit(remap_pair_history, static_argnums=3)
_refresh_jit = jax.jit(segments.refresh, static_argnums=(0, 1))


def _grown(nb, code: int) -> dict:
    """The sizes (:func:`~jaxdem.space.neighbors.sizes`) that overflowed, half as large again, on
    the ladder of :func:`~jaxdem.space.neighbors.ladder_size`."""
    old, out = sizes(nb), {}
    more = lambda v: ladder_size(int(1.5 * v) + 1)
    if code & int(_PEC.NEIGHBOR_LIST_OVERFLOW):
        out["max_occupancy"] = more(old["max_occupancy"])
    if code & int(_PEC.CELL_LIST_OVERFLOW):   # the binned build has no cell list: its run capacity
        key = "max_occupancy" if old["cell_list_capacity"] is None else "cell_list_capacity"
        out[key] = max(out.get(key, 0), more(old[key]))
    if code & PAIR_LIST_OVERFLOW:
        out["capacity"], out["width"] = more(old["capacity"]), more(old["width"])
    return out


def reallocate(scene: Scene, state: State, code: int) -> tuple[Scene, State]:
    """New neighbor list after an error: more capacity and/or coarser cells.

    Cells too small: a new allocation, cells sized for the current box compressed by 15 %,
    the pair capacity counted in the current box (not in the compressed one, whose extra pairs
    would only be padding that every step computes), every size kept at least as large as it
    was and rounded up to the ladder of :func:`~jaxdem.space.neighbors.ladder_size`.
    Otherwise the list keeps its cells, the sizes that overflowed (jax-md's candidates, its
    cell list, our pruned pair list or its slot map) grow by half and the others are rounded up
    to the ladder; only the list's update runs, so runs that reached different pair counts
    share their compiled programs. Growth is never undone by a later reallocation (without
    that the grid and the pair list took turns overflowing). The allocation inputs and the sizes are kept in
    ``scene.info["neighbor_alloc"]`` so that a checkpoint rebuilds exactly this list (same
    static fields) on resume."""
    prev = scene.info.get("neighbor_alloc", {})
    last_cells = prev.get("box", scene.info.get("cell_box"))
    nb = state.neighbors
    extra = prev.get("extra_capacity", 0)
    old = sizes(nb)
    periodic = scene.space.periodic
    fns, now = scene.neighbor_fns, (state.box if periodic else None)
    if code & 4 or last_cells is None:
        alloc_box = state.box * (0.85 if code & 4 else scene.alloc_box_factor)
        new = allocate(fns, state.position, alloc_box, periodic, extra_capacity=extra, count_box=state.box)
        grown = _grown(nb, code)
        new = resize(fns, new, state.position, now, **{
            k: None if v is None else ladder_size(max(v, old[k] or 0, grown.get(k, 0)))
            for k, v in sizes(new).items()})
    else:
        alloc_box = jnp.asarray(last_cells, state.box.dtype)
        new = resize(fns, nb, state.position, now, **{**on_ladder_sizes(old), **_grown(nb, code)})
    for _ in range(8):   # grown by half and still too small: grow again here, not after another chunk
        more = error_bits(new) & ~4
        if not more:
            break
        new = resize(fns, new, state.position, now, **_grown(new, more))
    remap = lambda h: None if h is None else _remap_jit(nb.idx, h, new.idx, scene.n)
    state = replace(state, neighbors=new, pair_history=remap(state.pair_history),
                    pair_rolling=remap(state.pair_rolling), pair_bridge=remap(state.pair_bridge),
                    reference_position=state.position, reference_box=state.box)
    if scene.features.n_segments:   # the candidate list too is valid only around the reference positions
        state = _refresh_jit(scene.features, scene.space, scene.params, state)
    info, got = dict(scene.info), sizes(new)
    info["neighbor_alloc"] = {"position": np.asarray(state.position), "box": np.asarray(alloc_box),
                              "extra_capacity": int(extra), "count_box": np.asarray(state.box),
                              "min_capacity": got["capacity"], "min_width": got["width"], "sizes": got}
    return replace(scene, state=state, info=info), state
