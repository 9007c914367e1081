"""Neighbor lists against brute force, and tangential history across rebuilds.

* In sheared (upper-triangular) periodic cells, 2D and 3D, the active contacts
  (pairs.active of the force evaluation) are exactly the overlapping pairs of an
  O(N²) numpy check over all 3^d periodic images: statically on a random overlapping
  configuration, and at every record of a run that compacts the cell by 20 % while
  particles move (the runner reallocates when the cells become too small).
* A loaded tangential spring survives a neighbor rebuild that moves its slot, and
  ``remap_pair_history`` equals a dict-based remap on random pair sets (N large
  enough that an i·N + j key would overflow int32).
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdem.engine import make_scene, run
from jaxdem.engine.forces import evaluate
from jaxdem.engine.servo import strain_rate_control
from jaxdem.space.neighbors import remap_pair_history

from test_physics_common import XLA_BUG, brute_force_contacts, glass, relaxed_packing, xla_dot_reduce_is_correct

SHEARED = {2: [[1.0, 0.0], [0.3, 1.0]],
           3: [[1.0, 0.0, 0.0], [0.2, 1.0, 0.0], [0.1, -0.15, 1.0]]}
N = {2: 100, 3: 200}   # >= 64: jaxdem asks for a cell list (jax-md uses all pairs below ~4 cells a side)


def _active_pairs(scene, state=None):
    state = scene.state if state is None else state
    c = jax.jit(functools.partial(evaluate, scene.features, scene.space))(scene.params, state)
    p = c.pairs
    act = np.asarray(p.active)
    i, j = np.asarray(p.i)[act], np.asarray(p.j)[act]
    branch = np.asarray(p.branch)[act]
    return {(int(a), int(b)): br for a, b, br in zip(i, j, branch)}


def _assert_pairs_sorted_by_j(idx, n):
    idx = np.asarray(idx)
    count = int(np.sum(idx[0] < n))
    assert count > 0 and np.all(idx[:, count:] == n)          # pairs first, then padding
    i, j = idx[:, :count]
    assert np.all(i < j) and np.all(np.diff(j) >= 0)


@pytest.mark.parametrize("periodic", [True, False], ids=["sheared_cell", "free_space"])
@pytest.mark.parametrize("dim", [2, 3])
def test_pair_list_runs_over_its_second_ends_in_order(dim, periodic):
    """The documented layout of the pair list: pairs i < j sorted by j (jax-md's sparse
    order) in the first slots, padding after them (the contact passes stop at the first
    padded slot), with a cell list and without (small scenes: all pairs)."""
    for n in (N[dim], 20):
        rows, x, r = relaxed_packing(n, dim, 0.5, seed=40 + dim, iters=0, box_rows=SHEARED[dim])
        sc = make_scene(dim=dim, position=x, radius=r, species=[0] * len(r), materials=glass(),
                        species_names=["glass"], box_rows=rows if periodic else None)
        _assert_pairs_sorted_by_j(sc.state.neighbors.idx, n)


@functools.lru_cache(maxsize=None)
def sheared_cell_scene(dim: int):
    """Random (unrelaxed) centres at solid fraction 0.5 in a sheared cell (built once per worker)."""
    rows, x, r = relaxed_packing(N[dim], dim, 0.5, seed=20 + dim, iters=0, box_rows=SHEARED[dim])
    sc = make_scene(dim=dim, position=x, radius=r, species=[0] * len(r), materials=glass(),
                    species_names=["glass"], box_rows=rows)
    return rows, r, sc


#: tests that share sheared_cell_scene(3) run on one worker, so that it is built once
SHEARED_3D = pytest.mark.xdist_group("sheared_cell_3d")


@SHEARED_3D
def test_allocation_prunes_as_the_traced_update_does():
    """The allocation's prune (the distances compiled, the packing on the host) and its host slot
    map give bitwise the lists of the prune and slot map that the traced update runs (radii and
    skin constants there, arguments here), at the allocation's own capacity and width and at
    tighter ones (which drop pairs, and slots)."""
    import jaxdem.space.neighbors as nb
    _, r, sc = sheared_cell_scene(3)
    fns, st = sc.neighbor_fns, sc.state
    grid, cap = st.neighbors.grid, st.neighbors.idx.shape[1]
    radius = jnp.asarray(fns.radius, st.position.dtype)
    n = len(r)
    keep = np.asarray(nb._in_reach_jit(fns.displacement, grid.idx, st.position, st.box, radius, fns.skin))
    for capacity in (cap, cap // 2):
        traced = jax.jit(lambda g, x, b: fns._prune(g, x, b, capacity))(grid.idx, st.position, st.box)
        np.testing.assert_array_equal(np.asarray(traced[0]), nb.pack_kept(np.asarray(grid.idx), keep, n, capacity))
        assert int(traced[1]) == int(keep.sum())
    assert int(traced[1]) > cap // 2  # the tighter capacity dropped pairs: both paths drop the same ones
    width = st.neighbors.slots.shape[1]
    for w in (width, width // 2):
        traced = jax.jit(lambda i: nb.slot_map(i, n, w))(st.neighbors.idx)
        host = nb.slot_map_host(np.asarray(st.neighbors.idx), n, w)
        np.testing.assert_array_equal(np.asarray(traced[0]), host[0])
        assert bool(traced[1]) == host[1] == (w < nb.max_degree(np.asarray(st.neighbors.idx), n))


@pytest.mark.parametrize("dim", [2, pytest.param(3, marks=SHEARED_3D)])
def test_the_compiled_allocation_is_jax_mds_allocation(dim):
    """jax-md's ``allocate`` (eager, some 75 small programs) and ours (sizes counted on the host,
    the list built by jax-md's ``update`` in one program) give the same list: the same pairs in
    the same order, capacities, cell size and error bits. In a sheared periodic cell (as it is, and
    compressed by 20 % with extra capacity), and in free space: with cells in 3D, with too few
    spheres for cells in 2D; a minimum candidate count only pads the list."""
    rng = np.random.default_rng(3 + dim)
    n = 300 if dim == 3 else 40     # a loose cloud in free space: cells in 3D; below 64 spheres none
    x, r = rng.uniform(0, 0.1, (n, dim)), rng.uniform(0.002, 0.003, n)
    scenes = [(sheared_cell_scene(dim)[2], True),
              (make_scene(dim=dim, position=x, radius=r, species=[0] * n, materials=glass(),
                          species_names=["glass"], domain=[0.1] * dim), False)]
    cells = 0
    for sc, periodic in scenes:
        fns, st = sc.neighbor_fns, sc.state
        for box, extra in ((st.box, 0), (st.box * 0.8, 2)) if periodic else ((None, 0), (None, 3)):
            kw = {} if box is None else {"box": box}
            ref = fns.grid_fns.allocate(st.position, extra_capacity=extra, **kw)
            ours = fns._allocate_grid(st.position, box, extra)
            np.testing.assert_array_equal(np.asarray(ours.idx), np.asarray(ref.idx))
            assert (ours.max_occupancy, ours.cell_list_capacity) == (ref.max_occupancy, ref.cell_list_capacity)
            assert int(ours.error.code) == int(ref.error.code)
            assert (ref.cell_size is None) == (ours.cell_size is None)
            if ref.cell_size is not None:
                np.testing.assert_array_equal(np.asarray(ours.cell_size), np.asarray(ref.cell_size))
            cells += ref.cell_list_capacity is not None
        box0 = st.box if periodic else None
        base = fns._allocate_grid(st.position, box0, 0)
        padded = fns._allocate_grid(st.position, box0, 0, min_occupancy=base.max_occupancy + 7)
        m = base.max_occupancy
        assert padded.max_occupancy == m + 7
        np.testing.assert_array_equal(np.asarray(padded.idx)[:, :m], np.asarray(base.idx))
        assert (np.asarray(padded.idx)[:, m:] == st.position.shape[0]).all()
    assert cells >= 2   # cell lists were compared, not only all-pairs lists
    assert cells >= 2   # cell lists were compared, not only all-pairs lists


def _pair_set(pairs, n):
    idx = np.asarray(pairs.idx)
    return {(int(i), int(j)) for i, j in idx.T if i < n}


def test_reallocations_keep_every_pair_on_the_ladder_of_sizes_and_one_structure():
    """A reallocation's list holds exactly the pairs of the list it replaces, with every size on
    the ladder (``ladder_size``): from two capacities too small for the pairs (grown in place,
    no allocation), and twice after cells too small (a new allocation each time), where the two
    results must have one static structure (jax-md's cell-list closures, kept in the list's
    static fields, are shared): a compiled step serves both."""
    from jaxdem.engine.reallocation import reallocate
    from jaxdem.space.neighbors import PAIR_LIST_OVERFLOW, error_bits, ladder_size, resize, sizes
    _, r, sc = sheared_cell_scene(2)
    st, n = sc.state, len(r)
    want = _pair_set(st.neighbors, n)
    assert len(want) > 50
    for cap in (len(want) * 2 // 3, len(want) * 3 // 4):
        short = resize(sc.neighbor_fns, st.neighbors, st.position, st.box, capacity=cap)
        assert error_bits(short) & PAIR_LIST_OVERFLOW
        _, new = reallocate(sc, st.set(neighbors=short, pair_history=st.pair_history[:cap]), PAIR_LIST_OVERFLOW)
        assert error_bits(new.neighbors) == 0 and _pair_set(new.neighbors, n) == want
        assert all(v == ladder_size(v) for v in sizes(new.neighbors).values() if v is not None), sizes(new.neighbors)
        assert new.pair_history.shape[0] == new.neighbors.idx.shape[1]
    (_, a), (_, b) = reallocate(sc, st, 4), reallocate(sc, st, 4)
    for new in (a, b):
        assert error_bits(new.neighbors) == 0 and _pair_set(new.neighbors, n) == want
        assert all(v == ladder_size(v) for v in sizes(new.neighbors).values() if v is not None)
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    assert jax.tree.map(jnp.shape, a) == jax.tree.map(jnp.shape, b)


@pytest.mark.parametrize("dim", [2, pytest.param(3, marks=SHEARED_3D)])
def test_contacts_match_brute_force_in_sheared_cell(dim):
    """Random (unrelaxed) centres at solid fraction 0.5: many overlaps, all images."""
    rows, r, sc = sheared_cell_scene(dim)
    assert sc.setup.use_cell_list
    box = rows.T
    frac = np.asarray(sc.state.position)
    expected = brute_force_contacts(frac, box, r)
    found = _active_pairs(sc)
    assert len(expected) > N[dim] // 2
    assert set(found) == set(expected), XLA_BUG if not xla_dot_reduce_is_correct() else "lost contacts"
    for (i, j), br in found.items():  # branch vectors are the minimum images
        assert abs(r[i] + r[j] - np.linalg.norm(br) - expected[(i, j)]) < 1e-12 * r[i]


# 2D is the case that reallocates (cells too small for the compressed box): 1.5 min, slow; the binned
# build (3D) reallocates too: its cells are sized for the box at the start
@pytest.mark.parametrize("dim,build", [pytest.param(2, "jax_md", marks=pytest.mark.slow), (3, "jax_md"),
                                       (3, "binned")])
def test_contacts_match_brute_force_during_compaction(dim, build):
    """Shrink a sheared cell by 20 % (linear) under strain-rate control; check every record."""
    reallocates = dim == 2 or build == "binned"
    phi0 = {2: 0.55, 3: 0.34}[dim]
    rows, x, r = relaxed_packing(N[dim], dim, phi0, seed=30 + dim, iters=300, box_rows=SHEARED[dim])
    mats = glass(friction=0.3, restitution=0.5, young_modulus=1.0e8)
    sc = make_scene(dim=dim, position=x, radius=r, species=[0] * len(r), materials=mats,
                    species_names=["glass"], box_rows=rows, damping=50.0, dt_factor=0.4,
                    alloc_box_factor=1.0 if reallocates else 0.75,  # the runner must reallocate
                    neighbor_build=build)
    sc = sc.with_features(deforming=True)
    steps = 1200
    rate = np.log(0.8) / (steps * float(sc.params.dt))  # L_kk < 0: shortening
    sc = dataclasses.replace(sc, params=sc.params.set(control=strain_rate_control(dim, rate, sc.dtype)))
    every = 60
    out = run(sc, steps, every, progress=False, trajectory_every=every)
    h, traj = out.history, out.trajectory
    final_box = np.asarray(out.scene.state.box)
    assert np.allclose(np.diag(final_box) / np.diag(rows.T), 0.8, rtol=1e-3)
    assert np.triu(final_box).tolist() == final_box.tolist()  # still upper triangular (sheared)
    counts = []
    for k in range(len(h["time"])):
        box = h["box"][k].T
        frac = np.linalg.solve(box, traj["position"][k].T).T
        counts.append(len(brute_force_contacts(frac, box, r)))
    counts = np.array(counts)
    print(f"{dim}D: contacts brute force {counts[:3]}...{counts[-3:]}, rebuilds {h['neighbor_rebuilds'][-1]}, "
          f"cells sized for {out.scene.info.get('neighbor_alloc', {}).get('box')}")
    assert counts[-1] > len(r)  # compacted into a contact network
    assert h["neighbor_rebuilds"][-1] > 0
    assert out.scene.setup.build == build
    if reallocates:  # the cells became too small for the compressed box: the runner reallocated them
        cell_box = np.asarray(out.scene.info["neighbor_alloc"]["box"])  # for a box more compressed than at start
        assert np.all(np.diag(cell_box) < np.diag(rows.T))
    # an active pair is an overlap (by jaxdem's own distance): equal counts at every record mean no lost pair
    np.testing.assert_array_equal(h["contacts"], counts,
                                  err_msg="" if xla_dot_reduce_is_correct() else XLA_BUG)
    # and explicitly, at the end (after the rebuilds, the list keeps its layout)
    end = out.scene
    if build == "jax_md":
        _assert_pairs_sorted_by_j(end.state.neighbors.idx, len(r))
    frac = np.asarray(end.state.position)
    assert set(_active_pairs(end)) == set(brute_force_contacts(frac, final_box, r))


def test_tangential_history_survives_forced_rebuild():
    """Load a sticking contact, then force a rebuild that moves its neighbor slot."""
    R = 1.0e-3
    d = 2 * R - 2e-6  # pair (3, 4) overlaps by 2 µm
    pos = np.array([[0.0, 0.0, 0.0], [2.5 * R, 0.0, 0.0], [0.0, 2.5 * R, 0.0],
                    [0.03, 0.0, 0.0], [0.03 + d, 0.0, 0.0]])
    vel = np.zeros_like(pos)
    vel[3] = [0.0, 0.01, 0.0]  # shear the contact (3, 4)
    sc = make_scene(dim=3, position=pos, radius=[R] * 5, species=[0] * 5, materials=glass(friction=0.5),
                    species_names=["glass"], velocity=vel, dt=1e-8, skin_ratio=0.3)  # (0, 1), (0, 2) listed
    step = jax.jit(sc.step_fn())
    ev = jax.jit(functools.partial(evaluate, sc.features, sc.space))

    def slot_and_ft(state):
        c = ev(sc.params, state)
        i, j = np.asarray(c.pairs.i), np.asarray(c.pairs.j)
        k = int(np.flatnonzero((i == 3) & (j == 4))[0])
        assert bool(c.pairs.active[k])
        return k, np.asarray(c.pairs.tangential_force[k]), float(c.pairs.normal_force[k])

    state = sc.state
    for _ in range(30):
        state = step(sc.params, state)
    slot0, ft0, fn0 = slot_and_ft(state)
    assert 0 < np.linalg.norm(ft0) < 0.5 * 0.5 * fn0  # loaded and sticking (|F_t| well below mu F_n)

    # (a) particle 0 jumps away: its pairs (0, 1), (0, 2) leave the list and (3, 4) moves slot
    jump = np.asarray(state.velocity).copy()
    jump[0] = [0.0, 0.0, 0.1 / float(sc.params.dt)]
    a = step(sc.params, state.set(velocity=jnp.asarray(jump)))
    # (b) the same step without the jump: no rebuild
    b = step(sc.params, state)
    assert int(a.rebuilds) == int(state.rebuilds) + 1 and int(b.rebuilds) == int(state.rebuilds)
    for _ in range(20):  # keep loading the spring in both
        a = step(sc.params, a.set(velocity=a.velocity.at[0].set(0.0)))
        b = step(sc.params, b)
    slot_a, ft_a, _ = slot_and_ft(a)
    slot_b, ft_b, _ = slot_and_ft(b)
    assert slot_a != slot_b
    assert np.linalg.norm(ft_b) > 1.2 * np.linalg.norm(ft0)  # still loading
    np.testing.assert_allclose(ft_a, ft_b, rtol=1e-12, atol=1e-12 * np.linalg.norm(ft_b))


def test_xla_cpu_fused_dot_reduce_is_correct():
    """The backend itself: jax-md neighbor lists rely on this pattern (see XLA_BUG)."""
    assert xla_dot_reduce_is_correct(), XLA_BUG


def _dict_remap(old_idx, old_hist, new_idx, n):
    table = {(int(i), int(j)): h for i, j, h in zip(old_idx[0], old_idx[1], old_hist) if i < n}
    out = np.zeros((new_idx.shape[1],) + old_hist.shape[1:])
    for k, (i, j) in enumerate(zip(new_idx[0], new_idx[1])):
        if i < n and (int(i), int(j)) in table:
            out[k] = table[(int(i), int(j))]
    return out


def _random_pairs(rng, n, count):
    count = min(count, n * (n - 1) // 2)
    pairs = set()
    while len(pairs) < count:
        i, j = sorted(rng.integers(0, n, 2))
        if i != j:
            pairs.add((int(i), int(j)))
    return list(pairs)


@pytest.mark.parametrize("n", [5, 60_000])
def test_remap_pair_history_matches_dict_remap(n):
    rng = np.random.default_rng(n)
    cap_old, cap_new = (10, 12) if n == 5 else (300, 400)
    remap = jax.jit(remap_pair_history, static_argnums=3)
    for trial in range(5):
        n_old = min(cap_old - 2, n * (n - 1) // 2 - 2)
        old = _random_pairs(rng, n, n_old)
        keep = [old[k] for k in rng.permutation(len(old))[: len(old) // 2]]
        fresh = [p for p in _random_pairs(rng, n, cap_new) if p not in set(old)]
        new = keep + fresh[: cap_new - len(keep) - 3]
        new = [new[k] for k in rng.permutation(len(new))]

        def pad(pairs, cap):
            arr = np.full((2, cap), n, np.int32)
            arr[:, :len(pairs)] = np.array(pairs, np.int32).T
            return arr

        old_idx, new_idx = pad(old, cap_old), pad(new, cap_new)
        perm = rng.permutation(cap_old)  # padding anywhere, not only at the end
        old_idx = old_idx[:, perm]
        hist = rng.normal(size=(cap_old, 3))
        got = np.asarray(remap(jnp.asarray(old_idx), jnp.asarray(hist), jnp.asarray(new_idx), n))
        want = _dict_remap(old_idx, hist, new_idx, n)
        np.testing.assert_array_equal(got, want)
        assert np.count_nonzero(np.any(want != 0, axis=1)) == len(keep)


@pytest.mark.parametrize("x64", [True, False], ids=["x64", "x32"])
def test_slot_map_is_the_stable_grouping_of_slot_ends(x64):
    """The slot map lists, for each particle, the slot ends it owns in slot order; the packed
    integer-key sort and the two-operand sort agree with numpy's stable argsort, with and without
    64-bit integers (float32 scenes run without x64: the packed keys must then not overflow)."""
    from jaxdem.space.neighbors import slot_map, sort_by_owner
    rng = np.random.default_rng(5)
    n, c, width = 50, 120, 12
    i = rng.integers(0, n, c)
    j = rng.integers(0, n, c)
    i, j = np.minimum(i, j), np.maximum(i, j)
    i[-15:] = n
    j[-15:] = n  # padding slots
    idx = np.stack([i, j]).astype(np.int32)
    owner = idx.reshape(-1)
    with jax.enable_x64(x64):
        for packed in (True, False):
            s, order = sort_by_owner(jnp.asarray(owner), n, packed=packed)
            np.testing.assert_array_equal(np.asarray(order), np.argsort(owner, kind="stable"))
            np.testing.assert_array_equal(np.asarray(s), owner[np.argsort(owner, kind="stable")])
        slots, too_many = slot_map(jnp.asarray(idx), n, width)
        slots = np.asarray(slots)
    from jaxdem.space.neighbors import slot_map_host
    host = slot_map_host(idx, n, width)
    np.testing.assert_array_equal(host[0], slots)   # the allocation's NumPy slot map: the same codes
    assert not bool(too_many) and not host[1]
    for p in range(n):
        ends = [k for k in range(2 * c) if owner[k] == p]  # ends i (k < C) then ends j, in slot order
        codes = [k if k < c else -(k - c) - 1 for k in ends]  # end j of slot s is ~s
        row = slots[p]
        assert row[:len(codes)].tolist() == codes
        assert (row[len(codes):] == c - 1).all()  # empty entries point at the last slot, a padded one
    assert idx[0, -1] == n
    with jax.enable_x64(x64):
        _, too_many = slot_map(jnp.asarray(idx), n, 1)
    assert bool(too_many)  # a particle with two slots does not fit a width of 1
    # ids so large that packed keys id × m + position overflow int32: the automatic choice must cope
    big_n = 10_000_000
    big = rng.integers(0, big_n + 1, 4000).astype(np.int32)
    with jax.enable_x64(x64):
        s, order = sort_by_owner(jnp.asarray(big), big_n)
    np.testing.assert_array_equal(np.asarray(order), np.argsort(big, kind="stable"))


@pytest.mark.parametrize("fractions", [(0.7, 0.85), pytest.param((0.2, 0.4), marks=pytest.mark.slow)],
                         ids=["prefix", "whole"])
def test_prefix_evaluation_gives_the_forces_of_the_whole_list(monkeypatch, fractions):
    """Running the contact law on a prefix of the slots (large lists) changes forces, moments and
    history by round-off only (XLA fuses arrays of another length differently). The prefix is
    the jax.numpy pass's (the fused loops skip the padding by themselves and ignore it), so the
    scene runs that pass. With the threshold lowered to this small scene, evaluate's lax.switch
    must take the 0.7 prefix (the list's pairs fill ~2/3 of it) or, when every prefix is too
    short, the whole list: the branch taken reports its slot count from inside the switch, and
    both agree with the plain whole-list evaluation."""
    import jaxdem.engine.forces as forces
    rows, x, r = relaxed_packing(300, 3, 0.62, seed=41, iters=200)
    rng = np.random.default_rng(42)
    sc = make_scene(dim=3, position=x, radius=r, species=[0] * len(r), materials=glass(friction=0.5),
                    species_names=["glass"], velocity=rng.normal(0.0, 0.05, x.shape),
                    angular_velocity=rng.normal(0.0, 50.0, x.shape), dt=2e-7, box_rows=rows, pair_kernel="xla")
    assert not sc.features.fused_pairs
    state = run(sc, 200, record_every=200, progress=False).scene.state  # tangential history built up
    n, cap = len(r), state.neighbors.idx.shape[1]
    count = int(np.sum(np.asarray(state.neighbors.idx[0]) < n))
    assert 0.2 * cap < count < 0.7 * cap and float(jnp.max(jnp.abs(state.pair_history))) > 0
    whole = jax.jit(lambda p, s: evaluate(sc.features, sc.space, p, s))(sc.params, state)
    monkeypatch.setattr(forces, "PREFIX_MIN_SLOTS", 1)
    monkeypatch.setattr(forces, "PREFIX_FRACTIONS", fractions)
    sizes = forces.prefix_sizes(cap)
    assert len(sizes) == 3 and sizes[-1] == cap
    taken = []
    reference_sums = forces._reference_sums

    def reporting(features, space, contact_set, virial, params, state, size=None):
        jax.debug.callback(functools.partial(taken.append, size))   # runs only in the branch taken
        return reference_sums(features, space, contact_set, virial, params, state, size)

    monkeypatch.setattr(forces, "_reference_sums", reporting)
    part = jax.jit(lambda p, s: evaluate(sc.features, sc.space, p, s))(sc.params, state)
    jax.effects_barrier()
    expected = sizes[0] if fractions == (0.7, 0.85) else cap
    assert taken == [expected], (taken, sizes, count)
    assert (expected < cap) == (fractions == (0.7, 0.85))
    np.testing.assert_array_equal(np.asarray(whole.pairs.i), np.asarray(part.pairs.i))
    np.testing.assert_array_equal(np.asarray(whole.pairs.active), np.asarray(part.pairs.active))
    for name, a, b in [("force", whole.force, part.force), ("torque", whole.torque, part.torque),
                       ("pair_history", whole.pair_history, part.pair_history),
                       ("normal_force", whole.pairs.normal_force, part.pairs.normal_force)]:
        # the same arithmetic, fused differently for another array length: round-off only
        a, b = np.asarray(a), np.asarray(b)
        rel = np.max(np.abs(a - b)) / np.max(np.abs(a))
        print(f"{fractions}: {name} prefix vs whole list {rel:.1e}")
        assert rel < 2e-14, name   # measured at most 3.2e-15 (force; the rest bit for bit)
    assert float(jnp.max(jnp.abs(whole.torque))) > 0
