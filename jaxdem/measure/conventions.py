"""Sign conventions and stress invariants: the one place where signs change.

Internally jaxdem uses the mechanics sign (tension positive): a repulsive
contact gives a negative (compressive) Love stress. Everything that is
*reported* (HDF5 history, summaries, plots) is compression positive, as in soil
mechanics and in the reference paper (Mahboubi, Ghaouti & Cambou). The
conversion is :func:`to_compression_positive` and nothing else in the package
may flip a sign on its own.

All functions accept a single tensor ``(d, d)`` or a batch ``(..., d, d)``,
work for ``d = 2`` and ``d = 3`` alike (the dimension is read from the shape),
are jittable and give finite reverse-mode gradients (safe square roots, guarded
divisions).

============================  ===================================================
function                      formula (``s`` compression-positive)
============================  ===================================================
to_compression_positive       ``-tensor``
principal_stresses            eigenvalues of ``sym(s)``, descending
mobilised_friction_angle_deg  ``asin((s1 - s3) / (s1 + s3))`` in degrees
mean_stress                   ``p = s_kk / d``
deviatoric_invariants         ``(I1, S_II) = (s_kk, (s'_ij s'_ij)^1/2)``
============================  ===================================================
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = [
    "to_compression_positive",
    "principal_stresses",
    "mobilised_friction_angle_deg",
    "mean_stress",
    "deviatoric_part",
    "deviatoric_invariants",
]


def to_compression_positive(tensor):
    """Converts a mechanics-sign tensor (tension positive) to compression positive.

    Used for stresses and for strains alike (so that, e.g., the volumetric
    strain of a contracting sample is positive).

    Args:
      tensor: array of any shape, mechanics sign.

    Returns:
      ``-tensor``, same shape and dtype.
    """
    return -tensor


def _sym(tensor):
    return 0.5 * (tensor + jnp.swapaxes(tensor, -1, -2))


@jax.jit
def principal_stresses(sigma_cp):
    """Principal values of a (compression-positive) stress tensor.

    Args:
      sigma_cp: ``(..., d, d)`` stress, compression positive. Only its symmetric
        part is used.

    Returns:
      ``(..., d)`` eigenvalues in descending order, ``s1 >= ... >= sd``.
    """
    sigma_cp = jnp.asarray(sigma_cp)
    return jnp.linalg.eigvalsh(_sym(sigma_cp))[..., ::-1]


@jax.jit
def mobilised_friction_angle_deg(sigma_cp):
    """Mobilised friction angle ``phi = asin((s1 - s3) / (s1 + s3))`` in degrees.

    ``s1`` and ``s3`` are the largest and the smallest principal stresses
    (compression positive; in 2D the two principal values). Where
    ``s1 + s3 <= 0`` (no confinement, or tension) the angle is reported as 0;
    the ratio is clipped to ``[0, 1]``.

    Args:
      sigma_cp: ``(..., d, d)`` stress, compression positive.

    Returns:
      ``(...)`` angle in degrees.
    """
    s = principal_stresses(sigma_cp)
    s1, s3 = s[..., 0], s[..., -1]
    total = s1 + s3
    positive = total > 0
    safe_total = jnp.where(positive, total, 1.0)
    ratio = jnp.where(positive, (s1 - s3) / safe_total, 0.0)
    return jnp.degrees(jnp.arcsin(jnp.clip(ratio, 0.0, 1.0)))


@jax.jit
def mean_stress(sigma_cp):
    """Mean stress ``p = s_kk / d``.

    Args:
      sigma_cp: ``(..., d, d)`` stress, compression positive.

    Returns:
      ``(...)`` mean stress (Pa).
    """
    sigma_cp = jnp.asarray(sigma_cp)
    d = sigma_cp.shape[-1]
    return jnp.trace(sigma_cp, axis1=-2, axis2=-1) / d


@jax.jit
def deviatoric_part(tensor):
    """Deviatoric part ``t'_ij = t_ij - (t_kk / d) delta_ij``.

    Args:
      tensor: ``(..., d, d)``.

    Returns:
      ``(..., d, d)`` traceless tensor.
    """
    tensor = jnp.asarray(tensor)
    d = tensor.shape[-1]
    trace = tensor[..., 0, 0]
    for k in range(1, d):            # added in a fixed order (see contacts.anisotropy_magnitude)
        trace = trace + tensor[..., k, k]
    return tensor - (trace / d)[..., None, None] * jnp.eye(d, dtype=tensor.dtype)


def _safe_sqrt(x):
    """sqrt with a zero (not NaN) gradient at 0 (double-where)."""
    positive = x > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


@jax.jit
def deviatoric_invariants(sigma_cp):
    """First invariant and deviatoric norm, ``(I1, S_II)``.

    ``I1 = s_kk`` and ``S_II = (s'_ij s'_ij)^{1/2}`` with
    ``s'_ij = s_ij - (I1 / d) delta_ij`` (paper section 4, true triaxial paths,
    where ``S_II / I1`` is plotted against ``e_II``). The same function gives
    ``e_II`` when applied to a strain tensor.

    Args:
      sigma_cp: ``(..., d, d)`` stress (or strain), compression positive.

    Returns:
      Tuple ``(I1, S_II)``, each ``(...)``.
    """
    sigma_cp = jnp.asarray(sigma_cp)
    i1 = jnp.trace(sigma_cp, axis1=-2, axis2=-1)
    dev = deviatoric_part(sigma_cp)
    s_ii = _safe_sqrt(jnp.sum(dev * dev, axis=(-2, -1)))
    return i1, s_ii
