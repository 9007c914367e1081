"""Numerical-stability stress tests on small scenes, through the public runner.

Scenes are built by ``jaxdem.build_scene`` from validated configs (or
``jaxdem.engine.make_scene``) and run by ``jaxdem.engine.run`` with the kinetic-energy
limit ``jaxdem.api.run`` would use (``KE_LIMIT_FACTOR`` x ``energy_budget``), so the
runtime guards fire exactly as users see them. Energies are computed independently in
numpy: kinetic energy from the history, elastic energy from the recorded positions by
an all-pairs overlap search (``test_physics_common.brute_force_contacts``).

1. Time step: on a dense frictional periodic Hertz packing (32 spheres, overlaps up to
   6.6 % of d), 0.1 to 0.5 x the critical step keep the total energy bounded;
   1 to 3 x stop with :class:`SimulationError` naming step, particle and quantity,
   the last good state finite.
2. Impacts of two spheres at 10, 100, 1000 m/s and initial overlaps of 10, 50, 90 % of
   d: they bounce apart, no guard fires, energy is kept (1 % / 10 %). Two cases
   that no contact law can handle are refused with a clear error by the runtime guards:
   coincident centres (no contact normal) and a 10 km/s impact (the spheres would pass
   through each other in one step: 1.3 radii of travel per step, the limit is 0.5).
3. A rapid 2D compaction (64 frictionless discs) forces two neighbor-list reallocations
   (capacity overflow, then cells too small); the active contacts equal an all-pairs
   count at every record.
4. A frictionless elastic periodic packing without damping keeps its energy over
   2000 steps at the default time step; float32 follows float64 on the same run.
5. Two scenes with cell lists and the same shapes in one process (a parameter sweep)
   trace side by side (a bug this file found, fixed in PairListFns.allocate).
"""
from __future__ import annotations

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdem.app.budget import KE_LIMIT_FACTOR, critical_time_step_of, energy_budget
from jaxdem.app.scenes import build_scene
from jaxdem.engine import SimulationError, make_scene, run
from jaxdem.engine import reallocation
from jaxdem.engine.servo import strain_rate_control
from jaxdem.io.config import validate_config
from jaxdem.space.neighbors import PAIR_LIST_OVERFLOW

from test_physics_common import brute_force_contacts, elastic_energy, glass, relaxed_packing

GLASS_CFG = {"young_modulus": 4.8e10, "poisson_ratio": 0.2, "density": 2800.0}


# ----------------------------------------------------------------------------- helpers


def packing_config(n, dim, phi, seed, friction, *, model="hertz_mindlin", precision="float64", speed=0.01,
                   **run_keys):
    """Validated config of a relaxed random periodic packing (overlaps kept), random velocities."""
    rows, x, r = relaxed_packing(n, dim, phi, seed=seed, radius=1.0e-3, iters=300)
    v = speed * np.random.default_rng(seed).normal(size=x.shape)
    raw = {"dim": dim, "precision": precision,
           "materials": {"glass": {**GLASS_CFG, "friction": friction}},
           # frictionless packings switch the tangential law off (a zero friction does not)
           "contact": {"model": model, **({"tangential": False} if friction == 0 else {})},
           "particles": {"material": "glass", "radius": r.tolist(), "position": x.tolist(), "velocity": v.tolist()},
           "cell": {"box": rows.tolist()},
           "run": {"steps": 1000, "record_every": 50, "progress": False, **run_keys}}
    return validate_config(raw)


def total_energy(scene, out, model="hertz_mindlin"):
    """Kinetic (history) + elastic (trajectory) energy at every record."""
    h, tr = out.history, out.trajectory
    e = []
    for k in range(len(h["step"])):
        box = h["box"][k].T
        frac = np.linalg.solve(box, tr["position"][k].T).T
        e.append(h["kinetic_energy"][k] + elastic_energy(scene, frac, box, model))
    return np.array(e)


def default_ke_limit(cfg, scene, steps):
    """The limit jaxdem.api.run applies by default."""
    return KE_LIMIT_FACTOR * energy_budget(cfg, scene, steps)["total"]


# ----------------------------------------------------------------------------- 1. time step


@pytest.fixture(scope="module")
def dense():
    cfg = packing_config(32, 3, 0.68, seed=1, friction=0.3)
    scene = build_scene(cfg)
    crit = critical_time_step_of(cfg, scene)
    scene = replace(scene, info={**scene.info, "critical_dt": crit})
    box = np.asarray(scene.state.box)
    e0 = energy_budget(cfg, scene, 1)["initial_kinetic"] + elastic_energy(scene, np.asarray(scene.state.position), box)
    return cfg, scene, crit, e0


def _with_dt(scene, dt):
    return replace(scene, params=replace(scene.params, dt=jnp.asarray(dt, scene.dtype)))


@pytest.mark.parametrize("factor", [0.1, 0.25, 0.5])
def test_dt_below_critical_keeps_energy_bounded(dense, factor):
    cfg, scene, crit, e0 = dense
    steps = 1000
    out = run(_with_dt(scene, factor * crit), steps, 50, progress=False, trajectory_every=50,
              ke_limit=default_ke_limit(cfg, scene, steps))
    assert out.steps == steps
    assert np.all(np.isfinite(out.trajectory["position"])) and np.all(np.isfinite(out.trajectory["velocity"]))
    e = total_energy(scene, out)
    # frictional, undamped: energy can only be dissipated (3 % allows the half-step kinetic energy)
    assert e.max() <= 1.03 * e0, f"{factor} x critical: energy rose to {e.max() / e0:.4f} E0"


@pytest.mark.parametrize("factor", [1.0, 1.5, 2.0, 3.0])
def test_dt_above_critical_stops_with_a_clear_error(dense, factor):
    cfg, scene, crit, e0 = dense
    steps = 1000
    snaps = []
    with pytest.raises(SimulationError) as info:
        run(_with_dt(scene, factor * crit), steps, 50, progress=False, trajectory_every=50,  # the compiled chunk
            ke_limit=default_ke_limit(cfg, scene, steps), on_checkpoint=snaps.append)     # of the test above
    err = info.value
    assert err.quantity in ("kinetic_energy", "position", "velocity")
    assert err.step is not None and 0 < err.step <= 200, err.step  # caught within the first records
    msg = str(err)
    assert f"at step {err.step}" in msg and "x the critical time step" in msg, msg
    if err.particle is not None:
        assert f"particle {err.particle}" in msg
    # the last good state handed back is before the failure and finite: nothing non-finite is kept
    assert snaps and snaps[-1] is err.snapshot and err.snapshot.step < err.step
    good = err.snapshot.scene.state
    assert np.all(np.isfinite(np.asarray(good.position))) and np.all(np.isfinite(np.asarray(good.velocity)))


# ----------------------------------------------------------------------------- 2. impacts

RADIUS = 0.01


def pair_config(overlap, speed):
    """Two glass spheres on the x axis (free space), centre distance 2R − overlap,
    approaching each other at relative speed ``speed``."""
    d = 2.0 * RADIUS - overlap
    return validate_config({
        "dim": 3, "precision": "float64", "materials": {"glass": dict(GLASS_CFG)},
        "particles": {"material": "glass", "radius": [RADIUS, RADIUS], "position": [[0, 0, 0], [d, 0, 0]],
                      "velocity": [[speed / 2, 0, 0], [-speed / 2, 0, 0]]},
        "run": {"steps": 400, "record_every": 1, "progress": False}})


@pytest.fixture(scope="module")
def pair_base():
    return build_scene(pair_config(-1.0e-4, 1.0))


def run_pair(base, overlap, speed, steps=400):
    """Run two spheres at (overlap, speed) with the default energy limit of their config.

    The state is the base scene's with the positions and velocities of ``pair_config``
    (the pair is in the neighbor list of the base scene, whose spheres are 0.1 mm apart),
    so that every case reuses one compiled chunk instead of building a scene each."""
    cfg = pair_config(overlap, speed)
    p = cfg["particles"]
    x, v = jnp.asarray(p["position"], base.dtype), jnp.asarray(p["velocity"], base.dtype)
    scene = replace(base, state=base.state.set(position=x, velocity=v, reference_position=x))
    budget = energy_budget(cfg, scene, steps)
    out = run(scene, steps, 1, progress=False, trajectory_every=1, ke_limit=KE_LIMIT_FACTOR * budget["total"])
    x, v = out.trajectory["position"], out.trajectory["velocity"]
    return {"out": out, "e_in": budget["initial_kinetic"] + budget["initial_elastic"],
            "ke_end": float(out.history["kinetic_energy"][-1]),
            "gap_end": float(np.linalg.norm(x[-1, 1] - x[-1, 0]) - 2 * RADIUS),
            "v_rel_end": float(v[-1, 1, 0] - v[-1, 0, 0]),  # > 0: receding (sphere 1 is on the +x side)
            "finite": bool(np.all(np.isfinite(x)) and np.all(np.isfinite(v)))}


@pytest.mark.parametrize("speed", [10.0, 100.0, 1000.0])
def test_fast_impact_bounces_and_keeps_energy(pair_base, speed):
    res = run_pair(pair_base, -1.0e-4, speed)
    assert res["finite"]
    assert res["gap_end"] > 0 and res["v_rel_end"] > 0, "the spheres did not bounce apart"
    assert abs(res["ke_end"] / res["e_in"] - 1) < 0.01, res["ke_end"] / res["e_in"]
    assert abs(res["v_rel_end"] / speed - 1) < 0.01
    # peak overlap grows as v^0.8 (31 % of d at 1 km/s): reported, not refused
    assert res["out"].history["max_overlap_ratio"].max() < 0.5


@pytest.mark.parametrize("fraction", [0.1, 0.5, 0.9])
def test_large_initial_overlap_pushes_apart(pair_base, fraction):
    res = run_pair(pair_base, fraction * 2 * RADIUS, 0.0)
    assert res["finite"]
    assert res["gap_end"] > 0 and res["v_rel_end"] > 0
    # the stored Hertz energy becomes kinetic energy, within the few steps the release takes
    assert abs(res["ke_end"] / res["e_in"] - 1) < 0.1, res["ke_end"] / res["e_in"]


def test_coincident_centres_are_refused(pair_base):
    # Two spheres with coincident centres (overlap = d) have no contact normal, hence no force:
    # without the guard they stayed fully overlapped and the run ended "normally".
    with pytest.raises(SimulationError, match=r"particles 0 and 1 have coincident centres at step 1\b") as e:
        run_pair(pair_base, 2 * RADIUS, 0.0)
    assert e.value.quantity == "position" and e.value.particle == 0


def test_hypervelocity_impact_is_refused(pair_base):
    # At 10 km/s relative (dt = 0.2 Rayleigh = 2.6e-6 s) each sphere moves 1.3 R per step; they
    # passed through each other silently, with 38 % more kinetic energy, before the travel guard.
    with pytest.raises(SimulationError, match=r"particle [01] moves \d\.\d\d of its radius per step at step 1\b") as e:
        run_pair(pair_base, -1.0e-4, 1.0e4)
    expected = 0.5e4 * float(pair_base.params.dt) / RADIUS
    assert e.value.quantity == "velocity" and e.value.value == pytest.approx(expected, rel=1e-3)


# ----------------------------------------------------------------------------- 3. reallocations


CELL_SCENE = dict(dim=2, n=64, phi0=0.40, seed=7)


def cell_list_scene():
    """64 frictionless discs at solid fraction 0.40 in a periodic cell (the smallest scene
    with a cell list), soft (E = 0.1 GPa), globally damped, capacity multiplier 1, deforming."""
    c = CELL_SCENE
    rows, x, r = relaxed_packing(c["n"], c["dim"], c["phi0"], seed=c["seed"], iters=100)
    sc = make_scene(dim=c["dim"], position=x, radius=r, species=[0] * c["n"], materials=glass(young_modulus=1.0e8),
                    species_names=["glass"], box_rows=rows, damping=50.0, dt_factor=0.4, capacity_multiplier=1.0,
                    deforming=True)
    assert sc.setup.use_cell_list
    return sc, r


@pytest.fixture(scope="module")
def cell_scene():
    jax.clear_caches()  # see test_two_scenes_with_cell_lists_in_one_process
    return cell_list_scene()


# slow (about 1.5 min): reallocation without a lost contact is also checked in test_robust_resume.py
@pytest.mark.slow
def test_rapid_compaction_reallocates_and_loses_no_contact(cell_scene, monkeypatch):
    """Compaction at a rate that takes the solid fraction from 0.40 to 0.85 in 1000 steps;
    the first 450 steps force two reallocations (capacity overflow at step 50, cells too
    small at 250), and every record's active contacts (history 'contacts') equal the
    all-pairs count."""
    sc, r = cell_scene
    dim, phi0, phi1, schedule, steps, every = 2, CELL_SCENE["phi0"], 0.85, 1000, 450, 50
    rate = np.log((phi0 / phi1) ** (1 / dim)) / (schedule * float(sc.params.dt))
    sc = replace(sc, params=sc.params.set(control=strain_rate_control(dim, rate, sc.dtype)))
    calls = []
    original = reallocation.reallocate

    def counting(scene, state, code):
        calls.append((int(state.step), int(code)))
        return original(scene, state, code)

    monkeypatch.setattr(reallocation, "reallocate", counting)
    out = run(sc, steps, every, progress=False, trajectory_every=every)
    h, tr = out.history, out.trajectory
    counts = np.array([len(brute_force_contacts(np.linalg.solve(h["box"][k].T, tr["position"][k].T).T,
                                                h["box"][k].T, r)) for k in range(len(h["step"]))])
    codes = [c for _, c in calls]
    print(f"reallocations (step, code): {calls}; contacts {counts.tolist()}")
    assert len(calls) >= 2, calls
    assert any(c & (3 | PAIR_LIST_OVERFLOW) for c in codes) and any(c & 4 for c in codes), codes  # capacity, cells
    assert counts.sum() >= 3 * len(counts)  # contacts to lose: 4 per record on average
    np.testing.assert_array_equal(h["contacts"], counts)


# slow (about 50 s, several reallocations): the list's sticky bits are checked in test_space_binned.py
@pytest.mark.slow
def test_an_overflow_between_records_is_caught_at_the_next_record():
    """39 spheres fall into a box of five planes and pile up: their pair list overflows at a
    rebuild between two records 2,500 steps apart, and a later rebuild fits again. The run must
    still reallocate and redo that record (the list's error bits stay set until a reallocation):
    at every record the kinetic plus potential energy stays below its start (the box dissipates),
    and at the end every touching pair is in the list. (With bits that a fitting rebuild cleared,
    the run went on without the lost pairs and the pile blew up: 1.3e-4 J of kinetic energy out
    of 3e-5 J of potential energy.)"""
    from jaxdem.engine import Material, Wall
    rng = np.random.default_rng(5)
    r0, lo, hi, g = 0.001, 0.0, 0.012, 9.81
    pos = np.column_stack([rng.uniform(lo + r0, hi - r0, 60), rng.uniform(lo + r0, hi - r0, 60),
                           rng.uniform(lo + 1.5 * r0, 0.014, 60)])
    keep = [0]
    for k in range(1, 60):
        if np.min(np.linalg.norm(pos[keep] - pos[k], axis=1)) > 2.1 * r0:
            keep.append(k)
    pos = pos[keep]
    n = len(pos)
    planes = [Wall((0, 0, 0), (0, 0, 1)), Wall((0, 0, 0), (1, 0, 0)), Wall((0, 0, 0), (0, 1, 0)),
              Wall((hi, hi, 0), (-1, 0, 0)), Wall((hi, hi, 0), (0, -1, 0))]
    sc = make_scene(dim=3, position=pos, radius=np.full(n, r0), species=np.zeros(n, int),
                    materials={"g": Material(5.0e7, 0.25, 2500.0, 0.3, 0.3)}, species_names=["g"], walls=planes,
                    gravity=[0.0, 0.0, -g], pair_kernel="xla", domain=[0.02, 0.02, 0.02], neighbor_build="jax_md")
    out = run(sc, 10000, 2500, progress=False, trajectory_every=2500)
    assert out.scene.state.neighbors.idx.shape[1] > sc.state.neighbors.idx.shape[1]   # it did reallocate
    m = np.asarray(sc.params.mass)
    potential = lambda x: float(np.sum(m * g * x[:, 2]))
    start = potential(pos)
    for ke, x in zip(out.history["kinetic_energy"], out.trajectory["position"]):
        assert ke + potential(x) < start
    x = np.asarray(out.scene.state.position)
    d = np.linalg.norm(x[:, None] - x[None], axis=-1) + 1e9 * np.eye(n)
    touching = {(int(i), int(j)) for i, j in np.argwhere(d < 2 * r0) if i < j}
    idx = np.asarray(out.scene.state.neighbors.idx)
    listed = {(int(min(i, j)), int(max(i, j))) for i, j in idx.T if i < n}
    assert len(touching) > 10 and touching <= listed


# ----------------------------------------------------------------------------- 4./5. energy, precision


ELASTIC_STEPS = 2000


class _ElasticRuns(dict):
    """The runs of :func:`elastic_runs`, each made when first asked for."""

    def __missing__(self, precision):
        self[precision] = _elastic_run(precision)
        return self[precision]


@pytest.fixture(scope="module")
def elastic_runs():
    """Frictionless elastic periodic packing (32 spheres, no damping, default dt = 0.2 Rayleigh
    step), every step recorded, per precision (run when a test first asks for it). Energy at
    integer time t: kinetic ½ m v(t−½)·v(t+½) (the leapfrog estimate) + elastic energy at x(t)."""
    return _ElasticRuns()


def _elastic_run(precision):
    out = {}
    for precision in (precision,):
        cfg = packing_config(32, 3, 0.66, seed=5, friction=0.0, precision=precision, speed=0.05)
        scene = build_scene(cfg)
        assert not scene.features.tangential and float(scene.params.damping) == 0.0
        res = run(scene, ELASTIC_STEPS, 1, progress=False, trajectory_every=1,
                  ke_limit=default_ke_limit(cfg, scene, ELASTIC_STEPS))
        m = np.asarray(scene.params.mass, float)
        v = np.asarray(res.trajectory["velocity"], float)  # row k: v(k + ½), x(k + 1)
        x = np.asarray(res.trajectory["position"], float)
        box = np.asarray(scene.state.box, float)
        rows = np.arange(0, ELASTIC_STEPS - 1, 50)
        ke = 0.5 * np.einsum("n,tnd,tnd->t", m, v[rows], v[rows + 1])
        pe = np.array([elastic_energy(scene, np.linalg.solve(box, x[k].T).T, box) for k in rows])
        out[precision] = {"e": ke + pe, "x": x[rows], "rebuilds": int(res.history["neighbor_rebuilds"][-1])}
    return out[precision]


def test_elastic_packing_energy_drift(elastic_runs):
    e = elastic_runs["float64"]["e"]
    rel = e / e[0] - 1
    q = len(rel) // 4
    trend = rel[-q:].mean() - rel[:q].mean()
    print(f"float64, {ELASTIC_STEPS} steps: max |E/E0 - 1| {np.abs(rel).max():.2e}, first-to-last quarter "
          f"{trend:+.2e}, rebuilds {elastic_runs['float64']['rebuilds']}")
    assert elastic_runs["float64"]["rebuilds"] > 0
    assert np.abs(rel).max() < 2e-2  # the leapfrog energy oscillates by (omega dt)^2: ~0.6 % here
    assert abs(trend) < 1e-2


# slow (about 1 min of extra float32 runs)
@pytest.mark.slow
def test_float32_follows_float64(elastic_runs):
    e64, e32 = elastic_runs["float64"]["e"], elastic_runs["float32"]["e"]
    d32 = np.abs(e32 / e32[0] - 1)
    rel = np.abs(e32 / e64 - 1)
    print(f"float32: max |E/E0 - 1| {d32.max():.2e}; max |E32/E64 - 1| {rel.max():.2e}")
    assert np.all(np.isfinite(e32))
    assert d32.max() < 2e-2 and rel.max() < 1e-2


# ----------------------------------------------------------------------------- 6. a found problem


# Found by this file: jax-md keeps the cell size (static metadata of a neighbor list) as a jax
# array, and jax could not compare the tree structures of two scenes with equal shapes in one
# process ("exception raised while checking equality of metadata fields"); PairListFns.allocate
# now stores it as a value-comparable array.
def test_two_scenes_with_cell_lists_in_one_process(cell_scene):
    """What the runner does when it compiles a chunk (an inner jitted function traced
    inside an outer jit), for two scenes built from the same arrays."""
    second, _ = cell_list_scene()
    jax.clear_caches()
    inner = jax.jit(lambda st: jnp.sum(st.position))
    try:
        values = [float(jax.jit(lambda st: inner(st))(sc.state)) for sc in (cell_scene[0], second)]
    finally:
        jax.clear_caches()
    assert values[0] == values[1]
