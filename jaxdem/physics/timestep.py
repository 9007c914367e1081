r"""Stable time-step estimates.

* Critical step of the stiffest two-particle system (linear spring):
  Δt_c = 2 √(m*/k), i.e. 2/ω for the undamped oscillator; with a dashpot
  Δt_c = 2/ω (√(1+ζ²) − ζ) (Belytschko).
* Hertz has no constant stiffness. We use the Rayleigh time step of the smallest
  particle, Δt_R = π R √(ρ/G) / (0.1631 ν + 0.8766) (Li et al. 2005), the usual
  bound in YADE/LIGGGHTS/EDEM, and also the critical step of the Hertz tangent
  stiffness at the largest overlap expected (when the caller gives one).

The scene's Δt is ``dt_factor`` times the smallest of these.
"""
from __future__ import annotations

import numpy as np


def rayleigh_time_step(radius, density, shear_modulus, poisson_ratio) -> float:
    """Rayleigh-wave time step (s) of the smallest/softest particle (arrays broadcast)."""
    r = np.asarray(radius, float)
    t = np.pi * r * np.sqrt(np.asarray(density) / np.asarray(shear_modulus)) / (
        0.1631 * np.asarray(poisson_ratio) + 0.8766)
    return float(np.min(t))


def linear_critical_time_step(m_star, k, zeta=0.0) -> float:
    """2/ω (√(1+ζ²) − ζ) with ω = √(k/m*), minimum over the given pairs."""
    omega = np.sqrt(np.asarray(k, float) / np.asarray(m_star, float))
    z = np.asarray(zeta, float)
    return float(np.min(2.0 / omega * (np.sqrt(1.0 + z * z) - z)))


def hertz_critical_time_step(m_star, e_star, r_star, overlap) -> float:
    """Critical step of the Hertz tangent stiffness 2E*√(R*δ) at overlap δ."""
    k = 2.0 * np.asarray(e_star) * np.sqrt(np.asarray(r_star) * np.asarray(overlap))
    return linear_critical_time_step(m_star, k)
