r"""Cundall's damped centred-difference integrator (reference paper, eqs. 1–5).

Equation of motion with mass-proportional damping, m ẍ + m α ẋ − ΣF = 0 (eq. 1),
integrated with velocities at half steps:

    v(t+½) = [v(t−½)(1 − αΔt/2) + Δt ΣF/m] / (1 + αΔt/2)        (eq. 2)
    ω(t+½) = [ω(t−½)(1 − αΔt/2) + Δt ΣM/I] / (1 + αΔt/2)        (eq. 3)
    x(t+1) = x(t) + v(t+½) Δt,   θ(t+1) = θ(t) + ω(t+½) Δt     (eqs. 4–5)

In a deforming periodic cell, v is the *fluctuating* velocity (relative to the
cell's homogeneous strain-rate field), so damping never resists the imposed
deformation. Cundall's local non-viscous damping (PFC) is the alternative:
each force component is reduced by c_l |F| sign(v) before the update.
"""
from __future__ import annotations

import jax.numpy as jnp


def centred_difference_velocity(v_half, force, inv_mass, dt, alpha):
    """Eqs. 2–3: the new half-step velocity.

    Args:
        v_half: ``(n, dim)`` velocity at t − ½ (or ``(n,)``/``(n, 3)`` angular velocity).
        force: net force (moment) at t, same shape.
        inv_mass: ``(n,)`` 1/m (or 1/I).
        dt: time step (s).
        alpha: global damping coefficient α (1/s); 0 gives plain leapfrog.
    """
    inv_m = inv_mass if v_half.ndim == 1 else inv_mass[:, None]
    a = 0.5 * alpha * dt
    return (v_half * (1.0 - a) + dt * force * inv_m) / (1.0 + a)


def local_damping_force(force, velocity, coefficient):
    """Cundall's local non-viscous damping: F − c_l |F| sign(v), component-wise."""
    return force - coefficient * jnp.abs(force) * jnp.sign(velocity)
