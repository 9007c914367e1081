"""Numerical-stability stress runs (the heavy versions of tests/test_stability.py).

Everything goes through the public runner (``jaxdem.build_scene`` / ``make_scene`` and
``jaxdem.engine.run`` with the energy limit ``jaxdem.api.run`` applies by default, and
``jaxdem.api.run`` itself where its stderr warning matters). Energies are computed
independently in numpy: kinetic from the history, elastic from the recorded positions by
an all-pairs overlap search.

1. ``dt``: time step from 0.1 to 3 x the critical step on dense frictional periodic 3D
   packings (Hertz and linear): stable and energy-bounded / stopped by a guard /
   completed with the energy grown beyond what the scene holds (flagged).
2. ``impact``: two spheres at 1 m/s ... 10 km/s, initial overlaps 1 % ... 100 % of d,
   a sphere on a wall at 1 and 10 km/s: bounced / refused by a guard / silently wrong.
3. ``compaction``: rapid compactions (2D and 3D) with capacity multiplier 1, so the
   runner has to reallocate the neighbor list several times; contacts against an
   all-pairs count at every record.
4. ``drift``: a long run of a frictionless elastic periodic packing, no damping:
   energy drift (max, final, linear trend).
5. ``precision``: the same long run in float32 against float64 (energy, positions).
6. ``reuse``: two ``jaxdem.api.run`` calls of scenes of the same shapes in one process.

    .venv/bin/python experiments/stress_stability.py            # everything (~15 min on 2 busy cores)
    .venv/bin/python experiments/stress_stability.py --only impact dt --quick

Prints one table per part; writes experiments/results/stability.json.
"""
from __future__ import annotations

import argparse
import contextlib
import datetime
import io
import json
import os
import platform
import sys
import tempfile
import time
import traceback
from dataclasses import replace
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT / "tests"))  # test_physics_common: packings and the all-pairs contact search

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jaxdem.app.budget import KE_LIMIT_FACTOR, critical_time_step_of, energy_budget  # noqa: E402
from jaxdem.app.run import versions  # noqa: E402
from jaxdem.app.scenes import build_scene  # noqa: E402
from jaxdem.engine import SimulationError, make_scene, run  # noqa: E402
from jaxdem.engine import runner as R  # noqa: E402
from jaxdem.engine.servo import strain_rate_control  # noqa: E402
from jaxdem.io.config import validate_config  # noqa: E402
from test_physics_common import (brute_force_contacts, elastic_energy, glass, minimum_image,  # noqa: E402
                                 relaxed_packing, xla_dot_reduce_is_correct)

GLASS = {"young_modulus": 4.8e10, "poisson_ratio": 0.2, "density": 2800.0}


def log(*a):
    print(*a, flush=True)


# ----------------------------------------------------------------------------- shared


def packing_config(n, dim, phi, seed, friction, *, model="hertz_mindlin", precision="float64", speed=0.01, iters=300,
                   **run_keys):
    rows, x, r = relaxed_packing(n, dim, phi, seed=seed, radius=1.0e-3, iters=iters)
    v = speed * np.random.default_rng(seed).normal(size=x.shape)
    return validate_config({
        "dim": dim, "precision": precision, "materials": {"glass": {**GLASS, "friction": friction}},
        "contact": {"model": model},
        "particles": {"material": "glass", "radius": r.tolist(), "position": x.tolist(), "velocity": v.tolist()},
        "cell": {"box": rows.tolist()}, "run": {"steps": 1000, "record_every": 50, "progress": False, **run_keys}})


def energies(scene, out, model):
    h, tr = out.history, out.trajectory
    e = []
    for k in range(len(h["step"])):
        box = np.asarray(h["box"][k], float).T
        frac = np.linalg.solve(box, np.asarray(tr["position"][k], float).T).T
        e.append(float(h["kinetic_energy"][k]) + elastic_energy(scene, frac, box, model))
    return np.array(e)


def initial_energy(cfg, scene, model):
    box = np.asarray(scene.state.box, float)
    return float(energy_budget(cfg, scene, 1)["initial_kinetic"]) + elastic_energy(
        scene, np.asarray(scene.state.position, float), box, model)


def overlap_stats(scene):
    r = np.asarray(scene.params.radius, float)
    c = brute_force_contacts(np.asarray(scene.state.position, float), np.asarray(scene.state.box, float), r)
    ov = np.array(list(c.values())) / (2 * r.mean())
    return {"contacts": len(c), "max_overlap_d": float(ov.max()) if ov.size else 0.0,
            "median_overlap_d": float(np.median(ov)) if ov.size else 0.0}


def table(title, header, rows):
    log(f"\n## {title}")
    log(" | ".join(header))
    for r in rows:
        log(" | ".join(str(x) for x in r))


# ----------------------------------------------------------------------------- 1. dt sweep


def part_dt(quick: bool) -> dict:
    factors = [0.1, 0.3, 0.5, 0.7, 1.0, 1.5, 2.0, 3.0] if quick else \
        [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.25, 1.5, 2.0, 2.5, 3.0]
    steps = 2000 if quick else 5000
    n = 32 if quick else 100
    packings = [("dense", 0.68), ("moderate", 0.645)]
    rows = []
    for pname, phi in packings:
        for model in ("hertz_mindlin", "linear"):
            cfg = packing_config(n, 3, phi, seed=1, friction=0.3, model=model)
            jax.clear_caches()  # see part 6
            scene = build_scene(cfg)
            crit = critical_time_step_of(cfg, scene)
            scene = replace(scene, info={**scene.info, "critical_dt": crit})
            e0 = initial_energy(cfg, scene, model)
            limit = KE_LIMIT_FACTOR * energy_budget(cfg, scene, steps)["total"]
            stats = overlap_stats(scene)
            log(f"dt sweep: {pname} packing (phi {phi}, {scene.n} spheres, overlap max {stats['max_overlap_d']:.2%} "
                f"median {stats['median_overlap_d']:.2%} of d), {model}, critical dt {crit:.3e} s")
            for f in factors:
                sc = replace(scene, params=replace(scene.params, dt=jnp.asarray(f * crit, scene.dtype)))
                row = {"packing": pname, "phi": phi, "n": scene.n, "model": model, "factor": f, "dt_s": f * crit,
                       "critical_dt_s": crit, "steps": steps, "api_warns": f * crit > crit, **stats}
                t = time.perf_counter()
                try:
                    out = run(sc, steps, 50, progress=False, trajectory_every=50, ke_limit=limit)
                    e = energies(scene, out, model)
                    finite = bool(np.all(np.isfinite(out.trajectory["position"])))
                    row.update(outcome="completed", finite=finite, e_max_over_e0=float(e.max() / e0),
                               e_end_over_e0=float(e[-1] / e0), ke_max_over_limit=float(out.history["kinetic_energy"].max()
                                                                                         / limit))
                    if not finite:
                        row["outcome"] = "NON-FINITE RESULT (silent)"
                    elif e.max() > 1.03 * e0:
                        row["outcome"] = "completed, energy grew (no error)"
                    else:
                        row["outcome"] = "stable, energy bounded"
                except SimulationError as err:
                    row.update(outcome="SimulationError", quantity=err.quantity, error_step=err.step,
                               particle=err.particle, message=str(err))
                row["wall_s"] = time.perf_counter() - t
                rows.append(row)
                log(f"  {f:5.2f} x: {row['outcome']}"
                    + (f" (E_max/E0 {row['e_max_over_e0']:.4f})" if "e_max_over_e0" in row else "")
                    + (f" ({row['quantity']} at step {row['error_step']})" if "quantity" in row else ""))
    # the user's path for two factors above critical: jaxdem.api.run with run.dt (warning + error + file)
    api_rows = []
    for f in (1.5, 3.0):
        cfg0 = packing_config(n, 3, 0.68, seed=1, friction=0.3)
        crit = critical_time_step_of(cfg0, build_scene(cfg0))
        cfg = packing_config(n, 3, 0.68, seed=1, friction=0.3, dt=f * crit, steps=steps)
        jax.clear_caches()
        err_text = io.StringIO()
        from jaxdem import api
        from jaxdem.io.output import read_result
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "dt.h5"
            row = {"factor": f}
            try:
                with contextlib.redirect_stderr(err_text):
                    s = api.run(cfg, out=path)
                row.update(outcome="completed", summary_complete=s.get("complete"))
            except SimulationError as err:
                row.update(outcome="SimulationError", message=str(err), step=err.step)
            stderr = err_text.getvalue()
            row["warning_on_stderr"] = "exceeds the critical time step" in stderr
            row["stderr_first_line"] = stderr.strip().splitlines()[0] if stderr.strip() else ""
            if path.exists():
                res = read_result(path)
                row["file_summary_complete"] = res["summary"].get("complete")
                row["file_records"] = int(len(res["history"].get("step", [])))
        api_rows.append(row)
        log(f"  api.run at {f} x critical: {row['outcome']}, warning on stderr: {row['warning_on_stderr']}, "
            f"result file complete = {row.get('file_summary_complete')}")
    hdr = ["packing", "law", "dt / critical", "outcome", "E_max/E0", "error"]
    table("1. time step sweep (frictional periodic 3D packing, mu 0.3, no damping)", hdr,
          [[r["packing"], r["model"], r["factor"], r["outcome"],
            f"{r['e_max_over_e0']:.4f}" if "e_max_over_e0" in r else "—",
            f"{r['quantity']} at step {r['error_step']}" if "quantity" in r else ""] for r in rows])
    return {"rows": rows, "api_runs": api_rows}


# ----------------------------------------------------------------------------- 2. impacts

RADIUS = 0.01


def pair_config(overlap, speed):
    d = 2.0 * RADIUS - overlap
    return validate_config({
        "dim": 3, "precision": "float64", "materials": {"glass": dict(GLASS)},
        "particles": {"material": "glass", "radius": [RADIUS, RADIUS], "position": [[0, 0, 0], [d, 0, 0]],
                      "velocity": [[speed / 2, 0, 0], [-speed / 2, 0, 0]]},
        "run": {"steps": 400, "record_every": 1, "progress": False}})


def wall_config(speed):
    return validate_config({
        "dim": 3, "precision": "float64", "materials": {"glass": dict(GLASS)},
        "particles": {"material": "glass", "radius": [RADIUS], "position": [[0.0, 0.0, RADIUS + 1e-4]],
                      "velocity": [[0.0, 0.0, -speed]]},
        "walls": [{"point": [0.0, 0.0, 0.0], "normal": [0.0, 0.0, 1.0]}],
        "run": {"steps": 400, "record_every": 1, "progress": False}})


def with_particles(base, cfg):
    """The base scene with the positions and velocities of ``cfg`` (same spheres, same walls).

    The pair/sphere–wall is in the base scene's neighbor list (0.1 mm apart), so every case
    reuses one compiled chunk instead of building (and compiling) a scene each."""
    p = cfg["particles"]
    x, v = jnp.asarray(p["position"], base.dtype), jnp.asarray(p["velocity"], base.dtype)
    return replace(base, state=base.state.set(position=x, velocity=v, reference_position=x))


def part_impact(quick: bool) -> dict:
    rows = []
    jax.clear_caches()
    base = build_scene(pair_config(-1e-4, 1.0))
    steps = 400
    cases = [("speed", -1e-4, v) for v in (1.0, 10.0, 100.0, 1000.0, 3000.0, 1.0e4)]
    cases += [("overlap", f * 2 * RADIUS, 0.0) for f in (0.01, 0.1, 0.3, 0.5, 0.9, 0.99, 1.0)]
    for kind, ov, v in cases:
        cfg = pair_config(ov, v)
        sc = with_particles(base, cfg)
        budget = energy_budget(cfg, sc, steps)
        e_in = budget["initial_kinetic"] + budget["initial_elastic"]
        row = {"kind": kind, "relative_speed_m_s": v, "initial_overlap_d": ov / (2 * RADIUS), "dt_s": float(sc.params.dt),
               "e_in_j": e_in}
        try:
            out = run(sc, steps, 1, progress=False, trajectory_every=1, ke_limit=KE_LIMIT_FACTOR * budget["total"])
            x, vel = out.trajectory["position"], out.trajectory["velocity"]
            sep = x[:, 1, 0] - x[:, 0, 0]
            dist = np.linalg.norm(x[:, 1] - x[:, 0], axis=-1)
            v_rel = float(vel[-1, 1, 0] - vel[-1, 0, 0])
            ke_end = float(out.history["kinetic_energy"][-1])
            crossed = bool(np.any(sep < 0))
            row.update(finite=bool(np.all(np.isfinite(x))), min_distance_d=float(dist.min() / (2 * RADIUS)),
                       max_overlap_ratio=float(out.history["max_overlap_ratio"].max()),
                       ke_end_over_e_in=ke_end / e_in if e_in > 0 else float("nan"), v_rel_end_m_s=v_rel,
                       centres_crossed=crossed, final_gap_d=float((dist[-1] - 2 * RADIUS) / (2 * RADIUS)))
            if crossed:
                row["outcome"] = "SILENT: passed through each other"
            elif dist[-1] <= 2 * RADIUS:
                row["outcome"] = "SILENT: still overlapping at the end, no error"
            elif abs(row["ke_end_over_e_in"] - 1) > 0.1:
                row["outcome"] = "bounced, energy error > 10 %"
            else:
                row["outcome"] = "bounced"
        except SimulationError as err:
            row.update(outcome="SimulationError", quantity=err.quantity, error_step=err.step, message=str(err))
        rows.append(row)
    wall_rows = []
    jax.clear_caches()
    wbase = build_scene(wall_config(1.0))
    for v in (1.0, 100.0, 1000.0, 1.0e4):
        cfg = wall_config(v)
        sc = with_particles(wbase, cfg)
        budget = energy_budget(cfg, sc, steps)
        row = {"relative_speed_m_s": v}
        try:
            out = run(sc, steps, 1, progress=False, ke_limit=KE_LIMIT_FACTOR * budget["total"])
            vz = float(out.scene.state.velocity[0, 2])
            row.update(outcome="bounced" if vz > 0 else "SILENT: did not bounce",
                       v_out_over_v_in=vz / v, ke_end_over_e_in=float(out.history["kinetic_energy"][-1])
                       / (budget["initial_kinetic"] + budget["initial_elastic"]))
        except SimulationError as err:
            row.update(outcome="SimulationError", quantity=err.quantity, error_step=err.step, message=str(err))
        wall_rows.append(row)
    table("2a. two glass spheres (R = 1 cm, Hertz, e = 1, dt = 0.2 Rayleigh)",
          ["case", "outcome", "KE_end/E_in", "min distance/d", "max overlap/d", "v_rel end (m/s)"],
          [[f"v = {r['relative_speed_m_s']:g} m/s" if r["kind"] == "speed" else f"overlap {r['initial_overlap_d']:.0%} d",
            r["outcome"], f"{r.get('ke_end_over_e_in', float('nan')):.4f}", f"{r.get('min_distance_d', float('nan')):.3f}",
            f"{r.get('max_overlap_ratio', float('nan')):.3f}", f"{r.get('v_rel_end_m_s', float('nan')):.4g}"]
           for r in rows])
    table("2b. sphere on a rigid wall", ["speed (m/s)", "outcome", "detail"],
          [[r["relative_speed_m_s"], r["outcome"],
            r.get("message", f"v_out/v_in = {r.get('v_out_over_v_in', float('nan')):.4f}")[:110]] for r in wall_rows])
    return {"pair_rows": rows, "wall_rows": wall_rows}


# ----------------------------------------------------------------------------- 3. compaction


def part_compaction(quick: bool) -> dict:
    cases = [(2, 400, 0.40, 0.85, 3000), (3, 300, 0.25, 0.62, 3000)]
    if quick:
        cases = [(2, 100, 0.40, 0.85, 2000)]
    rows = []
    original = R._reallocate
    for dim, n, phi0, phi1, steps in cases:
        jax.clear_caches()
        rows_b, x, r = relaxed_packing(n, dim, phi0, seed=11, iters=100)
        sc = make_scene(dim=dim, position=x, radius=r, species=[0] * n, materials=glass(0.3, 0.5, young_modulus=1.0e8),
                        species_names=["glass"], box_rows=rows_b, damping=50.0, dt_factor=0.4,
                        capacity_multiplier=1.0, deforming=True)
        rate = np.log((phi0 / phi1) ** (1 / dim)) / (steps * float(sc.params.dt))
        sc = replace(sc, params=sc.params.set(control=strain_rate_control(dim, rate, sc.dtype)))
        calls = []

        def counting(scene, state, code, calls=calls):
            calls.append({"step": int(state.step), "code": int(code), "capacity_before": int(state.neighbors.idx.shape[1])})
            return original(scene, state, code)

        R._reallocate = counting
        every = 50
        t = time.perf_counter()
        try:
            out = run(sc, steps, every, progress=False, trajectory_every=every)
        finally:
            R._reallocate = original
        wall = time.perf_counter() - t
        h, tr = out.history, out.trajectory
        brute = []
        for k in range(len(h["step"])):
            box = np.asarray(h["box"][k]).T
            brute.append(len(brute_force_contacts(np.linalg.solve(box, tr["position"][k].T).T, box, r)))
        brute = np.array(brute)
        recorded = np.asarray(h["contacts"])
        rows.append({"dim": dim, "n": n, "phi0": phi0, "phi1": phi1, "steps": steps, "records": int(len(brute)),
                     "reallocations": calls, "n_reallocations": len(calls), "rebuilds": int(h["neighbor_rebuilds"][-1]),
                     "contacts_first_last": [int(brute[0]), int(brute[-1])],
                     "records_with_lost_contacts": int(np.sum(recorded < brute)),
                     "records_with_extra_contacts": int(np.sum(recorded > brute)),
                     "equal_at_every_record": bool(np.array_equal(recorded, brute)),
                     "final_capacity": int(out.scene.state.neighbors.idx.shape[1]),
                     "cells_sized_for_box_diag": np.diag(np.asarray(out.scene.info.get("neighbor_alloc", {}).get(
                         "box", out.scene.info["cell_box"]))).tolist(), "wall_s": wall,
                     "compile_s": out.compile_time_s})
    table("3. rapid compaction, capacity multiplier 1 (reallocations forced)",
          ["dim", "N", "phi0 -> phi1", "steps", "reallocations (step:code)", "contacts", "lost records", "equal"],
          [[r["dim"], r["n"], f"{r['phi0']} -> {r['phi1']}", r["steps"],
            " ".join(f"{c['step']}:{c['code']}" for c in r["reallocations"]),
            f"{r['contacts_first_last'][0]} -> {r['contacts_first_last'][1]}", r["records_with_lost_contacts"],
            r["equal_at_every_record"]] for r in rows])
    return {"rows": rows, "xla_dot_reduce_canary_ok": xla_dot_reduce_is_correct(),
            "codes": "1/2: jax-md neighbor/cell-list capacity overflow, 4: cells too small for the compressed box, 16: pair-list capacity overflow"}


# ----------------------------------------------------------------------------- 4./5. drift, precision


def leapfrog_energy_series(cfg, scene, steps, every):
    """Run ``scene`` for ``steps`` in segments (1, every − 1, 1, every − 1, ...) through the
    runner, and return the sample steps t = 0, every, 2 every, ..., the total energy at
    each (kinetic ½ m v(t−½)·v(t+½), the leapfrog estimate, plus the elastic energy at
    x(t)), and x(t)."""
    limit = KE_LIMIT_FACTOR * energy_budget(cfg, scene, steps)["total"]
    m = np.asarray(scene.params.mass, float)
    box = np.asarray(scene.state.box, float)
    ts, es, xs = [], [], []
    rebuilds = 0
    t = 0
    while True:
        before = scene.state
        scene = run(scene, 1, 1, progress=False, ke_limit=limit).scene
        v0, v1 = np.asarray(before.velocity, float), np.asarray(scene.state.velocity, float)
        frac = np.asarray(before.position, float)
        ke = 0.5 * float(np.sum(m[:, None] * v0 * v1))
        ts.append(t)
        es.append(ke + elastic_energy(scene, frac, box, "hertz_mindlin"))
        xs.append(frac @ box.T)
        t += 1
        if t + every - 1 > steps:
            break
        scene = run(scene, every - 1, every - 1, progress=False, ke_limit=limit).scene
        t += every - 1
    rebuilds = int(scene.state.rebuilds)
    return np.array(ts, float), np.array(es), np.array(xs), rebuilds


def part_drift(quick: bool, precisions=("float64", "float32")) -> dict:
    n, steps, every = (32, 10000, 250) if quick else (128, 50000, 500)
    runs = {}
    for dt_factor in (0.2, 0.05):
        for prec in precisions:
            jax.clear_caches()
            cfg = packing_config(n, 3, 0.66, seed=5, friction=0.0, precision=prec, speed=0.05, dt_factor=dt_factor)
            scene = build_scene(cfg)
            stats = overlap_stats(scene)
            t = time.perf_counter()
            n_steps = steps
            ts, e, x, rebuilds = leapfrog_energy_series(cfg, scene, n_steps, every)
            wall = time.perf_counter() - t
            rel = e / e[0] - 1
            q = max(1, len(rel) // 4)
            runs[(dt_factor, prec)] = {
                "dt_factor": dt_factor, "precision": prec, "n": scene.n, "steps": n_steps,
                "dt_s": float(scene.params.dt), "e0_j": float(e[0]), **stats,
                "max_abs_rel_energy_error": float(np.max(np.abs(rel))), "final_rel_energy_error": float(rel[-1]),
                "trend_per_1e4_steps": float(np.polyfit(ts, rel, 1)[0] * 1e4) if len(rel) > 2 else float("nan"),
                "first_to_last_quarter": float(rel[-q:].mean() - rel[:q].mean()), "rebuilds": rebuilds,
                "wall_s": wall, "_e": e, "_x": x, "_ts": ts, "_r": np.asarray(scene.params.radius, float),
                "_box": np.asarray(scene.state.box, float)}
            log(f"  drift dt_factor {dt_factor} {prec}: max |E/E0-1| {runs[(dt_factor, prec)]['max_abs_rel_energy_error']:.2e}"
                f", trend {runs[(dt_factor, prec)]['trend_per_1e4_steps']:+.2e} per 1e4 steps ({wall:.0f} s)")
    out = {"energy": "kinetic 1/2 m v(t-1/2).v(t+1/2) + Hertz elastic energy at x(t), sampled every "
                     f"{every} steps",
           "drift": [{k: v for k, v in r.items() if not k.startswith("_")} for r in runs.values()],
           "precision": []}
    for dt_factor in (0.2, 0.05):
        a, b = runs.get((dt_factor, "float64")), runs.get((dt_factor, "float32"))
        if a is None or b is None:
            continue
        box = a["_box"]
        d = minimum_image(np.einsum("ij,tnj->tni", np.linalg.inv(box), b["_x"] - a["_x"]))
        d = np.einsum("ij,tnj->tni", box, d)
        rms = np.sqrt(np.mean(np.sum(d**2, axis=-1), axis=-1)) / (2 * a["_r"].mean())
        rel = np.abs(b["_e"] / a["_e"] - 1)
        k1 = int(np.argmax(rms > 0.01)) if np.any(rms > 0.01) else None
        out["precision"].append({
            "dt_factor": dt_factor, "max_rel_energy_difference": float(rel.max()),
            "final_rel_energy_difference": float(rel[-1]),
            "rms_position_difference_d": {int(t): float(v) for t, v in zip(a["_ts"][:: max(1, len(rms) // 10)],
                                                                           rms[:: max(1, len(rms) // 10)])},
            "final_rms_position_difference_d": float(rms[-1]),
            "first_step_rms_above_1pct_d": None if k1 is None else int(a["_ts"][k1])})
    table("4. energy drift, frictionless elastic periodic 3D packing, no damping",
          ["dt / Rayleigh", "precision", "N", "steps", "max |E/E0-1|", "final E/E0-1", "trend per 1e4 steps",
           "rebuilds"],
          [[v["dt_factor"], v["precision"], v["n"], v["steps"], f"{v['max_abs_rel_energy_error']:.2e}",
            f"{v['final_rel_energy_error']:+.2e}", f"{v['trend_per_1e4_steps']:+.2e}", v["rebuilds"]]
           for v in out["drift"]])
    table("5. float32 against float64 (same run)",
          ["dt / Rayleigh", "max |E32/E64-1|", "final RMS |x32-x64| / d", "first step with RMS > 1 % d"],
          [[p["dt_factor"], f"{p['max_rel_energy_difference']:.2e}", f"{p['final_rms_position_difference_d']:.2e}",
            p["first_step_rms_above_1pct_d"]] for p in out["precision"]])
    return out


# ----------------------------------------------------------------------------- 6. two runs, one process


def part_reuse(quick: bool) -> dict:
    """Two jaxdem.api.run calls of the same config (a sweep would change only dt). Failed with
    "exception raised while checking equality of metadata fields of pytree" until jax-md's
    cell size was stored as a value-comparable array (commit 2e155db)."""
    from jaxdem import api
    cfg = packing_config(100, 3, 0.6, seed=2, friction=0.3, steps=100)
    jax.clear_caches()
    res = {"scene": "3D periodic packing, 100 spheres (cell list on), the same config run twice by jaxdem.api.run"}
    for k in range(2):
        try:
            s = api.run(cfg)
            res[f"run_{k + 1}"] = f"ok, complete = {s['complete']}"
        except Exception as err:  # noqa: BLE001 - recording exactly what a user sees
            res[f"run_{k + 1}"] = f"{type(err).__name__}: {str(err).splitlines()[0]}"
            res[f"run_{k + 1}_where"] = traceback.format_exc().strip().splitlines()[-8:]
    jax.clear_caches()
    try:
        api.run(cfg)
        res["run_3_after_jax_clear_caches"] = "ok"
    except Exception as err:  # noqa: BLE001
        res["run_3_after_jax_clear_caches"] = f"{type(err).__name__}: {err}"
    table("6. two runs in one process", ["run", "result"], [[k, v] for k, v in res.items() if k.startswith("run_")
                                                           and not k.endswith("where")])
    return res


PARTS = {"dt": part_dt, "impact": part_impact, "compaction": part_compaction, "drift": part_drift,
         "reuse": part_reuse}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", nargs="+", choices=list(PARTS), default=list(PARTS))
    ap.add_argument("--quick", action="store_true", help="smaller scenes and shorter runs")
    ap.add_argument("--out", default=str(HERE / "results" / "stability.json"))
    a = ap.parse_args()
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    results = {}
    from jaxdem.app.run import source_revision
    rev = source_revision()
    commit, dirty = rev["commit"], rev["dirty"]
    for name in a.only:
        t = time.perf_counter()
        load = os.getloadavg()
        results[name] = PARTS[name](a.quick)
        results[name]["run"] = {"date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
                                "git_commit": commit, "git_dirty": dirty, "quick": a.quick,
                                "load_average_start": list(load), "load_average_end": list(os.getloadavg()),
                                "wall_time_s": time.perf_counter() - t}
    meta = {"date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
            "machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(), "versions": versions(),
            "git": {"commit": commit, "dirty": dirty}, "quick": a.quick,
            "load_average_start": list(load0), "load_average_end": list(os.getloadavg()),
            "wall_time_s": time.perf_counter() - t0}
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    previous = json.loads(out.read_text()) if out.exists() and set(a.only) != set(PARTS) else {}
    merged = {**previous.get("results", {}), **results}
    runs = {**previous.get("meta", {}).get("runs", {}), **{k: results[k]["run"] for k in results}}
    meta["runs"] = runs  # each part's own date, commit and load (a partial rerun keeps the others)
    out.write_text(json.dumps({"meta": meta, "results": merged}, indent=1, default=float))
    log(f"\nload average {load0[0]:.2f} (start) / {meta['load_average_end'][0]:.2f} (end), "
        f"{meta['wall_time_s']:.0f} s; wrote {out}")


if __name__ == "__main__":
    main()
