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

from test_physics_common import e_star_pair, e_star_wall, glass, hertz_impact, run_batch, sphere_mass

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
                      velocity=[-v_n * w_hat], dt=dt, walls=[Wall(point=(0.0,) * dim, normal=tuple(w_hat))],
                      pair_kernel="xla")   # one sphere, no pairs: the fused pair loop would only be compiled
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


#: Allowed relative errors, a few times those measured (2D and 3D): Δv_n 8.2e-11 (e = 1) and 2.8e-5
#: (e = 0.5); the spin given by the friction impulse 7.3e-15; for e = 1 the impulse ratio 1.9e-14 and
#: Δv_t, Δω against the impulse theory 8.2e-11.
TOL_DVN = {1.0: 5e-10, 0.5: 1e-4}
TOL_SPIN = 5e-14
TOL_IMPULSE = 1e-13
TOL_GROSS = 5e-10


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
    # the friction impulse against μ times the normal one, and the spin it gives (lever R) against it
    errors = dict(dv_n=dv_n / ((1 + e) * v_n) - 1, dv_t=dv_t / expected_dv_t - 1, dw=dw / expected_dw - 1,
                  impulse=dv_t / (-MU * dv_n) - 1, spin_of_impulse=dw / (-2.5 * dv_t / R) - 1)
    print(f"{oblique['dim']}D {name}: " + ", ".join(f"{k} {v:+.2e}" for k, v in errors.items()))
    assert abs(errors["dv_n"]) < TOL_DVN[e], errors
    assert abs(errors["spin_of_impulse"]) < TOL_SPIN, errors
    if e == 1.0:   # slides throughout: the impulse theory's values
        assert abs(errors["impulse"]) < TOL_IMPULSE, errors
        for k in ("dv_t", "dw"):
            assert abs(errors[k]) < TOL_GROSS, (k, errors)
    else:   # the Tsuji dashpot's short stick at first touch lowers the friction impulse (see above)
        assert -1e-2 < errors["impulse"] < 0, errors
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
    print(f"{oblique['dim']}D {name}: max |L - L0| / (m R |v0|) {np.max(np.abs(L - L0)) / scale:.1e}")
    assert np.max(np.abs(L - L0)) < 1e-14 * scale   # measured at most 2.0e-15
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
    print(f"{oblique['dim']}D {name}: v_t'/v_t {v_t / v_t0:.5f} (exp {5 / 7:.5f}, rel {v_t / (5 / 7 * v_t0) - 1:+.1e}), "
          f"exit slip/v_t {np.linalg.norm(slip) / v_t0:.2e}")
    # the rigid limit is approached as k_t grows (exit slip 0.0013 of v_t at 1000× k_t, see above):
    # bounds a few times those measured there
    assert abs(v_t / (5 / 7 * v_t0) - 1) < 2e-3   # measured at most 5.1e-4 (e = 1)
    assert np.linalg.norm(slip) < 5e-3 * v_t0     # measured at most 1.3e-3 (e = 1)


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
                      walls=[Wall(point=(0.0,) * dim, normal=tuple(w_hat))], pair_kernel="xla")   # no pairs
    assert not base.features.rotation and base.features.tangential and base.features.gravity
    params_list = [base.params.set(walls=base.params.walls.set(
        friction=jnp.full_like(base.params.walls.friction, mu))) for mu in mus]
    t_stop = v0 / (min(mus) * G)
    every = 200
    n = int(1.2 * t_stop / dt / every)
    _, rec = run_batch(base, params_list, [base.state] * len(mus), n, every)
    return dict(dim=dim, w_hat=w_hat, t_hat=t_hat, v0=v0, mus=mus, rec=rec, dt=dt, every=every,
                x0=np.asarray(base.state.position[0]))


#: Allowed, a few times the largest measured (2D and 3D, μ = 0.2 and 0.5): distance 6.8e-5 of
#: v0²/(2μg); speed left at the end 5.7e-4 of v0 (the tangential spring's last oscillation, of
#: ω Δt = 0.1); off its line 2.0e-13 of the distance; v(t) off v0 − μ g t 3.3e-5 of v0.
TOL_SLIDE = dict(distance=3e-4, stopped=2e-3, off_line=1e-12, line=1.5e-4)


@pytest.mark.parametrize("k", [0, 1], ids=["mu0.2", "mu0.5"])
def test_sliding_block_stops_after_v0_squared_over_2_mu_g(sliding, k):
    mu, v0, t_hat = sliding["mus"][k], sliding["v0"], sliding["t_hat"]
    x = sliding["rec"]["position"][k, :, 0]
    v = sliding["rec"]["velocity"][k, :, 0]
    distance = (x[-1] - sliding["x0"]) @ t_hat
    expected = v0**2 / (2 * mu * G)
    off_line = x[-1] - sliding["x0"] - distance * t_hat
    # constant deceleration mu g while it slides: v(t) = v0 - mu g t (velocity at t - dt/2)
    t = (np.arange(1, len(x) + 1) * sliding["every"] - 0.5) * sliding["dt"]
    sliding_now = t < 0.8 * v0 / (mu * G)
    v_t = v[sliding_now] @ t_hat
    line = np.max(np.abs(v_t - (v0 - mu * G * t[sliding_now]))) / v0
    print(f"{sliding['dim']}D mu={mu}: distance {distance:.6f} m, expected {expected:.6f} m, "
          f"rel {distance / expected - 1:+.2e}; final speed / v0 {np.linalg.norm(v[-1]) / v0:.1e}, "
          f"last records {np.max(np.abs(v[-5:] @ t_hat)) / v0:.1e}; off its line {np.linalg.norm(off_line) / expected:.1e}; "
          f"v(t) off v0 - mu g t {line:.1e}")
    assert abs(distance / expected - 1) < TOL_SLIDE["distance"]
    # it has stopped, and moved neither off its line nor off the wall
    assert np.linalg.norm(v[-1]) < TOL_SLIDE["stopped"] * v0 and np.max(np.abs(v[-5:] @ t_hat)) < TOL_SLIDE["stopped"] * v0
    assert np.linalg.norm(off_line) < TOL_SLIDE["off_line"] * expected
    assert line < TOL_SLIDE["line"]


# --- two spheres -------------------------------------------------------------------------
#
# Two equal spheres (mass m, I = 2/5 m R², no spin) meet with relative normal speed v_n and
# relative tangential speed w0 along t̂ (sphere 0 relative to sphere 1, centre of mass at rest).
# Equal and opposite impulses J: the relative velocity changes by 2J/m, each spin by
# R n × J_t / I (both the same way), and the slip of the contact point by 7 J_t / m.
#
# * Gross sliding (w0 > 7/2 μ (1 + e) v_n, as against a wall with m* = m/2): at every step of
#   the contact the slider is at the Coulomb limit, |F_t| = μ F_n, so in the contact frame the
#   tangential impulse is μ times the normal one (exactly, step by step; with a Tsuji dashpot
#   a short stick at first touch lowers it by 0.5 %, as against a wall); the rigid-body
#   changes follow, Δu_n = (1 + e) v_n, Δu_t = −μ (1 + e) v_n, Δω = 5/4 μ (1 + e) v_n / R,
#   in the limit of an instantaneous impact: while the spheres slide past each other the
#   contact normal turns by θ ≈ w0 t_c / 2R, and the fast tangential motion then has a part
#   w0 θ along it. At v_n = 1 m/s (θ = 0.02 rad) that changed Δu_n by 6 % and Δu_t by 10 %;
#   at v_n = 0.1 mm/s, θ ≈ 1.5e-5 rad and the impulse theory holds (the levers R − δ/2 differ
#   from R by δ/2R ~ 1e-6 there).
# * Stick with reversal: linear springs with k_t/k_n = 18/7 make the sticking tangential
#   oscillation (ω_t² = 7 k_t / m) three times as fast as the normal one (ω_n² = 2 k_n / m),
#   so over the contact, π/ω_n, the slip turns through 3π: it leaves reversed, w = −w0, the
#   tangential impulse is −2/7 m w0 (Δu_t = −4/7 w0, Δω = 5/7 w0 / R), and it sticks
#   throughout when (18/7) w0/v_n < μ (|F_t|/F_n = (18/7)(w0/v_n)|sin 3x|/(3 sin x) ≤ that).

PAIR_CASES = [  # (name, law, w0 / v_n, restitution)
    ("pair-gross-e1", "hertz_mindlin", 6.0, 1.0),
    ("pair-gross-e0.5", "hertz_mindlin", 6.0, 0.5),
    ("pair-stick-reversal", "linear", 0.05, 1.0),
]
REVERSAL_RATIO = 18.0 / 7.0   # k_t / k_n: ω_t = 3 ω_n
#: Normal approach speed (m/s): slow enough that the contact normal hardly turns (see above;
#: the sticking impact at 1 m/s turned it by ~4e-5 rad, which with J_n/J_t = 70 moved Δu_t by 1e-3).
PAIR_SPEED = 1.0e-4


def _pair_run(dim, law, cases):
    """Two-sphere oblique impacts of one law, vmapped; every step recorded. The spheres start
    overlapping by v_n Δt, as if they touched one step earlier (so the first step's tangential
    increment w0 Δt is the displacement since first touch)."""
    from jaxdem.physics.restitution import damping_ratio_from_restitution

    n_hat, t_hat = _frame(dim)
    v_n = PAIR_SPEED
    m = sphere_mass(R)
    if law == "linear":
        t_c = np.pi / np.sqrt(2.0 * (2.0 * e_star_pair() * R / 2) / m)
    else:
        t_c = hertz_impact(m / 2, R / 2, e_star_pair(), v_n)[0]
    dt = t_c / 1000
    pos = np.stack([np.zeros(dim), (2 * R - v_n * dt) * n_hat])
    base = make_scene(dim=dim, position=pos, radius=[R, R], species=[0, 0], model=law,
                      materials=glass(friction=MU, restitution=0.5), species_names=["glass"], dt=dt)
    assert base.features.rotation and base.features.tangential and base.n == 2
    params_list, state_list = [], []
    for _, _, ratio, e in cases:
        pt = base.params.pairs
        pt = pt.set(damping=jnp.full_like(pt.damping, damping_ratio_from_restitution(e, 1.0 if law == "linear" else 1.5)))
        if law == "linear":
            pt = pt.set(stiffness_ratio=jnp.full_like(pt.stiffness_ratio, REVERSAL_RATIO))
        params_list.append(base.params.set(pairs=pt))
        u = v_n * n_hat + ratio * v_n * t_hat   # of sphere 0 relative to sphere 1
        state_list.append(base.state.set(velocity=jnp.asarray(np.stack([u / 2, -u / 2]))))
    n = int(1.4 * t_c / dt)
    _, rec = run_batch(base, params_list, state_list, n)
    out = {}
    for k, (name, _, ratio, e) in enumerate(cases):
        v = np.concatenate([np.asarray(state_list[k].velocity)[None], rec["velocity"][k]])   # v(k − ½), k = 0..n
        x = np.concatenate([pos[None], rec["position"][k][:-1]])                             # x(k), k = 0..n−1
        force = m * np.diff(v, axis=0) / dt                  # on sphere 0, at step k (evaluated at x(k))
        branch = x[:, 1] - x[:, 0]
        normal = branch / np.linalg.norm(branch, axis=1)[:, None]
        fn = -np.sum(force[:, 0] * normal, axis=1)
        ft = np.linalg.norm(force[:, 0] + fn[:, None] * normal, axis=1)
        w = rec["angular_velocity"][k]
        out[name] = dict(ratio=ratio, e=e, v=v, w=np.concatenate([np.zeros_like(w[:1]), w]), fn=fn, ft=ft,
                         normal=normal, gap=np.linalg.norm(branch, axis=1) - 2 * R)
    return dict(dim=dim, n_hat=n_hat, t_hat=t_hat, v_n=v_n, m=m, dt=dt, cases=out)


@pytest.fixture(scope="module", params=[2, 3], ids=["2d", "3d"])
def pair_oblique(request):
    dim = request.param
    return {law: _pair_run(dim, law, [c for c in PAIR_CASES if c[1] == law]) for law in ("hertz_mindlin", "linear")}


def _relative_motion(run, c):
    """Relative velocity u = v_0 − v_1, the spins' sum axis component, and the contact point's
    slip w = u_t + R (ω_0 + ω_1) × n̂ (after the contact, levers R), at the end of the record."""
    n_hat, t_hat = run["n_hat"], run["t_hat"]
    u = c["v"][:, 0] - c["v"][:, 1]
    axis = _cross(n_hat, t_hat)
    spin = c["w"] @ axis if run["dim"] == 3 else c["w"] * axis   # (steps, 2): each sphere about n̂ × t̂
    # ω × n̂ along t̂: for ω = s (n̂ × t̂), (n̂ × t̂) × n̂ = t̂
    slip = u @ t_hat + R * np.sum(spin, axis=1)
    return u, spin, slip


@pytest.mark.parametrize("name", ["pair-gross-e1", "pair-gross-e0.5"])
def test_sphere_pair_gross_sliding(pair_oblique, name):
    run = pair_oblique["hertz_mindlin"]
    c = run["cases"][name]
    e, v_n, t_hat, n_hat = c["e"], run["v_n"], run["t_hat"], run["n_hat"]
    assert c["ratio"] > 3.5 * MU * (1 + e) and c["gap"][-1] > 0 and (c["gap"] < 0).any()
    touching = c["fn"] > 0
    # the contact frame: J_t = μ J_n, and for the elastic contact at every step
    j_n, j_t = np.sum(c["fn"][touching]), np.sum(c["ft"][touching])
    # (forces from velocity differences: compared with the peak force, at whose scale they are exact)
    off_limit = np.abs(c["ft"][touching] - MU * c["fn"][touching]) / (MU * np.max(c["fn"]))
    per_step = np.max(off_limit)
    # at the Coulomb limit from some step on to the end of the contact (the first for e = 1; after
    # the dashpot's short stick, 19 of 876 steps, for e = 0.5): measured off it by at most 7.3e-13 there
    first = int(np.argmax(off_limit < 3e-12))
    print(f"{run['dim']}D {name}: at the limit from step {first} of {touching.sum()} on, then off it by at most "
          f"{np.max(off_limit[first:]):.1e}")
    assert np.all(off_limit[first:] < 3e-12) and first < 0.05 * touching.sum()
    u, spin, slip = _relative_motion(run, c)
    du_n, du_t = (u[-1] - u[0]) @ n_hat, (u[-1] - u[0]) @ t_hat
    dw = spin[-1] - spin[0]
    expected_dw = -1.25 * MU * (1 + e) * v_n / R
    turn = np.arccos(np.clip(c["normal"][touching][-1] @ c["normal"][touching][0], -1, 1))
    # the velocities follow the impulses as rigid bodies: with J_t/J_n = μ (elastic) they are the
    # impulse theory's; with the dashpot's short initial stick, J_t/J_n is a little below μ
    ratio = j_t / j_n
    errors = dict(impulse=ratio / MU - 1, du_n=du_n / (-(1 + e) * v_n) - 1, du_t=du_t / (-ratio * (1 + e) * v_n) - 1,
                  dw0=dw[0] / (expected_dw * ratio / MU) - 1, dw1=dw[1] / (expected_dw * ratio / MU) - 1)
    print(f"{run['dim']}D {name}: per step max |F_t - mu F_n| / (mu F_n peak) {per_step:.1e}, normal turned {turn:.1e} rad, "
          + ", ".join(f"{k} {v:+.2e}" for k, v in errors.items()))
    if e == 1.0:   # elastic: slides from the first step to the last
        assert per_step < 3e-12   # measured 5.2e-13
        assert abs(errors["impulse"]) < 3e-13   # measured 4.0e-14
    else:   # the Tsuji dashpot's limit μ F_n grows like δ^(-3/4) at first touch: a short stick
        assert -1e-2 < errors["impulse"] < 0   # measured -4.7e-3 (physics, not error: see above)
    for k in ("du_n", "du_t", "dw0", "dw1"):
        assert abs(errors[k]) < 3e-4, k   # measured at most 6.7e-5 (du_n, e = 0.5)
    assert abs(slip[-1]) > 0 and slip[-1] > 0   # still slipping forward when it leaves
    if run["dim"] == 3:   # nothing out of the plane of incidence
        axis = _cross(n_hat, t_hat)
        assert abs((u[-1] - u[0]) @ axis) < 1e-12 * v_n
        assert np.max(np.abs(c["w"][-1] - np.outer(spin[-1], axis))) < 1e-9 * abs(expected_dw)


def test_sphere_pair_stick_reverses_the_slip(pair_oblique):
    run = pair_oblique["linear"]
    c = run["cases"]["pair-stick-reversal"]
    v_n, n_hat, t_hat = run["v_n"], run["n_hat"], run["t_hat"]
    w0 = c["ratio"] * v_n
    assert REVERSAL_RATIO * c["ratio"] < MU and c["gap"][-1] > 0
    touching = c["fn"] > 0
    stick = np.max(c["ft"][touching] / (MU * c["fn"][touching]))
    u, spin, slip = _relative_motion(run, c)
    du_n, du_t = (u[-1] - u[0]) @ n_hat, (u[-1] - u[0]) @ t_hat
    dw = spin[-1] - spin[0]
    errors = dict(exit_slip=slip[-1] / -w0 - 1, du_n=du_n / (-2 * v_n) - 1, du_t=du_t / (-4 / 7 * w0) - 1,
                  dw0=dw[0] / (-5 / 7 * w0 / R) - 1, dw1=dw[1] / (-5 / 7 * w0 / R) - 1)
    turns = int(np.sum(np.diff(np.sign(slip)) != 0))
    print(f"{run['dim']}D stick: max |F_t|/(mu F_n) {stick:.3f}, slip changes sign {turns} times, "
          + ", ".join(f"{k} {v:+.2e}" for k, v in errors.items()))
    bound = REVERSAL_RATIO * c["ratio"] / MU   # |F_t|/(μ F_n) at most this, reached at first and last touch
    assert stick < bound * (1 + 1e-2)   # sticks throughout: measured 0.429, bound 0.4286
    assert turns == 3    # w ∝ cos 3ω_n t: zero at 3ω_n t = π/2, 3π/2, 5π/2
    for k, v in errors.items():
        assert abs(v) < 5e-7, k   # measured at most 1.1e-7 (the exit slip)
