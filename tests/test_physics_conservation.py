"""Conservation laws: energy without damping or friction, momentum, angular momentum.

* A dense random periodic packing (slightly overlapping, random velocities),
  frictionless and elastic: the total energy, kinetic plus the Hertz potential
  8/15 E* √R* δ^{5/2} summed over contacts (computed here from positions by brute
  force), is conserved by the symplectic centred-difference scheme; the kinetic
  energy at integer time t is ½ m v(t−½)·v(t+½), the leapfrog estimate that makes
  a harmonic contact's energy exact. Total momentum Σ m v is conserved to round-off.
* Free-space collisions with friction, dashpots and rotations: Σ m v and the angular
  momentum Σ (m x × v + I ω) must be conserved to round-off: a contact's forces on
  its two spheres are opposite and act at one contact point, so their moments cancel
  about any point. (The state after a step holds x(t+1) and v(t+½); m x(t+1) × v(t+½)
  changes only by the moments of the forces at x(t+1), so the discrete invariant is exact.)
  This holds because the tangential force acts at the lever arms R − δ/2 from each centre,
  which meet at one point; lever arms R_i and R_j would leave each contact a moment δ n × F_t.
"""
from __future__ import annotations

import numpy as np

from jaxdem.space.neighbors import error_bits
import pytest

from jaxdem.engine import make_scene

from test_physics_common import brute_force_contacts, e_star_pair, glass, hertz_potential, relaxed_packing, run_single

N = 40
PHI = {2: 0.86, 3: 0.66}
#: Allowed, a few times the largest measured (2D and 3D): energy drift 7.6e-7 (leapfrog kinetic
#: energy) and 2.7e-6 (kinetic energy of the mean of the half-step velocities); momentum 4.9e-16 of
#: Σ m|v|; angular momentum 9.5e-13 of its scale.
TOL_DRIFT, TOL_DRIFT_MID, TOL_P, TOL_L = 3e-6, 1e-5, 3e-15, 5e-12


def _cross(a, b):
    if a.shape[-1] == 2:
        return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return np.cross(a, b)


@pytest.mark.parametrize("dim", [2, 3])
def test_energy_and_momentum_conserved_in_periodic_packing(dim):
    rows, x, r = relaxed_packing(N, dim, PHI[dim], seed=dim)
    box = rows.T
    frac = np.linalg.solve(box, x.T).T
    e_star = e_star_pair()
    pe0, n_contacts = hertz_potential(frac, box, r, e_star)
    assert n_contacts > N  # a connected, stressed packing
    mass = 4.0 / 3.0 * np.pi * r**3 * glass()["glass"].density
    rng = np.random.default_rng(10 + dim)
    v = rng.normal(size=(N, dim))
    v *= np.sqrt(pe0 / (0.5 * np.sum(mass[:, None] * v**2)))  # kinetic = potential energy
    # time step: omega dt = 0.01 for the stiffest Hertz tangent stiffness expected
    d_max = 3 * max(brute_force_contacts(frac, box, r).values())
    k = 2 * e_star * np.sqrt(r.min() / 2 * d_max)
    dt = 0.01 / np.sqrt(k / (mass.min() / 2))
    sc = make_scene(dim=dim, position=x, radius=r, species=[0] * N, materials=glass(), species_names=["glass"],
                    velocity=v, dt=dt, box_rows=rows, skin_ratio=0.05,  # thin skin: frequent rebuilds
                    tangential=False, dashpot=False)
    # undamped: α = 0 (global damping is compiled in, the identity at α = 0)
    assert not (sc.features.tangential or sc.features.normal_damping) and float(sc.params.damping) == 0.0
    n = 3000
    _, rec = run_single(sc, n)
    pos, vel = rec["position"], rec["velocity"]
    v_half = np.concatenate([np.asarray(sc.state.velocity)[None], vel])  # v(t - 1/2), t = 0..n
    ke = 0.5 * np.sum(mass[:, None, None] * (v_half[:-1] * v_half[1:]).transpose(1, 0, 2), axis=(0, 2))
    # potential at x(t), t = 1..n-1 (row k of rec holds x(k+1))
    every = 50
    ts = np.arange(0, n - 1, every)
    pe = np.array([hertz_potential(pos[t], box, r, e_star)[0] for t in ts])
    e0 = ke[0] + pe0  # at t = 0
    drift = np.max(np.abs((ke[ts + 1] + pe) / e0 - 1))
    v_mid = 0.5 * (v_half[:-1] + v_half[1:])  # the other second-order estimate of v(t)
    ke_mid = 0.5 * np.einsum("n,tnd->t", mass, v_mid**2)
    drift_mid = np.max(np.abs((ke_mid[ts + 1] + pe) / (ke_mid[0] + pe0) - 1))
    print(f"{dim}D: E0 {e0:.4e} J, {n_contacts} contacts, rebuilds {rec['rebuilds'][-1]}, "
          f"max |E/E0 - 1| = {drift:.2e} (with v(t) = mean of half steps: {drift_mid:.2e}), "
          f"KE/E0 range {ke.min() / e0:.3f}-{ke.max() / e0:.3f}")
    assert rec["rebuilds"][-1] > 0  # the neighbor list was rebuilt on the way
    assert np.ptp(ke) > 0.05 * e0  # energy really moved between kinetic and elastic
    p = np.einsum("n,tnd->td", mass, v_half)
    scale = np.sum(mass * np.linalg.norm(v, axis=-1))
    print(f"{dim}D: max |dP| / sum m|v| {np.max(np.abs(p - p[0])) / scale:.1e}")
    # the scheme's energy error is a bounded oscillation, of order (ω Δt)² = 1e-4 at most (ω Δt = 0.01
    # for the stiffest contact expected); measured far below it (see TOL_DRIFT)
    assert drift < TOL_DRIFT and drift_mid < TOL_DRIFT_MID
    assert np.max(np.abs(p - p[0])) < TOL_P * scale


def _free_cluster(dim):
    """Frictional, dissipative collisions of a free cluster of 12 spheres (cached per dim)."""
    if dim in _CLUSTER:
        return _CLUSTER[dim]
    rng = np.random.default_rng(3 + dim)
    n = 12
    r = 1.0e-3 * (1.0 + 0.5 * rng.random(n))
    x = np.zeros((0, dim))
    ball = 10e-3 if dim == 2 else 7e-3
    while len(x) < n:  # random non-overlapping centres in a ball
        c = rng.uniform(-1, 1, dim) * ball
        if np.linalg.norm(c) < ball and np.all(np.linalg.norm(x - c, axis=-1) > 2 * 1.5e-3 * 1.05):
            x = np.vstack([x, c])
    x -= x.mean(0)
    # converging, shearing and spinning: every pair contact slides or sticks
    v = -x * 4e3 + rng.normal(size=(n, dim)) * 2.0
    w = rng.normal(size=(n,) if dim == 2 else (n, 3)) * 2e3
    mats = glass(friction=0.5, restitution=0.7)
    mass = 4.0 / 3.0 * np.pi * r**3 * mats["glass"].density
    inertia = 0.4 * mass * r**2
    sc = make_scene(dim=dim, position=x, radius=r, species=[0] * n, materials=mats, species_names=["glass"],
                    velocity=v, angular_velocity=w, dt=2e-8, skin_ratio=0.3, capacity_multiplier=30.0)
    assert sc.features.rotation and sc.features.tangential and sc.features.normal_damping
    final, rec = run_single(sc, 100, every=100)
    # this bare loop has no reallocation: the list must have held every pair throughout
    assert error_bits(final.neighbors) == 0
    pos = np.concatenate([x[None], rec["position"]])
    vel = np.concatenate([v[None], rec["velocity"]])
    om = np.concatenate([w[None], rec["angular_velocity"]])
    # state after a step holds x(t+1) and v(t+1/2): their cross product changes only by the moments at x(t+1)
    p = np.einsum("n,tnd->td", mass, vel)
    L = np.einsum("n,tn...->t...", mass, _cross(pos, vel)) + np.einsum("n,tn...->t...", inertia, om)
    p_scale = np.sum(mass * np.linalg.norm(v, axis=-1))
    L_scale = np.sum(mass * np.linalg.norm(_cross(x, v).reshape(n, -1), axis=-1)) + \
        np.sum(inertia * np.abs(w).reshape(n, -1).max(-1))
    ke = 0.5 * np.sum(mass * np.sum(vel**2, -1), -1)
    print(f"{dim}D: KE lost {1 - ke[-1] / ke[0]:.3f}, max |dP|/P {np.max(np.abs(p - p[0])) / p_scale:.1e}, "
          f"max |dL|/L {np.max(np.abs(L - L[0])) / L_scale:.1e}")
    assert ke[-1] < 0.97 * ke[0]  # collisions happened (and dissipated)
    _CLUSTER[dim] = p, p_scale, L, L_scale
    return _CLUSTER[dim]


_CLUSTER = {}


@pytest.mark.parametrize("dim", [2, 3])
def test_momentum_conserved_in_free_space_with_friction(dim):
    p, p_scale, _, _ = _free_cluster(dim)
    assert np.max(np.abs(p - p[0])) < TOL_P * p_scale


# Lever arms R - delta/2 (engine/forces.py) sum to the centre distance; with R_i, R_j each
# contact left a spurious moment delta n x F_t (relative drift ~4e-4 here).
@pytest.mark.parametrize("dim", [2, 3])
def test_angular_momentum_conserved_in_free_space_with_friction(dim):
    _, _, L, L_scale = _free_cluster(dim)
    assert np.max(np.abs(L - L[0])) < TOL_L * L_scale
