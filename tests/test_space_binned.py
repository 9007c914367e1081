"""The binned neighbor build (``neighbors.build = "binned"``) against brute force.

* Its pairs are exactly those of an O(N²) numpy check (all periodic images) closer than
  R_i + R_j + skin: in sheared periodic cells and in free space (with a domain, without one,
  with particles far outside the domain), 2D and 3D, for scenes with one cell per axis and
  for elongated boxes where only some axes are split; it also equals jax-md's pruned list.
* Its layout is the pair list's: i < j, pairs first, padding after, the last slot padding.
* The error bits fire when they must (a compressed box, a cell over capacity, too many pairs)
  and not otherwise; the half stencil sees every pair of neighbouring cells once.
* Over a run it gives the trajectory of jax-md's list to round-off.
"""
from __future__ import annotations

import itertools
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdem.engine import make_scene, run
from jaxdem.engine.scene import make_space
from jaxdem.jaxmd import partition
from jaxdem.space import binned
from jaxdem.space.neighbors import NeighborSetup, allocate

from test_physics_common import glass, relaxed_packing

SHEARED = {2: [[1.0, 0.0], [0.3, 1.0]], 3: [[1.0, 0.0, 0.0], [0.2, 1.0, 0.0], [0.1, -0.15, 1.0]]}


def brute_pairs(x, r, skin, box=None):
    """Pairs i < j with |x_i − x_j| < r_i + r_j + skin (``box``: columns, minimum image over all images)."""
    n, d = x.shape
    out = set()
    shifts = [np.zeros(d)] if box is None else [box @ np.array(s, float) for s in
                                                 itertools.product((-1, 0, 1), repeat=d)]
    for i in range(n):
        dx = x[i + 1:] - x[i]
        best = np.min([np.sum((dx + s) ** 2, axis=1) for s in shifts], axis=0)
        reach = r[i] + r[i + 1:] + skin
        out |= {(i, i + 1 + int(j)) for j in np.nonzero(best < reach * reach)[0]}
    return out


def pair_set(nb, n):
    idx = np.asarray(nb.idx)
    count = int(np.sum(idx[0] < n))
    assert np.all(idx[:, count:] == n) and idx[0, -1] == n     # pairs first, then padding; last slot padding
    i, j = idx[:, :count]
    assert np.all(i < j)
    got = set(zip(i.tolist(), j.tolist()))
    assert len(got) == count                                   # no pair twice
    return got


def lists(x, r, box_cols, build, extent=None, alloc_box=None):
    """(allocated list, the same list updated by the traced path, fns) of a scene's positions."""
    n, dim = x.shape
    periodic = box_cols is not None
    box = np.eye(dim) if box_cols is None else box_cols
    pos = np.linalg.solve(box, x.T).T % 1.0 if periodic else x
    space = make_space(periodic, jnp.asarray(box))
    rc = 2 * float(r.max())
    setup = NeighborSetup(rc, 0.1 * rc, 1.5, periodic, n >= 64, build)
    grid_box = jnp.asarray(box) if periodic else jnp.asarray(np.ptp(x, 0) + rc if extent is None else extent)
    fns = setup.make_pair_list(space, grid_box, r, extent=extent)
    nb = allocate(fns, jnp.asarray(pos), jnp.asarray(box if alloc_box is None else alloc_box), periodic)
    upd = jax.jit(lambda p, nb: fns.update(p, nb, box=jnp.asarray(box) if periodic else None))(jnp.asarray(pos), nb)
    return nb, upd, fns


@pytest.mark.parametrize("where", ["sheared_cell", "free_domain", "free_no_domain"])
@pytest.mark.parametrize("dim", [2, 3])
def test_binned_pairs_are_the_brute_force_pairs(dim, where, n=1000):
    rows, x, r = relaxed_packing(n, dim, 0.5, seed=7 + dim, iters=0, box_rows=SHEARED[dim])
    box = np.asarray(rows, float).T if where == "sheared_cell" else None
    extent = (np.max(x, 0) + 1e-3) if where == "free_domain" else None
    if where == "free_domain":
        x = x - np.min(x, 0)
    nb, upd, fns = lists(x, r, box, "binned", extent=extent)
    expected = brute_pairs(x, r, fns.skin, box)
    assert len(expected) > n // 2
    assert pair_set(nb, n) == expected
    assert pair_set(upd, n) == expected
    assert int(upd.error.code) == 0 and not bool(upd.overflow)
    assert all(g >= 3 for g in nb.grid.cells), nb.grid.cells          # a real grid, not one cell


@pytest.mark.parametrize("dim", [2, 3])
def test_a_scene_too_small_for_three_cells_a_side_is_one_cell(dim):
    n = {2: 5, 3: 12}[dim]
    rows, x, r = relaxed_packing(n, dim, 0.5, seed=1, iters=0, box_rows=SHEARED[dim])
    box = np.asarray(rows, float).T
    nb, upd, fns = lists(x, r, box, "binned")
    assert nb.grid.cells == (1,) * dim
    assert pair_set(upd, n) == brute_pairs(x, r, fns.skin, box)


def test_particles_far_outside_the_domain_wrap_into_its_cells():
    """A free-space scene whose domain covers only part of the particles (e.g. grains parked below a
    silo, or grains that escaped): cells wrap, so every pair is still found."""
    _, x, r = relaxed_packing(400, 2, 0.5, seed=3, iters=0, box_rows=SHEARED[2])
    x = x - np.min(x, 0)
    far = x.copy()
    far[::7] += np.array([13.7, -29.1])          # a seventh of them far away, in clusters that still touch
    extent = np.max(x, 0) / 2                     # and the domain only a quarter of the original area
    nb, upd, fns = lists(far, r, None, "binned", extent=extent)
    expected = brute_pairs(far, r, fns.skin)
    assert pair_set(nb, len(r)) == expected == pair_set(upd, len(r))


def test_an_elongated_cell_splits_only_its_long_axes():
    """A periodic cell 20 r_list long and 2 r_list across: the short axis is one cell."""
    rng = np.random.default_rng(0)
    r = np.full(300, 0.5)
    box = np.diag([22.0 * 1.1, 2.0 * 1.1, 12.0 * 1.1])
    x = rng.random((300, 3)) @ box.T
    nb, upd, fns = lists(x, r, box, "binned")
    assert nb.grid.cells[1] == 1 and nb.grid.cells[0] >= 3 and nb.grid.cells[2] >= 3
    assert pair_set(upd, 300) == brute_pairs(x, r, fns.skin, box)


@pytest.mark.parametrize("cells", [(3, 3), (5, 1), (3, 3, 3), (4, 1, 7), (1, 1, 1)])
def test_half_stencil_sees_each_pair_of_neighbouring_cells_once(cells):
    h = binned.half_stencil(cells)
    assert tuple(h[0]) == (0,) * len(cells)
    axes = [(-1, 0, 1) if g >= 3 else (0,) for g in cells]
    full = set(itertools.product(*axes))
    half = {tuple(o) for o in h[1:]}
    assert half | {tuple(-v for v in o) for o in half} | {(0,) * len(cells)} == full
    assert not half & {tuple(-v for v in o) for o in half}


def test_error_bits_fire_when_the_list_cannot_hold_its_pairs():
    pec = partition.PartitionErrorCode
    rows, x, r = relaxed_packing(800, 3, 0.5, seed=5, iters=0, box_rows=SHEARED[3])
    box = np.asarray(rows, float).T
    nb, upd, fns = lists(x, r, box, "binned")
    pos = jnp.asarray(np.linalg.solve(box, x.T).T % 1.0)
    assert int(upd.error.code) == 0 and not bool(upd.overflow)
    update = jax.jit(lambda p, nb, b: fns.update(p, nb, box=b))
    # the box compressed by 20 %: the cells are narrower than the list radius across
    squeezed = update(pos, nb, jnp.asarray(0.8 * box))
    assert int(squeezed.error.code) & int(pec.CELL_SIZE_TOO_SMALL)
    # a cell capacity below the fullest cell
    import dataclasses
    tight = dataclasses.replace(nb, grid=dataclasses.replace(nb.grid, max_occupancy=1))
    assert int(update(pos, tight, jnp.asarray(box)).error.code) & int(pec.CELL_LIST_OVERFLOW)
    # a pair capacity below the pair count: the list's own overflow
    small = dataclasses.replace(nb, idx=nb.idx[:, : nb.idx.shape[1] // 2])
    assert bool(update(pos, small, jnp.asarray(box)).overflow)


@pytest.mark.parametrize("build", ["binned", "jax_md"])
def test_error_bits_stay_set_after_a_rebuild_that_fits(build):
    """An overflow at one rebuild is remembered by the next, which fits again: pairs were missed in
    between, and the runner looks at the bits only at records (a list whose bits reset let a long
    record interval run on with missing contacts; the run: ``test_stability.py``, slow)."""
    import dataclasses
    pec = partition.PartitionErrorCode
    rows, x, r = relaxed_packing(800, 3, 0.5, seed=5, iters=0, box_rows=SHEARED[3])
    box = np.asarray(rows, float).T
    periodic = build == "binned"            # jax-md's build in free space (its cells want a diagonal box)
    nb, upd, fns = lists(x, r, box if periodic else None, build)
    pos = jnp.asarray(np.linalg.solve(box, x.T).T % 1.0) if periodic else jnp.asarray(x)
    b = jnp.asarray(box) if periodic else None
    update = jax.jit(lambda p, nb: fns.update(p, nb, box=b))
    assert int(upd.error.code) == 0 and not bool(upd.overflow)
    # the list's own overflow at half its slots
    small = dataclasses.replace(nb, idx=nb.idx[:, : nb.idx.shape[1] // 2])
    assert bool(update(pos, small).overflow)
    # a list that overflowed at its last rebuild, rebuilt where its pairs fit: still flagged
    assert not bool(update(pos, nb).overflow)
    assert bool(update(pos, dataclasses.replace(nb, overflow=jnp.asarray(True))).overflow)
    if periodic:   # the grid's own bits too
        squeezed = jax.jit(lambda p, nb, bb: fns.update(p, nb, box=bb))(pos, nb, jnp.asarray(0.8 * box))
        assert int(squeezed.error.code) & int(pec.CELL_SIZE_TOO_SMALL)
        assert int(update(pos, squeezed).error.code) & int(pec.CELL_SIZE_TOO_SMALL)


def test_a_run_on_the_binned_list_is_the_run_on_jax_mds_list():
    """A frictional 3D packing relaxing in a sheared periodic cell for 400 steps with rebuilds: the two
    builds give the same contacts at every record and positions equal to round-off (the pair order,
    and so the order of each particle's force sum, differs)."""
    rows, x, r = relaxed_packing(300, 3, 0.58, seed=11, iters=0, box_rows=SHEARED[3])
    mats = glass(friction=0.3, restitution=0.5, young_modulus=1.0e8)
    outs = {}
    for build in ("jax_md", "binned"):
        sc = make_scene(dim=3, position=x, radius=r, species=[0] * len(r), materials=mats, species_names=["glass"],
                        box_rows=rows, damping=20.0, neighbor_build=build)
        outs[build] = run(sc, 400, 50, progress=False)
    a, b = outs["jax_md"], outs["binned"]
    assert a.scene.setup.build == "jax_md" and b.scene.setup.build == "binned"
    assert int(b.scene.state.rebuilds) > 0
    np.testing.assert_array_equal(a.history["contacts"], b.history["contacts"])
    err = np.max(np.abs(np.asarray(a.scene.state.position) - np.asarray(b.scene.state.position)))
    assert err < 1e-9, err   # fractional coordinates: 1e-9 of the cell, about 1e-8 of a radius


CLASSIC_EMITTERS = "--xla_cpu_use_fusion_emitters=false"


def test_a_batch_on_binned_lists_is_its_members_run_alone(request):
    """Two members (friction 0.1 and 0.5) batched on binned lists, 300 steps with rebuilds: each member's
    state is bitwise that of the member run alone on the batch's list structure (the rebuild under
    ``vmap`` prunes with each member's own radii and bins on the shared cells).

    Checked under XLA's default CPU emitters, the library's, in a process of its own: with the
    classic emitters the suite compiles with (tests/conftest.py) the batched and the single program
    can fuse a multiply-add into an FMA differently (seen on an AVX-512 CPU, AMD family 26: the
    integrator's velocity differs by one rounding from the second step on, positions by 1e-13 after
    300 steps)."""
    if CLASSIC_EMITTERS in os.environ.get("XLA_FLAGS", ""):
        env = dict(os.environ, XLA_FLAGS=os.environ["XLA_FLAGS"].replace(CLASSIC_EMITTERS, "").strip()
                   + " --xla_cpu_use_fusion_emitters=true")
        proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-n", "0",
                               request.node.nodeid], env=env, capture_output=True, text=True,
                              cwd=os.path.join(os.path.dirname(__file__), ".."), timeout=600)
        assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
        assert "1 passed" in proc.stdout, proc.stdout[-2000:]
        return
    from jaxdem.engine.ensemble import Batch, run_batch
    rows, x, r = relaxed_packing(200, 3, 0.58, seed=12, iters=0, box_rows=SHEARED[3])
    scenes = [make_scene(dim=3, position=x, radius=r, species=[0] * len(r), species_names=["glass"],
                         materials=glass(friction=mu, restitution=0.5, young_modulus=1.0e8), box_rows=rows,
                         damping=20.0, neighbor_build="binned") for mu in (0.1, 0.5)]
    batch = Batch.of(scenes)
    out = run_batch(batch, 300, 50, progress=False)
    finals = []
    for k in range(2):
        alone = run(batch.member(k), 300, 50, progress=False)
        assert int(alone.scene.state.rebuilds) > 0
        mine = out.members[k].scene.state
        np.testing.assert_array_equal(np.asarray(mine.position), np.asarray(alone.scene.state.position))
        np.testing.assert_array_equal(np.asarray(mine.pair_history), np.asarray(alone.scene.state.pair_history))
        finals.append(np.asarray(mine.position))
    assert np.max(np.abs(finals[0] - finals[1])) > 0     # the members differ


@pytest.mark.parametrize("cells", [(5, 4, 3), (3, 6), (4, 1), (3, 1, 5), (1, 1, 1)])
def test_a_run_is_the_three_cells_around_a_particles_cell(cells):
    """The laid-out rows (ghost copies of a row's end cells at both ends): the run of every cell
    holds exactly the particles of the three cells around it along the last axis, periodic
    neighbours included (the whole row when the last axis is one cell)."""
    rng = np.random.default_rng(len(cells) * 10 + cells[-1])
    d = len(cells)
    n = 40 * int(np.prod(cells))
    u = jnp.asarray(rng.random((n, d)))
    scale = jnp.asarray([float(g) for g in cells])
    runs = binned.sort_into_runs(u, cells, scale, pad=4)
    c = np.minimum(np.floor(np.asarray(u) * np.asarray(cells)).astype(int), np.asarray(cells) - 1)
    g_last = cells[-1]
    rows = np.ravel_multi_index(tuple(c[:, :-1].T), cells[:-1]) if d > 1 else np.zeros(n, int)
    ext = np.asarray(runs.ext)
    assert np.sum(ext < n) == n + (np.sum((c[:, -1] == 0) | (c[:, -1] == g_last - 1)) if g_last >= 3 else 0)
    for r in range(int(np.prod(cells[:-1]))):
        for cl in range(g_last):
            b, e = binned.run_bounds(runs, jnp.int32(r), jnp.int32(cl), g_last)
            got = sorted(ext[int(b):int(e)].tolist())
            near = {(cl + k) % g_last for k in (-1, 0, 1)} if g_last >= 3 else {0}
            want = sorted(np.flatnonzero((rows == r) & np.isin(c[:, -1], list(near))).tolist())
            assert got == want, (r, cl)


@pytest.mark.parametrize("dim,where", [(2, "sheared_cell"), (3, "sheared_cell"), (3, "free_domain"),
                                       (2, "free_no_domain"), (3, "far_outside"), (2, "one_cell")])
def test_the_host_search_gives_the_xla_programs_list_entry_for_entry(dim, where):
    """The compiled host loop (space.binned_host) and the XLA program walk the same runs in the same
    order: the allocation's list, the update's list, its slot map, its error bits and its overflow
    flag are equal, in the allocated cells and in a box squeezed below them (CELL_SIZE_TOO_SMALL)."""
    import copy
    n = 12 if where == "one_cell" else 800
    rows, x, r = relaxed_packing(n, dim, 0.5, seed=21 + dim, iters=0, box_rows=SHEARED[dim])
    box = np.asarray(rows, float).T if where in ("sheared_cell", "one_cell") else None
    extent = None
    if where in ("free_domain", "far_outside"):
        x = x - np.min(x, 0)
        extent = np.max(x, 0) + 1e-3
    if where == "far_outside":
        x[::5] += np.array([13.7, -29.1, 4.2][:dim])
        extent = extent / 2
    nb, _, fns = lists(x, r, box, "binned", extent=extent)
    assert fns.host                                    # on the CPU with numba: the host search
    xla = copy.copy(fns)
    xla.host = False
    periodic = box is not None
    pos = jnp.asarray(np.linalg.solve(box, x.T).T % 1.0 if periodic else x)
    allocated = {name: f.allocate(pos, jnp.asarray(box) if periodic else None) for name, f in
                 (("host", fns), ("xla", xla))}
    for field in ("idx", "slots"):
        np.testing.assert_array_equal(np.asarray(getattr(allocated["host"], field)),
                                      np.asarray(getattr(allocated["xla"], field)), err_msg=field)
    update = {name: jax.jit(lambda p, nb, b, f=f: f.update(p, nb, box=b)) for name, f in
              (("host", fns), ("xla", xla))}
    boxes = [None] if not periodic else [jnp.asarray(box), jnp.asarray(0.8 * box)]
    for b in boxes:
        out = {name: u(pos, nb, b) for name, u in update.items()}
        h, a = out["host"], out["xla"]
        np.testing.assert_array_equal(np.asarray(h.idx), np.asarray(a.idx))
        np.testing.assert_array_equal(np.asarray(h.slots), np.asarray(a.slots))
        assert int(h.grid.error.code) == int(a.grid.error.code) and bool(h.overflow) == bool(a.overflow)
        if b is None or b is boxes[0]:
            assert int(h.error.code) == 0 and not bool(h.overflow)
        elif nb.grid.cells != (1,) * dim:
            assert int(h.error.code) & int(partition.PartitionErrorCode.CELL_SIZE_TOO_SMALL)
    # a run capacity below the longest run: both flag the overflow
    import dataclasses
    tight = dataclasses.replace(nb, grid=dataclasses.replace(nb.grid, max_occupancy=1))
    codes = [int(u(pos, tight, boxes[0]).error.code) for u in update.values()]
    assert codes[0] == codes[1] and codes[0] & int(partition.PartitionErrorCode.CELL_LIST_OVERFLOW)
