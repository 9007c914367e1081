r"""Pendular liquid bridges: the capillary force of one bridge (an add-on to the contact law).

A bridge of liquid volume V between two spheres (radii R₁, R₂; a wall: R = R₁) at the
surface separation s ≥ 0 pulls them together with (Willett, Adams, Johnson & Seville 2000,
Langmuir 16:9396, their closed form for equal spheres used with the Derjaguin radius)::

    F(s) = 2π R γ cos θ / (1 + 2.1 S⁺ + 10 S⁺²),    S⁺ = (s/2) √(R / V),    R = 2 R₁R₂ / (R₁ + R₂)

γ the surface tension, θ the contact angle. In contact (s ≤ 0) the force is F(0) = 2πRγ cos θ.
A bridge forms when the two bodies touch and breaks at the rupture distance (Lian, Thornton &
Adams 1993, J. Colloid Interface Sci. 161:138)::

    s_c = (1 + θ/2) V^{1/3}          (θ in radians)

so whether a bridge exists is history (formed at contact, kept while s < s_c). The force is
multiplied by a smooth taper over the last :data:`TAPER` fraction of s_c (a cubic
smoothstep), so it falls continuously to zero at rupture and is differentiable in s, V, γ.

The alternative closed form of Rabinovich, Esayanur & Moudgil (2005, Langmuir 21:10992, their
eq. 11 at small filling angles), ``law = "rabinovich"``::

    F = 2π R γ cos θ / (1 + s / (2 d_sp)),    d_sp = (s/2) (−1 + √(1 + 2V / (π R s²)))

which also tends to 2πRγ cos θ at contact.

Water content. A sample with water content w (mass of water / mass of solids) holds, per
grain i, the liquid volume W_i = w ρ_s V_s,i / ρ_l. Each grain shares its liquid equally among
a nominal ``bridges_per_grain`` n_b bridges: it gives v_i = W_i / n_b to each
(:func:`bridge_share`), so a bridge between i and j holds V = v_i + v_j and a wall bridge V = v_i.
The liquid in bridges equals the sample's water when every grain has n_b bridges.
"""
from __future__ import annotations

import math

import jax.numpy as jnp

#: Fraction of the rupture distance over which the force is tapered to zero.
TAPER = 0.1


def bridge_share(water_content, solid_density, liquid_density, grain_volume, bridges_per_grain):
    """v_i = w ρ_s V_s,i / (ρ_l n_b): grain i's share of the liquid of each of its bridges (m³)."""
    return water_content * solid_density * grain_volume / (liquid_density * bridges_per_grain)


def rupture_distance(volume, contact_angle):
    """s_c = (1 + θ/2) V^{1/3} (Lian et al. 1993; θ in radians)."""
    return (1.0 + 0.5 * contact_angle) * jnp.cbrt(volume)


def taper(gap, s_c):
    """1 up to (1 − TAPER) s_c, a cubic smoothstep down to 0 at s_c, 0 beyond."""
    t = jnp.clip((s_c - gap) / (TAPER * s_c), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def willett_force(gap, radius, volume, gamma_cos):
    """Willett et al. (2000) F(s) without the taper; ``gap`` s (m, ≤ 0 counts as 0), ``radius`` the
    Derjaguin R (m), ``volume`` V (m³), ``gamma_cos`` γ cos θ (N/m). Attractive, ≥ 0."""
    s = jnp.maximum(gap, 0.0)
    s_plus = 0.5 * s * jnp.sqrt(radius / volume)
    return 2.0 * math.pi * radius * gamma_cos / (1.0 + 2.1 * s_plus + 10.0 * s_plus * s_plus)


def rabinovich_force(gap, radius, volume, gamma_cos):
    """Rabinovich et al. (2005) F(s) without the taper (arguments as :func:`willett_force`)."""
    s = jnp.maximum(gap, 0.0)
    pos = s > 0
    s_safe = jnp.where(pos, s, 1.0)
    d_sp = 0.5 * s_safe * (-1.0 + jnp.sqrt(1.0 + 2.0 * volume / (math.pi * radius * s_safe * s_safe)))
    contact = 2.0 * math.pi * radius * gamma_cos
    return jnp.where(pos, contact / (1.0 + s_safe / (2.0 * d_sp)), contact)


def bridge(law: str, gap, radius, volume, gamma_cos, contact_angle, had_bridge):
    """One bridge step: ``(attractive force magnitude, bridge exists now)``.

    A bridge exists when the bodies touch (gap ≤ 0) or when it existed at the last step and the gap
    is below the rupture distance. ``law``: ``"willett"`` or ``"rabinovich"`` (static).
    """
    s_c = rupture_distance(volume, contact_angle)
    exists = (gap <= 0.0) | (had_bridge & (gap < s_c))
    f = willett_force(gap, radius, volume, gamma_cos) if law == "willett" else \
        rabinovich_force(gap, radius, volume, gamma_cos)
    return jnp.where(exists, f * taper(gap, s_c), 0.0), exists
