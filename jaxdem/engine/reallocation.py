"""Neighbor-list reallocation after an error bit: more capacity or coarser cells, history kept
(tangential forces and, with rolling resistance, rolling moments, remapped by partner id)."""
from __future__ import annotations

from dataclasses import replace

import jax.numpy as jnp
import numpy as np

from jaxdem.engine import segments
from jaxdem.engine.scene import Scene
from jaxdem.engine.state import State
from jaxdem.space.neighbors import PAIR_LIST_OVERFLOW, allocate, remap_pair_history


def reallocate(scene: Scene, state: State, code: int) -> tuple[Scene, State]:
    """New neighbor list after an error: more capacity and/or coarser cells.

    Cells too small: cells sized for the current box compressed by 15 %; otherwise the
    cells stay as they were (sized for the box of the last allocation). jax-md's grid
    or cell list overflowed: the grid gets ``extra`` places per particle and per cell
    (16, then twice as many each time). Our pruned pair list overflowed: its capacity
    and slot-map width grow by half at least. Growth is never undone by a later
    reallocation. Either way the pair capacity is counted in the current box (not in the
    compressed one, whose extra pairs would only be padding that every step computes).
    The allocation inputs are kept in ``scene.info["neighbor_alloc"]`` so that a
    checkpoint can rebuild exactly this list (same static fields) on resume."""
    prev = scene.info.get("neighbor_alloc", {})
    last_cells = prev.get("box", scene.info.get("cell_box"))
    if code & 4 or last_cells is None:
        alloc_box = state.box * (0.85 if code & 4 else scene.alloc_box_factor)
    else:
        alloc_box = jnp.asarray(last_cells, state.box.dtype)
    nb = state.neighbors
    # growth is kept: without it the grid and the pair list took turns overflowing
    extra, min_capacity, min_width = (prev.get(k, 0) for k in ("extra_capacity", "min_capacity", "min_width"))
    if code & 3:
        extra = max(16, 2 * extra)
    if code & PAIR_LIST_OVERFLOW:
        min_capacity = max(min_capacity, int(1.5 * nb.idx.shape[1]) + 1)
        min_width = max(min_width, int(1.5 * nb.slots.shape[1]) + 1)
    new = allocate(scene.neighbor_fns, state.position, alloc_box, scene.space.periodic, extra_capacity=extra,
                   count_box=state.box, min_capacity=min_capacity, min_width=min_width)
    remap = lambda h: None if h is None else remap_pair_history(nb.idx, h, new.idx, scene.n)
    state = replace(state, neighbors=new, pair_history=remap(state.pair_history),
                    pair_rolling=remap(state.pair_rolling), pair_bridge=remap(state.pair_bridge),
                    reference_position=state.position, reference_box=state.box)
    if scene.features.n_segments:   # the candidate list too is valid only around the reference positions
        state = segments.refresh(scene.features, scene.space, scene.params, state)
    info = dict(scene.info)
    info["neighbor_alloc"] = {"position": np.asarray(state.position), "box": np.asarray(alloc_box),
                              "extra_capacity": int(extra), "count_box": np.asarray(state.box),
                              "min_capacity": min_capacity, "min_width": min_width}
    return replace(scene, state=state, info=info), state
