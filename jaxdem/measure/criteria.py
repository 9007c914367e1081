r"""Failure criteria of granular materials in the deviatoric plane, and their fit to limit points (paper Fig. 12).

Each criterion is written as the radius ``r(θ) = S_II / I_1`` of its trace in the
deviatoric plane at Lode angle θ (0 = axisymmetric compression, 60° = extension;
:mod:`jaxdem.measure.deviatoric`), for compression-positive principal stresses and
``S_II = (s_ij s_ij)^½``:

``mohr_coulomb``  (σ_I − σ_III) = (σ_I + σ_III) sin φ: one parameter φ (degrees).
``lade_duncan``   I_1³ / I_3 = k_1 (Lade & Duncan 1975): one parameter k_1 > 27.
``cjs``           S_II h(θ) = R_c I_1, h(θ) = (1 − γ cos 3θ)^{1/6} (Cambou & Jafari 1988):
                  two parameters R_c and γ (|γ| < 1).

:func:`fit_criteria` fits each to a set of limit points by least squares on the relative
radius error ``(r_fit(θ_i) − r_i)/r_i`` and reports the fitted parameters and the RMS and
largest relative error. CJS has two parameters against one for the others, so on five
points its fit error is smaller by construction; it is reported beside the others, not
instead of them.
"""
from __future__ import annotations

import math

import numpy as np
from scipy import optimize

from jaxdem.measure.deviatoric import lode_angle_deg, stress_ratio

_C = math.sqrt(2.0 / 3.0)


def _cosines(lode_deg):
    t = np.radians(np.asarray(lode_deg, float))
    return [np.cos(t), np.cos(t - 2 * np.pi / 3), np.cos(t + 2 * np.pi / 3)]   # major, intermediate, minor


def mohr_coulomb_ratio(lode_deg, phi_deg: float):
    """S_II/I_1 of the Mohr–Coulomb criterion with friction angle ``phi_deg`` at Lode angle ``lode_deg``."""
    c1, _, c3 = _cosines(lode_deg)
    sin_phi = math.sin(math.radians(phi_deg))
    # σ_k = I1/3 + r I1 sqrt(2/3) c_k: (σ1 − σ3) = sin φ (σ1 + σ3), solved for r
    return (2.0 / 3.0) * sin_phi / (_C * ((c1 - c3) - sin_phi * (c1 + c3)))


def lade_duncan_ratio(lode_deg, k1: float):
    """S_II/I_1 of the Lade–Duncan criterion I_1³/I_3 = ``k1`` at Lode angle ``lode_deg`` (root of
    Π_k (1/3 + r sqrt(2/3) c_k) = 1/k1 below the radius where the minor stress vanishes)."""
    if not k1 > 27.0:
        raise ValueError(f"Lade-Duncan k1 = {k1} must exceed 27 (the isotropic state)")
    out = []
    for t in np.atleast_1d(np.asarray(lode_deg, float)):
        c = np.array([ck for ck in _cosines(t)], float)
        f = lambda r: np.prod(1.0 / 3.0 + r * _C * c) - 1.0 / k1
        r_max = (1.0 / 3.0) / (_C * abs(c.min()))      # the minor principal stress reaches zero
        out.append(optimize.brentq(f, 0.0, r_max * (1.0 - 1e-12), xtol=1e-14))
    return np.asarray(out) if np.ndim(lode_deg) else float(out[0])


def cjs_ratio(lode_deg, r_c: float, gamma: float):
    """S_II/I_1 of the CJS criterion S_II (1 − γ cos 3θ)^{1/6} = R_c I_1 at Lode angle ``lode_deg``."""
    return r_c / (1.0 - gamma * np.cos(3.0 * np.radians(np.asarray(lode_deg, float)))) ** (1.0 / 6.0)


CRITERIA = ("mohr_coulomb", "lade_duncan", "cjs")


def criterion_ratio(name: str, lode_deg, params: dict):
    """S_II/I_1 of criterion ``name`` with fitted ``params`` (as :func:`fit_criteria` returns them)."""
    if name == "mohr_coulomb":
        return mohr_coulomb_ratio(lode_deg, params["phi_deg"])
    if name == "lade_duncan":
        return lade_duncan_ratio(lode_deg, params["k1"])
    if name == "cjs":
        return cjs_ratio(lode_deg, params["r_c"], params["gamma"])
    raise ValueError(f"unknown criterion {name!r}; known: {', '.join(CRITERIA)}")


def _errors(r_fit, r):
    rel = (np.asarray(r_fit) - r) / r
    return {"rms_relative_error": float(np.sqrt(np.mean(rel**2))), "max_relative_error": float(np.max(np.abs(rel)))}


def fit_criteria(principal) -> dict:
    """Fit the three criteria to limit points given by their principal stresses ``(n, 3)``
    (compression positive, any order; n ≥ 2). Returns per criterion its parameters and
    ``rms_relative_error`` / ``max_relative_error`` of the radius S_II/I_1."""
    s = np.asarray(principal, float)
    if s.ndim != 2 or s.shape[1] != 3 or len(s) < 2:
        raise ValueError(f"fit_criteria needs (n >= 2, 3) principal stresses, got shape {s.shape}")
    theta, r = lode_angle_deg(s), stress_ratio(s)
    out = {}

    def rel(model):
        return np.asarray(model) / r - 1.0

    mc = optimize.minimize_scalar(lambda p: np.sum(rel(mohr_coulomb_ratio(theta, p)) ** 2), bounds=(0.1, 89.0),
                                  method="bounded", options={"xatol": 1e-9})
    out["mohr_coulomb"] = {"phi_deg": float(mc.x), **_errors(mohr_coulomb_ratio(theta, mc.x), r)}
    # Lade-Duncan in log(k1 - 27) so the bound k1 > 27 holds
    ld = optimize.minimize_scalar(lambda q: np.sum(rel(lade_duncan_ratio(theta, 27.0 + math.exp(q))) ** 2),
                                  bounds=(-12.0, 12.0), method="bounded", options={"xatol": 1e-10})
    k1 = 27.0 + math.exp(ld.x)
    out["lade_duncan"] = {"k1": float(k1), **_errors(lade_duncan_ratio(theta, k1), r)}
    # CJS: r^-6 = R_c^-6 (1 - gamma cos 3theta) is linear in cos 3theta; start there, refine on the radius
    c3 = np.cos(3.0 * np.radians(theta))
    slope, icpt = np.polyfit(c3, r**-6.0, 1) if np.ptp(c3) > 0 else (0.0, float(np.mean(r**-6.0)))
    x0 = [float(icpt) ** (-1.0 / 6.0), float(np.clip(-slope / icpt, -0.99, 0.99))]
    cjs = optimize.least_squares(lambda x: rel(cjs_ratio(theta, x[0], x[1])), x0, bounds=([1e-6, -0.999], [10.0, 0.999]),
                                 xtol=1e-14, ftol=1e-14)
    out["cjs"] = {"r_c": float(cjs.x[0]), "gamma": float(cjs.x[1]), **_errors(cjs_ratio(theta, *cjs.x), r)}
    return out
