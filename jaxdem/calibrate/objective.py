r"""What a calibration matches: the peak and residual friction angles of a lab test's curve.

The peak of a recorded curve φ(ε₁) (mobilised friction angle against axial strain) is taken as
a softmax-weighted mean,

.. math::  \hat\varphi_{peak} = \sum_i w_i \varphi_i, \qquad w_i \propto \exp(\varphi_i / T),

so that it moves smoothly with the parameters where the plain maximum jumps from one record to
another. It is never above the maximum and never more than T ln(n) below it (n records: the
weights' mean gap to the maximum is T times their entropy less ln Σ exp(−gap/T) ≥ 0); a curve
that falls steeply from its peak is biased by far less. :func:`peak_bias` measures it on a run
(the calibration's log records it per evaluation). The residual angle is the lab summary's (the mean over the last
``residual_fraction`` of the axial strain), so a calibrated residual is the one ``jaxdem run``
reports.

Everything here takes NumPy or JAX arrays (``jax.numpy`` operations): the pathwise estimator
differentiates it.
"""
from __future__ import annotations

import jax.numpy as jnp

#: Default softmax temperature (degrees): about the record-to-record noise of a 1000-particle
#: dense sample's curve near its peak.
TEMPERATURE_DEG = 0.5


def soft_peak(phi, temperature: float = TEMPERATURE_DEG):
    """Softmax-weighted mean of ``phi`` along its last axis (degrees in, degrees out)."""
    phi = jnp.asarray(phi)
    w = jnp.exp((phi - jnp.max(phi, axis=-1, keepdims=True)) / temperature)
    return jnp.sum(w * phi, axis=-1) / jnp.sum(w, axis=-1)


def peak_bias(phi, temperature: float = TEMPERATURE_DEG):
    """``soft_peak − max`` (≤ 0), the softmax's bias on a curve."""
    return soft_peak(phi, temperature) - jnp.max(jnp.asarray(phi), axis=-1)


def residual(strain, phi, fraction: float):
    """Mean of ``phi`` over the records with ``strain`` ≥ (1 − fraction) × max strain (the lab
    summary's residual angle)."""
    strain, phi = jnp.asarray(strain), jnp.asarray(phi)
    late = strain >= jnp.max(strain) * (1.0 - fraction)
    return jnp.sum(jnp.where(late, phi, 0.0)) / jnp.sum(late)


#: The measures a target may name, and the curve function behind each.
MEASURES = ("peak_friction_angle_deg", "residual_friction_angle_deg")


def measures(strain, phi, *, temperature: float, residual_fraction: float) -> dict:
    """Both calibration measures of one shear curve."""
    return {"peak_friction_angle_deg": soft_peak(phi, temperature),
            "residual_friction_angle_deg": residual(strain, phi, residual_fraction)}
