r"""Contact laws for one contact (YADE's Law2 stage), written for ``vmap``.

A contact between particle *i* and a partner *j* (another sphere or a wall) is
described by its geometry (overlap δ > 0, unit normal **n** pointing from *i* to
*j*, relative velocity of *i* with respect to *j* at the contact point) and its
pair parameters (E*, G*, μ, β, R*, m*). The law returns the normal force
magnitude, the tangential force acting **on i**, and the new tangential history.

Normal (Kelvin: spring + dashpot, never attractive)::

    linear:  F_n = max(0, k_n δ + β √(m* k_n) δ̇),          k_n given or 2E*R*
    Hertz:   F_n = max(0, 4/3 E* √R* δ^{3/2} + β √(m* k_H) δ^{1/4} δ̇),
             k_H = 4/3 E* √R*                          (Johnson 1985, eq. 4.22;
                                                        Tsuji et al. 1992 dashpot)

β comes from the requested restitution (:mod:`jaxdem.physics.restitution`).

Tangential (Mindlin–Deresiewicz, incremental, with a Coulomb slider)::

    k_t = r · dF_el/dδ          r = 4G*/E* by default, so Hertz gives k_t = 8 G* √(R* δ)
    F_t ← rotate(F_t) − k_t v_t Δt,   then   |F_t| ≤ μ F_n   (rescaled when sliding)

The tangential spring force F_t is the contact's history: it is kept for the whole
life of the contact (and remapped by partner id when the neighbor list is rebuilt),
projected onto the current contact plane each step (keeping its length), and
rescaled onto the Coulomb cone when the contact slides — the TRUBAL/PFC
incremental scheme. The elastic tangential displacement is F_t / k_t.

Rolling resistance (optional, ``Features.rolling``): the elastic–plastic spring
rolling model of Iwashita & Oda (1998), in the form of Ai, Chen, Rotter & Ooi (2011,
Powder Technol. 206:269, "type C", EPSD) without its viscous part::

    Δθ_r = (ω_i − ω_j)_⊥ Δt                  the part normal to n (2D: the scalar ω_i − ω_j)
    k_r  = 2.25 k_n μ_r² R*²                 (Ai et al. 2011; LIGGGHTS ``rolling_friction epsd``)
    M_r ← rotate(M_r) − k_r Δθ_r,   then   |M_r| ≤ μ_r R* F_n   (rescaled when it exceeds it)

k_n is the current normal tangent stiffness dF_el/dδ (k for the linear law, 2E*√(R*δ)
for Hertz; LIGGGHTS' Hertz ``kn`` is the secant 4/3 E*√(R*δ), 2/3 of it), the 2.25
Ai et al.'s 3D prefactor, used in 2D too (our 2D particles are spheres). M_r, the
moment on i (−M_r on j; a wall has R* = R and ω_j = 0), is the contact's rolling
history, kept, rotated with the contact plane and remapped like F_t. The viscous
rolling dashpot of EPSD is left out, as in LIGGGHTS ``epsd2`` (whose stiffness is
k_t R*² instead).
"""
from __future__ import annotations

import enum

import jax.numpy as jnp

from jaxdem.physics.vector import project_and_keep_norm, safe_norm


class NormalLaw(enum.Enum):
    """Static choice of the elastic normal law; resolved before tracing."""

    LINEAR = "linear"
    HERTZ = "hertz_mindlin"

    @property
    def exponent(self) -> float:
        """Exponent p of F_el = k δ^p."""
        return 1.0 if self is NormalLaw.LINEAR else 1.5


def _safe_pow(x, a):
    """x^a for x > 0, 0 otherwise, with finite gradients at 0. The Hertz exponents
    (1/4, 1/2, 3/2) are built from square roots: a general ``pow`` costs ~10× more."""
    pos = x > 0
    y = jnp.where(pos, x, 1.0)
    if a == 0.5:
        p = jnp.sqrt(y)
    elif a == 1.5:
        p = y * jnp.sqrt(y)
    elif a == 0.25:
        p = jnp.sqrt(jnp.sqrt(y))
    else:
        p = y**a
    return jnp.where(pos, p, 0.0)


def normal_stiffness(law: NormalLaw, e_star, r_star, linear_stiffness):
    """Spring constant k of F_el = k δ^p (N/m for linear, N/m^{3/2} for Hertz).

    ``linear_stiffness`` (N/m) is used by the linear law when positive; otherwise
    k_n = 2E*R* (YADE's size-scaled default E·2R₁R₂/(R₁+R₂), with E* for E).
    """
    if law is NormalLaw.LINEAR:
        return jnp.where(linear_stiffness > 0, linear_stiffness, 2.0 * e_star * r_star)
    return 4.0 / 3.0 * e_star * jnp.sqrt(r_star)


def normal_force(law: NormalLaw, overlap, overlap_rate, k, m_star, beta, damped: bool):
    """Normal force magnitude (≥ 0) and the elastic part.

    Args:
        overlap: δ (m); contacts with δ ≤ 0 give 0.
        overlap_rate: dδ/dt (m/s), positive while approaching.
        k: stiffness from :func:`normal_stiffness`.
        beta: dimensionless dashpot (0 = elastic).
        damped: static; False compiles the dashpot out.
    """
    d = jnp.maximum(overlap, 0.0)
    p = law.exponent
    elastic = k * (d if p == 1.0 else _safe_pow(d, p))
    if not damped:
        return jnp.where(overlap > 0, elastic, 0.0), elastic
    shape = 1.0 if p == 1.0 else _safe_pow(d, 0.5 * (p - 1.0))
    dashpot = beta * jnp.sqrt(m_star * k) * shape * overlap_rate
    return jnp.where(overlap > 0, jnp.maximum(elastic + dashpot, 0.0), 0.0), elastic


def elastic_tangent_stiffness(law: NormalLaw, overlap, k):
    """dF_el/dδ: k (linear) or 3/2 k √δ = 2E*√(R*δ) (Hertz)."""
    if law is NormalLaw.LINEAR:
        return k * jnp.ones_like(overlap)
    return 1.5 * k * _safe_pow(jnp.maximum(overlap, 0.0), 0.5)


def tangential_force(ft_old, normal, v_contact, dt, k_t, mu, fn, active):
    """Incremental Mindlin spring with a Coulomb slider for one contact.

    Args:
        ft_old: ``(dim,)`` tangential force on i at the previous step (history).
        normal: ``(dim,)`` unit normal i → j.
        v_contact: ``(dim,)`` velocity of i relative to j at the contact point.
        dt: time step (s).
        k_t: tangential stiffness (N/m).
        mu: Coulomb friction coefficient.
        fn: normal force magnitude (N).
        active: whether the contact exists (δ > 0); the history is reset otherwise.

    Returns:
        ``(ft, sliding)``: new tangential force on i (also the new history) and a
        bool, True where the slider is at the Coulomb limit.
    """
    v_t = v_contact - jnp.sum(v_contact * normal, axis=-1, keepdims=True) * normal
    trial = project_and_keep_norm(ft_old, normal) - (k_t * dt)[..., None] * v_t
    size = safe_norm(trial)
    limit = mu * fn
    sliding = size >= limit
    scale = jnp.where(sliding, limit / jnp.where(size > 0, size, 1.0), 1.0)
    ft = jnp.where(active[..., None], trial * scale[..., None], 0.0)
    return ft, sliding & active


def rolling_stiffness(mu_r, r_star, k_n):
    """k_r = 2.25 k_n μ_r² R*² (N m/rad), Ai et al. 2011 (EPSD); ``k_n`` = dF_el/dδ (N/m)."""
    return 2.25 * k_n * mu_r * mu_r * r_star * r_star


def rolling_moment(mr_old, normal, omega_rel, dt, k_r, limit, active):
    """Incremental elastic–plastic rolling spring for one contact (Ai et al. 2011, type C).

    Args:
        mr_old: ``(a,)`` rolling moment on i at the previous step (history); a = 1 in 2D, 3 in 3D.
        normal: ``(dim,)`` unit normal i → j.
        omega_rel: ``(a,)`` ω_i − ω_j (ω_i for a wall).
        dt: time step (s).
        k_r: rolling stiffness (N m/rad), :func:`rolling_stiffness`.
        limit: the full-mobilisation moment μ_r R* F_n (N m).
        active: whether the contact exists; the history is reset otherwise.

    Returns:
        ``(a,)`` new rolling moment on i, also the new history. In 3D the part of ω_i − ω_j
        along n (twisting) is left out and the old moment is turned onto the current contact
        plane keeping its length (as the tangential spring is); in 2D both are scalars
        about z, normal to every contact normal.
    """
    if normal.shape[-1] == 3:
        omega_rel = omega_rel - jnp.sum(omega_rel * normal, axis=-1, keepdims=True) * normal
        mr_old = project_and_keep_norm(mr_old, normal)
    trial = mr_old - (k_r * dt)[..., None] * omega_rel
    size = safe_norm(trial)
    scale = jnp.where(size > limit, limit / jnp.where(size > 0, size, 1.0), 1.0)
    return jnp.where(active[..., None], trial * scale[..., None], 0.0)
