r"""The calibration loop: optax over unconstrained parameters, estimated gradients, a stopping rule.

The parameters θ are optimised as unconstrained u (:func:`to_unconstrained`): θ = lo + softplus(u)
for a parameter bounded below only (the frictions, lo = 0), θ = lo + (hi − lo) sigmoid(u) for one
bounded on both sides (the restitution, in (e_min, 1)). The
response J(θ) (the ensemble-mean peak and residual angles) is a JAX function with a custom
JVP (:func:`estimated_response`): its value and its Jacobian come from an estimator
(:mod:`jaxdem.calibrate.estimators`), run on the host through ``jax.pure_callback``, so
``jax.grad`` of any loss built on it is the chain rule applied to the estimated Jacobian and
optax sees ordinary gradients. The loss is ½ Σₖ ((Jₖ − Tₖ)/sₖ)² over the targets Tₖ, with sₖ
the target's tolerance.

The default optimiser is a Gauss–Newton (Levenberg–Marquardt) step on the residuals, written as
an optax transformation (:func:`scale_by_gauss_newton`) and chained with optax's clipping: for
one target and one parameter it is −(J − T)/J′, Newton's step with the estimated slope, which
is also the Polyak step scaled by 2 (``optimizer = "polyak_sgd"``, ``optax.scale_by_polyak``);
with several parameters the Polyak step along the gradient zig-zags where Gauss–Newton does
not. Adam (``optimizer = "adam"``) is there for losses that are not near zero at the optimum.

Stopping rule (:func:`converged`): every target is met within max(its tolerance, 2 standard
errors of the ensemble mean) — closer than that the ensemble cannot tell a better θ. A target
measured on the same packings (``jaxdem calibrate --evaluate``) shares their spread, and the
factor 2 is then set to 0 (``calibration.se_factor``).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxdem.calibrate.estimators import Estimate


def softplus_inverse(theta):
    theta = np.asarray(theta, float)
    return np.where(theta > 30.0, theta, np.log(np.expm1(np.maximum(theta, 1e-12))))


#: Bounds of a parameter that is only positive (the frictions): (lower, upper), upper None.
POSITIVE = (0.0, None)


def _bounds(bounds, d: int):
    return [POSITIVE] * d if bounds is None else [(float(lo), None if hi is None else float(hi)) for lo, hi in bounds]


def from_unconstrained(u, bounds=None):
    """θ of the unconstrained u, per parameter: lo + softplus(u) (upper None) or
    lo + (hi − lo) sigmoid(u); a JAX function (the loss differentiates through it)."""
    u = jnp.asarray(u)
    out = [lo + (jax.nn.softplus(u[i]) if hi is None else (hi - lo) * jax.nn.sigmoid(u[i]))
           for i, (lo, hi) in enumerate(_bounds(bounds, u.shape[0]))]
    return jnp.stack(out)


def to_unconstrained(theta, bounds=None) -> np.ndarray:
    """The u of θ (:func:`from_unconstrained`'s inverse); θ must lie strictly inside its bounds."""
    theta = np.asarray(theta, float)
    out = []
    for t, (lo, hi) in zip(theta, _bounds(bounds, theta.size)):
        if hi is None:
            out.append(float(softplus_inverse(t - lo)))
        else:
            x = np.clip((t - lo) / (hi - lo), 1e-12, 1 - 1e-12)
            out.append(float(np.log(x) - np.log1p(-x)))
    return np.array(out)


def inside(theta, bounds=None, margin: float = 1e-6) -> np.ndarray:
    """θ moved into its bounds (``margin`` from an exclusive lower bound; the upper one is inclusive)."""
    theta = np.asarray(theta, float).copy()
    for i, (lo, hi) in enumerate(_bounds(bounds, theta.size)):
        theta[i] = max(theta[i], lo + margin)
        if hi is not None:
            theta[i] = min(theta[i], hi)
    return theta


def converged(value, value_se, target, tolerance, se_factor: float = 2.0) -> bool:
    """Every target met within max(tolerance, ``se_factor`` × its standard error); NaN never is."""
    value, se, target, tol = (np.asarray(a, float) for a in (value, value_se, target, tolerance))
    bound = np.maximum(tol, se_factor * np.nan_to_num(se, nan=0.0))
    return bool(np.all(np.abs(value - target) <= bound))


def estimated_response(estimate_fn, n_measures: int, log: list):
    """J(θ) as a JAX function whose derivative is ``estimate_fn(theta) -> Estimate``'s Jacobian.

    Each call of the primal (or of its JVP) runs ``estimate_fn`` once on the host and appends
    the :class:`Estimate` to ``log``."""

    def host(theta):
        est: Estimate = estimate_fn(np.asarray(theta, float))
        log.append(est)
        return np.asarray(est.value, theta.dtype), np.asarray(est.jacobian, theta.dtype)

    def both(theta):
        shapes = (jax.ShapeDtypeStruct((n_measures,), theta.dtype),
                  jax.ShapeDtypeStruct((n_measures, theta.shape[0]), theta.dtype))
        return jax.pure_callback(host, shapes, theta)

    @jax.custom_jvp
    def response(theta):
        return both(theta)[0]

    @response.defjvp
    def _jvp(primals, tangents):
        (theta,), (dtheta,) = primals, tangents
        value, jac = both(theta)
        return value, jac @ dtheta

    return response


@dataclass
class Iterate:
    """One iteration's log entry."""

    iteration: int
    theta: list
    value: list
    value_se: list
    jacobian: list
    jacobian_se: list
    loss: float
    forward_equivalents: float
    wall_time_s: float
    extra: dict = field(default_factory=dict)


@dataclass
class CalibrationResult:
    parameters: list
    theta: np.ndarray
    converged: bool
    iterations: list
    forward_equivalents: float
    wall_time_s: float
    best: int = -1   #: the iterate that is the result (the last, but for Nelder–Mead the best seen)

    @property
    def final(self) -> Iterate:
        return self.iterations[self.best]


def conditioning(jacobian, value_se) -> dict | None:
    """How well the targets fix the parameters, near the result: from the Jacobian J of the
    matched measures (rows) against the parameters (columns) and the measures' standard errors,
    the Gauss–Newton covariance C = (Jᵀ W J)⁻¹, W = diag(1/SE²), of the parameters that match
    the ensemble means: each parameter's SE (√C_ii), their correlation, the condition number of
    W^½ J and its weakest direction (the unit parameter step that moves the measures least, in
    SEs). It takes J as exact: the Jacobian's own scatter (``jacobian_se``) widens the truth.
    None without a finite Jacobian (the derivative-free baselines)."""
    a = np.asarray(jacobian, float) / np.asarray(value_se, float)[:, None]
    if not np.all(np.isfinite(a)):
        return None
    cov = np.linalg.pinv(a.T @ a)
    sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    _, sv, vt = np.linalg.svd(a)
    return {"parameter_se": sd.tolist(), "correlation": (cov / np.outer(sd, sd)).tolist(),
            "condition_number": float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf"),
            "weakest_direction": (vt[-1] * np.sign(vt[-1][np.argmax(np.abs(vt[-1]))])).tolist()}


def scale_by_gauss_newton(damping: float = 1e-3) -> optax.GradientTransformationExtraArgs:
    """The Levenberg–Marquardt step −(AᵀA + λ diag(AᵀA))⁻¹ Aᵀ r from the residuals ``r`` and their
    Jacobian ``A`` (extra arguments of ``update``), in place of the gradient Aᵀ r it is given.
    For one residual and one parameter it is Newton's step −r/A, as the Polyak step scaled by 2."""

    def update(updates, state, params=None, *, residual, jacobian, **extra):
        a, r = jnp.atleast_2d(jacobian), jnp.atleast_1d(residual)
        ata = a.T @ a
        step = -jnp.linalg.solve(ata + damping * jnp.diag(jnp.diag(ata)) + 1e-300, a.T @ r)
        return step.reshape(jnp.shape(updates)), state

    return optax.GradientTransformationExtraArgs(optax.init_empty_state, update)


#: Optimisers of ``calibration.optimizer``.
OPTIMIZERS = ("gauss_newton", "polyak_sgd", "adam")


def make_optimizer(name: str, learning_rate: float, max_step: float):
    """The optax transformation, its update in u clipped to ``max_step`` per parameter:
    ``gauss_newton`` (the Levenberg–Marquardt step, scaled by ``learning_rate``), ``polyak_sgd``
    (the Polyak step size along the gradient, scaled by ``learning_rate``) or ``adam``."""
    if name == "gauss_newton":
        base = optax.chain(scale_by_gauss_newton(), optax.scale(learning_rate))
    elif name == "polyak_sgd":
        # optax.polyak_sgd(scaling=s) scales the gradient by s before the Polyak step, which then
        # divides by s² (the norm of the scaled gradient): its step is the Polyak step / s. Composed
        # here from optax's own parts so that the scaling multiplies it.
        base = optax.chain(optax.scale_by_polyak(max_learning_rate=1e6, f_min=0.0, eps=1e-12),
                           optax.scale(-learning_rate))
    elif name == "adam":
        base = optax.adam(learning_rate)
    else:
        raise ValueError(f"unknown optimizer {name!r}; one of {', '.join(OPTIMIZERS)}")
    return optax.chain(base, optax.clip(max_step))


def calibrate(estimate_fn, parameters: list[str], initial, targets: dict, tolerances: dict, measures: list[str], *,
              optimizer: str = "gauss_newton", learning_rate: float = 1.0, max_step: float = 1.0,
              max_iterations: int = 20, se_factor: float = 2.0, on_iterate=None, bounds=None) -> CalibrationResult:
    """Calibrate ``parameters`` (starting at ``initial``) until the response's ``measures``
    named in ``targets`` meet them (:func:`converged`), or ``max_iterations``. ``bounds``: one
    ``(lower, upper)`` per parameter (:func:`from_unconstrained`; default: positive).

    ``estimate_fn(theta) -> Estimate`` gives J and dJ/dθ over ``measures`` (in that order).
    ``on_iterate(Iterate)`` is called after every iteration (progress, logging)."""
    started = time.perf_counter()
    names = [m for m in measures if m in targets]
    sel = np.array([measures.index(m) for m in names])
    target = jnp.asarray([targets[m] for m in names])
    scale = jnp.asarray([tolerances[m] for m in names])
    log: list[Estimate] = []
    response = estimated_response(estimate_fn, len(measures), log)

    def loss_of_u(u):
        r = (response(from_unconstrained(u, bounds))[sel] - target) / scale
        return 0.5 * jnp.sum(r * r)

    value_and_grad = jax.value_and_grad(loss_of_u)
    opt = make_optimizer(optimizer, learning_rate, max_step)
    u = jnp.asarray(to_unconstrained(initial, bounds))
    state = opt.init(u)
    iterates, cost, done = [], 0.0, False
    for it in range(max_iterations):
        loss, g = value_and_grad(u)
        est = log[-1]
        cost += est.forward_equivalents
        done = converged(est.value[sel], est.value_se[sel], np.asarray(target), np.asarray(scale), se_factor)
        entry = Iterate(it, est.theta.tolist(), est.value.tolist(), est.value_se.tolist(), est.jacobian.tolist(),
                        est.jacobian_se.tolist(), float(loss), float(cost), time.perf_counter() - started,
                        dict(est.extra, converged=done))
        iterates.append(entry)
        if on_iterate is not None:
            on_iterate(entry)
        if done or it == max_iterations - 1:
            break
        # the residuals and their Jacobian in u, for the Gauss-Newton step (the others use g = Aᵀ r)
        residual = (est.value[sel] - np.asarray(target)) / np.asarray(scale)
        dtheta_du = np.diag(np.asarray(jax.jacfwd(lambda v: from_unconstrained(v, bounds))(u)))
        jac_u = est.jacobian[sel] * dtheta_du[None, :] / np.asarray(scale)[:, None]
        updates, state = opt.update(g, state, u, value=loss, residual=jnp.asarray(residual),
                                    jacobian=jnp.asarray(jac_u))
        u = optax.apply_updates(u, updates)
    theta = np.asarray(iterates[-1].theta)
    return CalibrationResult(list(parameters), theta, done, iterates, cost, time.perf_counter() - started)


def secant(evaluate_fn, parameters: list[str], initial, targets: dict, tolerances: dict, measures: list[str], *,
           second: float, max_iterations: int = 20, se_factor: float = 2.0, on_iterate=None,
           bounds=None) -> CalibrationResult:
    """The derivative-free baseline: the secant method on the ensemble-mean response, one
    parameter and one target. ``evaluate_fn(theta) -> (value (n,), value_se (n,))`` is one
    forward run of the ensemble; the first two points are ``initial`` and ``second``; the same
    stopping rule as :func:`calibrate`. Every point costs one forward run."""
    started = time.perf_counter()
    names = [m for m in measures if m in targets]
    if len(parameters) != 1 or len(names) != 1:
        raise ValueError("the secant baseline calibrates one parameter against one target")
    j, target, tol = measures.index(names[0]), targets[names[0]], tolerances[names[0]]
    xs, rs, iterates, done = [], [], [], False
    x = float(np.asarray(initial, float).ravel()[0])
    for it in range(max_iterations):
        value, se = (np.asarray(a, float) for a in evaluate_fn(np.array([x])))
        xs.append(x)
        rs.append(value[j] - target)
        done = converged(value[j], se[j], target, tol, se_factor)
        slope = (rs[-1] - rs[-2]) / (xs[-1] - xs[-2]) if len(xs) > 1 else float("nan")
        entry = Iterate(it, [x], value.tolist(), se.tolist(), [[slope]] * len(value), [[float("nan")]] * len(value),
                        float(0.5 * (rs[-1] / tol) ** 2), float(it + 1), time.perf_counter() - started,
                        {"converged": done})
        iterates.append(entry)
        if on_iterate is not None:
            on_iterate(entry)
        if done or it == max_iterations - 1:
            break
        if len(xs) == 1:
            x = float(second)
        else:
            if slope == 0 or not np.isfinite(slope):
                break
            x = float(inside([x - rs[-1] / slope], bounds)[0])
    return CalibrationResult(list(parameters), np.array([xs[-1]]), done, iterates, float(len(iterates)),
                             time.perf_counter() - started)



class _Met(Exception):
    """Raised inside scipy's Nelder–Mead when a point meets the targets."""


def nelder_mead(evaluate_fn, parameters: list[str], initial, targets: dict, tolerances: dict, measures: list[str], *,
                edge, max_iterations: int = 20, se_factor: float = 2.0, on_iterate=None,
                bounds=None) -> CalibrationResult:
    """The derivative-free baseline for several parameters and targets: scipy's Nelder–Mead on
    the loss ½ Σₖ ((Jₖ − Tₖ)/tolₖ)² of the ensemble-mean response, over the parameters
    themselves (kept in ``bounds``, default positive). The first simplex is ``initial`` and ``initial + edge eᵢ``;
    every point costs one forward run (``evaluate_fn(theta) -> (value (n,), value_se (n,))``), and
    ``max_iterations`` counts points. It stops at the first point that meets the stopping rule of
    :func:`calibrate`, or when the budget is spent; the result is the best point seen."""
    from scipy.optimize import minimize

    started = time.perf_counter()
    names = [m for m in measures if m in targets]
    sel = np.array([measures.index(m) for m in names])
    target = np.array([targets[m] for m in names])
    scale = np.array([tolerances[m] for m in names])
    x0 = np.asarray(initial, float).ravel()
    d = x0.size
    simplex = np.vstack([x0, x0 + np.diag(np.broadcast_to(np.asarray(edge, float), (d,)))])
    iterates: list[Iterate] = []

    def loss(theta):
        theta = inside(theta, bounds)
        value, se = (np.asarray(a, float) for a in evaluate_fn(theta))
        r = (value[sel] - target) / scale
        done = converged(value[sel], se[sel], target, scale, se_factor)
        nan = [[float("nan")] * d] * len(value)
        entry = Iterate(len(iterates), theta.tolist(), value.tolist(), se.tolist(), nan, nan,
                        float(0.5 * np.sum(r * r)), float(len(iterates) + 1), time.perf_counter() - started,
                        {"converged": done})
        iterates.append(entry)
        if on_iterate is not None:
            on_iterate(entry)
        if done or len(iterates) >= max_iterations:
            raise _Met
        return entry.loss if np.isfinite(entry.loss) else 1e300

    try:
        minimize(loss, x0, method="Nelder-Mead", bounds=[(lo + 1e-6, hi) for lo, hi in _bounds(bounds, d)],
                 options={"initial_simplex": simplex, "maxfev": max_iterations, "xatol": 1e-4, "fatol": 1e-6})
    except _Met:
        pass
    best = len(iterates) - 1 if iterates[-1].extra["converged"] else int(np.argmin([e.loss for e in iterates]))
    return CalibrationResult(list(parameters), np.asarray(iterates[best].theta), bool(iterates[best].extra["converged"]),
                             iterates, float(len(iterates)), time.perf_counter() - started, best)
