"""The periodic-cell laboratory: servo, stage goals, protocol bookkeeping (small scenes)."""
import numpy as np
import pytest

from jaxdem.io import validate_config
from jaxdem.app.scenes import build_lab_scene
from jaxdem.lab.goals import void_ratio_of_box
from jaxdem.lab.protocol import Protocol


def _cfg(dim, n=60, stages=()):
    raw = {
        "dim": dim, "experiment": "biaxial" if dim == 2 else "triaxial", "seed": 3,
        "materials": {"q": {"shear_modulus": 29e9, "poisson_ratio": 0.2, "density": 2650.0, "friction": 0.3,
                            "restitution": 0.5}},
        "sample": {"n_particles": n, "solid_fraction": 0.45 if dim == 2 else 0.3},
        "run": {"dt_factor": 0.5, "damping": 2e4, "record_every": 100, "chunk_steps": 4000, "progress": False},
        "servo": {"gain": 20.0, "max_strain_rate": 10.0},
        "stages": list(stages),
    }
    return validate_config(raw)


#: The 2D tests share the sample (n, seed, solid fraction) and so its compiled programs, found in the
#: session's compilation cache (tests/conftest.py) when they run one after the other on one worker;
#: they share the fused pass's compiled feature sets with tests/test_ensemble.py's runs, whose
#: worker they join.
LAB_2D = pytest.mark.xdist_group("ensemble_runs")
#: The 3D test shares its sample and compiled step with tests/test_true_triaxial.py's small paths.
LAB_3D = pytest.mark.xdist_group("lab_3d")


@pytest.mark.parametrize("dim", [pytest.param(2, marks=LAB_2D), pytest.param(3, marks=LAB_3D)])
def test_void_ratio_goal_and_stress_servo_hold(dim):
    target = 200e3
    cfg = _cfg(dim, stages=[
        {"kind": "compaction", "strain_rate": 100.0, "target_void_ratio": 0.5 if dim == 2 else 1.0},
        {"kind": "compaction", "strain_rate": 10.0, "target_stress": target, "unbalanced_force_tol": 0.02},
        {"kind": "equilibrate", "unbalanced_force_tol": 1e-12, "max_steps": 6000},
    ])
    p = Protocol(cfg, build_lab_scene(cfg), progress=False)
    p.run_stage(0, cfg["stages"][0])
    e = p.stage_info[0]["final_void_ratio"]
    goal_e = cfg["stages"][0]["target_void_ratio"]
    # stopped at the first record past the target: within one record of shrinking
    assert goal_e - 0.02 < e <= goal_e
    p.run_stage(1, cfg["stages"][1])
    assert p.stage_info[1]["reached"]
    p.run_stage(2, cfg["stages"][2])
    h = p.history()
    hold = h["stage"] == 2
    s = np.diagonal(h["stress"][hold], axis1=1, axis2=2)
    assert s.shape[0] >= 10
    # a stress-controlled axis holds its target within 1 % in a steady test
    assert np.all(np.abs(s.mean(axis=0) / target - 1.0) < 0.01), s.mean(axis=0)
    assert np.max(np.abs(s / target - 1.0)) < 0.02
    # the void ratio of the history agrees with the box and the solids
    assert np.isclose(h["void_ratio"][-1], float(void_ratio_of_box(p.scene.state.box, p.solids)))


@LAB_2D
def test_shear_stage_reaches_axial_strain_and_reports_summary():
    cfg = _cfg(2, stages=[
        {"kind": "compaction", "strain_rate": 100.0, "target_void_ratio": 0.45},
        {"kind": "compaction", "strain_rate": 10.0, "target_stress": 300e3, "unbalanced_force_tol": 0.02},
        {"kind": "shear", "axis": 0, "strain_rate": 20.0, "axial_strain": 0.03},
    ])
    p = Protocol(cfg, build_lab_scene(cfg), progress=False).run_all()
    h = p.history()
    s = p.summary(h)
    shear = h["stage"] == 2
    eps1 = h["strain"][shear][:, 0, 0]
    assert eps1[-1] >= 0.03 and eps1[-1] < 0.03 + 20.0 * 100 * float(p.scene.params.dt) * 1.01
    assert s["peak_friction_angle_deg"] >= s["residual_friction_angle_deg"] > 0
    assert abs(s["isotropic_stress_pa"] / 300e3 - 1) < 0.02
    # compression positive: the axial stress exceeds the lateral one while loading
    st = h["stress"][shear][-1]
    assert st[0, 0] > st[1, 1] > 0
    assert set(p.roses) == {"after_compaction", "end_of_loading"}
    # the confinement the servo held: the smallest lateral stress of the shear over the confining one
    lateral = h["stress"][shear][:, 1, 1]
    assert s["lateral_stress_min_ratio"] == pytest.approx(lateral.min() / s["isotropic_stress_pa"], rel=0.02)
    assert s["confinement_lost"] is False and s["lateral_stress_min_ratio"] > 0.5


def test_a_shear_whose_lateral_stress_collapses_reports_its_confinement_lost():
    """One record with the lateral stress at a fifth of the confining stress flags the shear; the same
    history without that record does not (report.summary on a made-up history: the rule, not a run)."""
    from jaxdem.lab.report import CONFINEMENT_LOST, summary
    n, p0 = 60, 100e3
    eps = np.linspace(0.0, 0.05, n)
    stress = np.zeros((n + 1, 2, 2))
    stress[:, 1, 1] = p0
    stress[0, 0, 0] = p0
    stress[1:, 0, 0] = p0 * (1.0 + 2.0 * np.sqrt(eps / 0.05))
    strain = np.zeros((n + 1, 2, 2))
    strain[1:, 0, 0] = eps
    h = {"stage": np.array([0] + [1] * n), "strain": strain, "stress": stress,
         "mobilised_friction_angle_deg": np.degrees(np.arcsin((stress[:, 0, 0] - stress[:, 1, 1])
                                                              / (stress[:, 0, 0] + stress[:, 1, 1]))),
         "volumetric_strain": np.concatenate([[0.0], -0.2 * eps]), "void_ratio": np.full(n + 1, 0.2),
         "coordination_number": np.full(n + 1, 3.8), "coordination_number_no_rattlers": np.full(n + 1, 3.9),
         "unbalanced_force_index": np.full(n + 1, 0.003)}
    cfg = {"experiment": "biaxial", "dim": 2, "precision": "float64", "output": {"residual_fraction": 0.2},
           "stages": [{"kind": "compaction"}, {"kind": "shear", "axis": 0}]}
    kw = dict(n_particles=10, dt=1e-7, steps=n, iso_stress=p0)
    info = [{"index": 0, "kind": "compaction"}, {"index": 1, "kind": "shear"}]
    held = summary(cfg, info, h, **kw)
    assert held["lateral_stress_min_ratio"] == pytest.approx(1.0) and held["confinement_lost"] is False
    h["stress"][40, 1, 1] = 0.2 * p0
    lost = summary(cfg, info, h, **kw)
    assert lost["lateral_stress_min_ratio"] == pytest.approx(0.2) and lost["confinement_lost"] is True
    assert 0.2 < CONFINEMENT_LOST < 1.0


@pytest.mark.parametrize("kind", ["shear", "unload", "stress_path", "equilibrate", "compaction"])
def test_a_stage_sets_its_own_servo_gain_and_held_axes_bound(kind):
    """``servo_gain`` (every running stage) and ``servo_max_strain_rate`` (the stages that drive
    one axis and hold the others) are the stage's own, the servo table's where absent, and the
    held axes' bound is never below 4 × strain_rate."""
    from jaxdem.lab.stages import STAGE_KINDS, StageContext
    dim = 3
    ctx = StageContext(dim, np.float64, 20.0, 10.0, 1e5, np.eye(dim), 0.6)
    st = {"kind": kind, "strain_rate": 5.0, "axis": 0, "axial_strain": 0.2, "target_stress": 1e5,
          "unbalanced_force_tol": 0.01, "b": 0.5, "deviatoric_strain": 0.1}
    held = kind in ("shear", "unload", "stress_path")
    control, _ = STAGE_KINDS[kind].targets(ctx, st)
    assert float(control.gain) == 20.0
    assert float(control.max_strain_rate) == (20.0 if held else 5.0)   # max(10, 4 x 5) where held
    control, _ = STAGE_KINDS[kind].targets(ctx, {**st, "servo_gain": 5.0, "servo_max_strain_rate": 40.0})
    assert float(control.gain) == 5.0
    assert float(control.max_strain_rate) == (40.0 if held else 5.0)
    if held:
        control, _ = STAGE_KINDS[kind].targets(ctx, {**st, "servo_max_strain_rate": 12.0})
        assert float(control.max_strain_rate) == 20.0


@LAB_2D
def test_a_stage_sets_the_traced_contact_parameters_as_the_materials_would():
    """A stage's ``restitution`` and ``tangential_stiffness_ratio`` (traced: no recompiling) give the
    pair and wall tables bitwise what a scene built with those values in ``materials`` and
    ``contact`` has; the other parameters are untouched. (That the restitution then acts as asked is
    tests/test_physics_impact.py::test_requested_restitution, which sets it the same way.)"""
    import jax
    st = {"kind": "compaction", "strain_rate": 100.0, "target_void_ratio": 0.3, "max_steps": 300}
    base = _cfg(2, stages=[{**st, "restitution": 0.3, "tangential_stiffness_ratio": 0.6}])
    raw = dict(base)
    raw["materials"] = {"q": {**base["materials"]["q"], "restitution": 0.3}}
    raw["contact"] = {**base["contact"], "tangential_stiffness_ratio": 0.6}
    raw["stages"] = [st]
    direct = validate_config(raw)
    with jax.enable_x64(True):
        staged = Protocol(base, build_lab_scene(base), progress=False)
        built = Protocol(direct, build_lab_scene(direct), progress=False)
        before = staged.scene.params
        staged.begin_stage(0, base["stages"][0])
        built.begin_stage(0, direct["stages"][0])
    for table in ("pairs", "walls"):
        a, b = getattr(staged.scene.params, table), getattr(built.scene.params, table)
        old = getattr(before, table)
        for field in ("damping", "stiffness_ratio") if table == "pairs" else ():   # no walls in the cell
            assert not np.array_equal(np.asarray(getattr(old, field)), np.asarray(getattr(a, field))), field
        for field in ("damping", "stiffness_ratio", "friction", "effective_young", "effective_shear",
                      "rolling_friction"):
            np.testing.assert_array_equal(np.asarray(getattr(a, field)), np.asarray(getattr(b, field)),
                                          err_msg=f"{table}.{field}")
