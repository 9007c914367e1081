"""Rolling resistance (elastic–plastic rolling spring) and blocked rotations, against analytic cases.

Rolling resistance (``contact.rolling``; Iwashita & Oda 1998, Ai et al. 2011 type C without
its dashpot, :func:`jaxdem.physics.contact.rolling_moment`), in 2D and 3D:

- (a) a solid sphere rolling without slipping on a flat wall under gravity, its rolling
  moment at the cap μ_r R m g, decelerates at a = (5/7) μ_r g (Ai et al. 2011): the
  deceleration is fitted to the recorded velocity;
- (b) under an imposed relative rotation (contacts held fixed, ω held) the moment grows by
  k_r Δθ_r per step, k_r = 2.25 k_n μ_r² R*² with k_n = dF_el/dδ, then stays at
  μ_r R* F_n, for a sphere pair (R* = R/2, the smaller μ_r of its two materials) and a
  sphere on a rigid wall (R* = R); the twisting part of ω_i − ω_j is left out, and an old
  moment is turned onto the current contact plane;
- (c) μ_r = 0 with rolling compiled in gives bitwise the trajectory of the step without it
  (a small frictional lattice on a floor, 300 steps);
- (d) forward-mode derivatives in μ_r: of the rolling sphere's speed, against a central
  difference and against dv/dμ_r = −(5/7) g t, and of the imposed-rotation moments,
  against their analytic derivatives (2 M/μ_r while elastic, M/μ_r at the cap);
- the rolling moments are history: a reallocation of the neighbor list remaps them by
  partner id, and a checkpoint stores and restores them.

Blocked rotations (``contact.rotation_blocked``, the traced ``Params.rotation_blocked``):
a blocked packing keeps ω exactly 0 while the free one spins, blocked equals free when no
moment acts, and one compiled function serves both values.

Every case is one scene of 2^dim soft spheres and a floor per dimension (same shapes, so its
neighbor list is allocated with the eager kernels compiled once, and two compiled runs, with
rolling and without, serve every test), its arrangement set through the state and its
materials through the traced parameters. Each dimension has this scene twice, with the
``jax.numpy`` pair pass and with the fused CPU loops; the tests whose moments come from
sphere–sphere contacts, (b) and (c), run on both, the others (sphere–wall contacts, history
plumbing, blocking: the same code with either pair pass) on the first. Errors measured
(float64) are in docs/validation.md, "Rolling resistance".
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from jaxdem.engine import Material, Wall, fused, make_scene
from jaxdem.engine.forces import evaluate
from jaxdem.physics.contact import rolling_moment

G = 9.81
R = 0.005                                                             # every sphere's radius (m)
SOFT = dict(young_modulus=1.0e8, poisson_ratio=0.3, density=2500.0)   # soft: a large time step
E_WALL = SOFT["young_modulus"] / (1.0 - SOFT["poisson_ratio"] ** 2)   # E* sphere–rigid wall
E_PAIR = E_WALL / 2.0                                                 # E* of two spheres
MASS = 4.0 / 3.0 * np.pi * R**3 * SOFT["density"]
REST = (MASS * G / (4.0 / 3.0 * E_WALL * np.sqrt(R))) ** (2.0 / 3.0)   # overlap of a sphere resting on the floor
STEPS, EVERY = 300, 10   # a shared run: 300 steps, recorded every 10


def lattice(dim):
    """2^dim spheres on a square (cubic) lattice standing on the floor (z = 0, up = the last axis), a
    thousandth of a diameter into each other, stirred: a small frictional packing. Sphere 1 stands on
    sphere 0."""
    grid = np.stack(np.meshgrid(*([np.arange(2)] * dim), indexing="ij"), axis=-1).reshape(-1, dim)
    x = grid * 2 * 0.999 * R
    x[:, -1] += R - REST
    v = 0.005 * np.random.default_rng(dim).standard_normal(x.shape)
    return x, v


N_PAIRS = {2: 4, 3: 12}      # lattice neighbours
N_ON_FLOOR = {2: 2, 3: 4}


def cluster(dim, rolling=True, blocked=False, pair_kernel="xla"):
    """The scene of every test: 2^dim spheres of material a (μ_r 0.2) but sphere 1, of b (μ_r 0.1), on
    a rigid floor, under gravity, built as the :func:`lattice` (its neighbor list holds the lattice
    pairs; the 3D lattice is also one whose slot sums XLA:CPU rounds differently if the rolling
    moments join them, which test (c) must see)."""
    mats = {"a": Material(**SOFT, friction=0.5, restitution=0.3, rolling_friction=0.2),
            "b": Material(**SOFT, friction=0.5, restitution=0.3, rolling_friction=0.1)}
    x, v = lattice(dim)
    species = np.zeros(len(x), np.int32)
    species[1] = 1
    return make_scene(dim=dim, position=x, radius=[R] * len(x), species=species, materials=mats,
                      species_names=["a", "b"], velocity=v, walls=[Wall(tuple([0.0] * dim),
                                                                         tuple([0.0] * (dim - 1) + [1.0]))],
                      gravity=[0.0] * (dim - 1) + [-G], rolling=rolling, rotation_blocked=blocked,
                      pair_kernel=pair_kernel, dt_factor=0.2)


def _runner(scene, steps=STEPS, every=EVERY):
    """Jitted ``(params, state) -> (final state, records every ``every`` steps)`` of ``steps`` steps,
    a ``fori_loop`` of steps per record as in :mod:`jaxdem.engine.runner`."""
    step = scene.step_fn()

    def run(params, state):
        def body(s, _):
            s = lax.fori_loop(0, every, lambda _, x: step(params, x), s)
            return s, dict(position=s.position, velocity=s.velocity, angular_velocity=s.angular_velocity,
                           pair_history=s.pair_history, wall_history=s.wall_history, time=s.time,
                           pair_rolling=s.pair_rolling, wall_rolling=s.wall_rolling)
        return lax.scan(body, state, None, length=steps // every)

    return jax.jit(run)


def _params(params, mu_r=None, friction=None):
    """``params`` with every pair's and wall's rolling friction and/or friction set."""
    out = {}
    for name in ("pairs", "walls"):
        t = getattr(params, name)
        if mu_r is not None:
            t = t.set(rolling_friction=jnp.full_like(t.rolling_friction, mu_r))
        if friction is not None:
            t = t.set(friction=jnp.full_like(t.friction, friction))
        out[name] = t
    return params.set(**out)


def _np(tree):
    return jax.tree.map(np.asarray, tree)


def _pairs_only(scenes):
    """The fused scenes are for the tests whose moments come from sphere–sphere contacts: the
    sphere–wall contacts and the history plumbing are the same code with either pair pass."""
    if scenes["kernel"] == "fused":
        pytest.skip("no sphere-sphere contact is tested here: the same code with either pair pass")


FUSED = pytest.mark.skipif(not fused.available(), reason="numba not installed")


@pytest.fixture(scope="module", params=[(2, "xla"), (3, "xla"), pytest.param((2, "fused"), marks=FUSED),
                                        pytest.param((3, "fused"), marks=FUSED)],
                ids=["2d", "3d", "2d-fused", "3d-fused"])
def scenes(request):
    """Per dimension and sphere–sphere pass (the ``jax.numpy`` one and the fused CPU loops): the
    cluster with rolling compiled in and without, each with its compiled run."""
    dim, kernel = request.param
    on, off = cluster(dim, pair_kernel=kernel), cluster(dim, rolling=False, pair_kernel=kernel)
    assert on.features.fused_pairs is off.features.fused_pairs is (kernel == "fused")
    return dict(dim=dim, kernel=kernel, on=on, off=off, run_on=_runner(on), run_off=_runner(off))


# ----------------------------------------------------------------------------- (a) rolling sphere, (d)

V0, MU_R = 0.1, 0.1


def _rolling_start(scene):
    """Sphere 0 rolling along x without slipping at its resting overlap; the others at rest on the
    floor far away."""
    dim, n = scene.dim, scene.n
    x = np.zeros((n, dim))
    x[:, 0] = 20 * R + 10 * R * np.arange(n)
    x[0, 0] = 0.0
    x[:, -1] = R - REST
    v = np.zeros((n, dim))
    v[0, 0] = V0
    w = np.zeros(scene.state.angular_velocity.shape)
    if dim == 2:
        w[0] = -V0 / R       # no slip at the contact point −R e_y
    else:
        w[0, 1] = V0 / R     # no slip at −R e_z
    return scene.state.set(position=jnp.asarray(x), velocity=jnp.asarray(v), angular_velocity=jnp.asarray(w))


def test_rolling_sphere_decelerates_at_five_sevenths_mu_r_g(scenes):
    _pairs_only(scenes)
    dim, scene, run = scenes["dim"], scenes["on"], scenes["run_on"]
    params, state = _params(scene.params, mu_r=MU_R), _rolling_start(scene)
    x0 = np.asarray(state.position)
    records = []
    for _ in range(6):   # 1800 steps, 0.049 s: the sphere slows from 0.1 to 0.066 m/s
        state, rec = run(params, state)
        records.append(_np(rec))
    rec = {k: np.concatenate([r[k] for r in records]) for k in ("time", "velocity", "angular_velocity", "position")}
    t, v = rec["time"], rec["velocity"][:, 0, 0]
    w = rec["angular_velocity"][:, 0] if dim == 2 else -rec["angular_velocity"][:, 0, 1]
    late = slice(len(t) // 5, None)   # long after the rolling spring reached its cap (a few steps)
    a = np.polyfit(t[late], v[late], 1)[0]
    a_theory = -5.0 / 7.0 * MU_R * G
    # the tangential spring, loaded from zero at the start, rings undamped about its mean 5/7 μ_r m g:
    # the fitted slope is 1.0e-4 off (2D and 3D alike), the contact point slides at 4e-3 v0 at most
    assert abs(a / a_theory - 1.0) < 3e-4, (a, a_theory)
    slip = np.abs(v[late] + w[late] * R)
    assert slip.max() < 1e-2 * V0, slip.max()   # it rolls: the contact point does not slide
    mr = np.asarray(state.wall_rolling[0, 0])
    np.testing.assert_allclose(np.linalg.norm(mr), MU_R * R * MASS * G, rtol=1e-9)   # at the cap, F_n = m g
    assert (mr[0] > 0) if dim == 2 else (mr[1] < 0)   # against the spin
    np.testing.assert_allclose(rec["position"][-1, 1:], x0[1:], rtol=0, atol=1e-3 * R)   # the others stay put


def test_derivative_of_the_rolling_sphere_in_mu_r(scenes):
    """(d) through the time step: forward mode over 300 steps against a central difference, and
    against dv/dμ_r = −5/7 g t (3D; the 2D law's derivative is checked in the imposed-rotation test)."""
    if scenes["dim"] == 2:
        pytest.skip("3D only")
    _pairs_only(scenes)
    scene, run = scenes["on"], scenes["run_on"]
    state = _rolling_start(scene)

    @jax.jit
    def speed_and_derivative(mu_r):
        return jax.jvp(lambda mu: run(_params(scene.params, mu_r=mu), state)[0].velocity[0, 0], (mu_r,),
                       (jnp.ones_like(mu_r),))

    h = 1e-5
    _, d_v = speed_and_derivative(jnp.asarray(MU_R))
    fd = (float(speed_and_derivative(jnp.asarray(MU_R + h))[0])
          - float(speed_and_derivative(jnp.asarray(MU_R - h))[0])) / (2 * h)
    assert float(d_v) == pytest.approx(fd, rel=1e-8)   # measured 1.9e-11
    # the tangential spring rings with an amplitude ∝ μ_r: 8.7e-3 off −5/7 g t after 300 steps
    assert float(d_v) == pytest.approx(-5.0 / 7.0 * G * STEPS * float(scene.params.dt), rel=2e-2)


# ----------------------------------------------------------------------------- (b) imposed rotation

DELTA = 5.0e-6   # fixed overlap (m)


def test_rolling_moment_slope_is_k_r_and_cap_is_mu_r_r_star_f_n(scenes):
    """Spheres 0 (μ_r 0.2) and 1 (μ_r 0.1) pressed together along x high above the floor, sphere 2
    (μ_r 0.2) pressed into the floor, the others far from everything; μ = 0, so that the only
    moments are rolling ones."""
    dim, scene = scenes["dim"], scenes["on"]
    x = np.zeros((scene.n, dim))
    x[:, 0] = 20 * R + 10 * R * np.arange(scene.n)
    x[:, -1] = 10 * R
    x[0, 0], x[1, 0] = 0.0, 2 * R - DELTA
    x[2, 0], x[2, -1] = -10 * R, R - DELTA
    nu, young = SOFT["poisson_ratio"], SOFT["young_modulus"]
    dt = float(scene.params.dt)
    a = 1 if dim == 2 else 3
    # ω (3D: with twisting parts along the normals), scaled below so that each cap is reached after 30.3 steps
    w = np.zeros((scene.n, a))
    w[:3] = [[1.0], [-0.5], [0.7]] if dim == 2 else [[0.3, 1.0, -0.4], [0.5, -0.5, 0.2], [0.6, 1.0, 0.9]]
    cases = {}
    for name, e_star, r_star, mu_r, normal, rel, delta in (
            # the overlaps as the geometry computes them from the positions (DELTA itself differs in the 13th digit)
            ("pair", young / (2 * (1 - nu**2)), R / 2, 0.1, np.eye(dim)[0], w[0] - w[1], 2 * R - (x[1, 0] - x[0, 0])),
            ("wall", young / (1 - nu**2), R, 0.2, -np.eye(dim)[-1], w[2], R - x[2, -1])):
        k_n = 2.0 * e_star * np.sqrt(r_star * delta)                 # Hertz dF_el/dδ
        f_n = 4.0 / 3.0 * e_star * np.sqrt(r_star) * delta**1.5
        k_r, cap = 2.25 * k_n * mu_r**2 * r_star**2, mu_r * r_star * f_n
        rolling = rel if dim == 2 else rel - rel.dot(normal) * normal
        scale = cap / k_r / (30.3 * dt * np.linalg.norm(rolling))
        cases[name] = dict(k_r=k_r, cap=cap, dtheta=rolling * scale * dt)
        if name == "pair":
            w[:2] *= scale
        else:
            w[2] *= scale
    state = scene.state.set(position=jnp.asarray(x), velocity=jnp.zeros_like(scene.state.velocity),
                            angular_velocity=jnp.asarray(w.reshape(scene.state.angular_velocity.shape)))
    slot = int(np.flatnonzero((np.asarray(state.neighbors.idx[0]) == 0) & (np.asarray(state.neighbors.idx[1]) == 1))[0])
    frictionless = _params(scene.params, friction=0.0)
    pt, wt = frictionless.pairs, frictionless.walls

    def imposed(scale):
        """45 force evaluations at fixed positions and ω, the history carried, every μ_r scaled by ``scale``."""
        params = frictionless.set(pairs=pt.set(rolling_friction=scale * pt.rolling_friction),
                                  walls=wt.set(rolling_friction=scale * wt.rolling_friction))

        def body(st, _):
            c = evaluate(scene.features, scene.space, params, st, contact_set=False)
            st = st.set(pair_history=c.pair_history, wall_history=c.wall_history, pair_rolling=c.pair_rolling,
                        wall_rolling=c.wall_rolling)
            return st, dict(pair=c.pair_rolling[slot], wall=c.wall_rolling[2, 0], torque=c.torque.reshape(-1, a),
                            tangential=jnp.concatenate([c.pair_history.ravel(), c.wall_history.ravel()]))
        return lax.scan(body, state, None, length=45)[1]

    # (d) for pairs and walls: forward mode in the scale of μ_r, at 1, and a central difference
    moments_and_derivatives = jax.jit(lambda s: jax.jvp(imposed, (s,), (jnp.ones_like(s),)))
    rec, d_rec = _np(moments_and_derivatives(jnp.asarray(1.0)))
    h = 1e-6
    up, down = (_np(moments_and_derivatives(jnp.asarray(1.0 + e))[0]) for e in (h, -h))
    np.testing.assert_array_equal(rec["tangential"], 0.0)   # μ = 0: no tangential force
    np.testing.assert_allclose(rec["torque"][:, 0], rec["pair"], rtol=1e-14, atol=0)    # +M_r on i
    np.testing.assert_allclose(rec["torque"][:, 1], -rec["pair"], rtol=1e-14, atol=0)   # −M_r on j
    np.testing.assert_allclose(rec["torque"][:, 2], rec["wall"], rtol=1e-14, atol=0)
    k = np.arange(1, 46)[:, None]
    elastic = k[:, 0] <= 30
    for name in ("pair", "wall"):
        moments, d_moments = rec[name], d_rec[name]
        k_r, cap, dtheta = cases[name]["k_r"], cases[name]["cap"], cases[name]["dtheta"]
        np.testing.assert_allclose(moments[elastic], -k_r * k[elastic] * dtheta, rtol=1e-13, atol=1e-15 * cap,
                                   err_msg=name)
        np.testing.assert_allclose(np.linalg.norm(moments[~elastic], axis=1), cap, rtol=1e-14, err_msg=name)
        np.testing.assert_allclose(moments[~elastic], np.broadcast_to(-cap * dtheta / np.linalg.norm(dtheta),
                                                                      moments[~elastic].shape), rtol=1e-13)
        # k_r ∝ μ_r² while elastic, the cap ∝ μ_r once saturated
        np.testing.assert_allclose(d_moments[elastic], 2.0 * moments[elastic], rtol=1e-13, atol=1e-15 * cap)
        np.testing.assert_allclose(d_moments[~elastic], moments[~elastic], rtol=1e-13, atol=1e-15 * cap)
        fd = (up[name] - down[name]) / (2 * h)
        np.testing.assert_allclose(d_moments, fd, rtol=1e-8, atol=1e-8 * cap, err_msg=name)


def test_rolling_moment_turns_with_the_contact_plane():
    """3D: an old moment with a part along the new normal is turned onto the contact plane, length kept."""
    old, n = jnp.asarray([0.6, 0.0, 0.8]), jnp.asarray([1.0, 0.0, 0.0])
    out = rolling_moment(old, n, jnp.zeros(3), 1e-6, jnp.asarray(0.0), jnp.asarray(10.0), jnp.asarray(True))
    np.testing.assert_allclose(np.asarray(out), [0.0, 0.0, 1.0], rtol=1e-15)
    off = rolling_moment(old, n, jnp.zeros(3), 1e-6, jnp.asarray(0.0), jnp.asarray(10.0), jnp.asarray(False))
    np.testing.assert_array_equal(np.asarray(off), 0.0)


# ----------------------------------------------------------------------------- (c) μ_r = 0 is bitwise off


def test_zero_rolling_friction_is_bitwise_the_step_without_rolling(scenes):
    """300 steps recorded every 10, as the runner does. Bitwise equality of two different compiled
    programs is what XLA:CPU gives here, not what it promises: it fuses, and so contracts into FMAs,
    according to the whole program, and recording every step in 3D makes even two runs of the step
    without rolling that record different fields differ in the last bit after 50 steps. The rolling
    moments are therefore arrays of their own (the tangential law reads the same history array with
    and without rolling) summed by a gather of their own."""
    dim, on, off = scenes["dim"], scenes["on"], scenes["off"]
    assert on.features.rolling and not off.features.rolling
    _, a = _np(scenes["run_on"](_params(on.params, mu_r=0.0), on.state))
    _, b = _np(scenes["run_off"](off.params, off.state))
    for name in ("position", "velocity", "angular_velocity", "pair_history", "wall_history"):
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    assert b["pair_rolling"] is None and b["wall_rolling"] is None   # no rolling leaves at all
    np.testing.assert_array_equal(a["pair_rolling"], 0.0)
    np.testing.assert_array_equal(a["wall_rolling"], 0.0)
    # not a void comparison: the lattice pairs' springs loaded (all but one or two), every floor contact,
    # spheres spinning
    assert np.count_nonzero(b["pair_history"].any(axis=(0, 2))) >= N_PAIRS[dim] - 2
    assert np.count_nonzero(b["wall_history"].any(axis=(0, 3))) == N_ON_FLOOR[dim]
    assert np.abs(b["angular_velocity"]).max() > 1.0


# ----------------------------------------------------------------------------- history: remap, checkpoint


@pytest.fixture(scope="module")
def loaded(scenes):
    """The lattice with rolling (μ_r of the materials) after 300 steps: springs loaded (3D only: the
    histories are rows per slot whatever the dimension)."""
    if scenes["dim"] == 2:
        pytest.skip("3D only")
    _pairs_only(scenes)
    on = scenes["on"]
    final, _ = scenes["run_on"](on.params, on.state)
    return dataclasses.replace(on, state=final)


def _by_pair(scene, state):
    idx = np.asarray(state.neighbors.idx)
    h = np.concatenate([np.asarray(state.pair_history), np.asarray(state.pair_rolling)], axis=1)
    return {(int(i), int(j)): h[s] for s, (i, j) in enumerate(idx.T) if i < scene.n}


@pytest.fixture(scope="module")
def reallocated(loaded):
    """The loaded lattice's pairs shuffled among their slots (histories along), so that the new list's
    order differs, then reallocated: (scene, shuffled state, scene and state after)."""
    from jaxdem.engine.reallocation import reallocate
    from jaxdem.space.neighbors import PAIR_LIST_OVERFLOW
    st = loaded.state
    n_pairs = int(np.sum(np.asarray(st.neighbors.idx[0]) < loaded.n))
    perm = np.concatenate([np.random.default_rng(0).permutation(n_pairs), np.arange(n_pairs, st.pair_history.shape[0])])
    shuffled = st.set(neighbors=st.neighbors.set(idx=st.neighbors.idx[:, perm]), pair_history=st.pair_history[perm],
                      pair_rolling=st.pair_rolling[perm])
    grown, state = reallocate(loaded, shuffled, PAIR_LIST_OVERFLOW | 1)
    return loaded, shuffled, grown, state



def test_rolling_history_is_remapped_on_reallocation(reallocated):
    scene, st, _, state = reallocated
    dim = scene.dim
    before, after = _by_pair(scene, st), _by_pair(scene, state)
    assert len(before) >= N_PAIRS[dim] and sum(np.any(v[dim:] != 0) for v in before.values()) >= 4, \
        "no rolling moments to carry"
    assert state.pair_rolling.shape == (state.neighbors.idx.shape[1], 3)
    assert not np.array_equal(np.asarray(state.neighbors.idx), np.asarray(st.neighbors.idx))   # rows had to move
    assert set(after) == set(before)
    for key, row in before.items():
        np.testing.assert_array_equal(after[key], row, err_msg=str(key))


def _checkpoint_round_trip(tmp_path, scene, fresh):
    from jaxdem.engine.snapshot import RunSnapshot
    from jaxdem.io.checkpoint import load_checkpoint, save_checkpoint
    path = tmp_path / "rolling.ckpt.h5"
    save_checkpoint(path, RunSnapshot(scene=scene, history={}, trajectory=None, records_done=0, origin_step=0,
                                      steps=STEPS, record_every=1))
    loaded = load_checkpoint(path, fresh).scene.state
    for name in ("pair_history", "wall_history", "pair_rolling", "wall_rolling"):
        np.testing.assert_array_equal(np.asarray(getattr(loaded, name)), np.asarray(getattr(scene.state, name)))


def test_rolling_history_is_checkpointed(tmp_path, loaded, scenes):
    assert np.any(np.asarray(loaded.state.pair_rolling) != 0) and np.any(np.asarray(loaded.state.wall_rolling) != 0)
    _checkpoint_round_trip(tmp_path, loaded, scenes["on"])


def test_rolling_history_is_checkpointed_after_a_reallocation(tmp_path, reallocated, scenes):
    """After a reallocation that grew the list, the list is rebuilt from the stored allocation inputs
    and the moments are loaded into their new slots."""
    _checkpoint_round_trip(tmp_path, reallocated[2], scenes["on"])


# ----------------------------------------------------------------------------- blocked rotations


def test_blocked_rotations_stay_zero_on_the_same_compiled_run(scenes):
    _pairs_only(scenes)
    off, run = scenes["off"], scenes["run_off"]
    blocked = cluster(scenes["dim"], rolling=False, blocked=True, pair_kernel=scenes["kernel"])
    assert blocked.features == off.features
    assert float(off.params.rotation_blocked) == 0.0 and float(blocked.params.rotation_blocked) == 1.0
    _, free = _np(run(off.params, off.state))
    _, held = _np(run(blocked.params, off.state))   # one state pytree (a scene's list has its own functions)
    assert run._cache_size() == 1, "flipping Params.rotation_blocked compiled the run anew"
    np.testing.assert_array_equal(held["angular_velocity"], 0.0)
    assert np.count_nonzero(held["pair_history"].any(axis=(0, 2))) >= N_PAIRS[scenes["dim"]] - 2, "no moments"
    assert np.abs(free["angular_velocity"]).max() > 1.0
    assert not np.array_equal(held["position"], free["position"])
    # spinning at the start, with friction and global damping: blocked, ω keeps its initial value exactly
    spin = 50.0 * np.random.default_rng(1).standard_normal(off.state.angular_velocity.shape)
    damped = blocked.params.set(damping=jnp.full_like(blocked.params.damping, 50.0))
    _, held = _np(run(damped, off.state.set(angular_velocity=jnp.asarray(spin))))
    np.testing.assert_array_equal(held["angular_velocity"], np.broadcast_to(spin, held["angular_velocity"].shape))
    assert run._cache_size() == 1


def test_blocked_equals_free_without_moments(scenes):
    """Frictionless, undamped, spinning spheres: no moment acts, so blocking changes nothing."""
    _pairs_only(scenes)
    off, run = scenes["off"], scenes["run_off"]
    free = _params(off.params, friction=0.0)
    spin = 50.0 * np.random.default_rng(1).standard_normal(off.state.angular_velocity.shape)
    state = off.state.set(angular_velocity=jnp.asarray(spin))
    _, a = _np(run(free, state))
    _, b = _np(run(free.set(rotation_blocked=jnp.ones_like(free.rotation_blocked)), state))
    for name in ("position", "velocity", "angular_velocity"):
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    np.testing.assert_array_equal(a["angular_velocity"][-1], spin)
    assert np.abs(a["position"][-1] - a["position"][0]).max() > 1e-3 * R   # the spheres moved
