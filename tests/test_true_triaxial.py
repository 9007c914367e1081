"""True-triaxial stress paths: the deviatoric plane, the path servo, b control, the failure-criterion fits."""
import math

import numpy as np
import pytest

from jaxdem.app.ensemble import limit_points
from jaxdem.app.scenes import build_lab_scene
from jaxdem.io import validate_config
from jaxdem.lab.protocol import Protocol
from jaxdem.lab.report import window_mean
from jaxdem.lab.stages import path_servo
from jaxdem.measure.conventions import deviatoric_invariants
from jaxdem.measure.criteria import (cjs_ratio, criterion_ratio, fit_criteria, lade_duncan_ratio,
                                     mohr_coulomb_ratio)
from jaxdem.measure.deviatoric import (b_value, direction_deg, direction_of_b, lode_angle_deg, path_direction,
                                       plane_coordinates, principal_of, stress_ratio)


# ----------------------------------------------------------------------------- the deviatoric plane

def test_b_and_lode_angle_of_hand_computed_stresses():
    # s = (3, 2, 1): b = (2 - 1)/(3 - 1) = 0.5, Lode angle 30 deg (pure shear), in any axis order
    for s in ([3.0, 2.0, 1.0], [1.0, 3.0, 2.0], [2.0, 1.0, 3.0]):
        assert b_value(s) == pytest.approx(0.5, abs=1e-15)
        assert lode_angle_deg(s) == pytest.approx(30.0, abs=1e-12)
    assert lode_angle_deg([3.0, 1.0, 1.0]) == pytest.approx(0.0, abs=1e-12)     # compression
    assert lode_angle_deg([3.0, 3.0, 1.0]) == pytest.approx(60.0, abs=1e-12)    # extension
    assert direction_of_b(0.0) == 0.0 and direction_of_b(1.0) == pytest.approx(60.0)
    assert direction_of_b(0.5) == pytest.approx(30.0)
    # tan(theta) = sqrt(3) b / (2 - b)
    for b in (0.125, 0.25, 0.75):
        assert math.tan(math.radians(direction_of_b(b))) == pytest.approx(math.sqrt(3) * b / (2 - b))


def test_invariants_against_hand_computed_tensors():
    # sigma = diag(300, 200, 100) kPa: I1 = 600, deviator (100, 0, -100), S_II = 100 sqrt 2
    sig = np.diag([300e3, 200e3, 100e3])
    i1, s_ii = deviatoric_invariants(sig)
    assert float(i1) == pytest.approx(600e3)
    assert float(s_ii) == pytest.approx(100e3 * math.sqrt(2), rel=1e-12)
    assert stress_ratio([300e3, 200e3, 100e3]) == pytest.approx(math.sqrt(2) / 6, rel=1e-12)
    # e_II of a strain tensor with off-diagonal terms: e^d = e - tr(e)/3 I
    eps = np.array([[0.03, 0.01, 0.0], [0.01, -0.01, 0.0], [0.0, 0.0, -0.005]])
    dev = eps - np.trace(eps) / 3 * np.eye(3)
    assert float(deviatoric_invariants(eps)[1]) == pytest.approx(math.sqrt(np.sum(dev * dev)), rel=1e-12)


def test_directions_in_the_deviatoric_plane():
    for theta in (0.0, 30.0, 60.0, 95.0, 150.0, 240.0, 333.0):
        d = path_direction(theta)
        assert abs(d.sum()) < 1e-14 and np.linalg.norm(d) == pytest.approx(1.0, abs=1e-14)
        assert direction_deg(100e3 + 40e3 * d) == pytest.approx(theta, abs=1e-9)
        # the plane coordinates of p 1 + lambda d are lambda (cos, sin)
        assert np.allclose(plane_coordinates(100e3 + 40e3 * d),
                           40e3 * np.array([math.cos(math.radians(theta)), math.sin(math.radians(theta))]))
    # 0: compression along axis 0; 120: along axis 1; 60: extension along axis 2
    assert np.argmax(path_direction(0.0)) == 0 and np.argmax(path_direction(120.0)) == 1
    assert np.argmin(path_direction(60.0)) == 2
    # principal_of inverts stress_ratio and the Lode angle
    s = principal_of(0.2, 17.0, i1=3e5)
    assert stress_ratio(s) == pytest.approx(0.2) and lode_angle_deg(s) == pytest.approx(17.0)
    assert s.sum() == pytest.approx(3e5)


def test_path_servo_drives_the_most_distinct_axis():
    # b = 0: axis 0 shortened; b = 1 (extension along axis 2): axis 2 lengthened; b = 0.5: axis 0 shortened
    assert path_servo(0.0, 1.0)[:2] == (0, -1.0)
    assert path_servo(60.0, 1.0)[:2] == (2, 1.0)
    assert path_servo(30.0, 1.0)[:2] == (0, -1.0)
    assert path_servo(direction_of_b(0.75), 1.0)[:2] == (2, 1.0)
    assert path_servo(150.0, 1.0)[:2] == (1, -1.0)


@pytest.mark.parametrize("theta", [0.0, 13.9, 30.0, 60.0, 150.0, 275.0])
def test_path_servo_targets_lie_on_the_ray(theta):
    """On the path's ray every servo target equals the stress of its axis; off the ray it does not."""
    p = 76e3
    axis, sign, target, coupling = path_servo(theta, p)
    d = path_direction(theta)
    # the driven axis carries the largest share of the deviator, shortened if it is the major one
    assert abs(d[axis]) == pytest.approx(np.max(np.abs(d)), abs=1e-12)
    assert sign == (-1.0 if d[axis] > 0 else 1.0)
    for lam in (0.0, 5e3, 31e3):
        s = p + lam * d
        goal = target + coupling @ s
        others = [k for k in range(3) if k != axis]
        assert np.allclose(goal[others], s[others], rtol=1e-13, atol=1e-9)
        # the targets keep the mean stress: with the driven axis's stress they sum to 3p
        assert goal[others].sum() + s[axis] == pytest.approx(3 * p, rel=1e-13)
    s_off = p + 10e3 * path_direction(theta + 20.0)
    goal = target + coupling @ s_off
    assert not np.allclose(goal[others], s_off[others], rtol=1e-3)


def test_window_mean_against_a_direct_average():
    rng = np.random.default_rng(1)
    x = np.cumsum(rng.uniform(0.0, 2e-4, 200))
    v = rng.standard_normal((200, 3))
    got = window_mean(x, v, 0.005)
    for i in (0, 57, 199):
        sel = np.abs(x - x[i]) <= 0.0025
        assert np.allclose(got[i], v[sel].mean(axis=0), rtol=1e-12, atol=1e-14)


# ----------------------------------------------------------------------------- criteria

def test_lade_duncan_and_mohr_coulomb_agree_in_compression():
    """Through one compression point sigma1 = K sigma3: MC with sin(phi) = (K-1)/(K+1) and LD with
    k1 = (K+2)^3/K have the same radius at theta = 0; in extension LD is the larger."""
    K = 3.2
    phi = math.degrees(math.asin((K - 1) / (K + 1)))
    k1 = (K + 2) ** 3 / K
    r = stress_ratio([K, 1.0, 1.0])
    assert mohr_coulomb_ratio(0.0, phi) == pytest.approx(r, rel=1e-12)
    assert lade_duncan_ratio(0.0, k1) == pytest.approx(r, rel=1e-10)
    # MC in extension, sigma1 = sigma2 = K sigma3
    assert mohr_coulomb_ratio(60.0, phi) == pytest.approx(stress_ratio([K, K, 1.0]), rel=1e-12)
    assert lade_duncan_ratio(60.0, k1) > mohr_coulomb_ratio(60.0, phi)
    # LD: I1^3/I3 = k1 at every Lode angle of its trace
    for t in (10.0, 30.0, 55.0):
        s = principal_of(lade_duncan_ratio(t, k1), t)
        assert s.sum() ** 3 / np.prod(s) == pytest.approx(k1, rel=1e-9)


@pytest.mark.parametrize("name,params", [("mohr_coulomb", {"phi_deg": 34.0}), ("lade_duncan", {"k1": 62.0}),
                                         ("cjs", {"r_c": 0.21, "gamma": 0.75})])
def test_each_criterion_fits_its_own_points_exactly(name, params):
    lode = np.array([0.0, direction_of_b(0.125), direction_of_b(0.25), direction_of_b(0.5), 60.0])
    pts = np.array([principal_of(criterion_ratio(name, t, params), t, i1=3 * 76e3) for t in lode])
    fit = fit_criteria(pts)
    assert fit[name]["rms_relative_error"] < 1e-6
    for k, v in params.items():
        assert fit[name][k] == pytest.approx(v, rel=1e-5)
    # and a one-parameter criterion does not fit another's points exactly: the error is the shape's
    if name != "mohr_coulomb":
        assert fit["mohr_coulomb"]["rms_relative_error"] > 1e-3


def test_cjs_recovers_mohr_coulomb_limits_when_gamma_matches():
    # CJS r(0)/r(60) = ((1 + g)/(1 - g))^(1/6): with the MC ratio of the two radii, g is fixed
    phi = 30.0
    q = mohr_coulomb_ratio(0.0, phi) / mohr_coulomb_ratio(60.0, phi)
    g = (q**6 - 1) / (q**6 + 1)
    rc = mohr_coulomb_ratio(0.0, phi) * (1 - g) ** (1 / 6)
    assert cjs_ratio(60.0, rc, g) == pytest.approx(mohr_coulomb_ratio(60.0, phi), rel=1e-12)


def test_limit_points_average_seeds_and_fit():
    """The ensemble's limit points: seed means and standard errors; criteria fitted to the means."""
    rng = np.random.default_rng(0)
    entries = []
    for b in (0.0, 0.25, 0.5, 1.0):
        t = direction_of_b(b)
        for seed in (1, 2, 3):
            s = principal_of(lade_duncan_ratio(t, 50.0) * (1 + 0.01 * rng.standard_normal()), t, i1=228e3)
            lp = {"mean_stress_pa": s.mean(), "s_ii_over_i1": stress_ratio(s), "lode_angle_deg": lode_angle_deg(s),
                  "b": b_value(s), "deviatoric_strain": 0.03, "friction_angle_deg": 30.0,
                  "principal_stresses_pa": list(s)}
            entries.append({"seed": seed, "stages[3].b": b, "stress_path": {
                "limit_point": lp, "direction_deg": t, "b": b, "b_max_deviation": 0.01,
                "b_max_deviation_smoothed": 0.005, "mean_stress_max_deviation": 0.01,
                "mean_stress_max_deviation_smoothed": 0.005, "mean_unbalanced_force_index": 0.005,
                "max_unbalanced_force_index": 0.01, "residual_s_ii_over_i1": 0.2}})
    out = limit_points(entries, ["stages[3].b", "seed"])
    assert [p["stages[3].b"] for p in out["limit_points"]] == [0.0, 0.25, 0.5, 1.0]
    p0 = out["limit_points"][0]
    r = [e["stress_path"]["limit_point"]["s_ii_over_i1"] for e in entries[:3]]
    assert p0["s_ii_over_i1"] == pytest.approx(np.mean(r))
    assert p0["s_ii_over_i1_se"] == pytest.approx(np.std(r, ddof=1) / math.sqrt(3))
    assert set(out["criterion_fit_error"]) == {"mohr_coulomb", "lade_duncan", "cjs"}
    # 1 % noise on Lade-Duncan points: LD fits to about the noise, MC worse
    assert out["criterion_fit_error"]["lade_duncan"] < 0.02 < out["criterion_fit_error"]["mohr_coulomb"]


# ----------------------------------------------------------------------------- b control in a simulation

def _cfg(stages, n=60, friction=0.3, stress=200e3):
    raw = {
        "dim": 3, "experiment": "triaxial", "seed": 3,
        "materials": {"q": {"shear_modulus": 29e9, "poisson_ratio": 0.2, "density": 2650.0, "friction": friction,
                            "restitution": 0.5}},
        "sample": {"n_particles": n, "solid_fraction": 0.3},
        "run": {"dt_factor": 0.5, "damping": 2e4, "record_every": 100, "chunk_steps": 4000, "progress": False},
        "servo": {"gain": 20.0, "max_strain_rate": 10.0},
        "stages": [{"kind": "compaction", "strain_rate": 100.0, "target_void_ratio": 1.0},
                   {"kind": "compaction", "strain_rate": 10.0, "target_stress": stress,
                    "unbalanced_force_tol": 0.02}] + list(stages),
    }
    return validate_config(raw)


def _two_paths(n, friction, stress, path_friction=None):
    """Two paths from one prepared sample (compacted at ``friction``, sheared at ``path_friction``): b = 0.5
    in the first sextant (axis 0 driven) and its image at 150 deg (axis 1 driven); their stress-path
    summaries."""
    more = {} if path_friction is None else {"friction": path_friction}
    paths = [{"kind": "stress_path", "b": 0.5, "strain_rate": 5.0, "deviatoric_strain": 0.03, **more},
             {"kind": "stress_path", "direction_deg": 150.0, "strain_rate": 5.0, "deviatoric_strain": 0.03, **more}]
    cfg = _cfg(paths[:1], n, friction, stress)
    prep = Protocol(cfg, build_lab_scene(cfg), progress=False)
    for k in range(2):
        prep.run_stage(k, cfg["stages"][k])
    out = []
    for path, driven in zip(paths, (0, 1)):
        c = _cfg([path], n, friction, stress)
        p = prep.fork(c)
        p.run_stage(2, c["stages"][2])
        h = p.history()
        s = p.summary(h)["stress_path"]
        rows = h["stage"] == 2
        assert s["b"] == pytest.approx(0.5, abs=1e-12)
        assert 0.03 <= s["final_deviatoric_strain"] < 0.032
        eps = np.diagonal(h["strain"][rows][-1])
        assert np.argmax(eps) == driven            # the driven axis is the one shortened most
        lp = s["limit_point"]
        # the limit point: the largest S_II/I_1 of the window-averaged stresses, below the raw records' largest
        assert lp["s_ii_over_i1"] <= np.max(h["s_ii_over_i1"][rows])
        assert lp["mean_stress_pa"] == pytest.approx(stress, rel=0.02)
        assert lp["s_ii_over_i1"] > 0.1             # a frictional sample carries a deviator
        out.append(s)
    return out


@pytest.mark.xdist_group("lab_3d")
def test_stress_path_follows_its_ray_on_a_small_sample():
    """60 spheres: on average the path holds its mean stress and its b; its stresses averaged over 0.5 %
    of e_II hold b within 0.08 and the mean stress within 2 %. Record by record a sample this small
    fluctuates (b by 0.07 to 0.28, and a sudden rearrangement dropped the mean stress by 11 % for one
    record on the 150 deg path); those maxima are reported, not bounded here. The trajectory is chaotic:
    two CPUs (their vector units round differently) gave two realisations, with a smoothed b deviation
    below 0.05 on one and 0.051 on the other; the bound leaves room for that spread, the slow 150-sphere
    test below holds b within 0.02."""
    for s in _two_paths(60, 0.3, 200e3):
        assert abs(s["b_mean"] - 0.5) < 0.05, s
        assert s["mean_stress_mean_deviation"] < 0.01, s
        assert s["b_max_deviation_smoothed"] < 0.08, s
        assert s["mean_stress_max_deviation_smoothed"] < 0.02, s


@pytest.mark.slow
def test_stress_path_holds_b_within_002_and_mean_stress_within_2_percent():
    """150 spheres prepared dense as in Table II (compacted at friction 0.1 to 76 kPa, sheared at 0.5):
    after e_II = 1 %, the stresses averaged over 0.5 % of e_II hold b within 0.02 and the mean stress
    within 2 %, on both paths."""
    for s in _two_paths(150, 0.1, 76e3, path_friction=0.5):
        assert s["b_max_deviation_smoothed"] < 0.02, s
        assert s["mean_stress_max_deviation_smoothed"] < 0.02, s
