r"""Pair parameters (YADE's Ip2 stage): mixing of two materials, done once per scene.

Effective values of a pair of materials 1, 2 (Johnson 1985, §4.2 and §7.2):

    1/E* = (1 − ν₁²)/E₁ + (1 − ν₂²)/E₂
    1/G* = (2 − ν₁)/G₁ + (2 − ν₂)/G₂          (Mindlin)
    R*   = R₁R₂/(R₁ + R₂),   m* = m₁m₂/(m₁ + m₂)

A rigid wall has E = G = ∞ (its terms vanish) and infinite radius and mass, so a
sphere–wall contact has R* = R and m* = m. Friction of a pair is the smaller of the
two coefficients, and so is its rolling friction μ_r, restitution the smaller of the
two requested values (documented choices; YADE mixes friction the same way). A rigid
wall takes the sphere's friction and rolling friction.

All tables are traced ``jax.Array`` values: friction or restitution can be
differentiated and swept without recompiling.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jaxdem.jaxmd import dataclasses

from jaxdem.physics.restitution import damping_ratio_from_restitution


@dataclasses.dataclass
class MaterialTable:
    """Per-species properties, shape ``(n_species,)`` each, SI units."""

    young_modulus: jnp.ndarray
    poisson_ratio: jnp.ndarray
    shear_modulus: jnp.ndarray
    density: jnp.ndarray
    friction: jnp.ndarray
    restitution: jnp.ndarray
    rolling_friction: jnp.ndarray


@dataclasses.dataclass
class PairTable:
    """Mixed pair parameters, shape ``(n_species, n_targets)``.

    ``n_targets`` is ``n_species`` for sphere–sphere pairs and ``n_walls`` for
    sphere–wall pairs. ``damping`` is the dimensionless β of
    :mod:`jaxdem.physics.restitution`; ``stiffness_ratio`` is k_t / (dF_n/dδ);
    ``rolling_friction`` is μ_r of the rolling model (read only with ``Features.rolling``).
    """

    effective_young: jnp.ndarray
    effective_shear: jnp.ndarray
    friction: jnp.ndarray
    damping: jnp.ndarray
    stiffness_ratio: jnp.ndarray
    rolling_friction: jnp.ndarray


def _inverse_sum(a, b):
    return 1.0 / (a + b)


def _compliances(mat: MaterialTable):
    return (1.0 - mat.poisson_ratio**2) / mat.young_modulus, (2.0 - mat.poisson_ratio) / mat.shear_modulus


@functools.partial(jax.jit, static_argnames=("exponent", "stiffness_ratio"))   # one program at scene set-up
def mix_pairs(mat: MaterialTable, exponent: float, stiffness_ratio=None) -> PairTable:
    """Sphere–sphere pair table for every pair of species.

    Args:
        mat: species properties.
        exponent: static exponent of the elastic normal force (1 linear, 1.5 Hertz).
        stiffness_ratio: optional fixed k_t / k_n; default Mindlin's 4G*/E*
            (= 2(1−ν)/(2−ν) for equal materials), which makes the linear and Hertz
            tangential stiffness consistent with the normal one.
    """
    ce, cg = _compliances(mat)
    e_star = _inverse_sum(ce[:, None], ce[None, :])
    g_star = _inverse_sum(cg[:, None], cg[None, :])
    mu = jnp.minimum(mat.friction[:, None], mat.friction[None, :])
    rest = jnp.minimum(mat.restitution[:, None], mat.restitution[None, :])
    mu_r = jnp.minimum(mat.rolling_friction[:, None], mat.rolling_friction[None, :])
    ratio = 4.0 * g_star / e_star if stiffness_ratio is None else jnp.full_like(e_star, stiffness_ratio)
    return PairTable(e_star, g_star, mu, damping_ratio_from_restitution(rest, exponent), ratio, mu_r)


@functools.partial(jax.jit, static_argnames=("exponent", "stiffness_ratio"))
def mix_walls(mat: MaterialTable, wall_material: jnp.ndarray, exponent: float, stiffness_ratio=None) -> PairTable:
    """Sphere–wall pair table, shape ``(n_species, n_walls)``.

    Args:
        wall_material: ``(n_walls,)`` int species index of each wall, −1 for rigid.
    """
    ce, cg = _compliances(mat)
    rigid = wall_material < 0
    w = jnp.where(rigid, 0, wall_material)
    ce_w = jnp.where(rigid, 0.0, ce[w])
    cg_w = jnp.where(rigid, 0.0, cg[w])
    e_star = _inverse_sum(ce[:, None], ce_w[None, :])
    g_star = _inverse_sum(cg[:, None], cg_w[None, :])
    mu_w = jnp.where(rigid[None, :], mat.friction[:, None], jnp.minimum(mat.friction[:, None], mat.friction[w][None, :]))
    e_w = jnp.where(rigid[None, :], mat.restitution[:, None],
                    jnp.minimum(mat.restitution[:, None], mat.restitution[w][None, :]))
    mu_r_w = jnp.where(rigid[None, :], mat.rolling_friction[:, None],
                       jnp.minimum(mat.rolling_friction[:, None], mat.rolling_friction[w][None, :]))
    ratio = 4.0 * g_star / e_star if stiffness_ratio is None else jnp.full_like(e_star, stiffness_ratio)
    return PairTable(e_star, g_star, mu_w, damping_ratio_from_restitution(e_w, exponent), ratio, mu_r_w)


def effective(a, b):
    """Harmonic combination a b / (a + b) (R*, m*); pass ``b = inf`` for a wall."""
    return jnp.where(jnp.isinf(b), a, a * b / (a + jnp.where(jnp.isinf(b), 1.0, b)))
