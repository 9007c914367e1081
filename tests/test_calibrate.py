"""Calibration: each gradient estimator on problems whose derivative is known, the custom-JVP
plumbing (``jax.grad`` of a loss sees the estimated Jacobian), the stopping rule, the optax loop,
truncated derivative propagation, a short DEM window against finite differences, and the
config and command-line errors.

The smooth surrogate has M "packings": J_m(θ) = f(θ) + c_m sin(ω_m θ₀) per measure, a fixed,
smooth spread per packing (as a packing's response is fixed once it is prepared), so the
derivative of the ensemble mean is known in closed form.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdem.calibrate.estimators import antithetic_smoothing, crn_differences, orthogonal_directions, pathwise
from jaxdem.calibrate.loop import (calibrate, converged, estimated_response, from_unconstrained, nelder_mead, secant,
                                   softplus_inverse, to_unconstrained)
from jaxdem.calibrate.objective import peak_bias, residual, soft_peak
from jaxdem.calibrate.pathwise import run_blocks, truncate_tangent

ROOT = Path(__file__).resolve().parents[1]


class Surrogate:
    """Two parameters, two measures: J_m = (20 + 15 θ₀ − 8 θ₀² + 3 θ₁ + c_m sin(ω_m θ₀),
    16 + 4 θ₀ + 10 θ₁ + c_m cos(ω_m θ₁)), for M packings (c_m, ω_m)."""

    def __init__(self, m=8, seed=0):
        rng = np.random.default_rng(seed)
        self.c = jnp.asarray(rng.normal(0.0, 0.5, m))
        self.w = jnp.asarray(rng.uniform(2.0, 6.0, m))
        self.calls = 0

    def response(self, theta):   # (M, 2)
        t0, t1 = theta[0], theta[1]
        peak = 20 + 15 * t0 - 8 * t0**2 + 3 * t1 + self.c * jnp.sin(self.w * t0)
        res = 16 + 4 * t0 + 10 * t1 + self.c * jnp.cos(self.w * t1)
        return jnp.stack([peak, res], axis=-1)

    def evaluate(self, thetas):
        self.calls += 1
        return np.asarray(jax.vmap(self.response)(jnp.asarray(np.atleast_2d(thetas))))

    def forward_equivalents(self, k):
        return float(k)

    def jvp(self, theta, direction):
        return jax.jvp(self.response, (jnp.asarray(theta),), (jnp.asarray(direction),))

    def jvp_equivalents(self, d):
        return 3.0 * d

    def mean_jacobian(self, theta):
        return np.asarray(jax.jacfwd(lambda t: jnp.mean(self.response(t), axis=0))(jnp.asarray(theta)))


THETA = np.array([0.3, 0.1])


def test_crn_differences_are_the_derivative_of_the_ensemble_mean():
    s = Surrogate()
    exact = s.mean_jacobian(THETA)
    for h in (0.02, 0.01):
        est = crn_differences(s, THETA, h)
        # central differences: error h²/6 |J'''|; |J'''| <= |c| ω³ here
        bound = h**2 / 6 * float(np.max(np.abs(s.c) * s.w**3)) + 1e-9
        np.testing.assert_allclose(est.jacobian, exact, rtol=0, atol=bound)
        assert est.forward_equivalents == 4 and s.calls == (1 if h == 0.02 else 2)
        # the packings' spread: in dpeak/dθ₀ and dres/dθ₁, none in the cross terms (the same for all)
        assert np.all(np.diag(est.jacobian_se) > 0) and est.jacobian_se[0, 1] < 1e-9 and est.jacobian_se[1, 0] < 1e-9
    mean = np.mean(np.asarray(s.response(jnp.asarray(THETA))), axis=0)
    np.testing.assert_allclose(crn_differences(s, THETA, 1e-3).value, mean, atol=1e-4)


def test_antithetic_smoothing_averages_to_the_smoothed_gradient():
    s = Surrogate()
    est = antithetic_smoothing(s, THETA, 0.02, 4000, np.random.default_rng(1))
    # the smoothed response's gradient differs from the exact one by O(σ²) (σ² |J'''| / 2 here)
    exact = s.mean_jacobian(THETA)
    sigma_bias = 0.02**2 / 2 * float(np.max(np.abs(s.c) * s.w**3))
    # the direction sampling's own error: the estimator's spread over 4000 pairs
    spread = 4.0 * np.max(np.abs(exact)) / np.sqrt(4000)
    np.testing.assert_allclose(est.jacobian, exact, rtol=0, atol=sigma_bias + spread)
    assert est.forward_equivalents == 8000
    # two parameters from one pair: every column is estimated (not only the direction's projection)
    one = antithetic_smoothing(s, THETA, 0.02, 1, np.random.default_rng(2))
    assert one.forward_equivalents == 2 and np.all(one.jacobian != 0)


def test_orthogonal_directions_make_a_few_pairs_exact_on_a_linear_response():
    """A block of d orthogonal directions of length √d averages εεᵀ to the identity, so d pairs
    give a linear response's gradient exactly (Gaussian directions only on average); with one
    parameter each direction is ±1 and one pair is the central difference at σ."""
    rng = np.random.default_rng(3)
    eps = orthogonal_directions(5, 2, rng)
    assert eps.shape == (5, 2)
    np.testing.assert_allclose(np.linalg.norm(eps, axis=1), np.sqrt(2), rtol=1e-12)
    np.testing.assert_allclose(eps[:2].T @ eps[:2] / 2, np.eye(2), atol=1e-12)
    np.testing.assert_allclose(eps[2:4].T @ eps[2:4] / 2, np.eye(2), atol=1e-12)
    assert np.all(np.abs(orthogonal_directions(3, 1, rng)) == 1.0)

    class Linear:   # J_m = a_m + B θ, the same slope on every packing
        B = np.array([[15.0, 3.0], [4.0, 10.0]])

        def evaluate(self, thetas):
            a = np.arange(6.0)[None, :, None]
            return a + np.einsum("nd,kd->kn", self.B, np.atleast_2d(thetas))[:, None, :]

        def forward_equivalents(self, k):
            return float(k)

    est = antithetic_smoothing(Linear(), THETA, 0.05, 2, np.random.default_rng(4))
    np.testing.assert_allclose(est.jacobian, Linear.B, rtol=1e-10)
    np.testing.assert_allclose(est.jacobian_se, 0.0, atol=1e-9)


def test_pathwise_is_the_exact_derivative_on_a_smooth_response():
    s = Surrogate()
    est = pathwise(s, THETA)
    np.testing.assert_allclose(est.jacobian, s.mean_jacobian(THETA), rtol=1e-12, atol=1e-12)
    assert est.forward_equivalents == 6


def test_grad_of_a_loss_sees_the_estimated_jacobian():
    """The custom JVP: jax.grad of ½ Σ (J − T)² equals (J − T)ᵀ dJ/dθ from the estimator, and
    each differentiation runs the estimator once."""
    s = Surrogate()
    log = []
    response = estimated_response(lambda th: crn_differences(s, th, 0.01), 2, log)
    target = jnp.asarray([25.0, 20.0])
    loss = lambda th: 0.5 * jnp.sum((response(th) - target) ** 2)
    g = jax.grad(loss)(jnp.asarray(THETA))
    assert len(log) == 1
    est = log[0]
    np.testing.assert_allclose(np.asarray(g), (est.value - np.asarray(target)) @ est.jacobian, rtol=1e-12)
    # the primal alone gives the estimator's value
    np.testing.assert_allclose(np.asarray(response(jnp.asarray(THETA))), est.value, rtol=1e-12)
    # jit sees it as a callback (no tracer leaks into the estimator)
    np.testing.assert_allclose(np.asarray(jax.jit(jax.grad(loss))(jnp.asarray(THETA))), np.asarray(g), rtol=1e-12)


def test_stopping_rule():
    assert converged([24.1], [0.5], [24.0], [0.2])                   # within the tolerance
    assert converged([24.9], [0.5], [24.0], [0.2])                   # within 2 standard errors
    assert not converged([24.9], [0.5], [24.0], [0.2], se_factor=0)  # same packings: tolerance only
    assert not converged([25.2], [0.5], [24.0], [0.2])               # outside both
    assert not converged([24.0, 30.0], [0.1, 0.1], [24.0, 20.0], [0.2, 0.2])   # every target must be met
    assert not converged([np.nan], [0.1], [24.0], [0.2])
    assert converged([24.1], [np.nan], [24.0], [0.2])                # one packing: no SE, the tolerance


def _surrogate_calibration(optimizer, rate, its, tol=0.01):
    s = Surrogate()
    truth = np.array([0.35, 0.12])
    target = np.mean(np.asarray(s.response(jnp.asarray(truth))), axis=0)
    names = ["peak_friction_angle_deg", "residual_friction_angle_deg"]
    res = calibrate(lambda th: crn_differences(s, th, 0.01), ["friction", "rolling_friction"], [0.15, 0.05],
                    dict(zip(names, target)), dict.fromkeys(names, tol), names, optimizer=optimizer,
                    learning_rate=rate, max_iterations=its, se_factor=0.0)
    return s, truth, res


def test_the_loop_recovers_the_parameters_of_a_target():
    s, truth, res = _surrogate_calibration("gauss_newton", 1.0, 8)
    assert res.converged, [e.value for e in res.iterations[-3:]]
    # J is met within 0.01 degrees; θ then within that over the Jacobian's smallest singular value
    sv = np.linalg.svd(s.mean_jacobian(res.theta), compute_uv=False).min()
    np.testing.assert_allclose(res.theta, truth, atol=0.02 / sv)
    assert res.forward_equivalents == 4 * len(res.iterations)
    assert all(e.theta[0] > 0 and e.theta[1] > 0 for e in res.iterations)   # softplus keeps them positive


def test_polyak_is_newton_on_one_residual():
    """One parameter, one target: the Polyak step scaled by 2 and the Gauss-Newton step coincide (to
    the Levenberg-Marquardt damping, 1e-3 of the step)."""
    s = Surrogate()
    resp = lambda th: np.mean(np.asarray(s.response(jnp.asarray([th[0], 0.1]))), axis=0)
    names = ["peak_friction_angle_deg"]

    def est_fn(th):
        e = crn_differences(s, np.array([th[0], 0.1]), 0.01)
        return type(e)(np.asarray(th), e.value, e.value_se, e.jacobian[:, :1], e.jacobian_se[:, :1],
                       e.forward_equivalents, e.estimator)

    runs = [calibrate(est_fn, ["friction"], [0.15], {names[0]: float(resp([0.33])[0])}, {names[0]: 1e-6},
                      ["peak_friction_angle_deg", "residual_friction_angle_deg"], optimizer=o, learning_rate=lr,
                      max_iterations=3, se_factor=0.0) for o, lr in (("polyak_sgd", 2.0), ("gauss_newton", 1.0))]
    np.testing.assert_allclose([e.theta for e in runs[0].iterations], [e.theta for e in runs[1].iterations],
                               rtol=2e-3)
    assert abs(runs[1].iterations[-1].theta[0] - 0.33) < 1e-3


def test_adam_descends_the_same_loss():
    """Adam at a constant rate does not settle within 0.01 degrees; it brings the loss down."""
    _, truth, res = _surrogate_calibration("adam", 0.05, 100)
    losses = [e.loss for e in res.iterations]
    assert min(losses[-10:]) < 1e-3 * losses[0]
    np.testing.assert_allclose(res.iterations[int(np.argmin(losses))].theta, truth, atol=0.05)


def test_secant_baseline_recovers_one_parameter():
    s = Surrogate()
    names = ["peak_friction_angle_deg", "residual_friction_angle_deg"]
    mean = lambda th: np.mean(np.asarray(s.response(jnp.asarray([th[0], 0.1]))), axis=0)
    target = float(mean([0.33])[0])
    res = secant(lambda th: (mean(th), np.full(2, 0.05)), ["friction"], [0.15], {names[0]: target},
                 {names[0]: 1e-3}, names, second=0.25, se_factor=0.0)
    assert res.converged and abs(res.theta[0] - 0.33) < 1e-3
    assert res.forward_equivalents == len(res.iterations) <= 6
    # the SE rule: within 2 SE = 0.1 degrees it stops earlier
    early = secant(lambda th: (mean(th), np.full(2, 0.05)), ["friction"], [0.15], {names[0]: target},
                   {names[0]: 1e-3}, names, second=0.25)
    assert len(early.iterations) <= len(res.iterations)
    assert abs(mean(early.theta)[0] - target) <= 0.1


def test_nelder_mead_baseline_recovers_two_parameters():
    """The derivative-free baseline for (μ, μ_r) against (peak, residual) on the surrogate: it
    stops at the first point that meets both targets, one forward run per point, and with too
    small a budget it returns the best point it saw, not converged."""
    s = Surrogate()
    names = ["peak_friction_angle_deg", "residual_friction_angle_deg"]
    mean = lambda th: np.mean(np.asarray(s.response(jnp.asarray(th))), axis=0)
    truth = np.array([0.35, 0.12])
    targets = dict(zip(names, mean(truth)))
    res = nelder_mead(lambda th: (mean(th), np.full(2, 0.05)), ["friction", "rolling_friction"], [0.15, 0.05],
                      targets, dict.fromkeys(names, 0.02), names, edge=0.1, max_iterations=200, se_factor=0.0)
    assert res.converged and res.final.theta == res.iterations[-1].theta
    assert np.all(np.abs(mean(res.theta) - mean(truth)) <= 0.02)
    np.testing.assert_allclose(res.theta, truth, atol=0.01)
    assert res.forward_equivalents == len(res.iterations) <= 200
    short = nelder_mead(lambda th: (mean(th), np.full(2, 0.05)), ["friction", "rolling_friction"], [0.15, 0.05],
                        targets, dict.fromkeys(names, 0.02), names, edge=0.1, max_iterations=4, se_factor=0.0)
    assert not short.converged and len(short.iterations) == 4
    assert short.final.loss == min(e.loss for e in short.iterations)
    np.testing.assert_allclose(short.theta, short.final.theta)


def test_conditioning_is_the_scatter_of_the_parameters_that_match_noisy_means():
    """The parameters' SE and correlation that ``conditioning`` states are those of the exact
    solutions θ̂ = J⁻¹(y − c) for means y drawn with the stated SE (a linear response, 20,000
    draws); an ill-conditioned J (nearly parallel rows, as the peak and residual angles against
    μ and μ_r) gives large, strongly correlated SEs and the weak direction along which the rows
    nearly agree; a derivative-free iterate (NaN Jacobian) gives None."""
    from jaxdem.calibrate.loop import conditioning
    rng = np.random.default_rng(3)
    se = np.array([0.6, 0.3])
    for jac in (np.array([[20.0, 60.0], [2.0, 25.0]]), np.array([[20.0, 60.0], [19.0, 58.0]])):
        draws = np.linalg.solve(jac, (rng.standard_normal((20_000, 2)) * se).T).T
        got = conditioning(jac, se)
        np.testing.assert_allclose(got["parameter_se"], draws.std(axis=0), rtol=0.03)
        np.testing.assert_allclose(got["correlation"][0][1], np.corrcoef(draws.T)[0, 1], atol=0.02)
        w = jac / se[:, None]
        assert np.isclose(got["condition_number"], np.linalg.cond(w))
        step = np.asarray(got["weakest_direction"])
        assert np.isclose(np.linalg.norm(w @ step), np.linalg.svd(w)[1][-1])
    assert got["condition_number"] > 100 and abs(got["correlation"][0][1]) > 0.99
    assert conditioning(np.full((2, 2), np.nan), se) is None


def test_a_calibration_result_is_plotted(tmp_path):
    """The iterates' figure from a result file laid out as jaxdem calibrate writes it."""
    from jaxdem.io.output import write_result
    from jaxdem.plot import plot_result
    s, truth, res = _surrogate_calibration("gauss_newton", 1.0, 8)
    its = res.iterations
    log = {k: np.array([getattr(e, k) for e in its]) for k in ("theta", "value", "value_se", "jacobian",
                                                                  "jacobian_se", "loss", "forward_equivalents")}
    summary = {"calibration": "calibrate", "parameters": res.parameters, "optimizer": "gauss_newton",
               "estimator": "crn_differences", "seeds": [1, 2], "calibrated": {"friction": float(res.theta[0]),
                                                                               "rolling_friction": float(res.theta[1])},
               "targets": {"peak_friction_angle_deg": 25.0, "residual_friction_angle_deg": 18.0}}
    out = write_result(tmp_path / "cal.h5", history={}, final={}, config_toml="", summary=summary,
                       extra={"calibration": log})
    files = plot_result(out)
    assert [Path(f).name for f in files] == ["cal_iterates.png"] and Path(files[0]).stat().st_size > 10_000


def test_softplus_inverse():
    th = np.array([1e-3, 0.3, 5.0, 40.0])
    np.testing.assert_allclose(np.asarray(jax.nn.softplus(jnp.asarray(softplus_inverse(th)))), th, rtol=1e-12)


def test_bounded_parameters_transform_both_ways_and_keep_their_range():
    """θ = lo + softplus(u) below-bounded, lo + (hi − lo) sigmoid(u) bounded on both sides; the
    inverse round-trips, and every u maps inside the bounds (the restitution stays in (e_min, 1))."""
    bounds = [(0.0, None), (0.029, 1.0)]
    th = np.array([0.3, 0.95])
    np.testing.assert_allclose(np.asarray(from_unconstrained(to_unconstrained(th, bounds), bounds)), th, rtol=1e-12)
    for u in ([-40.0, -40.0], [40.0, 40.0], [0.0, 0.0]):
        t = np.asarray(from_unconstrained(jnp.asarray(u), bounds))
        assert t[0] >= 0.0 and 0.029 <= t[1] <= 1.0, t
    # the frictions' transform is the plain softplus it always was
    np.testing.assert_array_equal(np.asarray(from_unconstrained(jnp.asarray([0.7, -0.2]))),
                                  np.asarray(jax.nn.softplus(jnp.asarray([0.7, -0.2]))))


class Bounded:
    """One parameter in (0, 1), two measures, M packings: J_m = (20 + 12 θ + c_m θ², 18 + 3 θ),
    so the ensemble mean's derivative is 12 + 2 θ mean(c) and 3; records every trial point."""

    def __init__(self, m=6):
        self.c = np.random.default_rng(5).normal(0.0, 1.0, m)
        self.points = []

    def evaluate(self, thetas):
        thetas = np.atleast_2d(thetas)
        self.points += thetas[:, 0].tolist()
        t = thetas[:, :1]
        return np.stack([20 + 12 * t + self.c[None] * t**2, 18 + 3 * t + 0 * self.c[None]], axis=-1)

    def forward_equivalents(self, k):
        return float(k)


def test_trial_points_stay_inside_a_bound_and_the_difference_is_over_their_spacing():
    """Near an upper bound of 1 (restitution) the step beyond it shrinks to half the distance: every
    trial point stays inside, and the difference over the actual spacing is still the derivative
    (exact for the linear measure, to O(h) for the quadratic one); far from the bounds the stencil
    is the plain central difference. The smoothing's σ shrinks the same way."""
    b = Bounded()
    box = [(0.029, 1.0)]
    est = crn_differences(b, [0.99], 0.03, box)
    assert max(b.points) <= 1.0 and est.extra["step_down"] == [0.03]
    assert est.extra["step_up"][0] == pytest.approx(0.005, rel=1e-12)
    np.testing.assert_allclose(est.jacobian[1, 0], 3.0, rtol=1e-12)
    exact = 12 + 2 * 0.99 * b.c.mean()
    assert abs(est.jacobian[0, 0] - exact) <= abs(b.c.mean()) * 0.03 + 1e-12
    b.points = []
    far = crn_differences(b, [0.5], 0.03, box)
    assert b.points == [0.53, 0.47] and far.extra["step_up"] == far.extra["step_down"] == [0.03]
    np.testing.assert_allclose(far.jacobian[0, 0], 12 + 2 * 0.5 * b.c.mean(), rtol=1e-10)
    b.points = []
    sm = antithetic_smoothing(b, [0.99], 0.03, 2, np.random.default_rng(0), box)
    assert max(b.points) <= 1.0 and min(b.points) >= 0.029 and sm.extra["sigma"][0] == pytest.approx(0.005, rel=1e-12)
    np.testing.assert_allclose(sm.jacobian[1, 0], 3.0, rtol=1e-12)


def test_the_loop_calibrates_a_bounded_parameter_without_leaving_its_range():
    """Gauss–Newton on the sigmoid transform recovers a target set near the upper bound, every
    iterate and trial point inside (0.029, 1]; the derivative-free baselines keep it inside too."""
    b = Bounded()
    names = ["peak_friction_angle_deg", "residual_friction_angle_deg"]
    truth = 0.93
    target = {names[0]: float(np.mean(b.evaluate([[truth]])[0, :, 0]))}
    b.points = []
    box = [(0.029, 1.0)]
    res = calibrate(lambda th: crn_differences(b, th, 0.03, box), ["restitution"], [0.4], target,
                    dict.fromkeys(names, 0.01), names, max_iterations=10, se_factor=0.0, bounds=box)
    assert res.converged and abs(res.theta[0] - truth) < 0.01 / 10
    assert all(0.029 < p <= 1.0 for p in b.points) and all(0.029 < e.theta[0] < 1.0 for e in res.iterations)

    def mean_of(th):
        v = b.evaluate(np.atleast_2d(th))[0]
        return v.mean(axis=0), v.std(axis=0, ddof=1) / np.sqrt(len(v))

    b.points = []
    sec = secant(mean_of, ["restitution"], [0.4], target, dict.fromkeys(names, 0.01), names, second=0.99,
                 se_factor=0.0, bounds=box)
    assert sec.converged and abs(sec.theta[0] - truth) < 0.01 and all(0.029 < p <= 1.0 for p in b.points)
    b.points = []
    nm = nelder_mead(mean_of, ["restitution"], [0.7], target, dict.fromkeys(names, 0.01), names, edge=0.25,
                     max_iterations=40, se_factor=0.0, bounds=box)
    assert nm.converged and all(0.029 < p <= 1.0 for p in b.points)


def test_pathwise_derivative_in_the_restitution_of_a_short_dem_window_matches_finite_differences():
    """The restitution acts through the dashpot's β(e) (a piecewise-linear table lookup): the exact
    forward-mode derivative of a shaken packing's final kinetic energy in e, with e set as a stage
    or a calibration sets it (:func:`with_contact_parameter`), equals the central difference."""
    from jaxdem.lab.protocol import with_contact_parameter
    sc = _shaken_packing()
    step = sc.step_fn()

    def energy(e):
        st, _ = run_blocks(step, with_contact_parameter(sc, "restitution", e).params, sc.state, 4, 50, 1.0,
                           lambda p, s: 0.0)
        return 0.5 * jnp.sum(st.velocity**2)

    f = jax.jit(energy)
    _, d = jax.jit(lambda e: jax.jvp(energy, (e,), (1.0,)))(0.5)
    h = 1e-6
    fd = (f(0.5 + h) - f(0.5 - h)) / (2 * h)
    assert abs(float(fd)) > 1e-3 * float(f(0.5)), "the restitution does not act: the check is void"
    np.testing.assert_allclose(float(d), float(fd), rtol=1e-5)


def test_soft_peak_and_residual():
    eps = np.linspace(0, 0.05, 51)
    phi = 25 * np.exp(-((eps - 0.015) / 0.01) ** 2) + 10
    hard = phi.max()
    for t in (0.1, 0.5, 2.0):
        b = float(peak_bias(phi, t))
        assert -t * np.log(len(phi)) <= b <= 0   # the bound of the module's docstring
    assert abs(float(soft_peak(phi, 1e-3)) - hard) < 1e-9
    # smooth in a parameter where the max jumps between records: the derivative exists and is finite
    d = jax.grad(lambda a: soft_peak(a * jnp.asarray(phi), 0.5))(1.0)
    assert np.isfinite(float(d)) and abs(float(d) - hard) < 1.0
    np.testing.assert_allclose(float(residual(eps, phi, 0.2)), phi[eps >= eps.max() * 0.8].mean())


def test_truncated_propagation_on_a_linear_recurrence():
    """x ← a x + θ, block steps per block: the tangent obeys t ← a t + 1 within a block and
    t ← α t at each block's end; α = 1 is the exact derivative."""
    a, block, n_blocks = 0.9, 5, 6

    def final(theta, alpha):
        step = lambda p, x: a * x + p
        st, rec = run_blocks(step, theta, jnp.asarray(0.0), n_blocks, block, alpha, lambda p, x: x)
        return st

    def expected(alpha):
        t = 0.0
        for _ in range(n_blocks):
            for _ in range(block):
                t = a * t + 1.0
            t *= alpha
        return t

    for alpha in (1.0, 0.8, 0.0):
        _, t = jax.jvp(lambda th: final(th, alpha), (jnp.asarray(1.0),), (jnp.asarray(1.0),))
        np.testing.assert_allclose(float(t), expected(alpha), rtol=1e-12)
    exact = jax.grad(lambda th: final(th, 1.0))(1.0)
    np.testing.assert_allclose(float(exact), expected(1.0), rtol=1e-12)
    # the primal is untouched
    assert float(final(1.0, 0.5)) == float(final(1.0, 1.0))
    # integer leaves pass through
    x, t = jax.jvp(lambda v: truncate_tangent({"x": v, "n": jnp.asarray(3)}, 0.5)["x"], (2.0,), (1.0,))
    assert float(t) == 0.5


def _shaken_packing():
    """30 frictional discs in a relaxed periodic packing, shaken from random velocities."""
    from test_physics_common import glass, relaxed_packing
    from jaxdem.engine import make_scene
    rows, x, r = relaxed_packing(30, 2, 0.80, seed=5, iters=200)
    rng = np.random.default_rng(3)
    return make_scene(dim=2, position=x, radius=r, species=[0] * len(r),
                      materials=glass(friction=0.3, restitution=0.8, young_modulus=1e8),
                      species_names=["glass"], box_rows=rows, velocity=rng.normal(0, 0.05, x.shape), dt_factor=0.2)


def test_pathwise_derivative_of_a_short_dem_window_matches_finite_differences():
    """A frictional periodic packing shaken from random velocities for 200 steps (not yet
    chaotic): the forward-mode derivative of its final kinetic energy in μ, with α = 1, equals the
    central difference to 1e-5 relative; with α = 0.5 it differs and is finite. (The step h = 1e-6:
    at h = 1e-4 some stick-slip switch or contact falls inside ±h and the difference is off by 3 %;
    measured at h = 1e-5, 1e-6, 1e-7: within 1e-7 of the pathwise value.)"""
    sc = _shaken_packing()
    step = sc.step_fn()

    def energy(mu, alpha):
        pairs = sc.params.pairs.set(friction=jnp.full_like(sc.params.pairs.friction, mu))
        st, _ = run_blocks(step, sc.params.set(pairs=pairs), sc.state, 4, 50, alpha, lambda p, s: 0.0)
        return 0.5 * jnp.sum(st.velocity**2)

    e = jax.jit(energy)
    _, d1 = jax.jit(lambda m: jax.jvp(lambda v: energy(v, 1.0), (m,), (1.0,)))(0.3)
    h = 1e-6
    fd = (e(0.3 + h, 1.0) - e(0.3 - h, 1.0)) / (2 * h)
    assert abs(float(fd)) > 1e-3 * float(e(0.3, 1.0)), "friction does not act: the check is void"
    np.testing.assert_allclose(float(d1), float(fd), rtol=1e-5)
    _, dh = jax.jit(lambda m: jax.jvp(lambda v: energy(v, 0.5), (m,), (1.0,)))(0.3)
    assert np.isfinite(float(dh)) and float(dh) != float(d1)


# ----------------------------------------------------------------------------- config and command line
def _cal(*sets):
    from jaxdem.io.config import load_config
    return load_config(ROOT / "configs" / "calibrate_friction_2d.toml", list(sets))


def test_shipped_calibration_configs_validate():
    from jaxdem.io.config import load_config
    from jaxdem.io.config.calibration import check_tests
    for name in ("calibrate_friction_2d", "calibrate_friction_3d", "calibrate_friction_rolling_2d",
                 "calibrate_dense_loose_2d"):
        cfg = load_config(ROOT / "configs" / f"{name}.toml")
        assert len(cfg["calibration"]["initial"]) == len(cfg["calibration"]["parameters"])
        check_tests(cfg)


@pytest.mark.parametrize("sets, key", [
    (["calibration.initial=[0.1, 0.2]"], "calibration.initial"),
    (["calibration.parameters=[\"rolling_friction\"]"], "calibration.parameters"),     # contact.rolling = false
    (["calibration.parameters=[\"damping\"]"], "calibration.parameters[0]"),
    (["calibration.parameters=[\"friction\", \"restitution\"]", "calibration.initial=[0.3, 1.0]",
      "target.residual_friction_angle_deg=18.0"], "calibration.initial[1]"),
    (["calibration.parameters=[\"tangential_stiffness_ratio\"]", "contact.tangential=false",
      "stages[2].friction=0.0", "calibration.initial=[0.5]"], "calibration.parameters"),
    (["calibration.initial=[-0.1]"], "calibration.initial[0]"),
    (["calibration.estimator=\"newton\""], "calibration.estimator"),
    (["ensemble.seed=[1]"], "ensemble"),
    (["calibration.optimizer=\"secant\"", "target.residual_friction_angle_deg=18.0"], "calibration.optimizer"),
])
def test_bad_calibrations_name_the_key(sets, key):
    from jaxdem.io.config import ConfigError
    with pytest.raises(ConfigError) as err:
        _cal(*sets)
    assert err.value.key == key, str(err.value)


def test_a_calibration_needs_a_target():
    import tomllib

    from jaxdem.io.config import ConfigError, validate_config
    text = (ROOT / "configs" / "calibrate_friction_2d.toml").read_text()
    text = text[:text.index("[target]")]
    with pytest.raises(ConfigError) as err:
        validate_config(tomllib.loads(text))
    assert err.value.key == "target"


@pytest.mark.parametrize("args, needle", [
    (["--evaluate", "mu=0.3"], "--evaluate"),
    (["--evaluate", "friction=abc"], "--evaluate"),
    (["--evaluate", "friction=-0.3"], "must be > 0"),
    (["--set", 'calibration.parameters=["friction", "restitution"]', "--set", "calibration.initial=[0.3, 0.5]",
      "--set", "target.residual_friction_angle_deg=18.0", "--evaluate", "restitution=1.5"], "and <= 1"),
    (["--set", "calibration.seeds=[]"], "calibration.seeds"),
])
def test_calibrate_command_rejects_bad_input_before_any_step(tmp_path, args, needle):
    out = tmp_path / "cal.h5"
    res = subprocess.run([sys.executable, "-m", "jaxdem", "calibrate", str(ROOT / "configs" / "calibrate_friction_2d.toml"),
                          *args, "--out", str(out)], capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert res.returncode == 2, res.stderr
    assert needle in res.stderr
    assert not out.exists() and not list(tmp_path.iterdir())


# slow (about 3 min: two small packings prepared, an ensemble run, two truncated JVPs of the shear);
# the CI siblings are the short DEM window and the truncation's recurrence above
@pytest.mark.slow
def test_lab_pathwise_primal_is_the_forward_run_and_truncation_tames_it():
    """The pathwise estimator of a lab test: its primal equals the batched forward run's measures to
    round-off; the exact (α = 1) derivative of a 1 % shear is orders of magnitude above the
    ensemble's central difference, the truncated one (α = 0.8) within an order of it."""
    from jaxdem.app.calibrate import packings
    cfg = _cal("sample.n_particles=60", "calibration.seeds=[1, 2]", "stages[3].axial_strain=0.01",
               "run.progress=false")
    with jax.enable_x64(True):
        m = packings(cfg)
        v = m.evaluate(np.array([[0.3], [0.33], [0.27]]))
        fd = np.mean((v[1] - v[2])[:, 0]) / 0.06
        exact = m.jvp(np.array([0.3]), np.array([1.0]), alpha=1.0)
        gap_exact = m.evaluations[-1]["primal_gap_deg_max"]
        truncated = m.jvp(np.array([0.3]), np.array([1.0]), alpha=0.8)
    np.testing.assert_allclose(exact[0][:, 0], v[0][:, 0], atol=1e-4)
    assert gap_exact < 1e-4 and m.evaluations[-1]["primal_gap_deg_max"] < 1e-4
    print(f"peak: FD {fd:.1f}/unit mu; pathwise alpha=1 {exact[1][:, 0]}, alpha=0.8 {truncated[1][:, 0]}")
    assert np.max(np.abs(exact[1][:, 0])) > 100 * abs(fd)
    assert 0.1 * abs(fd) < abs(np.mean(truncated[1][:, 0])) < 10 * abs(fd)


def test_the_gradient_validation_scores_an_estimate_against_its_reference():
    """experiments/validate_gradients.py's rule: within 15 % of |reference| + 2 combined SE, with the
    estimate's own SE at most half of |reference|; a reference that noisy leaves it undecided. A
    diverged estimate with a huge SE disagrees (it once 'agreed' through its own spread)."""
    sys.path.insert(0, str(ROOT / "experiments"))
    from validate_gradients import agrees, columns
    ref = {"mean": 30.0, "se": 4.0}
    assert agrees({"mean": 25.0, "se": 3.0}, ref)                         # 5 <= 4.5 + 2·5
    assert not agrees({"mean": 5.0, "se": 1.0}, ref)                      # 25 > 4.5 + 2·4.1
    assert not agrees({"mean": -2e30, "se": 6e30}, ref)                   # its SE swamps the slope
    assert agrees({"mean": 0.0, "se": 1.0}, {"mean": 10.0, "se": 6.0}) is None
    old = {"alpha": 0.8, "rows": [{"fd_h": {}, "fd_h2": {}, "smoothing": {}, "pathwise": {}}]}
    assert [k for k, _ in columns(old)] == ["fd_h", "fd_h2", "smoothing", "pathwise"]
    new = {"alpha": [0.5, 0.0], "rows": [{"fd_h": {}, "fd_h2": {}, "pathwise_0.5": {}, "pathwise_0": {}}]}
    assert [k for k, _ in columns(new)] == ["fd_h", "fd_h2", "pathwise_0.5", "pathwise_0"]


# slow (about 4 min: small packings prepared twice, a few ensemble runs); the CI siblings are the
# surrogate calibrations above, which run the same loop functions
@pytest.mark.slow
def test_calibrate_end_to_end_writes_its_iterates_and_both_baselines_share_the_packings(tmp_path):
    """jaxdem.calibrate on a tiny 2D config, Gauss–Newton and the Nelder–Mead baseline: the result
    file holds one /calibration row per iteration, the summary's forward runs add up (2 per
    iteration for one parameter's central differences, 1 per point for the baseline), the
    verification runs on fresh seeds, and a target met at the start stops at iteration 0."""
    import h5py

    from jaxdem.api import calibrate, evaluate
    sets = ["sample.n_particles=40", "calibration.seeds=[1, 2]", "stages[3].axial_strain=0.005",
            "run.progress=false", "calibration.max_iterations=2", "calibration.se_factor=0.0"]
    at = evaluate(ROOT / "configs" / "calibrate_friction_2d.toml", {"friction": 0.3}, overrides=sets)
    target = f"target.peak_friction_angle_deg={at['peak_friction_angle_deg']}"
    gn = calibrate(ROOT / "configs" / "calibrate_friction_2d.toml", tmp_path / "gn.h5", sets + [target])
    assert gn["forward_equivalents"] == 2 * gn["iterations"] and gn["verification"]["seeds"] == [3, 4]
    with h5py.File(tmp_path / "gn.h5") as f:
        assert f["calibration/theta"].shape == (gn["iterations"], 1)
    nm = calibrate(ROOT / "configs" / "calibrate_friction_2d.toml", tmp_path / "nm.h5",
                   sets + [target, 'calibration.optimizer="nelder_mead"', "calibration.max_iterations=3"],
                   verify=False)
    assert nm["estimator"] is None and nm["forward_equivalents"] == nm["iterations"] <= 3
    done = calibrate(ROOT / "configs" / "calibrate_friction_2d.toml", None,
                     sets + [target, "calibration.initial=[0.3]"], verify=False)
    assert done["iterations"] == 1 and done["converged"] and done["calibrated"]["friction"] == pytest.approx(0.3, abs=1e-12)


# ----------------------------------------------------------------------------- several tests at once
def _dense_loose(*sets):
    from jaxdem.io.config import load_config
    return load_config(ROOT / "configs" / "calibrate_dense_loose_2d.toml", list(sets))


@pytest.mark.parametrize("sets, key", [
    (['target.tests[0].set={"stages[7].friction" = 0.5}'], "target.tests[0].set: stages[7]"),
    (['target.tests[0].set={"stages[1].friction" = -0.5}'], "target.tests[0].set: stages[1].friction"),
    (['target.tests[0].set={"sample.n_particles" = 100}'], "target.tests[0].set"),
    (['target.tests[0].set={"calibration.seeds" = [1]}'], 'target.tests[0].set."calibration.seeds"'),
    (['target.tests[0].name="two words"'], "target.tests[0].name"),
    (['calibration.estimator="pathwise"'], "calibration.estimator"),
])
def test_a_bad_further_test_names_its_key(sets, key):
    from jaxdem.io.config import ConfigError
    from jaxdem.io.config.calibration import check_tests
    with pytest.raises(ConfigError) as err:
        check_tests(_dense_loose(*sets))
    assert err.value.key == key, str(err.value)


def test_further_tests_are_the_config_with_their_keys_set_and_their_targets_are_prefixed():
    from jaxdem.io.config.calibration import check_tests, config_at, targets_of
    cfg = _dense_loose()
    check_tests(cfg)
    import tomllib
    raw = tomllib.loads((ROOT / "configs" / "calibrate_dense_loose_2d.toml").read_text())["target"]
    assert targets_of(cfg) == {"peak_friction_angle_deg": raw["peak_friction_angle_deg"],
                               "residual_friction_angle_deg": raw["residual_friction_angle_deg"],
                               "loose.peak_friction_angle_deg": raw["tests"][0]["peak_friction_angle_deg"]}
    at = config_at(cfg)
    dense, loose = at(0, 3, {"friction": 0.4, "rolling_friction": 0.1}), at(1, 3, {"friction": 0.4, "rolling_friction": 0.1})
    assert [st.get("friction") for st in dense["stages"]] == [0.035, 0.035, 0.4, None]
    assert [st.get("friction") for st in loose["stages"]] == [0.05, 0.5, 0.4, None]
    assert loose["stages"][1]["target_stress"] == 535e3 and loose["stages"][2]["rolling_friction"] == 0.1
    assert {k: v for k, v in loose.items() if k != "stages"} == {k: v for k, v in dense.items() if k != "stages"}


# slow (about 70 s of CPU: 40 discs prepared three times and sheared by 0.4 %, two batch shapes compiled);
# its CI siblings are the two tests above (the tests' configs) and the surrogate loops (any measures)
@pytest.mark.slow
def test_a_further_test_batched_with_the_first_measures_what_it_measures_alone():
    """The loose test's columns of a dense + loose evaluation equal an evaluation of the loose
    config alone (its stages written into the config): the batch changes nothing a test measures."""
    from jaxdem.app.calibrate import packings
    small = ["sample.n_particles=40", "calibration.seeds=[1]", "stages[3].axial_strain=0.004", "run.progress=false",
             "stages[2].max_steps=3000"]
    both = _dense_loose(*small)
    alone = _dense_loose(*small, "stages[0].friction=0.05", "stages[1].friction=0.5", "stages[1].target_stress=535e3",
                         "target.tests=[]")
    theta = np.array([[0.3, 0.05]])
    with jax.enable_x64(True):
        model = packings(both)
        v = model.evaluate(theta)
        ref = packings(alone).evaluate(theta)
    assert model.measure_names == ["peak_friction_angle_deg", "residual_friction_angle_deg",
                                   "loose.peak_friction_angle_deg", "loose.residual_friction_angle_deg"]
    assert v.shape == (1, 1, 4)
    np.testing.assert_allclose(v[0, 0, 2:], ref[0, 0], rtol=0, atol=1e-6)
    assert abs(v[0, 0, 0] - v[0, 0, 2]) > 1e-3        # two different packings, not one run twice
