"""Normal impacts against analytic answers: Hertz theory, requested restitution, float32.

Every number checked here is measured from raw positions and velocities recorded
at every step of a scene's own step function; the expected values come from
closed-form theory (Johnson 1985, §11.1) or from the restitution the user asked for.
"""
from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np
import pytest

from jaxdem.engine import Wall, make_scene, run
from jaxdem.lab.protocol import with_contact_parameter
from jaxdem.physics.restitution import damping_ratio_from_restitution

from test_physics_common import (crossing_times, e_star_pair, e_star_wall, glass, hertz_impact, run_batch,
                                 run_single, sphere_mass)

R = 0.01          # m
DT = 5.0e-8       # s: a Hertz contact below lasts ~700-1100 steps
#: Relative error allowed against Hertz theory (with the exact contact-time constant, see
#: test_physics_common.HERTZ_TIME), a few times the largest measured (2D and 3D, pair and wall, at
#: ~800-930 steps per contact): contact time 7.9e-7, peak overlap 5.8e-7, peak force 8.7e-7 (the
#: largest sampled m Δv/Δt, a step's mean force).
HERTZ_TOLERANCE = 3e-6
RESTITUTIONS = (0.1, 0.3, 0.5, 0.7, 0.9, 1.0)
#: Allowed restitution error in units of β ω Δt (see test_requested_restitution).
ERROR_PER_BETA_OMEGA_DT = {"hertz_mindlin": 1.0, "linear": 2.5}


X0, Y0 = 0.1, 0.1  # the pair sits at y = +Y0 around x = X0, the wall sphere at y = -Y0: far apart


def _layout(dim, v_pair, v_wall, dt, gap_steps=5):
    """Positions and velocities: a sphere pair closing at ``v_pair`` (relative) along x, and one
    sphere moving at ``-v_wall`` onto the rigid wall x = 0 (normal +x); both touch after a few steps."""
    pos = np.zeros((3, dim))
    vel = np.zeros((3, dim))
    gap = v_pair * dt * gap_steps
    pos[0, :2] = [X0 - R - gap / 2, Y0]
    pos[1, :2] = [X0 + R + gap / 2, Y0]
    pos[2, :2] = [R + v_wall * dt * gap_steps, -Y0]
    vel[0, 0], vel[1, 0], vel[2, 0] = v_pair / 2, -v_pair / 2, -v_wall
    return pos, vel


def _scene(dim, v_pair, v_wall, dt=DT, precision="float64", materials=None, model="hertz_mindlin"):
    pos, vel = _layout(dim, v_pair, v_wall, dt)
    return make_scene(dim=dim, position=pos, radius=[R] * 3, species=[0] * 3,
                      materials=glass() if materials is None else materials, species_names=["glass"],
                      velocity=vel, dt=dt, precision=precision, model=model,
                      walls=[Wall(point=(0.0,) * dim, normal=(1.0,) + (0.0,) * (dim - 1))])


def _gaps(position):
    """Surface gaps (m) of the pair and of the wall sphere, per record."""
    x = np.asarray(position, np.float64)
    return np.linalg.norm(x[..., 1, :] - x[..., 0, :], axis=-1) - 2 * R, x[..., 2, 0] - R


def _theory(target, speed):
    m = sphere_mass(R)
    m_star, r_star, e_star = (m / 2, R / 2, e_star_pair()) if target == "pair" else (m, R, e_star_wall())
    return hertz_impact(m_star, r_star, e_star, speed)


@functools.lru_cache(maxsize=None)
def measured_impact(dim, precision="float64", speed=10.0):
    """{target: (measured, expected)} for the contact time, peak overlap and peak force."""
    sc = _scene(dim, speed, speed, precision=precision)
    n = int(1.3 * max(_theory(t, speed)[0] for t in ("pair", "wall")) / DT) + 20
    _, rec = run_single(sc, n)
    t = DT * np.arange(1, n + 1)
    v = np.concatenate([np.asarray(sc.state.velocity, np.float64)[None], rec["velocity"].astype(np.float64)])
    m = sphere_mass(R)
    out = {}
    for target, gap, k in zip(("pair", "wall"), _gaps(rec["position"]), (0, 2)):
        t_in, t_out = crossing_times(t, gap)
        # the contact force from the velocity change over each step: F(t) = m dv/dt
        force = m * np.linalg.norm(np.diff(v[:, k], axis=0), axis=-1) / DT
        measured = dict(contact_time=t_out - t_in, peak_overlap=float(np.max(-gap)), peak_force=float(force.max()))
        t_c, d_max, f_max = _theory(target, speed)
        out[target] = measured, dict(contact_time=t_c, peak_overlap=d_max, peak_force=f_max)
    return out, rec


@pytest.mark.parametrize("dim", [2, 3])
def test_hertz_impact_matches_theory(dim):
    results, rec = measured_impact(dim)
    for target, (measured, expected) in results.items():
        for q in ("contact_time", "peak_overlap", "peak_force"):
            rel = measured[q] / expected[q] - 1
            print(f"{dim}D {target} {q}: expected {expected[q]:.6e} measured {measured[q]:.6e} rel {rel:+.2e}")
            assert abs(rel) < HERTZ_TOLERANCE, (target, q, measured[q], expected[q])
    # the motion stays on the lines of centres (and in the x-y plane in 2D)
    x = rec["position"]
    assert np.all(x[:, :2, 1] == Y0) and np.all(x[:, 2, 1] == -Y0) and np.all(x[..., 2:] == 0.0)
    # elastic: the rebound speeds equal the approach speeds
    v_end = rec["velocity"][-1, :, 0]
    rebound = ((v_end[1] - v_end[0]) / 10.0 - 1.0, v_end[2] / 10.0 - 1.0)
    print(f"{dim}D rebound speed / approach speed - 1: pair {rebound[0]:+.1e}, wall {rebound[1]:+.1e}")
    assert max(map(abs, rebound)) < 2e-7   # measured at most 4.3e-8 (wall)


def test_hertz_impact_runner_contacts_record():
    """The user path: ``run`` with ``record_every=1``; contact counts give t_c within 1 %."""
    speed = 10.0
    sc = _scene(3, speed, speed)
    t_pair, d_pair, _ = _theory("pair", speed)
    t_wall = _theory("wall", speed)[0]
    steps = int(1.3 * max(t_pair, t_wall) / DT)
    out = run(sc, steps, 1, progress=False)
    h = out.history
    for name, count, t_c in (("pair", h["contacts"], t_pair), ("wall", h["wall_contacts"], t_wall)):
        in_contact = count > 0
        measured = in_contact.sum() * DT  # one row per step: resolution DT < t_c / 600
        print(f"runner {name}: contact time {measured:.6e} expected {t_c:.6e} rel {measured / t_c - 1:+.2e}, "
              f"resolution DT / t_c {DT / t_c:.1e}")
        assert not in_contact[0] and not in_contact[-1] and count.max() == 1
        # counting the steps in contact gives the contact time to within one step (DT / t_c = 1.1e-3
        # and 1.2e-3; measured 0.76 and 0.21 of a step)
        assert abs(measured - t_c) < DT, (name, measured, t_c)
    # the record of the peak pair overlap (max_overlap_ratio = delta / min diameter)
    overlap = h["max_overlap_ratio"].max() * 2 * R / d_pair - 1
    print(f"runner: recorded peak pair overlap rel {overlap:+.1e}")
    assert abs(overlap) < 2e-6   # measured -3.6e-7 (the step-sampled peak, as above)


def _restitution_batch(model, speeds, dim=3):
    """Measured restitution for every (e, speed), pair and wall; one compiled, vmapped scan.

    The time step resolves the longest contact with ~1600 steps (~800 for the fastest
    Hertz impact). The dashpot sees the half-step velocity v(t - dt/2), so the
    restitution error is first order in dt (about beta * omega * dt: ~3 % for e = 0.1
    with the linear law at 215 steps per contact).
    """
    mats = glass(restitution=0.5)  # dashpots compiled in; beta is a traced parameter
    m = sphere_mass(R)
    if model == "linear":  # undamped half period of the pair (the longer one), k = 2 E* R*
        t_long = np.pi * np.sqrt((m / 2) / (2 * e_star_pair() * R / 2))
    else:
        t_long = _theory("pair", min(speeds))[0]
    dt = t_long / 1600
    base = _scene(dim, speeds[0], speeds[0], materials=mats, model=model, dt=dt)
    p = 1.0 if model == "linear" else 1.5
    params_list, state_list, cases = [], [], []
    for e in RESTITUTIONS:
        # as a stage's (or a calibration's) restitution sets it: every pair's and wall's beta(e)
        params = with_contact_parameter(base, "restitution", e).params
        beta = damping_ratio_from_restitution(jnp.asarray(e, base.dtype), p)
        assert np.all(np.asarray(params.pairs.damping) == np.asarray(beta))
        assert np.all(np.asarray(params.walls.damping) == np.asarray(beta))
        for v in speeds:
            pos, vel = (jnp.asarray(a) for a in _layout(dim, v, v, dt))
            state_list.append(base.state.set(position=pos, velocity=vel, reference_position=pos))
            params_list.append(params)
            cases.append((e, v))
    every = 20
    n = int(2.0 * t_long / dt / every) + 2
    _, rec = run_batch(base, params_list, state_list, n, every)
    return cases, rec, np.pi * dt / t_long


@pytest.mark.parametrize("model", ["hertz_mindlin", "linear"])
def test_requested_restitution(model):
    """The measured restitution is the requested one up to the dashpot's first-order error: it sees
    v(t − Δt/2), an error of about β ω Δt (ω Δt = π Δt / t_c of the pair's longest contact). Measured
    over e = 0.1-0.9: at most 0.31 β ω Δt (Hertz; 1.7e-3 at e = 0.1) and 0.86 β ω Δt (linear; 4.2e-3
    at e = 0.1); allowed 1 and 2.5 β ω Δt (Hertz 5.5e-3 to 1.5e-4, linear 1.2e-2 capped at the
    former 1e-2, to 3.4e-4), plus 5e-6 for the elastic impacts (measured at most 9.0e-7)."""
    speeds = (1.0, 10.0)  # Hertz with Tsuji's dashpot: e must not depend on the impact speed
    cases, rec, omega_dt = _restitution_batch(model, speeds)
    p = 1.0 if model == "linear" else 1.5
    for k, (e, v) in enumerate(cases):
        vel = rec["velocity"][k, :, :, 0]
        # The contacts are over: no force (velocities bitwise constant) over the last quarter of
        # the run while separating. A clamped (non-attractive) contact that separates stays force-free.
        tail = vel[-max(2, len(vel) // 4):]
        assert np.all(tail == tail[-1]), "contact still active at the end of the run"
        for target, gap, v_after in zip(("pair", "wall"), _gaps(rec["position"][k]),
                                        (vel[-1, 1] - vel[-1, 0], vel[-1, 2])):
            assert (gap < 0).any() and v_after > 0, "no complete impact"
            measured = v_after / v  # = -v_rel_after / v_rel_before
            allowed = min(1e-2, ERROR_PER_BETA_OMEGA_DT[model] * float(damping_ratio_from_restitution(e, p))
                          * omega_dt) + 5e-6
            print(f"{model} {target} e={e} v={v}: measured {measured:.5f} rel {measured / e - 1:+.2e} "
                  f"(allowed {allowed:.1e})")
            assert abs(measured / e - 1) < allowed, (model, target, e, v, measured)


def test_float32_matches_float64():
    """The same impacts in float32: elastic ones agree with float64 within 5e-4; a damped
    float32 scene (dashpot tables in float32 too) gives the requested restitution."""
    r64, _ = measured_impact(3, "float64")
    speed = 10.0
    sc = _scene(3, speed, speed, precision="float32", materials=glass(restitution=0.5))
    elastic = sc.params.set(pairs=sc.params.pairs.set(damping=jnp.zeros_like(sc.params.pairs.damping)),
                            walls=sc.params.walls.set(damping=jnp.zeros_like(sc.params.walls.damping)))
    n = int(1.3 * max(_theory(t, speed)[0] for t in ("pair", "wall")) / DT) + 20
    _, rec = run_batch(sc, [elastic, sc.params], [sc.state, sc.state], n)
    assert rec["position"].dtype == np.float32 and rec["velocity"].dtype == np.float32
    assert sc.params.pairs.damping.dtype == np.float32
    t = DT * np.arange(1, n + 1)
    v = rec["velocity"].astype(np.float64)
    m = sphere_mass(R)
    for target, gap, k in zip(("pair", "wall"), _gaps(rec["position"][0]), (0, 2)):
        t_in, t_out = crossing_times(t, gap)
        force = m * np.linalg.norm(np.diff(v[0, :, k], axis=0), axis=-1) / DT
        for q, b in (("contact_time", t_out - t_in), ("peak_force", force.max())):
            a = r64[target][0][q]
            print(f"float32 vs float64 {target} {q}: {a:.6e} {b:.6e} rel {b / a - 1:+.2e}")
            assert abs(b / a - 1) < 5e-4, (target, q, a, b)   # measured at most 1.6e-4 (pair contact time)
    v_end = v[1, -1, :, 0]
    for target, v_after in (("pair", v_end[1] - v_end[0]), ("wall", v_end[2])):
        print(f"float32 e=0.5 {target}: measured {v_after / speed:.5f} rel {v_after / speed / 0.5 - 1:+.1e}")
        assert abs(v_after / speed / 0.5 - 1) < 1.5e-3   # measured at most 3.6e-4 (pair)
