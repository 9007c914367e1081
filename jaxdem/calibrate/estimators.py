r"""Estimators of the gradient of an ensemble's expected response, behind one interface.

A *model* maps trial parameters to the responses of M fixed, independently prepared
packings: ``model.evaluate(thetas)`` with ``thetas`` of shape (K, d) returns an array
(K, M, n) — every trial point on every packing, n measures (peak and residual angles) — and
``model.forward_equivalents(K)`` says what that costs in forward runs of the whole ensemble
(one evaluation of the M packings at one θ). A model whose response is a JAX function may
also give ``model.jvp(theta, direction)`` → ``(values (M, n), tangents (M, n))``.

What is estimated is d/dθ of E[J(θ)], the mean over preparations, not the derivative of one
chaotic trajectory (see ``docs/calibration.md``). Every estimator returns an
:class:`Estimate`: the value J(θ) and the Jacobian dJ/dθ, each with its standard error over
the M packings.

* :func:`crn_differences` — central differences θ ± h eᵢ on the same packings (common random
  numbers): 2d evaluations of the ensemble. Their value is the mean of the ± responses, which
  is J(θ) + O(h²).
* :func:`antithetic_smoothing` — the gradient of the smoothed response E_ε[J(θ + σε)], from K
  antithetic pairs θ ± σεₖ along orthogonal directions shared by the packings: 2K evaluations
  whatever d (several parameters at the run count of one).
* :func:`pathwise` — forward-mode derivative of each packing's response (``model.jvp``),
  with whatever the model does to tame it (truncated propagation,
  :mod:`jaxdem.calibrate.pathwise`); d JVPs.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Estimate:
    """J(θ) (n,) and dJ/dθ (n, d), each with its standard error over the packings, and the cost."""

    theta: np.ndarray
    value: np.ndarray
    value_se: np.ndarray
    jacobian: np.ndarray
    jacobian_se: np.ndarray
    forward_equivalents: float
    estimator: str
    extra: dict = field(default_factory=dict)


def mean_se(x, axis=0):
    x = np.asarray(x, float)
    m = x.shape[axis]
    se = np.std(x, axis=axis, ddof=1) / np.sqrt(m) if m > 1 else np.full(np.mean(x, axis=axis).shape, np.nan)
    return np.mean(x, axis=axis), se


def _room(theta, bounds):
    """Per parameter, the distance from θ to its lower and to its upper bound (inf: none)."""
    d = theta.size
    bounds = [(0.0, None)] * d if bounds is None else bounds
    below = np.array([t - lo for t, (lo, _) in zip(theta, bounds)])
    above = np.array([np.inf if hi is None else hi - t for t, (_, hi) in zip(theta, bounds)])
    return below, above


def crn_differences(model, theta, step, bounds=None) -> Estimate:
    """Central differences with step ``step`` (a number or one per parameter) on the model's
    packings: per packing m, (J_m(θ + h eᵢ) − J_m(θ − h eᵢ)) / 2h; the mean and standard
    error over the packings. Where a step would reach a bound (``bounds``: ``(lower, upper)`` per
    parameter, default positive) that side's step is half the distance to it, and the difference
    is taken over the points' actual spacing (first-order accurate there, second-order elsewhere)."""
    theta = np.asarray(theta, float)
    d = theta.size
    h = np.broadcast_to(np.asarray(step, float), (d,))
    below, above = _room(theta, bounds)
    up, down = np.where(h < above, h, above / 2), np.where(h < below, h, below / 2)
    points = np.concatenate([theta + np.diag(up), theta - np.diag(down)])      # (2d, d)
    out = np.asarray(model.evaluate(points), float)                           # (2d, M, n)
    plus, minus = out[:d], out[d:]
    per_packing = np.moveaxis((plus - minus) / (up + down)[:, None, None], 0, -1)  # (M, n, d)
    jac, jac_se = mean_se(per_packing)
    value, value_se = mean_se(out.mean(axis=0))
    return Estimate(theta, value, value_se, jac, jac_se, model.forward_equivalents(2 * d), "crn_differences",
                    {"step": h.tolist(), "step_up": up.tolist(), "step_down": down.tolist()})


def orthogonal_directions(pairs: int, d: int, rng: np.random.Generator) -> np.ndarray:
    """``pairs`` directions in d dimensions, each of length √d, orthogonal within every block of
    d (the rows of a random orthogonal matrix, from the QR factorisation of a Gaussian one, scaled
    by √d): the mean of εεᵀ over a block is the identity exactly, where Gaussian directions reach
    it only on average (Choromanski et al. 2018, orthogonal evolution strategies). With one
    parameter every direction is ±1."""
    blocks = []
    for _ in range(-(-pairs // d)):
        q, r = np.linalg.qr(rng.standard_normal((d, d)))
        blocks.append((q * np.sign(np.diag(r))).T * np.sqrt(d))
    return np.concatenate(blocks)[:pairs]


def antithetic_smoothing(model, theta, sigma, pairs: int, rng: np.random.Generator, bounds=None) -> Estimate:
    """Smoothing with antithetic pairs: directions ε₁ … ε_K (:func:`orthogonal_directions`),
    per packing (1/K) Σₖ (J_m(θ + σ εₖ) − J_m(θ − σ εₖ)) εₖ / 2σ, the gradient of the response
    averaged over the sphere of radius σ√d (which differs from J's by O(σ²)); the mean and
    standard error over the packings. Gaussian directions would add the spread of εεᵀ about the
    identity, which the packings' standard error does not see (with one parameter and two pairs
    they had measured the slope times a mean ε² of 0.03); orthogonal blocks of d directions have
    none, so the standard error over the packings is the estimate's error, to first order.
    Where a point could reach a bound (``bounds``, as :func:`crn_differences`; a direction's
    entries are at most √d) that parameter's σ shrinks to keep every point within half the
    distance to it."""
    theta = np.asarray(theta, float)
    d = theta.size
    below, above = _room(theta, bounds)
    s = np.broadcast_to(np.asarray(sigma, float), (d,))
    room = np.minimum(below, above) / np.sqrt(d)
    s = np.where(s < room, s, room / 2)
    eps = orthogonal_directions(pairs, d, rng)
    points = np.concatenate([theta + s * eps, theta - s * eps])               # (2K, d)
    out = np.asarray(model.evaluate(points), float)                           # (2K, M, n)
    diff = (out[:pairs] - out[pairs:]) / 2.0                                  # (K, M, n)
    per_packing = np.einsum("kmn,kd->mnd", diff, eps / s) / pairs             # (M, n, d)
    jac, jac_se = mean_se(per_packing)
    value, value_se = mean_se(out.mean(axis=0))
    return Estimate(theta, value, value_se, jac, jac_se, model.forward_equivalents(2 * pairs),
                    "antithetic_smoothing", {"sigma": s.tolist(), "directions": eps.tolist()})


def pathwise(model, theta, **options) -> Estimate:
    """Forward-mode derivatives of each packing's response, one JVP per parameter (``options``,
    e.g. the truncation ``alpha``, go to ``model.jvp``)."""
    theta = np.asarray(theta, float)
    d = theta.size
    cols, value = [], None
    for i in range(d):
        v, t = model.jvp(theta, np.eye(d)[i], **options)
        value = np.asarray(v, float) if value is None else value
        cols.append(np.asarray(t, float))
    per_packing = np.stack(cols, axis=-1)                                     # (M, n, d)
    jac, jac_se = mean_se(per_packing)
    val, val_se = mean_se(value)
    return Estimate(theta, val, val_se, jac, jac_se, model.jvp_equivalents(d), "pathwise", dict(options))


ESTIMATORS = ("crn_differences", "antithetic_smoothing", "pathwise")


def estimator(name: str, *, step=0.02, sigma=0.02, pairs: int = 2, seed: int = 0, alpha: float = 0.5,
              bounds=None):
    """``estimate(model, theta) -> Estimate`` of the estimator ``name`` with its settings (the
    smoothing's directions drawn from one generator seeded by ``seed``; ``bounds`` the
    parameters' ``(lower, upper)``, which the trial points stay inside)."""
    if name == "crn_differences":
        return lambda model, theta: crn_differences(model, theta, step, bounds)
    if name == "antithetic_smoothing":
        rng = np.random.default_rng(seed)
        return lambda model, theta: antithetic_smoothing(model, theta, sigma, pairs, rng, bounds)
    if name == "pathwise":
        return lambda model, theta: pathwise(model, theta, alpha=alpha)
    raise ValueError(f"unknown estimator {name!r}; one of {', '.join(ESTIMATORS)}")
