r"""The deviatoric plane of three principal stresses: directions, b and the Lode angle (reference paper §4.2).

Principal values are compression positive and keep the identity of the cell axes
(``s[k]`` is the stress on axis k; not sorted). Directions in the deviatoric plane are
angles θ measured from the projection of axis 0 towards that of axis 1:

* the unit deviatoric direction of θ is ``d_k = sqrt(2/3) cos(θ − 120° k)``: θ = 0 is
  compression along axis 0 (s0 > s1 = s2), 120° along axis 1, 240° along axis 2; θ = 60°
  is extension along axis 2 (s0 = s1 > s2), 180° along axis 0, 300° along axis 1;
* inside the first sextant (0 ≤ θ ≤ 60°, s0 ≥ s1 ≥ s2) θ is the Lode angle of the paper's
  b = (s22 − s33)/(s11 − s33): ``tan θ = √3 b / (2 − b)``, so b = 0 is θ = 0 and b = 1 is
  θ = 60° (b = 0.5 is 30°, the direction of pure shear).

Everything here is numpy on the host except :func:`path_direction`, whose result becomes
a traced servo target.
"""
from __future__ import annotations

import math

import numpy as np

#: sqrt(2/3): the length of a principal axis' unit vector projected on the deviatoric plane.
_C = math.sqrt(2.0 / 3.0)


def direction_of_b(b: float) -> float:
    """θ (degrees, 0 to 60) of a path with the paper's b in the first sextant (s0 ≥ s1 ≥ s2)."""
    if not 0.0 <= b <= 1.0:
        raise ValueError(f"b = {b} is outside [0, 1]")
    return math.degrees(math.atan2(math.sqrt(3.0) * b, 2.0 - b))


def path_direction(direction_deg: float) -> np.ndarray:
    """Unit deviatoric principal stress direction ``d`` (3,) of θ (``Σ d = 0``, ``|d| = 1``)."""
    t = math.radians(direction_deg)
    return _C * np.cos(t - np.radians([0.0, 120.0, 240.0]))


def plane_coordinates(principal) -> np.ndarray:
    """(x, y) of principal stresses (..., 3) in the deviatoric plane: x along θ = 0, y along θ = 90°."""
    s = np.asarray(principal, float)
    dev = s - s.mean(axis=-1, keepdims=True)
    return np.stack([dev @ path_direction(0.0), dev @ path_direction(90.0)], axis=-1)


def direction_deg(principal) -> np.ndarray:
    """θ (degrees, 0 to 360) of principal stresses (..., 3) in the deviatoric plane."""
    xy = plane_coordinates(principal)
    return np.degrees(np.arctan2(xy[..., 1], xy[..., 0])) % 360.0


def b_value(principal) -> np.ndarray:
    """The paper's b = (s_II − s_III)/(s_I − s_III) of principal stresses (..., 3), sorted here
    (NaN where the deviator vanishes)."""
    s = np.sort(np.asarray(principal, float), axis=-1)[..., ::-1]
    span = s[..., 0] - s[..., 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(span > 0, (s[..., 1] - s[..., 2]) / np.where(span > 0, span, 1.0), np.nan)


def lode_angle_deg(principal) -> np.ndarray:
    """The Lode angle (degrees, 0 = axisymmetric compression to 60 = axisymmetric extension) of
    principal stresses (..., 3), in any order: ``tan θ = √3 b/(2 − b)``."""
    b = b_value(principal)
    return np.degrees(np.arctan2(math.sqrt(3.0) * b, 2.0 - b))


def stress_ratio(principal) -> np.ndarray:
    """S_II / I_1 of principal stresses (..., 3): the radius of the deviatoric plane per unit I_1."""
    s = np.asarray(principal, float)
    i1 = s.sum(axis=-1)
    dev = s - i1[..., None] / 3.0
    return np.sqrt(np.sum(dev * dev, axis=-1)) / i1


def principal_of(ratio, lode_deg, i1: float = 1.0) -> np.ndarray:
    """Sorted principal stresses (s_I ≥ s_II ≥ s_III) with S_II/I_1 = ``ratio`` at Lode angle ``lode_deg``
    and first invariant ``i1`` (inverse of :func:`stress_ratio` and :func:`lode_angle_deg`)."""
    r, t = np.broadcast_arrays(np.asarray(ratio, float), np.asarray(lode_deg, float))
    d = _C * np.cos(np.radians(t)[..., None] - np.radians([0.0, 120.0, 240.0]))
    s = i1 * (1.0 / 3.0 + r[..., None] * d)
    return np.sort(s, axis=-1)[..., ::-1]
