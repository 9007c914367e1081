"""The silo's pieces against closed forms and against each other: segment walls (interior, end
points, corners, the gate), liquid bridges (the Willett and Rabinovich closed forms, formation at
contact, rupture, the static balance of a wet pair), the discharge (parking) and jam detection
on a silo that must jam and one that must flow."""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdem.engine import Material, Wall, fused, make_scene, run
from jaxdem.engine.forces import evaluate
from jaxdem.engine.scene import Capillary, Segment
from jaxdem.physics import capillary

E, NU, RHO = 5.0e7, 0.25, 2500.0
R = 0.001
G = 9.81


def mats(friction=0.0, restitution=1.0, rolling_friction=0.0):
    return {"g": Material(E, NU, RHO, friction, restitution, rolling_friction)}


def e_star_wall():
    return E / (1.0 - NU**2)


def e_star_pair():
    return E / (2.0 * (1.0 - NU**2))


def scene(position, radius=R, segments=(), walls=(), friction=0.0, restitution=1.0, gravity=None,
          rolling_friction=None, pair_kernel="xla", **kw):
    position = np.atleast_2d(np.asarray(position, float))
    n = len(position)
    return make_scene(dim=2, position=position, radius=np.full(n, radius), species=np.zeros(n, int),
                      materials=mats(friction, restitution, rolling_friction or 0.0), species_names=["g"],
                      segments=segments, walls=walls, gravity=gravity, pair_kernel=pair_kernel,
                      rolling=rolling_friction is not None, **kw)


# --------------------------------------------------------------------------- capillary law


def test_willett_and_rabinovich_closed_forms():
    r, v, gc = 1e-3, 2e-11, 0.0727
    s = np.array([0.0, 1e-6, 1e-5, 5e-5, 1e-4])
    s_plus = 0.5 * s * np.sqrt(r / v)
    expected = 2 * np.pi * r * gc / (1 + 2.1 * s_plus + 10 * s_plus**2)
    got = np.asarray(capillary.willett_force(jnp.asarray(s), r, v, gc))
    np.testing.assert_allclose(got, expected, rtol=1e-14)
    # Rabinovich: the same contact value, d_sp from its own formula
    d_sp = 0.5 * s[1:] * (-1 + np.sqrt(1 + 2 * v / (np.pi * r * s[1:] ** 2)))
    rab = np.asarray(capillary.rabinovich_force(jnp.asarray(s), r, v, gc))
    np.testing.assert_allclose(rab[1:], 2 * np.pi * r * gc / (1 + s[1:] / (2 * d_sp)), rtol=1e-14)
    assert rab[0] == pytest.approx(2 * np.pi * r * gc, rel=1e-15)
    assert np.all(np.diff(rab) < 0) and np.all(np.diff(got) < 0)


def test_bridge_forms_at_contact_and_breaks_at_the_rupture_distance():
    r, v, gc, theta = 1e-3, 2e-11, 0.0727, 0.3
    s_c = (1 + theta / 2) * v ** (1 / 3)
    gaps = jnp.asarray([-1e-6, 0.5 * s_c, 0.95 * s_c, 0.999 * s_c, s_c, 1.2 * s_c])
    f_new, exists_new = capillary.bridge("willett", gaps, r, v, gc, theta, jnp.zeros(6, bool))
    f_old, exists_old = capillary.bridge("willett", gaps, r, v, gc, theta, jnp.ones(6, bool))
    # no bridge forms without contact; an existing one lasts up to s_c
    np.testing.assert_array_equal(np.asarray(exists_new), [True, False, False, False, False, False])
    np.testing.assert_array_equal(np.asarray(exists_old), [True, True, True, True, False, False])
    assert float(f_new[1]) == 0.0
    # untapered below (1 - TAPER) s_c, continuous to zero at s_c
    assert float(f_old[1]) == pytest.approx(float(capillary.willett_force(gaps[1], r, v, gc)), rel=1e-15)
    assert 0 < float(f_old[3]) < 1e-3 * float(f_old[1])
    assert float(f_old[4]) == 0.0


def test_bridge_force_gradient_matches_finite_differences():
    r, v, gc, theta = 1e-3, 2e-11, 0.0727, 0.0
    s_c = float(capillary.rupture_distance(v, theta))
    f = lambda s: capillary.bridge("willett", s, r, v, gc, theta, jnp.asarray(True))[0]
    for s in (0.3 * s_c, 0.93 * s_c, 0.97 * s_c):
        h = 1e-6 * s_c
        fd = (f(s + h) - f(s - h)) / (2 * h)
        assert float(jax.grad(f)(s)) == pytest.approx(float(fd), rel=1e-6)


@pytest.mark.parametrize("pair_kernel", ["xla", pytest.param("fused", marks=pytest.mark.skipif(
    not fused.available(), reason="numba not installed"))])
def test_a_wet_pair_rests_where_hertz_balances_the_bridge(pair_kernel):
    """Two touching wet spheres, no gravity, damped: at rest the Hertz force equals the bridge's
    pull at contact, 4/3 E* √R* δ^{3/2} = 2π R γ cos θ (R the Derjaguin radius, R* = R/2), on
    both pair passes."""
    cap = Capillary(0.003, surface_tension=0.0727, contact_angle=0.2)
    sc = scene([[0.01, 0.01], [0.01 + 2 * R - 1e-9, 0.01]], restitution=0.3, capillary=cap, damping=200.0,
               domain=[0.02, 0.02], pair_kernel=pair_kernel)
    assert sc.features.fused_pairs is (pair_kernel == "fused")
    out = run(sc, 40000, 1000, progress=False)
    st = out.scene.state
    delta = 2 * R - float(jnp.linalg.norm(st.position[1] - st.position[0]))
    f_bridge = 2 * np.pi * R * 0.0727 * np.cos(0.2)
    expected = (f_bridge / (4 / 3 * e_star_pair() * np.sqrt(R / 2))) ** (2 / 3)
    assert delta == pytest.approx(expected, rel=1e-6)
    assert float(jnp.sum(st.pair_bridge)) == 1.0


def test_no_bridge_without_contact_and_none_after_rupture():
    cap = Capillary(0.003)
    share = capillary.bridge_share(0.003, RHO, 1000.0, 4 / 3 * np.pi * R**3, 4.0)
    s_c = float(capillary.rupture_distance(2 * share, 0.0))
    # apart by half the rupture distance, at rest: nothing pulls them together
    sc = scene([[0.01, 0.01], [0.01 + 2 * R + 0.5 * s_c, 0.01]], capillary=cap, domain=[0.02, 0.02])
    out = run(sc, 2000, 1000, progress=False)
    np.testing.assert_array_equal(np.asarray(out.scene.state.velocity), 0.0)
    # touching, then pulled apart fast enough to escape the pull: the bridge holds until the gap
    # reaches s_c, then breaks
    v = 0.3
    sc = scene([[0.01, 0.01], [0.01 + 2 * R - 1e-9, 0.01]], capillary=cap, domain=[0.02, 0.02],
               velocity=[[-v, 0.0], [v, 0.0]])
    step = jax.jit(sc.step_fn())
    st, gaps, bridged = sc.state, [], []
    for _ in range(int(3 * s_c / (2 * v * float(sc.params.dt)))):
        # a step's force pass sees the positions at its start: the bridge it keeps is theirs
        gaps.append(float(jnp.linalg.norm(st.position[1] - st.position[0])) - 2 * R)
        st = step(sc.params, st)
        bridged.append(float(st.pair_bridge[0, 0]))
    gaps, bridged = np.array(gaps), np.array(bridged)
    assert bridged[gaps < 0.99 * s_c].min() == 1.0
    assert bridged[gaps > 1.01 * s_c].max() == 0.0


# --------------------------------------------------------------------------- segment walls


def _vertical_force(sc):
    force = jax.jit(lambda p, s: evaluate(sc.features, sc.space, p, s, contact_set=False).force)
    return np.asarray(force(sc.params, sc.state))[0]


@pytest.mark.parametrize("where", ["interior", "shared vertex, straight", "apex of a roof"])
def test_one_contact_per_touching_sphere_on_segments(where):
    """A sphere pressed onto a segment wall by δ feels the Hertz force of one sphere–plane contact,
    4/3 E* √R δ^{3/2}, also on the vertex shared by two segments (no double contact)."""
    delta = 1e-6
    y = R - delta
    if where == "interior":   # (a second segment far away: every case has the same shapes, one compilation)
        segs = [Segment((0.0, 0.0), (0.02, 0.0)), Segment((0.0, 0.025), (0.02, 0.025))]
        x = (0.007, y)
    elif where == "shared vertex, straight":
        segs = [Segment((0.0, 0.0), (0.01, 0.0)), Segment((0.01, 0.0), (0.02, 0.0))]
        x = (0.01, y)
    else:   # a roof Λ: the vertex is the closest point of both segments
        segs = [Segment((0.0, -0.002), (0.01, 0.0)), Segment((0.01, 0.0), (0.02, -0.002))]
        x = (0.01, y)
    f = _vertical_force(scene([x], segments=segs, domain=[0.03, 0.03]))
    expected = 4 / 3 * e_star_wall() * np.sqrt(R) * delta**1.5
    assert f[1] == pytest.approx(expected, rel=1e-12)
    assert abs(f[0]) < 1e-12 * expected


def test_a_sphere_in_a_concave_corner_touches_both_sides():
    delta = 1e-6
    segs = [Segment((0.0, 0.0), (0.02, 0.0)), Segment((0.0, 0.0), (0.0, 0.02))]
    f = _vertical_force(scene([(R - delta, R - delta)], segments=segs, domain=[0.03, 0.03]))
    expected = 4 / 3 * e_star_wall() * np.sqrt(R) * delta**1.5
    np.testing.assert_allclose(f, [expected, expected], rtol=1e-12)


@pytest.mark.parametrize("rolling_friction", [None, 0.05])
def test_a_segment_and_a_plane_on_the_same_line_give_the_same_motion(rolling_friction):
    """A sphere rolling and sliding down a 30° incline (μ = 0.3, without and with rolling
    resistance) for 0.2 s, through many list rebuilds: the long segment and the infinite plane give
    the same trajectory to round-off."""
    a = math.radians(30.0)
    t = np.array([math.cos(a), -math.sin(a)])
    nrm = np.array([math.sin(a), math.cos(a)])
    p0 = np.array([0.005, 0.05])
    x0 = p0 + (R - 1e-7) * nrm
    kw = dict(friction=0.3, restitution=0.5, gravity=[0.0, -G], domain=[0.1, 0.1], rolling_friction=rolling_friction)
    seg = scene([x0], segments=[Segment(tuple(p0 - 0.01 * t), tuple(p0 + 0.09 * t))], **kw)
    pla = scene([x0], walls=[Wall(tuple(p0), tuple(nrm))], **kw)
    steps = int(0.2 / float(seg.params.dt))
    a_out, b_out = run(seg, steps, 500, progress=False), run(pla, steps, 500, progress=False)
    assert int(a_out.scene.state.rebuilds) > 20
    xa, xb = np.asarray(a_out.scene.state.position), np.asarray(b_out.scene.state.position)
    travelled = np.linalg.norm(xb - x0)
    assert travelled > 0.05
    assert np.max(np.abs(xa - xb)) < 1e-9 * travelled
    np.testing.assert_allclose(np.asarray(a_out.scene.state.angular_velocity),
                               np.asarray(b_out.scene.state.angular_velocity), rtol=1e-8)


def test_a_gate_switched_off_lets_spheres_fall_out_and_they_leave():
    """Three spheres rest on a gate; with it off they fall below the exit level and are parked at
    rest on their sites, counted in the record as discharged."""
    xs = [0.004, 0.008, 0.012]
    pos = [(x, 0.03 + R - 2e-6) for x in xs]
    park = np.array([[0.004 * (k + 1), 0.002] for k in range(3)])
    segs = [Segment((0.0, 0.03), (0.016, 0.03))]
    sc = scene(pos, segments=segs, restitution=0.5, gravity=[0.0, -G], domain=[0.03, 0.05], exit_level=0.01,
               park_position=park)
    held = run(sc, 5000, 1000, progress=False)
    assert int(held.history["discharged"][-1]) == 0
    assert np.all(np.asarray(held.scene.state.position)[:, 1] > 0.03)
    opened = held.scene
    from dataclasses import replace
    opened = replace(opened, params=replace(opened.params, segment_on=jnp.zeros(1)))
    # free fall over 0.02 m takes 64 ms
    out = run(opened, int(0.1 / float(sc.params.dt)), 1000, progress=False)
    st = out.scene.state
    assert int(out.history["discharged"][-1]) == 3
    np.testing.assert_array_equal(np.asarray(st.position), park)
    np.testing.assert_array_equal(np.asarray(st.velocity), 0.0)
    mass = float(jnp.sum(sc.params.mass))
    assert float(out.history["discharged_mass"][-1]) == pytest.approx(mass, rel=1e-15)


# --------------------------------------------------------------------------- the silo


def test_fill_positions_are_inside_the_silo_and_do_not_overlap():
    from jaxdem.silo.geometry import fill_positions, random_diameters, silo_geometry
    d0 = 0.002
    geom, park = silo_geometry(20 * d0, 60 * d0, 4 * d0, 15.0, 3 * d0, 400, 2.2 * d0)
    radius = 0.5 * random_diameters(400, 0.8 * d0, 1.2 * d0, 3)
    x = fill_positions(geom, radius, 0.05 * d0, 3)
    d = np.linalg.norm(x[:, None] - x[None], axis=-1) - radius[:, None] - radius[None]
    np.fill_diagonal(d, np.inf)
    assert d.min() >= 0.05 * d0 * (1 - 1e-12)
    assert np.all(x[:, 0] - radius >= 0) and np.all(x[:, 0] + radius <= geom.width)
    assert np.all(x[:, 1] >= geom.floor_height(x[:, 0]) + radius)
    assert np.all(park[:, 1] < geom.exit_level) and geom.exit_level < geom.y_orifice


def _checks(t_end, ke_at, interval=0.02, rows=4):
    """Records of checks of ``interval`` s ending at ``t_end``, kinetic energy ``ke_at(t)``."""
    parts = []
    for c in range(int(round(t_end / interval))):
        t = (c + np.arange(1, rows + 1) / rows) * interval
        parts.append({"time": t, "kinetic_energy": np.array([ke_at(x) for x in t])})
    return parts


def test_the_flow_counts_as_stopped_only_if_calm_over_the_whole_jam_time():
    """A burst of motion 0.3 s ago, inside a 0.5 s jam_time, keeps the flow running, though the last
    four checks (0.08 s) are calm; a burst 0.6 s ago does not. Records shorter than the window are an
    error, not a silent answer."""
    from jaxdem.silo.protocol import flow_stopped
    mass, v_rest, jam = 1.0, 1e-3, 0.5
    burst = lambda t0: (lambda t: 0.5 * mass * (10 * v_rest) ** 2 if abs(t - t0) < 0.01 else 0.0)
    t = 2.0
    n_checks = math.ceil(jam / 0.02)
    for t_burst, stopped in [(t - 0.3, False), (t - 0.6, True)]:
        parts = _checks(t, burst(t_burst))
        assert flow_stopped(parts[-(n_checks + 1):], t, 0.0, 0.0, mass, jam, v_rest) is stopped
    calm = _checks(t, lambda _: 0.0)
    assert flow_stopped(calm, t, t - 0.4, 0.0, mass, jam, v_rest) is False     # a grain left 0.4 s ago
    assert flow_stopped(calm, t, 0.0, t - 0.4, mass, jam, v_rest) is False     # the gate opened 0.4 s ago
    with pytest.raises(ValueError, match="jam_time"):
        flow_stopped(calm[-4:], t, 0.0, 0.0, mass, jam, v_rest)


#: A small silo of grains 10 times softer than the paper cases' (a time step 3.2 times longer): the
#: protocol and its jam test are the same, in a tenth of the steps.
SMALL = ["silo.n_particles=80", "silo.width_ratio=14", "silo.height_ratio=30", "silo.jam_time=0.25",
         "silo.discharge_time=3.0", "materials.glass.young_modulus=5.0e6", "run.progress=false"]


@pytest.mark.parametrize("opening, jams", [(1.8, True), (9.0, False)])
def test_jam_detection_on_silos_that_must_jam_and_must_flow(opening, jams, tmp_path):
    """An orifice narrower than two mean diameters arches at once; one of nine lets 80 grains out.
    The result file holds the silo's groups and draws its three figures."""
    from jaxdem.api import run as api_run
    from jaxdem.io.output import read_result
    from jaxdem.plot import plot_result
    out = tmp_path / "silo.h5"
    s = api_run("configs/silo_2d_b4_dry.toml", out=out, overrides=SMALL + [f"silo.opening_ratio={opening}"])
    assert s["jammed"] is jams
    r = read_result(out)
    assert {"silo", "snapshot", "velocity_field", "frames", "final_contacts"} <= set(r)
    assert int(r["history"]["discharged"][-1]) == s["discharged"]
    files = plot_result(out)
    assert sorted(f.rsplit("_", 1)[-1] for f in files) == ["discharge.gif", "discharge.png", "silo.png"]
    if jams:
        assert s["outcome"] == "jammed" and s["grains_in_orifice_column"] >= s["arch_size"]
        assert s["discharged_fraction"] < 0.2
    else:
        assert s["outcome"] in ("emptied", "stopped") and s["discharged_fraction"] > 0.9
        assert s["mass_flow_rate"] > 0


@pytest.mark.parametrize("override, message", [
    (["dim=3", "run.gravity=[0.0, 0.0, -9.81]"], "dim"),
    (["silo.opening_ratio=50"], "silo.opening_ratio"), (["silo.diameters=[0.003, 0.002]"], "silo.diameters"),
    (["run.gravity=[9.81, 0.0]"], "run.gravity")])
def test_bad_silo_configs_name_the_key(override, message):
    from jaxdem.io.config import ConfigError, load_config
    with pytest.raises(ConfigError, match=message.replace(".", r"\.")):
        load_config("configs/silo_2d_b4_dry.toml", override)
