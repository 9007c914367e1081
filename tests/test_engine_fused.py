"""The fused CPU pair pass (``jaxdem.engine.fused``) against the ``jax.numpy`` pass.

Two code paths for one computation. ``tests/test_pair_passes.py`` compares them over a
pairwise covering of every feature switch on small random clusters; here, on dense random
overlapping packings with random velocities, spins and tangential histories (so that some
contacts slide and some stick, many slots per particle, many blocks of the fused loops),
every output of the force evaluation must agree to round-off, with walls beside the pairs
too, and the sums a time step asks for (with the virial) as well. Derivatives through a
run of steps and batched (``vmap``) evaluation must agree, a switched-off feature's inputs
are never read, the kernel's operand tables are what it unpacks, and ``run.pair_kernel``
is validated.
"""
from __future__ import annotations

import ast
import functools
import inspect
import itertools
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdem.engine import Material, Wall, fused, make_scene
from jaxdem.engine.forces import evaluate
from jaxdem.engine.scene import use_fused_pairs
from jaxdem.io.config import ConfigError, validate_config
from jaxdem.measure.contacts import contact_virial

from test_physics_common import GLASS, relaxed_packing

pytestmark = pytest.mark.skipif(not fused.available(), reason="numba not installed")

CASES = {
    "3d_hertz": dict(dim=3),
    "2d_hertz_damped": dict(dim=2, restitution=0.7),
    "3d_deforming": dict(dim=3, deforming=True),
    "2d_deforming": dict(dim=2, deforming=True),
    "3d_float32": dict(dim=3, precision="float32"),
    "2d_walls_free_space": dict(dim=2, walls=True),
}
#: Dense packings and walls beside the pairs. Every switch against every other (law, dashpot,
#: tangential, rotation, deforming, periodic, species, dimension, precision, what is asked for)
#: is tests/test_pair_passes.py's, which replaced this test's one-switch-at-a-time cases.
FULL_CASES = ("3d_hertz", "2d_hertz_damped", "2d_walls_free_space")


def _scene(dim, model="hertz_mindlin", restitution=1.0, friction=0.4, rotation=True, deforming=False,
           two_species=False, precision="float64", walls=False, pair_kernel="xla", n=None, seed=3, tangential=True,
           rolling=False):
    n = n or (120 if dim == 2 else 150)
    rows, x, r = relaxed_packing(n, dim, 0.9 if dim == 2 else 0.66, seed=seed + dim, iters=0)
    mats = {"a": Material(**GLASS, friction=friction, restitution=restitution, rolling_friction=0.1)}
    names = ["a"]
    species = np.zeros(n, np.int32)
    if two_species:
        mats["b"] = Material(young_modulus=7e10, poisson_ratio=0.3, density=2500.0, friction=0.2,
                             restitution=restitution)
        names.append("b")
        species[::3] = 1
    kw = {}
    if walls:   # free space, a floor and a side wall cutting into the packing
        lo = x.min(0)
        kw["walls"] = [Wall(tuple(np.r_[0.0, lo[1] + 0.5 * r.mean()]), (0.0, 1.0), "a"),
                       Wall(tuple(np.r_[lo[0] + 0.5 * r.mean(), 0.0]), (1.0, 0.0), "rigid")]
        rows = None
    sc = make_scene(dim=dim, position=x, radius=r, species=species, materials=mats, species_names=names,
                    box_rows=rows, model=model, rotation=rotation, tangential=tangential, deforming=deforming,
                    precision=precision, pair_kernel=pair_kernel, rolling=rolling, **kw)
    rng = np.random.default_rng(seed)
    st = sc.state
    a = st.angular_velocity.shape
    dt = float(sc.params.dt)
    scale = 1e-3 * float(r.mean())   # tangential history ~ the normal forces' scale
    fn_scale = float(jnp.max(evaluate(sc.features, sc.space, sc.params, st).pairs.normal_force))
    # random histories on the pairs; padded slots hold zeros, as every rebuild leaves them
    history = 0.3 * fn_scale * rng.standard_normal(st.pair_history.shape)
    history[np.asarray(st.neighbors.idx[0]) >= n] = 0.0
    st = st.set(velocity=jnp.asarray(0.05 * rng.standard_normal(st.velocity.shape), sc.dtype),
                angular_velocity=jnp.asarray(50.0 * rng.standard_normal(a), sc.dtype),
                pair_history=jnp.asarray(history, sc.dtype))
    if deforming:
        st = st.set(strain_rate=jnp.asarray(0.02 / dt * scale / float(r.mean())
                                            * rng.standard_normal((dim, dim)), sc.dtype))
    return sc, st


def _both(sc, st):
    ref = jax.jit(functools.partial(evaluate, sc.features, sc.space))(sc.params, st)
    f = sc.with_features(fused_pairs=True).features
    got = jax.jit(functools.partial(evaluate, f, sc.space))(sc.params, st)
    return ref, got


@pytest.mark.parametrize("case", FULL_CASES)
def test_fused_pass_matches_reference(case):
    sc, st = _scene(**CASES[case])
    ref, got = _both(sc, st)
    tol = 2e-5 if sc.dtype == jnp.float32 else 1e-11
    p, q = ref.pairs, got.pairs
    valid = np.asarray(p.i) < sc.n
    assert np.array_equal(np.asarray(p.active), np.asarray(q.active))
    n_active = int(np.sum(np.asarray(p.active)))
    assert n_active > sc.n // 2                  # a real packing: many contacts
    if sc.features.tangential:
        sliding = np.asarray(p.active) & (np.linalg.norm(np.asarray(p.tangential_force), axis=1)
                                          >= 0.999 * np.asarray(p.friction) * np.asarray(p.normal_force))
        assert 0 < int(sliding.sum()) < n_active    # both sliding and sticking contacts are exercised
    for name in ("i", "j"):
        assert np.array_equal(np.asarray(getattr(p, name)), np.asarray(getattr(q, name)))
    for name in ("branch", "normal", "normal_force", "tangential_force"):
        a, b = np.asarray(getattr(p, name))[valid], np.asarray(getattr(q, name))[valid]
        assert np.max(np.abs(a - b)) <= tol * max(np.max(np.abs(a)), 1e-300), name
    for name in ("force", "torque", "pair_history", "wall_history", "wall_normal_force"):
        a, b = np.asarray(getattr(ref, name)), np.asarray(getattr(got, name))
        if a.size:
            assert np.max(np.abs(a - b)) <= tol * max(np.max(np.abs(a)), 1e-300), name
    if not sc.features.tangential or not sc.features.rotation:
        assert np.all(np.asarray(got.torque) == 0.0)


@pytest.mark.parametrize("case,virial", [("3d_deforming", True), ("2d_deforming", True), ("3d_float32", True),
                                          ("3d_hertz", False), ("3d_rolling", False)])
def test_fused_step_sums_match_reference(case, virial):
    """What a time step asks for (no contact set; the virial where the cell is servo-controlled):
    the fused pass's sums and virial equal the reference pass's, and the virial is Love's
    contact sum of the full contact set (``contact_virial``). A call that writes the contact set
    forms loop 2's terms from it (no packed rows): its sums and new histories are bitwise the
    step's."""
    sc, st = _scene(**{**CASES, "3d_rolling": dict(dim=3, rolling=True)}[case])
    f = sc.with_features(fused_pairs=True).features
    ref = jax.jit(functools.partial(evaluate, sc.features, sc.space, contact_set=False, virial=virial))(sc.params, st)
    got = jax.jit(functools.partial(evaluate, f, sc.space, contact_set=False, virial=virial))(sc.params, st)
    assert got.pairs is None and ref.pairs is None
    with_set = jax.jit(functools.partial(evaluate, f, sc.space, virial=virial))(sc.params, st)
    assert with_set.pairs is not None
    assert np.count_nonzero(np.asarray(with_set.torque)) > sc.n // 2
    for name in ("force", "torque", "pair_history", "pair_rolling") + (("virial",) if virial else ()):
        a, b = getattr(with_set, name), getattr(got, name)
        if a is not None:
            assert np.array_equal(np.asarray(a), np.asarray(b)), name
    tol = 2e-5 if sc.dtype == jnp.float32 else 1e-11
    names = ("force", "torque", "pair_history") + (("virial",) if virial else ())
    for name in names:
        a, b = np.asarray(getattr(ref, name)), np.asarray(getattr(got, name))
        assert np.max(np.abs(a - b)) <= tol * max(np.max(np.abs(a)), 1e-300), name
    if virial:
        full = jax.jit(functools.partial(evaluate, sc.features, sc.space))(sc.params, st)
        love = np.asarray(contact_virial(full.pairs))
        assert np.max(np.abs(love)) > 0
        np.testing.assert_allclose(np.asarray(got.virial), love, rtol=0, atol=tol * np.max(np.abs(love)))
    else:
        assert got.virial is None


def test_fused_results_do_not_depend_on_the_thread_count():
    """The loops are cut into pieces per thread, but every sum is taken in one fixed order
    (particle sums in slot-map order, the virial over whole blocks of slots in block order):
    one thread and two give the same bits."""
    import numba
    sc, st = _scene(dim=3, deforming=True, n=1500)
    f = sc.with_features(fused_pairs=True).features
    capacity = st.neighbors.idx.shape[1]
    cuts = [max(1, min(k * fused.CHUNKS_PER_THREAD, capacity // 512)) for k in (1, 2)]
    assert cuts[0] != cuts[1], cuts            # the two runs cut the loops into different pieces
    threads = numba.get_num_threads()
    out = []
    try:
        for k in (1, min(2, numba.config.NUMBA_NUM_THREADS)):
            numba.set_num_threads(k)
            ev = jax.jit(lambda p, s: evaluate(f, sc.space, p, s, contact_set=False, virial=True))  # traced anew
            out.append(ev(sc.params, st))
    finally:
        numba.set_num_threads(threads)
    if numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("one Numba thread only")
    for name in ("force", "torque", "pair_history", "virial"):
        np.testing.assert_array_equal(np.asarray(getattr(out[0], name)), np.asarray(getattr(out[1], name)), name)


def test_fused_gradients_match_reference():
    """d(kinetic energy after 30 steps)/d(friction, dt) through the fused and the reference pass."""
    sc, st = _scene(dim=3, restitution=0.8, n=80)

    def loss(features, friction, dt):
        params = sc.params.set(dt=dt, pairs=sc.params.pairs.set(friction=friction))
        step = sc.with_features(**{"fused_pairs": features}).step_fn()
        s = jax.lax.fori_loop(0, 30, lambda _, s: step(params, s), st)
        return jnp.sum(params.mass[:, None] * s.velocity**2) + jnp.sum(s.angular_velocity**2 / params.inv_inertia[:, None])

    args = (sc.params.pairs.friction, sc.params.dt)
    ref = jax.jit(jax.grad(functools.partial(loss, False), argnums=(0, 1)))(*args)
    got = jax.jit(jax.grad(functools.partial(loss, True), argnums=(0, 1)))(*args)
    for a, b in zip(ref, got):
        a, b = np.asarray(a), np.asarray(b)
        assert np.all(np.isfinite(a)) and np.max(np.abs(a)) > 0
        np.testing.assert_allclose(b, a, rtol=1e-8, atol=1e-12 * np.max(np.abs(a)))
    _, fwd = jax.jvp(functools.partial(loss, True), args, (jnp.ones_like(args[0]), jnp.zeros_like(args[1])))
    np.testing.assert_allclose(float(fwd), float(np.sum(np.asarray(ref[0]))), rtol=1e-8)


def test_fused_pass_under_vmap():
    """A batch of two (parameters, state) members gives each member its own forces, bit for
    bit those of the member alone; the members differ (another friction and damping, the
    velocities reversed) by far more than round-off, so a batch that gave every member the
    first one's results would fail."""
    sc, st = _scene(dim=2, restitution=0.7)
    f = sc.with_features(fused_pairs=True).features
    pt = sc.params.pairs
    p2 = sc.params.set(pairs=pt.set(friction=0.5 * pt.friction, damping=2.0 * pt.damping))
    st2 = st.set(velocity=-st.velocity)
    members = ((sc.params, st), (p2, st2))
    stack = lambda a, b: jnp.stack([a, b])
    params, batch = (jax.tree_util.tree_map(stack, *parts) for parts in zip(*members))
    ev = functools.partial(evaluate, f, sc.space)
    out = jax.jit(jax.vmap(ev))(params, batch)
    single = [jax.jit(ev)(*m) for m in members]
    for name in ("force", "torque", "pair_history"):
        for k in range(2):
            np.testing.assert_array_equal(np.asarray(getattr(out, name)[k]), np.asarray(getattr(single[k], name)))
        a, b = (np.asarray(getattr(one, name)) for one in single)
        apart = np.max(np.abs(a - b)) / np.max(np.abs(a))
        print(f"members differ in {name} by {apart:.2e} of its largest value")
        assert apart > 1e-3, name


def test_pair_kernel_choice():
    assert use_fused_pairs("xla") is False
    assert use_fused_pairs("auto") is (jax.default_backend() == "cpu")
    with pytest.raises(ValueError, match="run.pair_kernel"):
        use_fused_pairs("numba")
    raw = {"dim": 2, "experiment": "explicit", "materials": {"g": {"young_modulus": 1e9, "poisson_ratio": 0.2,
                                                                   "density": 2500.0}},
           "particles": {"position": [[0.0, 0.0]], "radius": [1e-3], "material": "g"},
           "run": {"steps": 1, "pair_kernel": "gpu"}}
    with pytest.raises(ConfigError, match="run.pair_kernel"):
        validate_config(raw)


def _poisoned(sc, st, off):
    """``(params, state)`` with ``value`` in what only the feature ``off`` reads, for NaN and 0.
    Rotation: the angular velocities; tangential springs: the pairs' histories (padded slots
    hold zeros, the list's invariant), the friction and the stiffness ratios; the dashpot: its
    damping coefficients; a deforming cell: the velocity gradient; rolling resistance: the
    rolling friction and the pairs' rolling moments."""
    pairs = (st.neighbors.idx[0] < sc.n)[:, None]

    def fill(value):
        s, pt = st, sc.params.pairs
        full = lambda x: jnp.full_like(x, value)
        if off == "rotation":
            s = s.set(angular_velocity=full(s.angular_velocity))
        elif off == "tangential":
            s = s.set(pair_history=jnp.where(pairs, full(s.pair_history), 0.0))
            pt = pt.set(friction=full(pt.friction), stiffness_ratio=full(pt.stiffness_ratio))
        elif off == "normal_damping":
            pt = pt.set(damping=full(pt.damping))
        elif off == "deforming":
            s = s.set(strain_rate=full(s.strain_rate))
        elif off == "rolling":
            s = s.set(pair_rolling=jnp.where(pairs, full(s.pair_rolling), 0.0))
            pt = pt.set(rolling_friction=full(pt.rolling_friction))
        return sc.params.set(pairs=pt), s

    return fill(jnp.nan), fill(0.0)


@pytest.mark.parametrize("off,dim", [("rotation", 3), ("rotation", 2), ("tangential", 3), ("normal_damping", 3),
                                     ("deforming", 3), ("rolling", 3)])
def test_fused_pass_never_reads_what_a_disabled_feature_needs(off, dim):
    """With a feature switched off, NaN in the inputs only that feature reads changes nothing.

    The fused pass is one opaque call (its inputs are always passed), so what the jaxpr
    test of ``test_features_compiled.py`` shows for the reference pass is checked here by
    behaviour: the forces stay finite, equal bit for bit to those with zeros in the same
    inputs, and equal to the jax.numpy pass with the feature off (which never sees NaN: its
    code for the feature is not compiled in). The same NaN with the feature on does show."""
    sc, st = _scene(dim=dim, restitution=0.6, deforming=True, rolling=off == "rolling")
    (params, state), (clean_params, clean) = _poisoned(sc, st, off)
    assert any(np.isnan(np.asarray(x)).any() for x in jax.tree_util.tree_leaves((params, state)))
    off_features = sc.with_features(**{off: False})
    f = off_features.with_features(fused_pairs=True).features
    ev = jax.jit(functools.partial(evaluate, f, sc.space))
    got, zeros = ev(params, state), ev(clean_params, clean)
    ref = jax.jit(functools.partial(evaluate, off_features.features, sc.space))(clean_params, clean)
    for name in ("force", "torque", "pair_history"):
        a = np.asarray(getattr(got, name))
        assert np.all(np.isfinite(a)), name
        np.testing.assert_array_equal(a, np.asarray(getattr(zeros, name)))
        b = np.asarray(getattr(ref, name))
        rel = np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300)
        print(f"{off} off, {dim}D: {name} fused vs jax.numpy {rel:.1e}")
        assert rel <= 2e-14, name   # measured at most 3.9e-15 (pair_history, rotation off in 2D)
    on = sc.with_features(fused_pairs=True).features   # the same poison with the feature on does show
    hit = jax.jit(functools.partial(evaluate, on, sc.space))(params, state)
    shows = hit.torque if off == "rolling" else hit.force     # a rolling moment turns, it does not push
    assert not np.all(np.isfinite(np.asarray(shows))), "the poisoned input is not read at all"


def test_a_cached_piece_is_named_by_everything_it_was_compiled_from(monkeypatch):
    """The modules Numba caches on disk (the driver, one per floating type, and each feature set's
    piece of loop 1) are named by a digest of their own source, of the kernels' source and of
    Numba's optimisation level, so a changed kernel or level never loads a function compiled
    before (Numba's own cache checks only the module's file); the modules written for a feature
    set compile and are what the pass registers. What a call asks for (the contact set, the
    virial: fused.ASKED) is read at run time, not compiled: it names no piece."""
    src = fused.piece_module_source(np.float64, fused.FLAG_HERTZ)
    name = fused.piece_module_name(np.float64, fused.FLAG_HERTZ, src)
    assert name.startswith(f"fused_piece_float64_{fused.FLAG_HERTZ}_") and name.endswith(".py")
    assert fused.piece_module_name(np.float64, fused.FLAG_HERTZ, src) == name
    asked = fused.FLAG_HERTZ | fused.FLAG_CONTACTS | fused.FLAG_VIRIAL
    assert fused.piece_module_source(np.float64, asked) == src
    assert fused.piece_module_name(np.float64, asked, fused.piece_module_source(np.float64, asked)) == name
    kernels = fused.Path(fused.__file__).read_text()
    assert fused.piece_module_name(np.float64, fused.FLAG_HERTZ, src, kernels + "\n# edited") != name
    assert fused.piece_module_name(np.float32, fused.FLAG_HERTZ,
                                   fused.piece_module_source(np.float32, fused.FLAG_HERTZ)) != name
    assert fused.piece_module_name(np.float64, 0, fused.piece_module_source(np.float64, 0)) != name
    driver = fused.driver_module_source(np.float64)
    driver_name = fused.driver_module_name(np.float64, driver)
    assert "both_passes(" in driver and "slot_piece(" not in driver   # the driver has no feature set in it
    assert fused.driver_module_name(np.float64, driver) != fused.driver_module_name(
        np.float32, fused.driver_module_source(np.float32))
    monkeypatch.setattr(fused.numba.config, "OPT", 0)
    assert fused.piece_module_name(np.float64, fused.FLAG_HERTZ, src) != name
    assert fused.driver_module_name(np.float64, driver) != driver_name
    monkeypatch.undo()
    compile(src, name, "exec")   # the modules are valid Python
    compile(driver, "driver", "exec")
    sc, st = _scene(dim=2, n=30)
    fused.fused_pair_sums(sc.features, sc.params, st)
    written = {p.name for p in fused._handler_folder().glob("fused_*.py")}
    flags = fused.flags_of(sc.features) | fused.FLAG_ONE_SPECIES * (sc.params.pairs.effective_young.size == 1)
    dtype = np.asarray(st.position).dtype.type
    assert fused.piece_module_name(dtype, flags, fused.piece_module_source(dtype, flags)) in written
    assert fused.driver_module_name(dtype, fused.driver_module_source(dtype)) in written


def test_operand_tables_are_what_the_kernel_unpacks(monkeypatch):
    """The fused call's operands are listed once (fused.INPUTS, OUTPUTS, CONTACT_OUTPUTS): the
    loops unpack exactly those names in that order (checked at import), and a table that
    disagreed with the kernel, or an operand whose shape disagreed with the table, is refused
    instead of running with buffers read as the wrong arrays."""
    names = tuple(op.name for op in fused.INPUTS + fused.OUTPUTS + fused.CONTACT_OUTPUTS)
    assert fused.kernel_operand_names() == names
    assert fused.kernel_operand_names(fused.both_passes) == names
    fused.check_operand_tables()
    for source in (fused.piece_source(fused.FLAG_CONTACTS), fused.driver_source()):
        assert [line.rsplit("# ", 1)[1] for line in source.splitlines()
                if line.startswith(" " * 8) and "# " in line] == list(names)
    swapped = list(fused.INPUTS)
    swapped[2], swapped[3] = swapped[3], swapped[2]   # pos <-> vel: same dtype and shape
    monkeypatch.setattr(fused, "INPUTS", tuple(swapped))
    with pytest.raises(RuntimeError, match="unpacks"):
        fused.check_operand_tables()
    monkeypatch.undo()
    sc, st = _scene(dim=2, n=30)
    wrong = [op._replace(shape=("capacity",)) if op.name == "radius" else op for op in fused.INPUTS]
    monkeypatch.setattr(fused, "INPUTS", tuple(wrong))
    with pytest.raises(ValueError, match="operand radius has shape"):
        fused.fused_pair_sums(sc.features, sc.params, st)


def _one_pair_operands(real):
    """Loop 1's arguments for one 3D pair (frictional, spinning, rolling, damped Hertz, wet) and a padded block."""
    n, cap = 2, fused.BLOCK
    idx = np.full((2, cap), n, np.int32)
    idx[:, 0] = (0, 1)
    arr = lambda *v: np.array(v, real)
    history = np.zeros((cap, 3), real)
    history[0] = (0.01, -0.02, 0.005)
    rolling = np.zeros((cap, 3), real)
    rolling[0] = (1e-6, 2e-6, -1e-6)
    return (idx, arr([0.0, 0.0, 0.0], [0.95, 0.1, 0.05]), arr([0.1, 0.0, 0.02], [-0.1, 0.03, 0.0]),
            arr([0.0, 0.0, 1.0], [0.5, 0.0, 0.0]), np.eye(3, dtype=real), np.zeros((3, 3), real), arr(0.5, 0.5),
            arr(1.0, 1.2), np.zeros(2, np.int32), arr(1e3), arr(0.3), arr(0.5), arr(0.8), arr(0.1),
            arr(1e-3, 1e-3), real(0.0), real(1e-3), real(0.07), real(0.2), history, rolling, np.zeros((cap, 1), real),
            np.zeros((cap, 3), real), np.zeros((cap, 3), real), np.zeros((cap, 1), real),
            np.zeros((cap, 8), real), np.zeros((1, 9), real), np.zeros((cap, 3), real), np.zeros((cap, 3), real),
            np.zeros(cap, real), np.zeros(cap, real))


@pytest.mark.skipif(not fused.available(), reason="numba not installed")
def test_a_float32_scene_computes_loop_one_in_float32():
    """Loop 1 compiled for float32 arrays types its arithmetic float32 (no float64 constant promotes
    it), and its outputs are the float64 loop's to float32 round-off."""
    flags = (fused.FLAG_HERTZ | fused.FLAG_DAMPED | fused.FLAG_TANGENTIAL | fused.FLAG_ROTATION | fused.FLAG_3D
             | fused.FLAG_ONE_SPECIES | fused.FLAG_CONTACTS | fused.FLAG_VIRIAL | fused.FLAG_ROLLING
             | fused.FLAG_CAPILLARY)
    from numba import njit
    options = {k: v for k, v in fused.slot_pass.targetoptions.items() if k != "nopython"}
    loop = njit(**{**options, "cache": False})(fused.slot_pass.py_func)   # compiled (and typed) here
    outs, packs = {}, {}
    for real in (np.float32, np.float64):
        ops = _one_pair_operands(real)
        loop(flags, True, True, 0, fused.BLOCK, *ops)        # with the contact set
        outs[real] = ops
        ops = _one_pair_operands(real)
        loop(flags, False, True, 0, fused.BLOCK, *ops)       # a time step's call: the packed rows
        packs[real] = ops
    sig = next(s for s in loop.signatures if s[6].dtype == fused.types.float32)
    typemap = loop.overloads[sig].type_annotation.typemap
    names = ("dist", "inv", "depth", "root", "k", "fn", "kt_el", "rate", "keep", "ktdt", "scale", "tx", "limit",
             "krdt", "turn", "ux", "cap", "cut", "vol", "s_c", "sep", "attraction", "s_plus", "t", "net")
    kinds = {name: {str(t) for v, t in typemap.items() if v.split(".")[0] == name} for name in names}
    assert all(kinds[name] == {"float32"} for name in names), kinds
    f32, f64 = outs[np.float32], outs[np.float64]
    for k in (22, 23, 24, 27, 28, 29):   # ft_out, mr_out, bridge_out, branch, normal, fn_out
        assert np.any(f64[k][0] != 0)
        np.testing.assert_allclose(f32[k][0], f64[k][0], rtol=2e-6, atol=1e-6 * np.max(np.abs(f64[k][0])))
    p32, p64 = packs[np.float32][25][0], packs[np.float64][25][0]          # packed
    assert np.any(p64 != 0) and np.all(outs[np.float64][25] == 0)          # written only without the contact set
    np.testing.assert_allclose(p32, p64, rtol=2e-6, atol=1e-6 * np.max(np.abs(p64)))


@pytest.mark.skipif(not fused.available(), reason="numba not installed")
def test_folding_the_switches_keeps_what_a_kernel_computes():
    """A feature set's loop 1 is compiled from slot_pass's source with its switches written in as
    constants (fused.folded_source). The switches it folds are every name slot_pass binds from
    ``flags``; the folded source reads none of them; and on a kernel that uses every form the
    folding rewrites (if/else, conditional expressions, and/or/not, derived switches), the folded
    function computes what the original computes, for every value of its switches."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(fused.slot_pass.py_func)))
    bound = {t.id for node in ast.walk(tree) if isinstance(node, ast.Assign)
             for t in node.targets if isinstance(t, ast.Name)
             and any(isinstance(x, ast.Name) and x.id in ("flags", "tangential") for x in ast.walk(node.value))}
    assert bound == set(fused.SWITCHES) | {"moments"}
    for flags in (0, 255, 1167, 7295):
        loads = {n.id for n in ast.walk(ast.parse(fused.folded_source(fused.slot_pass, flags)))
                 if isinstance(n, ast.Name) and isinstance(n.ctx, ast.Load)}
        assert not loads & (set(fused.SWITCHES) | {"moments"}), flags
    namespace = {"njit": fused.njit, "FLAG_HERTZ": fused.FLAG_HERTZ, "FLAG_3D": fused.FLAG_3D,
                 "FLAG_ROLLING": fused.FLAG_ROLLING, "FLAG_TANGENTIAL": fused.FLAG_TANGENTIAL,
                 "FLAG_ROTATION": fused.FLAG_ROTATION}
    exec(compile(textwrap.dedent(_TOY_KERNEL), "toy", "exec"), namespace)
    toy = namespace["toy"]
    x = np.linspace(-1.0, 2.0, 7)
    for bits in itertools.product((0, 1), repeat=5):
        flags = sum(b * f for b, f in zip(bits, (fused.FLAG_HERTZ, fused.FLAG_3D, fused.FLAG_ROLLING,
                                                  fused.FLAG_TANGENTIAL, fused.FLAG_ROTATION)))
        folded = dict(namespace)
        exec(compile(fused.fold_switches(_TOY_KERNEL, flags), "folded", "exec"), folded)
        for v in x:
            assert folded["toy"](flags, v) == toy(flags, v), (flags, v)


_TOY_KERNEL = '''
@njit
def toy(flags, v):
    hertz = (flags & FLAG_HERTZ) != 0
    three = (flags & FLAG_3D) != 0
    rolling = (flags & FLAG_ROLLING) != 0
    tangential = (flags & FLAG_TANGENTIAL) != 0
    rotation = (flags & FLAG_ROTATION) != 0
    moments = tangential and rotation
    d = 3 if three else 2
    out = v * d
    if hertz:
        out = out * abs(v) ** 0.5
    else:
        out -= 1.0
    if v > 0 and rolling:
        out += 10.0
    if not moments or v < 0:
        out *= -1.0
    if three or v > 1.5:
        out += 0.25
    if moments:
        if three:
            out += 100.0
        else:
            pass
    return out
'''
