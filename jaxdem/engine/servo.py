r"""The cell servo: mixed strain/stress control of each principal direction.

Every principal direction k of the cell is either strain-rate controlled
(L_kk prescribed) or stress controlled, with a bounded proportional law on the
measured compression-positive Love stress σ_kk:

    L_kk = clip(g ε̇_max (σ_kk − σ*_kk)/σ*_kk, −ε̇_max, ε̇_max)

(too much compression → the cell expands). The target is affine in the measured stress,
σ*_kk = c_k + Σ_j C_kj σ_jj: a constant (C = 0) for compaction and constant lateral
stress, coupled to the strain-controlled axis for a radial stress path at constant mean
stress (``stress_path`` stages). Isotropic compaction (all axes at a
rate, or all at a target stress), biaxial/triaxial compression at constant lateral
stress, unloading and true-triaxial paths are all this one mechanism with other
``Control`` values; the values are traced, so switching stage does not recompile.
The velocity gradient is diagonal (no shear of the cell) and the cell moves as
B(t+Δt) = (I + L Δt) B(t).
"""
from __future__ import annotations

import jax.numpy as jnp

from jaxdem.engine.state import Control


def servo_strain_rate(control: Control, stress_cp):
    """Velocity gradient L (diagonal) from the measured compression-positive stress."""
    s = jnp.diagonal(stress_cp)
    goal = control.target_stress + control.coupling @ s
    target = jnp.where(goal > 0, goal, 1.0)
    error = (s - goal) / target
    servo = jnp.clip(control.gain * control.max_strain_rate * error,
                     -control.max_strain_rate, control.max_strain_rate)
    rate = jnp.where(control.stress_controlled > 0, servo, control.strain_rate)
    return jnp.diag(rate)


def strain_rate_control(dim: int, rate, dtype) -> Control:
    """All axes strain-rate controlled at L_kk = rate[k] (no servo)."""
    z = jnp.zeros(dim, dtype)
    return Control(z, z, jnp.broadcast_to(jnp.asarray(rate, dtype), (dim,)), jnp.asarray(1.0, dtype),
                   jnp.asarray(1.0, dtype), jnp.zeros((dim, dim), dtype))
