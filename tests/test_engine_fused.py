"""The fused CPU pair pass (``jaxdem.engine.fused``) against the ``jax.numpy`` pass.

Two code paths for one computation: on random overlapping packings with random
velocities, spins and tangential histories (so that some contacts slide and some
stick), every output of the force evaluation must agree to round-off, feature by
feature (2D/3D, Hertz/linear, dashpots, no friction, no rotation, a deforming cell,
two species, float32, walls beside the pairs). Derivatives through a run of steps and
batched (``vmap``) evaluation must agree as well, and ``run.pair_kernel`` is validated.
"""
from __future__ import annotations

import functools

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
    "2d_hertz": dict(dim=2),
    "3d_linear_damped": dict(dim=3, model="linear", restitution=0.5),
    "2d_hertz_damped": dict(dim=2, restitution=0.7),
    "3d_frictionless": dict(dim=3, friction=0.0, tangential=False),   # compiled out by its switch
    "3d_no_rotation": dict(dim=3, rotation=False),
    "3d_deforming": dict(dim=3, deforming=True),
    "2d_deforming": dict(dim=2, deforming=True),
    "3d_two_species": dict(dim=3, two_species=True, restitution=0.8),
    "3d_float32": dict(dim=3, precision="float32"),
    "2d_walls_free_space": dict(dim=2, walls=True),
}


def _scene(dim, model="hertz_mindlin", restitution=1.0, friction=0.4, rotation=True, deforming=False,
           two_species=False, precision="float64", walls=False, pair_kernel="xla", n=None, seed=3, tangential=True):
    n = n or (120 if dim == 2 else 150)
    rows, x, r = relaxed_packing(n, dim, 0.9 if dim == 2 else 0.66, seed=seed + dim, iters=0)
    mats = {"a": Material(**GLASS, friction=friction, restitution=restitution)}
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
                    precision=precision,
                    pair_kernel=pair_kernel, **kw)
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


@pytest.mark.parametrize("case", list(CASES))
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
                                          ("3d_hertz", False)])
def test_fused_step_sums_match_reference(case, virial):
    """What a time step asks for (no contact set; the virial where the cell is servo-controlled):
    the fused pass's sums and virial equal the reference pass's, and the virial is Love's
    contact sum of the full contact set (``contact_virial``)."""
    sc, st = _scene(**CASES[case])
    f = sc.with_features(fused_pairs=True).features
    ref = jax.jit(functools.partial(evaluate, sc.features, sc.space, contact_set=False, virial=virial))(sc.params, st)
    got = jax.jit(functools.partial(evaluate, f, sc.space, contact_set=False, virial=virial))(sc.params, st)
    assert got.pairs is None and ref.pairs is None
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
    """A batch of two states gives each state's own forces."""
    sc, st = _scene(dim=2)
    f = sc.with_features(fused_pairs=True).features
    st2 = st.set(velocity=-st.velocity)
    batch = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), st, st2)
    ev = functools.partial(evaluate, f, sc.space)
    out = jax.jit(jax.vmap(ev, (None, 0)))(sc.params, batch)
    for k, one in enumerate((st, st2)):
        single = jax.jit(ev)(sc.params, one)
        np.testing.assert_array_equal(np.asarray(out.force[k]), np.asarray(single.force))
        np.testing.assert_array_equal(np.asarray(out.pair_history[k]), np.asarray(single.pair_history))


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


@pytest.mark.parametrize("off", ["rotation", "tangential", "normal_damping", "deforming"])
def test_fused_pass_never_reads_what_a_disabled_feature_needs(off):
    """With a feature switched off, NaN in the inputs only that feature reads changes nothing.

    The fused pass is one opaque call (its inputs are always passed), so what the jaxpr
    test of ``test_features_compiled.py`` shows for the reference pass is checked here by
    behaviour: the forces stay finite and equal to those of zeroed inputs."""
    sc, st = _scene(dim=3, restitution=0.6, deforming=True)
    f = sc.with_features(fused_pairs=True, **{off: False}).features
    if off == "rotation":
        poison = dict(state=st.set(angular_velocity=jnp.full_like(st.angular_velocity, jnp.nan)),
                      clean=st.set(angular_velocity=jnp.zeros_like(st.angular_velocity)))
    elif off == "tangential":   # NaN histories on the pairs (padded slots hold zeros, the list's invariant)
        pairs = (st.neighbors.idx[0] < sc.n)[:, None]
        poison = dict(state=st.set(pair_history=jnp.where(pairs, jnp.nan, st.pair_history)),
                      clean=st.set(pair_history=jnp.zeros_like(st.pair_history)))
    elif off == "deforming":
        poison = dict(state=st.set(strain_rate=jnp.full_like(st.strain_rate, jnp.nan)),
                      clean=st.set(strain_rate=jnp.zeros_like(st.strain_rate)))
    else:
        poison = dict(state=st, clean=st)
    params = sc.params
    clean_params = params
    if off == "normal_damping":
        pairs = params.pairs
        params = params.set(pairs=pairs.set(damping=jnp.full_like(pairs.damping, jnp.nan)))
        clean_params = clean_params.set(pairs=pairs.set(damping=jnp.zeros_like(pairs.damping)))
    ev = jax.jit(functools.partial(evaluate, f, sc.space))
    got, ref = ev(params, poison["state"]), ev(clean_params, poison["clean"])
    for name in ("force", "torque", "pair_history"):
        a = np.asarray(getattr(got, name))
        assert np.all(np.isfinite(a)), name
        np.testing.assert_array_equal(a, np.asarray(getattr(ref, name)))
    on = sc.with_features(fused_pairs=True).features   # the same poison with the feature on does show
    hit = jax.jit(functools.partial(evaluate, on, sc.space))(params, poison["state"])
    assert not np.all(np.isfinite(np.asarray(hit.force))), "the poisoned input is not read at all"
