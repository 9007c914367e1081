"""Friction against analytic answers: oblique impacts on a rigid wall and a sliding block.

Rigid-body impulse theory for a sphere (I = 2/5 m R^2) hitting a wall with normal
ŵ, normal approach speed v_n and tangential velocity v_t along t̂, no initial spin:

* gross sliding over the whole contact (v_t > 7/2 μ (1 + e) v_n): the friction impulse
  is μ times the normal one, Δv_t = −μ (1 + e) v_n, Δω = 5/2 μ (1 + e) v_n / R (ŵ × t̂);
* always, for any stick/slip history: the contact forces act at the contact point
  (lever R along −ŵ), so the angular momentum about that point,
  L = I ω + m R ŵ × v, is conserved; the friction impulse is bounded by Coulomb,
  |Δv_t| ≤ μ |Δv_n|, and kinetic energy cannot grow;
* in the rigid (stiff-spring) limit a contact that sticks ends rolling,
  v_t' = 5/7 v_t (from the conserved L with slip velocity 0). With Mindlin's
  k_t = 8 G* √(R* δ) the exit slip is not zero (the tangential spring rebounds, as
  in Maw, Barber & Fawcett 1976); it vanishes as k_t grows (measured exit slip / v_t at
  v_t/v_n = 0.2, e = 1: 0.82 at 1×, 0.30 at 10×, 0.023 at 100×, 0.0013 at 1000×).
  The rolling check uses 1000× k_t (ω_t Δt ≈ 0.2, still well resolved).

In gross sliding with a Tsuji dashpot the Coulomb limit μ F_n grows like δ^{-3/4}
at first touch, faster than the spring can follow, so a short initial stick lowers
the friction impulse slightly (0.5 % at 80°); elastic contacts slide throughout.

A block (a sphere with rotations blocked) launched at v0 on a horizontal wall under
gravity stops after v0² / (2 μ g).
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from jaxdem.engine import Wall, make_scene

from test_physics_common import e_star_wall, glass, hertz_impact, run_batch, sphere_mass

R = 0.01
MU = 0.3
G = 9.81


def _frame(dim):
    """Wall normal ŵ and tangential direction t̂ (off-axis in 3D)."""
    if dim == 2:
        return np.array([0.0, 1.0]), np.array([1.0, 0.0])
    a = np.deg2rad(30.0)
    return np.array([0.0, 0.0, 1.0]), np.array([np.cos(a), np.sin(a), 0.0])


def _cross(a, b):
    """a × b; a scalar (z) in 2D."""
    if a.shape[-1] == 2:
        return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return np.cross(a, b)


def _contact_momentum(m, inertia, w_hat, v, omega):
    """Angular momentum about the contact point: I ω + m R ŵ × v."""
    return inertia * omega + m * R * _cross(np.broadcast_to(w_hat, v.shape), v)


CASES = [  # (name, v_t / v_n, restitution, tangential stiffness ratio factor)
    ("gross-e1", 6.0, 1.0, 1.0),
    ("gross-e0.5", 6.0, 0.5, 1.0),
    ("small-e1", 0.2, 1.0, 1.0),
    ("small-e0.5", 0.2, 0.5, 1.0),
    ("small-stiff-e1", 0.2, 1.0, 1000.0),
    ("small-stiff-e0.5", 0.2, 0.5, 1000.0),
]


@pytest.fixture(scope="module", params=[2, 3], ids=["2d", "3d"])
def oblique(request):
    """All oblique impacts of one dimension in one vmapped run."""
    from jaxdem.physics.restitution import damping_ratio_from_restitution

    dim = request.param
    w_hat, t_hat = _frame(dim)
    v_n = 1.0
    m = sphere_mass(R)
    t_c = hertz_impact(m, R, e_star_wall(), v_n)[0]
    dt = t_c / 800
    base = make_scene(dim=dim, position=[(R + 5 * v_n * dt) * w_hat], radius=[R], species=[0],
                      materials=glass(friction=MU, restitution=0.5), species_names=["glass"],
                      velocity=[-v_n * w_hat], dt=dt, walls=[Wall(point=(0.0,) * dim, normal=tuple(w_hat))])
    assert base.features.rotation and base.features.tangential
    params_list, state_list = [], []
    for _, ratio, e, stiff in CASES:
        walls = base.params.walls
        walls = walls.set(damping=jnp.full_like(walls.damping, damping_ratio_from_restitution(e, 1.5)),
                          stiffness_ratio=walls.stiffness_ratio * stiff)
        params_list.append(base.params.set(walls=walls))
        state_list.append(base.state.set(velocity=jnp.asarray([-v_n * w_hat + ratio * v_n * t_hat])))
    n = int(1.5 * t_c / dt)
    _, rec = run_batch(base, params_list, state_list, n)
    return dict(dim=dim, w_hat=w_hat, t_hat=t_hat, v_n=v_n, m=m, inertia=0.4 * m * R**2, rec=rec,
                v0=np.stack([np.asarray(s.velocity[0]) for s in state_list]))


def _case(oblique, name):
    k = [c[0] for c in CASES].index(name)
    rec = oblique["rec"]
    v = rec["velocity"][k, :, 0]
    w = rec["angular_velocity"][k, :, 0]
    x = rec["position"][k, :, 0]
    gap = x @ oblique["w_hat"] - R
    assert (gap < 0).any() and gap[-1] > 0, "the impact must be complete within the record"
    return CASES[k], v, w, gap


@pytest.mark.parametrize("name", ["gross-e1", "gross-e0.5"])
def test_oblique_gross_sliding(oblique, name):
    (_, ratio, e, _), v, w, _ = _case(oblique, name)
    w_hat, t_hat, v_n = oblique["w_hat"], oblique["t_hat"], oblique["v_n"]
    assert ratio > 3.5 * MU * (1 + e)  # the theory's condition for sliding throughout
    dv_t = (v[-1] - v[0]) @ t_hat   # velocity before contact is v[0] (force-free steps)
    dv_n = (v[-1] - v[0]) @ w_hat
    expected_dv_t = -MU * (1 + e) * v_n
    axis = _cross(w_hat, t_hat)
    dw = w[-1] @ axis if oblique["dim"] == 3 else w[-1] * axis
    expected_dw = 2.5 * MU * (1 + e) * v_n / R
    print(f"{oblique['dim']}D {name}: dv_n {dv_n:.6f} (exp {(1 + e) * v_n}), dv_t {dv_t:.6f} (exp {expected_dv_t}),"
          f" dw {dw:.5f} (exp {expected_dw:.5f})")
    assert abs(dv_n / ((1 + e) * v_n) - 1) < 0.01
    assert abs(dv_t / expected_dv_t - 1) < 0.01
    assert abs(dw / expected_dw - 1) < 0.01
    if oblique["dim"] == 3:  # no velocity or spin out of the plane of incidence
        assert abs((v[-1] - v[0]) @ axis) < 1e-12 * v_n
        assert np.linalg.norm(w[-1] - (w[-1] @ axis) * axis) < 1e-9 * abs(expected_dw)


@pytest.mark.parametrize("name", [c[0] for c in CASES])
def test_oblique_invariants(oblique, name):
    """Exact for any stick/slip history: L about the contact point, Coulomb bound, no energy gain."""
    (_, ratio, e, _), v, w, gap = _case(oblique, name)
    m, inertia, w_hat = oblique["m"], oblique["inertia"], oblique["w_hat"]
    L = _contact_momentum(m, inertia, w_hat, v, w)
    L0 = _contact_momentum(m, inertia, w_hat, oblique["v0"][[c[0] for c in CASES].index(name)], 0.0 * w[0])
    scale = m * R * np.linalg.norm(v[0])
    assert np.max(np.abs(L - L0)) < 1e-12 * scale
    dv = v[-1] - v[0]
    dv_n = dv @ w_hat
    dv_t = np.linalg.norm(dv - dv_n * w_hat)
    assert dv_t <= MU * dv_n * (1 + 1e-9)
    ke = 0.5 * m * np.sum(v**2, -1) + 0.5 * inertia * (w**2 if w.ndim == 1 else np.sum(w**2, -1))
    assert ke[-1] <= ke[0] * (1 + 1e-12)
    if e == 1.0 and ratio >= 1.0:  # frictional sliding dissipates
        assert ke[-1] < ke[0] * (1 - 1e-3)


@pytest.mark.parametrize("name", ["small-stiff-e1", "small-stiff-e0.5"])
def test_oblique_small_angle_rigid_limit_rolls(oblique, name):
    """Stiff tangential spring (rigid-Coulomb limit): a sticking impact ends rolling, v_t' = 5/7 v_t."""
    (_, ratio, e, _), v, w, _ = _case(oblique, name)
    w_hat, t_hat, v_n = oblique["w_hat"], oblique["t_hat"], oblique["v_n"]
    assert ratio < 3.5 * MU * (1 + e)  # sliding stops during the contact
    v_t0 = ratio * v_n
    v_t = v[-1] @ t_hat
    slip = v[-1] - (v[-1] @ w_hat) * w_hat + (R * np.cross(w[-1], -w_hat) if oblique["dim"] == 3 else
                                              R * w[-1] * np.array([w_hat[1], -w_hat[0]]))
    print(f"{oblique['dim']}D {name}: v_t'/v_t {v_t / v_t0:.5f} (exp {5 / 7:.5f}), "
          f"exit slip/v_t {np.linalg.norm(slip) / v_t0:.2e}")
    assert abs(v_t / (5 / 7 * v_t0) - 1) < 0.01
    assert np.linalg.norm(slip) < 0.01 * v_t0


@pytest.fixture(scope="module", params=[2, 3], ids=["2d", "3d"])
def sliding(request):
    dim = request.param
    w_hat, t_hat = _frame(dim)
    m = sphere_mass(R)
    k_hertz = 4.0 / 3.0 * e_star_wall() * np.sqrt(R)
    d_eq = (m * G / k_hertz) ** (2.0 / 3.0)  # static equilibrium overlap: F_n(d_eq) = m g
    omega = np.sqrt(1.5 * k_hertz * np.sqrt(d_eq) / m)
    dt = 0.1 / omega
    v0 = 0.5
    mus = (0.2, 0.5)
    base = make_scene(dim=dim, position=[(R - d_eq) * w_hat], radius=[R], species=[0],
                      materials=glass(friction=0.5), species_names=["glass"], velocity=[v0 * t_hat],
                      dt=dt, rotation=False, gravity=tuple(-G * w_hat),
                      walls=[Wall(point=(0.0,) * dim, normal=tuple(w_hat))])
    assert not base.features.rotation and base.features.tangential and base.features.gravity
    params_list = [base.params.set(walls=base.params.walls.set(
        friction=jnp.full_like(base.params.walls.friction, mu))) for mu in mus]
    t_stop = v0 / (min(mus) * G)
    every = 200
    n = int(1.2 * t_stop / dt / every)
    _, rec = run_batch(base, params_list, [base.state] * len(mus), n, every)
    return dict(dim=dim, w_hat=w_hat, t_hat=t_hat, v0=v0, mus=mus, rec=rec, dt=dt, every=every,
                x0=np.asarray(base.state.position[0]))


@pytest.mark.parametrize("k", [0, 1], ids=["mu0.2", "mu0.5"])
def test_sliding_block_stops_after_v0_squared_over_2_mu_g(sliding, k):
    mu, v0, t_hat = sliding["mus"][k], sliding["v0"], sliding["t_hat"]
    x = sliding["rec"]["position"][k, :, 0]
    v = sliding["rec"]["velocity"][k, :, 0]
    distance = (x[-1] - sliding["x0"]) @ t_hat
    expected = v0**2 / (2 * mu * G)
    print(f"{sliding['dim']}D mu={mu}: distance {distance:.6f} m, expected {expected:.6f} m, "
          f"rel {distance / expected - 1:+.2e}")
    assert abs(distance / expected - 1) < 0.01
    # it has stopped, and moved neither off its line nor off the wall
    assert np.linalg.norm(v[-1]) < 1e-2 * v0 and np.linalg.norm(v[-5:] @ t_hat) < 1e-2 * v0 * 5
    off_line = x[-1] - sliding["x0"] - distance * t_hat
    assert np.linalg.norm(off_line) < 1e-6 * expected
    # constant deceleration mu g while it slides: v(t) = v0 - mu g t (velocity at t - dt/2)
    t = (np.arange(1, len(x) + 1) * sliding["every"] - 0.5) * sliding["dt"]
    sliding_now = t < 0.8 * v0 / (mu * G)
    v_t = v[sliding_now] @ t_hat
    assert np.max(np.abs(v_t - (v0 - mu * G * t[sliding_now]))) < 1e-3 * v0
