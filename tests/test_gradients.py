"""Gradients through the whole step (contact law, slot-map sums, neighbor-list cond,
integration), against central finite differences and against impulse theory.

Two equal spheres collide obliquely in free space (no damping, restitution 1) with a
tangential speed high enough for gross sliding over the whole contact. The friction
impulse is then μ times the normal one, so each sphere's final spin is linear in μ:
ω' = 5/2 μ |Δv_n| / R per sphere (Δv_n its normal velocity change, (1 + e) v_n,rel / 2 for
equal masses), and dω'/dμ ≈ ω'/μ. Reverse-mode
``jax.grad`` of ω'(μ) through a ``lax.fori_loop`` of steps must match both the central
difference of two forward runs and that analytic derivative.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from jaxdem.engine import make_scene

from test_physics_common import glass

R = 0.01
V_N = 0.01  # relative normal approach speed (m/s): slow, so the contact lasts ~150 steps
V_T = 0.05  # relative tangential speed: above the 7 μ v_n of sliding throughout (2.4x at μ = 0.3)
STEPS = 600


@pytest.fixture(scope="module")
def collision():
    # slow enough that the spheres barely move sideways while in contact (the theory's fixed
    # normal): at 20 m/s tangential they slid past each other with most of the impulse missing
    gap = 1.0e-7
    position = np.array([[0.0, 0.0, 0.0], [2 * R + gap, 0.0, 0.0]])
    velocity = np.array([[0.5 * V_N, 0.5 * V_T, 0.0], [-0.5 * V_N, -0.5 * V_T, 0.0]])
    sc = make_scene(dim=3, position=position, radius=[R, R], species=[0, 0], materials=glass(friction=0.3),
                    species_names=["glass"], velocity=velocity, dt_factor=0.05)
    step = sc.step_fn()

    def final_spin(mu):
        pairs = dataclasses.replace(sc.params.pairs, friction=jnp.full_like(sc.params.pairs.friction, mu))
        params = dataclasses.replace(sc.params, pairs=pairs)
        st = lax.fori_loop(0, STEPS, lambda _, s: step(params, s), sc.state)
        return st.angular_velocity[0, 2], st

    return sc, jax.jit(final_spin)


def test_collision_is_over_and_slides_throughout(collision):
    sc, final_spin = collision
    w, st = final_spin(0.3)
    x, v = np.asarray(st.position), np.asarray(st.velocity)
    assert np.linalg.norm(x[1] - x[0]) > 2 * R, "the spheres are still in contact: run longer"
    assert v[1, 0] - v[0, 0] > 0.99 * V_N  # elastic: they separate at the approach speed
    # gross sliding, impulse theory: friction impulse μ m |Δv_n| on each sphere, so its spin is
    # 5/2 μ |Δv_n| / R (levers R − δ/2 instead of R: a relative difference of order δ/R)
    dv_n = abs(v[0, 0] - 0.5 * V_N)
    assert float(w) == pytest.approx(-2.5 * 0.3 * dv_n / R, rel=2e-3)


@pytest.mark.parametrize("mu", [0.2, 0.3])
def test_gradient_of_spin_wrt_friction(collision, mu):
    _, final_spin = collision
    grad = float(jax.grad(lambda m: final_spin(m)[0])(jnp.asarray(mu)))
    h = 1e-4 * mu
    fd = (float(final_spin(mu + h)[0]) - float(final_spin(mu - h)[0])) / (2 * h)
    assert grad == pytest.approx(fd, rel=1e-6)
    # linear in μ while sliding, up to the small turn of the contact normal that the friction
    # impulse itself causes (measured 4e-5 relative)
    assert grad == pytest.approx(float(final_spin(mu)[0]) / mu, rel=1e-3)
    assert grad == pytest.approx(-2.5 * V_N / R, rel=1e-2)  # |Δv_n| = (1 + e) v_n / 2 = v_n
