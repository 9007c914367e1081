r"""Mapping from a requested coefficient of restitution to the normal dashpot.

Both normal laws are written in one dimensionless form. With overlap δ, effective
mass m*, and normal stiffness k (F_el = k δ^p), the damped, non-attractive law is

    F_n = max(0, k δ^p + β √(m* k) δ^q δ̇),     q = (p − 1)/2,

i.e. p = 1, q = 0 for the linear spring–dashpot (β = 2ζ), and p = 3/2, q = 1/4 for
Hertz with the Tsuji et al. (1992) non-linear dashpot, whose restitution does not
depend on the impact speed. Scaling δ = δ₀ x and t = T τ with
T² = m*/(k δ₀^{p−1}) removes every parameter except β:

    x'' = −max(0, x^p + β x^q x'),   x(0) = 0, x'(0) = 1,   e = −x'(τ_end).

The clamp (no attraction) changes e(β) from the textbook closed forms, so we do not
use them: e(β) is tabulated once by integrating this ODE (classical RK4, fine step),
and β(e) is read off by monotone linear interpolation. The lookup is a ``jnp.interp``
so that the restitution stays a traced, differentiable parameter.
"""
from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np

#: Grid of dimensionless damping values covered by the table.
_BETA_MAX = 6.0
_N_BETA = 601
H_STEP = 1.0e-3


@functools.lru_cache(maxsize=None)
def restitution_table(p: float) -> tuple[np.ndarray, np.ndarray]:
    """Tabulate restitution e against dimensionless damping β for exponent ``p``.

    Returns:
        ``(e, beta)``: two float64 arrays, ``e`` strictly decreasing in ``beta``.
    """
    q = 0.5 * (p - 1.0)
    beta = np.linspace(0.0, _BETA_MAX, _N_BETA)
    h = H_STEP  # dimensionless step: a contact lasts ~3 time units
    x = np.zeros_like(beta)
    v = np.ones_like(beta)
    e = np.full_like(beta, np.nan)
    live = np.ones(beta.shape, bool)

    def acc(x, v):
        xp = np.maximum(x, 0.0)
        return -np.maximum(0.0, xp**p + beta * xp**q * v)

    for _ in range(200_000):
        k1x, k1v = v, acc(x, v)
        k2x, k2v = v + 0.5 * h * k1v, acc(x + 0.5 * h * k1x, v + 0.5 * h * k1v)
        k3x, k3v = v + 0.5 * h * k2v, acc(x + 0.5 * h * k2x, v + 0.5 * h * k2v)
        k4x, k4v = v + h * k3v, acc(x + h * k3x, v + h * k3v)
        x_new = x + h / 6.0 * (k1x + 2 * k2x + 2 * k3x + k4x)
        v_new = v + h / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
        # Contact ends when the overlap closes, or when the clamped force vanishes
        # while separating: from then on x'' = 0 and x' is the exit velocity.
        ended = live & ((x_new <= 0.0) | ((v_new < 0.0) & (acc(x_new, v_new) == 0.0)))
        e = np.where(ended, -v_new, e)
        live &= ~ended
        x, v = x_new, v_new
        if not live.any():
            break
    keep = np.isfinite(e) & (e > 0)
    e, beta = e[keep], beta[keep]
    # Enforce strict monotonicity for interpolation (it is monotone up to round-off).
    e = np.minimum.accumulate(e)
    mono = np.concatenate([[True], np.diff(e) < 0])
    return e[mono], beta[mono]


def damping_ratio_from_restitution(restitution, p: float):
    """β(e) for normal-force exponent ``p`` (1 linear, 1.5 Hertz); traced and differentiable.

    Args:
        restitution: requested normal coefficient of restitution, in (e_min, 1].
        p: static exponent of the elastic normal force.
    """
    e_tab, beta_tab = restitution_table(float(p))
    # The result keeps the precision of ``restitution`` (a float32 scene stays float32;
    # float64 tables would promote every force and break the step's dtypes).
    restitution = jnp.asarray(restitution)
    dtype = restitution.dtype if jnp.issubdtype(restitution.dtype, jnp.floating) else jnp.result_type(float)
    # jnp.interp needs increasing abscissae.
    return jnp.interp(restitution, jnp.asarray(e_tab[::-1], dtype), jnp.asarray(beta_tab[::-1], dtype))


def min_restitution(p: float) -> float:
    """Smallest restitution the table covers for exponent ``p``."""
    return float(restitution_table(float(p))[0][-1])
