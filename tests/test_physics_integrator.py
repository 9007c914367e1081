"""The damped centred-difference update (reference paper eqs. 2-5) against a hand computation.

A free particle under gravity and a pair of unlike spheres in contact (Hertz normal
spring + Tsuji dashpot, incremental Mindlin spring with a Coulomb slider, rotations),
with Cundall's global damping α > 0: a few steps of jaxdem's step function are
compared with the same physics written out independently in numpy:

    F = m g + Σ contacts;   v(t+½) = [v(t−½)(1 − αΔt/2) + Δt F/m] / (1 + αΔt/2)   (eq. 2)
    ω(t+½) = [ω(t−½)(1 − αΔt/2) + Δt M/I] / (1 + αΔt/2)                          (eq. 3)
    x(t+1) = x(t) + v(t+½) Δt                                                    (eq. 4)
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from jaxdem.engine import Material, make_scene
from jaxdem.physics.restitution import damping_ratio_from_restitution

from test_physics_common import run_batch

MATS = {"a": Material(young_modulus=4.8e10, poisson_ratio=0.2, density=2800.0, friction=0.35, restitution=0.6),
        "b": Material(young_modulus=7.0e10, poisson_ratio=0.3, density=2500.0, friction=0.5, restitution=0.8)}
RADIUS = np.array([0.01, 0.007, 0.005])
SPECIES = [0, 1, 0]
ALPHA = 300.0   # 1/s, global damping
#: Lever arms of the tangential force about each centre. jaxdem applies F_t at R_i and R_j
#: from the centres (in the contact velocity and in the moments). If engine/forces.py moves
#: to contact-point levers R - δ/2 (which conserve angular momentum, see
#: test_physics_conservation), set this to True.
CONTACT_POINT_LEVERS = True
DT = 1.0e-7
STEPS = 3


def _cross_w(w, r):
    """ω × r (ω scalar in 2D)."""
    if r.shape[-1] == 2:
        return w * np.array([-r[1], r[0]])
    return np.cross(w, r)


def _moment(r, f):
    if r.shape[-1] == 2:
        return r[0] * f[1] - r[1] * f[0]
    return np.cross(r, f)


def hand_steps(x, v, w, gravity, steps):
    """The model written out for particles 0-1 in contact and 2 free; returns per-step (x, v, w)."""
    names = ["a", "b", "a"]
    m = np.array([4 / 3 * np.pi * RADIUS[k] ** 3 * MATS[names[k]].density for k in range(3)])
    inertia = 0.4 * m * RADIUS**2
    a, b = MATS["a"], MATS["b"]
    g_a, g_b = (mat.young_modulus / (2 * (1 + mat.poisson_ratio)) for mat in (a, b))
    e_star = 1 / ((1 - a.poisson_ratio**2) / a.young_modulus + (1 - b.poisson_ratio**2) / b.young_modulus)
    g_star = 1 / ((2 - a.poisson_ratio) / g_a + (2 - b.poisson_ratio) / g_b)
    mu = min(a.friction, b.friction)
    beta = float(damping_ratio_from_restitution(min(a.restitution, b.restitution), 1.5))
    r_star = RADIUS[0] * RADIUS[1] / (RADIUS[0] + RADIUS[1])
    m_star = m[0] * m[1] / (m[0] + m[1])
    k = 4 / 3 * e_star * np.sqrt(r_star)
    hist = np.zeros(x.shape[1])
    out = []
    x, v, w = x.copy(), v.copy(), w.copy()
    for _ in range(steps):
        force = m[:, None] * gravity[None, :]
        torque = np.zeros_like(w)
        branch = x[1] - x[0]
        dist = np.linalg.norm(branch)
        n = branch / dist
        overlap = RADIUS[0] + RADIUS[1] - dist
        assert overlap > 0
        v_rel = v[0] - v[1]
        l0, l1 = (RADIUS[0] - overlap / 2, RADIUS[1] - overlap / 2) if CONTACT_POINT_LEVERS else RADIUS[:2]
        fn = max(0.0, k * overlap**1.5 + beta * np.sqrt(m_star * k) * overlap**0.25 * (v_rel @ n))
        v_c = v_rel + _cross_w(l0 * w[0] + l1 * w[1], n)
        v_t = v_c - (v_c @ n) * n
        k_t = 8 * g_star * np.sqrt(r_star * overlap)
        proj = hist - (hist @ n) * n
        if np.linalg.norm(proj) > 0:
            proj *= np.linalg.norm(hist) / np.linalg.norm(proj)
        ft = proj - k_t * v_t * DT
        if np.linalg.norm(ft) >= mu * fn:
            ft *= mu * fn / np.linalg.norm(ft)
        hist = ft
        f0 = -fn * n + ft
        force[0] += f0
        force[1] -= f0
        torque[0] += _moment(l0 * n, ft)
        torque[1] += _moment(l1 * n, ft)
        c = 0.5 * ALPHA * DT
        v = (v * (1 - c) + DT * force / m[:, None]) / (1 + c)
        w = (w * (1 - c) + DT * (torque / inertia if w.ndim == 1 else torque / inertia[:, None])) / (1 + c)
        x = x + v * DT
        out.append((x.copy(), v.copy(), w.copy(), np.linalg.norm(ft) / (mu * fn)))
    return out


@pytest.mark.parametrize("dim", [2, 3])
def test_step_matches_hand_computation(dim):
    if dim == 3:
        n = np.array([1.0, 0.5, -0.3])
        gravity = np.array([0.0, 0.0, -9.81])
        w0 = np.array([[10.0, -20.0, 30.0], [-5.0, 15.0, 8.0], [1.0, 2.0, 3.0]])
        t = np.array([0.3, -0.2, 0.5])  # a tangential direction (made orthogonal below)
    else:
        n = np.array([1.0, 0.4])
        gravity = np.array([0.0, -9.81])
        w0 = np.array([10.0, -20.0, 3.0])
        t = np.array([-0.4, 1.0])
    n /= np.linalg.norm(n)
    t = t - (t @ n) * n
    t /= np.linalg.norm(t)
    overlap = 1.0e-5
    x0 = np.zeros((3, dim))
    x0[1] = (RADIUS[0] + RADIUS[1] - overlap) * n
    x0[2] = -0.05 * n  # far from both
    cases = {"stick": 0.01, "slide": 50.0}  # tangential speed of particle 0 (m/s)
    vs = []
    for speed in cases.values():
        v0 = np.zeros((3, dim))
        v0[0] = 0.3 * n + speed * t
        v0[1] = -0.2 * n
        v0[2] = 0.7 * t
        vs.append(v0)
    sc = make_scene(dim=dim, position=x0, radius=RADIUS, species=SPECIES, materials=MATS, species_names=["a", "b"],
                    velocity=vs[0], angular_velocity=w0, dt=DT, damping=ALPHA, gravity=tuple(gravity))
    f = sc.features
    assert f.rotation and f.tangential and f.normal_damping and f.global_damping and f.gravity
    states = [sc.state.set(velocity=jnp.asarray(v0)) for v0 in vs]
    _, rec = run_batch(sc, [sc.params] * len(states), states, STEPS)
    for b, (name, v0) in enumerate(zip(cases, vs)):
        hand = hand_steps(x0, v0, w0, gravity, STEPS)
        for s, (x_h, v_h, w_h, slip) in enumerate(hand):
            worst = {q: np.max(np.abs(rec[q][b, s] - h) / np.maximum(np.abs(h), 1e-300))
                     for q, h in (("velocity", v_h), ("angular_velocity", w_h), ("position", x_h))}
            print(dim, name, "step", s, "relative difference from the hand computation:",
                  ", ".join(f"{q} {v:.1e}" for q, v in worst.items()))
            # round-off only: measured at most 6.7e-16 (velocity), 3.5e-16 (spin), 3.4e-16 (position)
            np.testing.assert_allclose(rec["velocity"][b, s], v_h, rtol=3e-15, atol=0)
            np.testing.assert_allclose(rec["angular_velocity"][b, s], w_h, rtol=3e-15, atol=0)
            np.testing.assert_allclose(rec["position"][b, s], x_h, rtol=2e-15, atol=0)
        # the two cases really are a sticking and a sliding contact
        ratio = [h[3] for h in hand]
        print(dim, name, "|F_t| / mu F_n per step:", np.round(ratio, 4))
        assert (max(ratio) < 0.5) if name == "stick" else np.allclose(ratio, 1.0)
    # the free particle: damped free fall, closed form of eq. 2 iterated
    c = 0.5 * ALPHA * DT
    v_free = vs[0][2].copy()
    for s in range(STEPS):
        v_free = (v_free * (1 - c) + DT * gravity) / (1 + c)
        np.testing.assert_allclose(rec["velocity"][0, s, 2], v_free, rtol=1e-14)
    np.testing.assert_allclose(rec["angular_velocity"][0, -1, 2], w0[2] * ((1 - c) / (1 + c)) ** STEPS, rtol=1e-14)
