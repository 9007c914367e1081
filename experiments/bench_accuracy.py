"""Error against cost: time-step factor, precision and loading rate (benchmark issue, item 1).

Part A, impacts with analytic answers (3D, glass spheres R = 1 cm, Hertz-Mindlin):

* normal impact of a sphere pair and of a sphere on a rigid wall at 1 and 10 m/s:
  contact time, peak overlap and peak force against Hertz theory (Johnson 1985 §11.1,
  the formulas of ``tests/test_physics_common.hertz_impact``), elastic (e = 1);
  restitution against the requested e = 0.5 and e = 1;
* an oblique frictional impact on the wall (v_t / v_n = 6, μ = 0.3: gross sliding
  throughout): Δv_t and Δω against rigid-body impulse theory,
  Δv_t = −μ (1 + e) v_n, Δω = 5/2 μ (1 + e) v_n / R (as in ``tests/test_physics_friction.py``),
  e = 1 and 0.5 (with e = 0.5 a short initial stick lowers the impulse by ~0.5 % at any Δt).

Every case is measured from the raw positions and velocities of every step, for each
``dt_factor`` (fraction of the Rayleigh time step, the scene's critical step) and
precision. Cost: steps per contact (of the shortest contact in the set) and wall time
per contact = (measured wall time per step of the 3-sphere scene) × steps per contact.
For such tiny scenes the wall time per step is launch overhead, so steps per contact is
the number that carries over to large scenes.

Part B, periodic triaxial test (a small ``configs/triaxial_3d_dense.toml``): ONE sample
is prepared (the stages up to 'equilibrate', float64, the config's dt_factor) and kept;
only the shear stage is then run from that same state for every variant
dt_factor × strain rate × precision (the float arrays of the prepared scene are cast
for float32), to 6 % axial strain (the smoothed peak of a 300-sphere sample is at 2-3 %).
The reference is the default dt_factor / 4 at half the default rate, float64. Reported
against it: the peak friction angle (the summary's definition, the largest recorded
value), the peak of the curve smoothed over 0.5 % strain, the mean angle before 1 % strain,
and the wall time of each variant's shear (measured, and steps x the median ms/step of its
precision, which is less sensitive to the load of shared cores). Two float64 replicas of
the default, nudged by 1e-9 of the cell, measure how far a single sample's peak moves for
reasons other than Δt, rate or precision (chaotic divergence of the grain trajectories).

Each precision runs in its own process: float64 turns jax_enable_x64 on process-wide,
and float32 in such a process is neither what users get nor as fast.

    .venv/bin/python experiments/bench_accuracy.py              # full run (~15 min on 2 idle cores)
    .venv/bin/python experiments/bench_accuracy.py --quick      # smoke run (~3 min on 2 idle cores)
    .venv/bin/python experiments/bench_accuracy.py --part A     # impacts only (~2 min)
    .venv/bin/python experiments/bench_accuracy.py --from-json experiments/results/accuracy.json  # redraw

Writes experiments/results/accuracy.json, accuracy.png and accuracy.md (--quick: to
out/bench_accuracy/ unless --out is given), prints the tables and a recommendation
computed from the data. The prepared triaxial sample is cached under out/bench_accuracy/
(keyed by the config and the jaxdem sources; --fresh prepares it again).
"""
from __future__ import annotations

import argparse
import copy
import hashlib
import json
import math
import os
import platform
import re
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))

import jaxdem  # noqa: E402  (sets XLA_FLAGS before jax starts its backend)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax import lax  # noqa: E402

# Every precision runs in its own process (like experiments/bench_throughput.py): a float64 scene
# turns jax_enable_x64 on for the whole process, and a float32 scene stepped in such a process is
# not the float32 a user gets (weakly typed constants and indices become 64-bit; measured ~2x
# slower per step on the 100-sphere lab scene). Workers print progress on stderr, JSON on stdout.

PRECISIONS = ("float64", "float32")
IMPACT_THRESHOLD = 0.01     # relative error for the impact recommendation
ANGLE_THRESHOLD = 0.5       # degrees, for the triaxial recommendation
LIBRARY_DEFAULT_DT_FACTOR = 0.2   # run.dt_factor when a config gives none (jaxdem/io/config.py)
LAB_DT_FACTOR = 0.8               # what the shipped lab configs use


def _json_safe(x):
    """NaN/inf as None, numpy scalars as Python numbers (strict JSON)."""
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def load_average() -> list[float]:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:  # pragma: no cover
        return []


# ============================================================================ Part A: impacts

R = 0.01  # m
GLASS = dict(young_modulus=4.8e10, poisson_ratio=0.2, density=2800.0)
MU = 0.3
OBLIQUE_RATIO = 6.0  # v_t / v_n > 7/2 μ (1 + e): gross sliding throughout
X_PAIR, Y_PAIR = 0.05, 0.05


def _glass(friction=0.0, restitution=0.5):
    from jaxdem.engine import Material
    return {"glass": Material(**GLASS, friction=friction, restitution=restitution)}


def _mass():
    return 4.0 / 3.0 * np.pi * R**3 * GLASS["density"]


def _e_star_pair():
    return GLASS["young_modulus"] / (2.0 * (1.0 - GLASS["poisson_ratio"] ** 2))


def _e_star_wall():
    return GLASS["young_modulus"] / (1.0 - GLASS["poisson_ratio"] ** 2)


def hertz_impact(m_star, r_star, e_star, v):
    """Analytic Hertz impact (Johnson 1985 §11.1): contact time, peak overlap, peak force."""
    t_c = 2.868 * (m_star**2 / (r_star * e_star**2 * v)) ** 0.2
    d_max = (15.0 * m_star * v**2 / (16.0 * e_star * np.sqrt(r_star))) ** 0.4
    f_max = 4.0 / 3.0 * e_star * np.sqrt(r_star) * d_max**1.5
    return t_c, d_max, f_max


def _theory(target, v):
    m = _mass()
    if target == "pair":
        return hertz_impact(m / 2, R / 2, _e_star_pair(), v)
    return hertz_impact(m, R, _e_star_wall(), v)


def critical_dt() -> float:
    """The scenes' critical step: the Rayleigh step of the sphere (as make_scene computes it)."""
    from jaxdem.physics.timestep import rayleigh_time_step
    g = GLASS["young_modulus"] / (2.0 * (1.0 + GLASS["poisson_ratio"]))
    return rayleigh_time_step(R, GLASS["density"], g, GLASS["poisson_ratio"])


def _recorder(scene, n):
    step = scene.step_fn()

    def run_one(params, state):
        def body(st, _):
            st = step(params, st)
            return st, (st.position, st.velocity, st.angular_velocity)
        return lax.scan(body, state, None, length=n)[1]
    return run_one


def _batch(scene, params_list, state_list, n):
    stack = lambda *xs: jnp.stack(xs)
    params = jax.tree.map(stack, *params_list)
    state = jax.tree.map(stack, *state_list)
    x, v, w = jax.jit(jax.vmap(_recorder(scene, n)))(params, state)
    return np.asarray(x, np.float64), np.asarray(v, np.float64), np.asarray(w, np.float64)


def _wall_per_step(scene, steps=20000, repeats=5) -> float:
    """Wall time (s) per step of a scene's compiled loop (best of ``repeats``, compile excluded)."""
    step = scene.step_fn()
    fn = jax.jit(lambda p, s: lax.fori_loop(0, steps, lambda _, st: step(p, st), s))
    jax.block_until_ready(fn(scene.params, scene.state))
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(scene.params, scene.state))
        best = min(best, time.perf_counter() - t0)
    return best / steps


def _with_dt_and_beta(params, dt, beta, dtype):
    pt, wt = params.pairs, params.walls
    return params.set(dt=jnp.asarray(dt, dtype), pairs=pt.set(damping=jnp.full_like(pt.damping, beta)),
                      walls=wt.set(damping=jnp.full_like(wt.damping, beta)))


def _crossing_times(t, gap):
    """Start and end of the contact: where the sampled surface gap first turns negative and
    last turns positive again (linear interpolation; the positions move linearly within a step)."""
    idx = np.flatnonzero(gap < 0)
    if idx.size == 0:
        raise RuntimeError("no contact happened")
    a, b = idx[0], idx[-1]
    if a == 0 or b == gap.size - 1:
        raise RuntimeError("contact not fully inside the record")
    t_in = t[a - 1] + (t[a] - t[a - 1]) * gap[a - 1] / (gap[a - 1] - gap[a])
    t_out = t[b] + (t[b + 1] - t[b]) * gap[b] / (gap[b] - gap[b + 1])
    return t_in, t_out


def normal_impacts(dt_factors, precision, speeds, restitutions=(1.0, 0.5)):
    """Normal impacts (pair + wall in one scene) for every (dt_factor, e, speed) in one vmapped run."""
    from jaxdem.engine import Wall, make_scene
    from jaxdem.physics.restitution import damping_ratio_from_restitution
    t_crit = critical_dt()
    dim = 3

    def layout(v, dt, gap_steps=3.5):
        pos, vel = np.zeros((3, dim)), np.zeros((3, dim))
        gap = v * dt * gap_steps
        pos[0, :2] = [X_PAIR - R - gap / 2, Y_PAIR]
        pos[1, :2] = [X_PAIR + R + gap / 2, Y_PAIR]
        pos[2, :2] = [R + v * dt * gap_steps, -Y_PAIR]
        vel[0, 0], vel[1, 0], vel[2, 0] = v / 2, -v / 2, -v
        return pos, vel

    dt0 = dt_factors[0] * t_crit
    pos, vel = layout(speeds[0], dt0)
    base = make_scene(dim=dim, position=pos, radius=[R] * 3, species=[0] * 3, materials=_glass(),
                      species_names=["glass"], velocity=vel, dt=dt0, precision=precision,
                      walls=[Wall(point=(0.0,) * dim, normal=(1.0, 0.0, 0.0))])
    t_c_long = max(_theory(t, min(speeds))[0] for t in ("pair", "wall"))
    n = int(math.ceil(2.5 * t_c_long / (min(dt_factors) * t_crit))) + 10
    params_list, state_list, cases = [], [], []
    for f in dt_factors:
        dt = f * t_crit
        for e in restitutions:
            beta = 0.0 if e == 1.0 else float(damping_ratio_from_restitution(jnp.asarray(e, base.dtype), 1.5))
            p = _with_dt_and_beta(base.params, dt, beta, base.dtype)
            for v in speeds:
                x, u = (jnp.asarray(a, base.dtype) for a in layout(v, dt))
                params_list.append(p)
                state_list.append(base.state.set(position=x, velocity=u, reference_position=x))
                cases.append((f, e, v))
    x, u, _ = _batch(base, params_list, state_list, n)
    m = _mass()
    out = []
    for k, (f, e, v) in enumerate(cases):
        dt = f * t_crit
        t = dt * np.arange(1, n + 1)
        v_all = np.concatenate([np.asarray(state_list[k].velocity, np.float64)[None], u[k]])
        gaps = {"pair": np.linalg.norm(x[k, :, 1] - x[k, :, 0], axis=-1) - 2 * R, "wall": x[k, :, 2, 0] - R}
        after = {"pair": (u[k, -1, 1, 0] - u[k, -1, 0, 0]) / v, "wall": u[k, -1, 2, 0] / v}
        for target, sphere in (("pair", 0), ("wall", 2)):
            gap = gaps[target]
            if gap[-1] <= 0:
                raise RuntimeError(f"impact {target} f={f} e={e} v={v} not over at the end of the record")
            t_in, t_out = _crossing_times(t, gap)
            force = m * np.linalg.norm(np.diff(v_all[:, sphere], axis=0), axis=-1) / dt
            t_c, d_max, f_max = _theory(target, v)
            row = {"dt_factor": f, "precision": precision, "restitution": e, "speed": v, "target": target,
                   "steps_per_contact": t_c / dt,
                   "restitution_measured": float(after[target]),
                   "err_restitution": float(after[target] / e - 1.0)}
            if e == 1.0:  # Hertz theory is elastic
                row.update({"contact_time": t_out - t_in, "peak_overlap": float(np.max(-gap)),
                            "peak_force": float(force.max()),
                            "err_contact_time": (t_out - t_in) / t_c - 1.0,
                            "err_peak_overlap": float(np.max(-gap)) / d_max - 1.0,
                            "err_peak_force": float(force.max()) / f_max - 1.0})
            out.append(row)
    return out, base


def oblique_impacts(dt_factors, precision, restitutions=(1.0, 0.5), v_n=1.0):
    """Oblique gross-sliding impacts on the wall, every (dt_factor, e) in one vmapped run."""
    from jaxdem.engine import Wall, make_scene
    from jaxdem.physics.restitution import damping_ratio_from_restitution
    t_crit = critical_dt()
    w_hat = np.array([0.0, 0.0, 1.0])
    a = np.deg2rad(30.0)
    t_hat = np.array([np.cos(a), np.sin(a), 0.0])
    m = _mass()
    t_c = hertz_impact(m, R, _e_star_wall(), v_n)[0]
    dt0 = dt_factors[0] * t_crit
    v0 = -v_n * w_hat + OBLIQUE_RATIO * v_n * t_hat
    base = make_scene(dim=3, position=[(R + 3.5 * v_n * dt0) * w_hat], radius=[R], species=[0],
                      materials=_glass(friction=MU), species_names=["glass"], velocity=[v0], dt=dt0,
                      precision=precision, walls=[Wall(point=(0.0, 0.0, 0.0), normal=tuple(w_hat))])
    assert base.features.rotation and base.features.tangential
    n = int(math.ceil(2.0 * t_c / (min(dt_factors) * t_crit))) + 10
    params_list, state_list, cases = [], [], []
    for f in dt_factors:
        dt = f * t_crit
        for e in restitutions:
            beta = 0.0 if e == 1.0 else float(damping_ratio_from_restitution(jnp.asarray(e, base.dtype), 1.5))
            params_list.append(_with_dt_and_beta(base.params, dt, beta, base.dtype))
            x = jnp.asarray([(R + 3.5 * v_n * dt) * w_hat], base.dtype)
            state_list.append(base.state.set(position=x, reference_position=x))
            cases.append((f, e))
    x, u, w = _batch(base, params_list, state_list, n)
    axis = np.cross(w_hat, t_hat)
    out = []
    for k, (f, e) in enumerate(cases):
        gap = x[k, :, 0] @ w_hat - R
        if not ((gap < 0).any() and gap[-1] > 0):
            raise RuntimeError(f"oblique impact f={f} e={e} not complete in the record")
        dv = u[k, -1, 0] - v0
        dv_t, dv_n = dv @ t_hat, dv @ w_hat
        dw = w[k, -1, 0] @ axis
        exp_dv_t = -MU * (1 + e) * v_n
        exp_dw = 2.5 * MU * (1 + e) * v_n / R
        out.append({"dt_factor": f, "precision": precision, "restitution": e, "speed": v_n,
                    "target": "oblique_wall", "steps_per_contact": t_c / (f * t_crit),
                    "dv_t": float(dv_t), "dw": float(dw), "dv_n": float(dv_n),
                    "err_dv_t": float(dv_t / exp_dv_t - 1.0), "err_dw": float(dw / exp_dw - 1.0),
                    "err_dv_t_vs_mu_dv_n": float(-dv_t / (MU * dv_n) - 1.0)})
    return out, base


#: Part A quantities: (key in the rows, label)
A_QUANTITIES = (("err_contact_time", "Hertz contact time"), ("err_peak_overlap", "Hertz peak overlap"),
                ("err_peak_force", "Hertz peak force"), ("err_restitution", "restitution (e = 0.5, 1)"),
                ("err_dv_t", "oblique impact Δv_t, Δω"))


def _worst(rows, key):
    vals = [r[key] for r in rows if key in r]
    if key == "err_dv_t":
        vals += [r["err_dw"] for r in rows if "err_dw" in r]
    return max(vals, key=abs) if vals else float("nan")


def log(*args):
    print(*args, file=sys.stderr, flush=True)


def _worker(kind: str, job: dict):
    """Run ``--worker kind`` in a fresh process; returns its JSON (last stdout line)."""
    import subprocess
    p = subprocess.run([sys.executable, __file__, "--worker", kind, "--job", json.dumps(job)],
                       stdout=subprocess.PIPE, text=True)
    if p.returncode != 0:
        raise RuntimeError(f"worker {kind} {job.get('precision', '')} failed (exit {p.returncode})")
    return json.loads(p.stdout.strip().splitlines()[-1])


def part_a(dt_factors, speeds) -> dict:
    log(f"\n== Part A: impacts (dt_factor {list(dt_factors)}, speeds {list(speeds)} m/s) ==")
    t0 = time.perf_counter()
    rows, points = [], []
    for prec in PRECISIONS:
        r = _worker("A", {"dt_factors": list(dt_factors), "speeds": list(speeds), "precision": prec})
        rows += r["rows"]
        points += r["points"]
    log(f"Part A took {time.perf_counter() - t0:.1f} s")
    return {"critical_dt_s": critical_dt(), "speeds_m_s": list(speeds), "oblique": {"v_n": 1.0, "v_t_over_v_n":
            OBLIQUE_RATIO, "friction": MU}, "rows": rows, "points": points}


def impacts_worker(dt_factors, speeds, precision) -> dict:
    """Part A for one precision (in its own process)."""
    t_crit = critical_dt()
    rows, points = [], []
    for prec in (precision,):
        normal, scene_n = normal_impacts(dt_factors, prec, speeds)
        oblique, scene_o = oblique_impacts(dt_factors, prec)
        rows += normal + oblique
        s_normal = _wall_per_step(scene_n)
        s_oblique = _wall_per_step(scene_o)
        for f in dt_factors:
            sel_n = [r for r in normal if r["dt_factor"] == f]
            sel_o = [r for r in oblique if r["dt_factor"] == f]
            steps_min = min(r["steps_per_contact"] for r in sel_n)  # the shortest contact: wall at the top speed
            steps_max = max(r["steps_per_contact"] for r in sel_n)
            steps_obl = sel_o[0]["steps_per_contact"]
            p = {"dt_factor": f, "precision": prec, "dt_s": f * t_crit,
                 "steps_per_contact_min": steps_min, "steps_per_contact_max": steps_max,
                 "steps_per_contact_oblique": steps_obl,
                 "wall_s_per_step_normal": s_normal, "wall_s_per_step_oblique": s_oblique,
                 "wall_s_per_contact": s_normal * steps_min,
                 "wall_s_per_contact_oblique": s_oblique * steps_obl}
            for key, _ in A_QUANTITIES:
                p[key] = _worst(sel_n + sel_o, key)
            p["err_restitution_e1"] = _worst([r for r in sel_n if r["restitution"] == 1.0], "err_restitution")
            p["err_restitution_e05"] = _worst([r for r in sel_n if r["restitution"] == 0.5], "err_restitution")
            p["err_dv_t_only"] = max((r["err_dv_t"] for r in sel_o), key=abs)
            p["err_dw_only"] = max((r["err_dw"] for r in sel_o), key=abs)
            p["worst"] = max((p[k] for k, _ in A_QUANTITIES), key=abs)
            points.append(p)
    log(f"  {precision}: {1e6 * s_normal:.1f} µs/step (normal scene), {1e6 * s_oblique:.1f} µs/step (oblique)")
    return {"rows": rows, "points": points}


# ============================================================================ Part B: triaxial shear

def _sources_hash() -> str:
    h = hashlib.sha256()
    for p in sorted((ROOT / "jaxdem").rglob("*.py")):
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


def _lab_cfg(config, n_particles, precision="float64"):
    cfg = jaxdem.load_config(config, [f"sample.n_particles={n_particles}", "run.progress=false"])
    cfg["precision"] = precision
    return cfg


def _split_stages(cfg):
    """(index of the last preparation stage ('equilibrate'), index of the shear stage)."""
    kinds = [s["kind"] for s in cfg["stages"]]
    shear = kinds.index("shear")
    prep = [k for k in range(shear) if kinds[k] == "equilibrate"]
    return (prep[-1] if prep else shear - 1), shear


def _state_arrays(scene) -> dict:
    st = scene.state
    out = {name: np.asarray(getattr(st, name)) for name in
           ("position", "velocity", "angular_velocity", "box", "strain_rate", "pair_history", "wall_history",
            "step", "time")}
    out["idx"] = np.asarray(st.neighbors.idx)
    for k, leaf in enumerate(jax.tree_util.tree_leaves(scene.params)):
        out[f"param_{k:03d}"] = np.asarray(leaf)
    return out


def prepare_sample(cfg, cache_dir: Path, fresh: bool):
    """Run the preparation stages once (float64, the config's dt_factor) and return the
    prepared state as numpy arrays, plus a summary; cached in ``cache_dir``."""
    from jaxdem.app.budget import check_time_step, default_ke_limit, energy_budget
    from jaxdem.io.config import dump_toml
    from jaxdem.app.scenes import build_lab_scene
    from jaxdem.lab.protocol import Protocol
    prep_end, _ = _split_stages(cfg)
    key = hashlib.sha256((dump_toml({k: v for k, v in cfg.items() if k != "stages"})
                          + json.dumps(cfg["stages"][:prep_end + 1], sort_keys=True)
                          + _sources_hash()).encode()).hexdigest()[:16]
    path = cache_dir / f"prepared_{cfg['sample']['n_particles']}_{key}.npz"
    if path.exists() and not fresh:
        data = dict(np.load(path, allow_pickle=False))
        info = json.loads(str(data.pop("info_json")))
        log(f"prepared sample: cached {path} (preparation took {info['wall_time_s']:.0f} s)")
        info["cached"] = str(path)
        return data, info
    t0 = time.perf_counter()
    scene, crit, _ = check_time_step(cfg, build_lab_scene(cfg))
    ke_limit = default_ke_limit(cfg, energy_budget(cfg, scene, 0))
    proto = Protocol(cfg, scene, progress=False, ke_limit=ke_limit)
    for k in range(prep_end + 1):
        t1 = time.perf_counter()
        proto.run_stage(k, cfg["stages"][k])
        log(f"  preparation stage {k} {cfg['stages'][k]['kind']}: {proto.stage_info[-1].get('steps', 0)} steps, "
            f"{time.perf_counter() - t1:.0f} s")
    h = proto.history()
    stress = np.diagonal(h["stress"][-1])
    info = {"n_particles": proto.scene.n, "steps": proto.steps, "wall_time_s": time.perf_counter() - t0,
            "iso_stress_pa": proto.iso_stress, "stress_pa": stress.tolist(), "void_ratio": float(h["void_ratio"][-1]),
            "coordination_number": float(h["coordination_number"][-1]),
            "unbalanced_force_index": float(h["unbalanced_force_index"][-1]), "critical_dt_s": crit,
            "dt_factor": cfg["run"]["dt_factor"], "ke_limit_j": ke_limit, "stages": proto.stage_info,
            "load_average": load_average()}
    data = _state_arrays(proto.scene)
    cache_dir.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, info_json=np.asarray(json.dumps(info)), **data)
    os.replace(tmp, path)
    log(f"prepared sample: {info['n_particles']} spheres, e = {info['void_ratio']:.3f}, "
        f"Z = {info['coordination_number']:.2f}, stress {np.mean(stress) / 1e3:.1f} kPa, "
        f"{info['steps']} steps, {info['wall_time_s']:.0f} s")
    info["cached"] = str(path)
    return data, info


class ShearTemplate:
    """A lab scene of one precision whose space and neighbor functions every variant of that
    precision reuses (so the runner's compiled chunk is reused too)."""

    ALLOC_BOX_FACTOR = 0.9  # cells sized for a box 10 % more compressed than the prepared one

    def __init__(self, cfg, data):
        from jaxdem.app.budget import critical_time_step_of
        from jaxdem.app.scenes import build_lab_scene
        from jaxdem.space.neighbors import allocate, remap_pair_history
        self.scene = build_lab_scene(cfg)
        self.crit = critical_time_step_of(cfg, self.scene)
        sc = self.scene
        dtype = sc.dtype
        f = lambda a: jnp.asarray(a, dtype)
        n = sc.n
        if data["position"].shape[0] != n:
            raise RuntimeError("the prepared sample does not match the config")
        pos, box = f(data["position"]), f(data["box"])
        nbrs = allocate(sc.neighbor_fns, pos, box * self.ALLOC_BOX_FACTOR, True)
        history = remap_pair_history(jnp.asarray(data["idx"]), f(data["pair_history"]), nbrs.idx, n)
        self.state = sc.state.set(
            position=pos, velocity=f(data["velocity"]), angular_velocity=f(data["angular_velocity"]), box=box,
            strain_rate=f(data["strain_rate"]), neighbors=nbrs, pair_history=history,
            wall_history=f(data["wall_history"]), reference_position=pos, reference_box=box,
            step=jnp.asarray(data["step"], jnp.int32), time=f(data["time"]))
        leaves, tree = jax.tree_util.tree_flatten(sc.params)
        stored = [data[f"param_{k:03d}"] for k in range(len(leaves))]
        if any(a.shape != np.shape(b) for a, b in zip(stored, leaves)):
            raise RuntimeError("the prepared parameters do not match the scene's")
        self.params = jax.tree_util.tree_unflatten(
            tree, [jnp.asarray(a, b.dtype) for a, b in zip(stored, leaves)])

    def scene_with_dt(self, dt_factor, perturb_seed=None):
        """The prepared scene at ``dt_factor``; with ``perturb_seed`` every fractional coordinate
        moved by a random ±PERTURBATION (a replica that differs only by a round-off-sized nudge)."""
        from dataclasses import replace
        dt = dt_factor * self.crit
        params = self.params.set(dt=jnp.asarray(dt, self.scene.dtype))
        state = self.state
        if perturb_seed is not None:
            rng = np.random.default_rng(perturb_seed)
            s = np.asarray(state.position, np.float64)
            s = s + PERTURBATION * rng.uniform(-1.0, 1.0, s.shape)
            s = jnp.asarray(s - np.floor(s), self.scene.dtype)
            state = state.set(position=s, reference_position=s)
        return replace(self.scene, params=params, state=state, alloc_box_factor=self.ALLOC_BOX_FACTOR,
                       info={**self.scene.info, "dt": dt, "critical_dt": self.crit,
                             "critical_dt_factor": dt_factor})


#: Fractional-coordinate nudge of the replicas (1e-9 of the cell: ~5e-12 m, 1e-4 of a typical overlap).
PERTURBATION = 1.0e-9
#: Strain window of the smoothed friction-angle curve (moving average) and its grid.
SMOOTH_WINDOW = 0.005
SMOOTH_GRID = 1.0e-4
#: The pre-peak part of the curve: mean friction angle over 0 < ε1 <= EARLY_STRAIN.
EARLY_STRAIN = 0.01


def smoothed_curve(strain, phi, window=SMOOTH_WINDOW, grid=SMOOTH_GRID):
    """(strain grid, moving average of phi over ``window`` of axial strain), from the records."""
    g = np.arange(0.0, float(strain[-1]) + 0.5 * grid, grid)
    y = np.interp(g, strain, phi)
    w = max(1, int(round(window / grid)))
    if len(y) <= w:
        return g, y
    avg = np.convolve(y, np.ones(w) / w, mode="valid")
    return g[w // 2: w // 2 + len(avg)], avg


_LAST_RUNS: list = []


def _capture_runs():
    """Keep the RunOutput of every runner call made by Protocol.run_stage (its compile time is
    not in stage_info): wraps the name ``run`` in jaxdem.lab.protocol, in this process only."""
    import jaxdem.lab.protocol as protocols
    if getattr(protocols.run, "_bench_wrapped", False):
        return
    original = protocols.run

    def run(*args, **kwargs):
        out = original(*args, **kwargs)
        _LAST_RUNS.append(out)
        return out
    run._bench_wrapped = True
    protocols.run = run


def shear_variant(template, cfg, data, info, dt_factor, rate, axial_strain, precision, perturb_seed=None):
    from jaxdem.lab.protocol import Protocol
    _, shear = _split_stages(cfg)
    st = dict(cfg["stages"][shear])
    st.update(strain_rate=rate, axial_strain=axial_strain)
    c = copy.deepcopy(cfg)
    c["precision"] = precision
    c["run"]["dt_factor"] = dt_factor
    c["stages"][shear] = st
    scene = template.scene_with_dt(dt_factor, perturb_seed)
    proto = Protocol(c, scene, progress=False, ke_limit=info["ke_limit_j"])
    proto.iso_stress = info["iso_stress_pa"]
    _LAST_RUNS.clear()
    t0 = time.perf_counter()
    proto.run_stage(shear, st)
    wall = time.perf_counter() - t0
    compile_s = sum(o.compile_time_s for o in _LAST_RUNS)
    h = proto.history()
    s = proto.summary(h)
    axis = st.get("axis", 0)
    strain = h["strain"][:, axis, axis]
    phi = h["mobilised_friction_angle_deg"]
    steps = proto.stage_info[-1]["steps"]
    g, smooth = smoothed_curve(strain, phi)
    k = int(np.argmax(smooth))
    early = (strain > 0) & (strain <= EARLY_STRAIN)
    return {"dt_factor": dt_factor, "strain_rate": rate, "precision": precision, "replica": perturb_seed,
            "dt_s": float(scene.params.dt),
            "steps": int(steps), "records": int(len(phi)), "wall_time_s": wall, "compile_time_s": compile_s,
            "run_time_s": wall - compile_s, "ms_per_step": 1e3 * (wall - compile_s) / max(steps, 1),
            "peak_friction_angle_deg": s["peak_friction_angle_deg"], "axial_strain_at_peak": s["axial_strain_at_peak"],
            "smoothed_peak_friction_angle_deg": float(smooth[k]), "axial_strain_at_smoothed_peak": float(g[k]),
            "early_friction_angle_deg": float(np.mean(phi[early])) if early.any() else float("nan"),
            "final_friction_angle_deg": float(phi[-1]), "final_axial_strain": float(strain[-1]),
            "final_volumetric_strain": s["final_volumetric_strain"], "final_void_ratio": s["final_void_ratio"],
            "mean_unbalanced_force_index": s["mean_unbalanced_force_index"],
            "lateral_stress_mean_deviation": s["lateral_stress_mean_deviation"],
            "reached": bool(proto.stage_info[-1]["reached"]), "load_average": load_average(),
            "curve": {"axial_strain": strain[:: max(1, len(strain) // 200)].tolist(),
                      "friction_angle_deg": phi[:: max(1, len(phi) // 200)].tolist()},
            "smoothed_curve": {"axial_strain": g.tolist(), "friction_angle_deg": smooth.tolist()}}


#: Part B quantities: (key of the variant, error key, label)
B_QUANTITIES = (("peak_friction_angle_deg", "err_peak_angle_deg", "peak φ (max of the records)"),
                ("smoothed_peak_friction_angle_deg", "err_smoothed_peak_deg",
                 f"peak φ ({SMOOTH_WINDOW:.1%} strain moving average)"),
                ("early_friction_angle_deg", "err_early_deg", f"mean φ over ε1 ≤ {EARLY_STRAIN:.0%} (pre-peak)"))


def _print_variant(v):
    tag = f" replica {v['replica']}" if v["replica"] is not None else ""
    log(f"  dt_factor {v['dt_factor']:<5g} rate {v['strain_rate']:>5g}/s {v['precision']}{tag}: peak "
          f"{v['peak_friction_angle_deg']:.3f} deg at {v['axial_strain_at_peak']:.4f} (smoothed "
          f"{v['smoothed_peak_friction_angle_deg']:.3f} at {v['axial_strain_at_smoothed_peak']:.4f}), {v['steps']} steps, "
          f"{v['run_time_s']:.1f} s (+{v['compile_time_s']:.1f} s compile), {v['ms_per_step']:.3f} ms/step, load "
        f"{v['load_average'][0] if v['load_average'] else '?'}")


def _thin(curve: dict, n: int = 200) -> dict:
    """Every k-th point of a stored curve (at most ~n points)."""
    k = max(1, len(curve["axial_strain"]) // n)
    return {name: [float(f"{x:.5g}") for x in list(values)[::k]] for name, values in curve.items()}


def step_costs(variants) -> dict:
    """Each variant's ``cost_s``: its steps times the median ms/step of its precision's variants (the
    cores are shared, so a variant's own wall time carries the load of the moment; the median, not
    the least, since one variant's time can be mismeasured: a float32 run once read 0.04 ms/step
    beside 0.18–0.19 for the others). Returns that ms/step per precision."""
    import statistics
    ms = {prec: statistics.median(v["ms_per_step"] for v in variants if v["precision"] == prec)
          for prec in PRECISIONS if any(v["precision"] == prec for v in variants)}
    for v in variants:
        v["cost_s"] = v["steps"] * ms[v["precision"]] / 1e3
    return ms


def shear_worker(job: dict) -> dict:
    """Part B for one precision (in its own process): every shear variant from the prepared sample."""
    config, n, prec = Path(job["config"]), job["n_particles"], job["precision"]
    cfg = _lab_cfg(config, n)
    data = dict(np.load(job["prepared"], allow_pickle=False))
    info = json.loads(str(data.pop("info_json")))
    _capture_runs()
    template = ShearTemplate(_lab_cfg(config, n, prec), data)
    variants = []
    for f, rate, seed in job["runs"]:
        variants.append(shear_variant(template, cfg, data, info, f, rate, job["axial_strain"], prec, perturb_seed=seed))
        _print_variant(variants[-1])
    return {"variants": variants}


def part_b(config, n_particles, dt_factors, rate_factors, axial_strain, cache_dir, fresh, replicas) -> dict:
    cfg = _lab_cfg(config, n_particles)
    _, shear = _split_stages(cfg)
    default_dt = cfg["run"]["dt_factor"]
    default_rate = cfg["stages"][shear]["strain_rate"]
    log(f"\n== Part B: triaxial shear ({config.name}, {n_particles} spheres, to {axial_strain:.0%} axial strain; "
        f"dt_factor {list(dt_factors)}, rate x {list(rate_factors)} of {default_rate:g}/s, {replicas} perturbed "
        f"replicas of the default) ==")
    t0 = time.perf_counter()
    info = _worker("prep", {"config": str(config), "n_particles": n_particles, "cache_dir": str(cache_dir),
                            "fresh": fresh, "precision": "float64"})
    ref_dt, ref_rate = default_dt / 4.0, default_rate / 2.0
    combos = [(f, default_rate * r) for r in rate_factors for f in dt_factors]
    if (ref_dt, ref_rate) not in combos:
        combos.append((ref_dt, ref_rate))
    combos.sort(key=lambda c: 1.0 / (c[0] * c[1]))  # cheapest first: the first one compiles
    variants = []
    for prec in PRECISIONS:
        runs = [(f, rate, None) for f, rate in combos]
        if prec == "float64":
            runs += [(default_dt, default_rate, seed) for seed in range(1, replicas + 1)]
        variants += _worker("B", {"config": str(config), "n_particles": n_particles, "precision": prec,
                                  "prepared": info["cached"], "runs": runs, "axial_strain": axial_strain})["variants"]
    ref = next(v for v in variants if v["precision"] == "float64" and v["dt_factor"] == ref_dt
               and v["strain_rate"] == ref_rate and v["replica"] is None)
    for v in variants:
        v["reference"] = v is ref
        for key, err, _ in B_QUANTITIES:
            v[err] = v[key] - ref[key]
        v["err_final_angle_deg"] = v["final_friction_angle_deg"] - ref["final_friction_angle_deg"]
        v["err_strain_at_peak"] = v["axial_strain_at_peak"] - ref["axial_strain_at_peak"]
        g0, y0 = (np.asarray(ref["smoothed_curve"][k]) for k in ("axial_strain", "friction_angle_deg"))
        g1, y1 = (np.asarray(v["smoothed_curve"][k]) for k in ("axial_strain", "friction_angle_deg"))
        lo, hi = max(g0[0], g1[0]), min(g0[-1], g1[-1])
        grid = np.linspace(lo, hi, 200)
        v["curve_rms_deg"] = float(np.sqrt(np.mean((np.interp(grid, g1, y1) - np.interp(grid, g0, y0)) ** 2)))
    best_ms = step_costs(variants)
    # the sample's sensitivity: the default run and its replicas differ only by a 1e-9 nudge
    same = [v for v in variants if v["precision"] == "float64" and v["dt_factor"] == default_dt
            and v["strain_rate"] == default_rate]
    sensitivity = {}
    for key, _, _ in B_QUANTITIES:
        vals = np.array([v[key] for v in same])
        sensitivity[key] = {"values": vals.tolist(), "std": float(np.std(vals, ddof=1)) if len(vals) > 1 else None,
                            "range": float(np.ptp(vals)) if len(vals) > 1 else None}
    f32 = []
    for v in variants:
        if v["precision"] == "float32":
            w = next(u for u in variants if u["precision"] == "float64" and u["dt_factor"] == v["dt_factor"]
                     and u["strain_rate"] == v["strain_rate"] and u["replica"] is None)
            f32.append({"dt_factor": v["dt_factor"], "strain_rate": v["strain_rate"],
                        **{err: v[key] - w[key] for key, err, _ in B_QUANTITIES},
                        "ms_per_step_ratio_f64_over_f32": w["ms_per_step"] / v["ms_per_step"]})
    for v in variants:  # keep the stored smoothed curves short (the RMS above used them in full)
        v["smoothed_curve"], v["curve"] = _thin(v["smoothed_curve"]), _thin(v["curve"])
    log(f"Part B took {time.perf_counter() - t0:.1f} s")
    return {"config": str(config.relative_to(ROOT)) if config.is_relative_to(ROOT) else str(config),
            "n_particles": n_particles, "axial_strain": axial_strain, "default_dt_factor": default_dt,
            "default_strain_rate": default_rate, "reference": {"dt_factor": ref_dt, "strain_rate": ref_rate,
                                                               "precision": "float64"},
            "preparation": info, "alloc_box_factor": ShearTemplate.ALLOC_BOX_FACTOR,
            "replicas": {"count": replicas, "perturbation_fractional": PERTURBATION, "sensitivity": sensitivity},
            "smoothing": {"window_strain": SMOOTH_WINDOW, "grid_strain": SMOOTH_GRID}, "early_strain": EARLY_STRAIN,
            "median_ms_per_step": best_ms,
            "float32_minus_float64": f32, "variants": variants}


# ============================================================================ recommendation, outputs

def one_run_scatter(b: dict, key: str, err: str) -> dict:
    """Scatter of one run's value of ``key`` for reasons other than Δt, rate or precision: the std of the
    default and its nudged replicas, and from the float32 - float64 pairs at the same dt and rate (round-off
    is a perturbation too; a difference of two runs has twice the variance); ``std`` is the larger."""
    sens = dict(b["replicas"]["sensitivity"][key])
    f32 = b["float32_minus_float64"]
    pair = float(np.sqrt(np.mean([r[err] ** 2 for r in f32]) / 2.0)) if f32 else 0.0
    sens["pair_std"] = pair
    sens["std"] = max(sens["std"] or 0.0, pair) or None
    return sens


def recommend(a: dict | None, b: dict | None) -> dict:
    rec = {}
    lines = []
    if a:
        rec["impacts"] = {}
        for prec in PRECISIONS:
            pts = sorted((p for p in a["points"] if p["precision"] == prec), key=lambda p: p["dt_factor"])
            per_q = {}
            for key, label in A_QUANTITIES:
                # the largest factor below which every smaller factor passes too
                passing = None
                for p in pts:
                    if abs(p[key]) < IMPACT_THRESHOLD:
                        passing = p["dt_factor"]
                    else:
                        break
                per_q[key] = passing
            all_pass = None
            for p in pts:
                if abs(p["worst"]) < IMPACT_THRESHOLD:
                    all_pass = p
                else:
                    break
            rec["impacts"][prec] = {"largest_dt_factor_all_below": all_pass["dt_factor"] if all_pass else None,
                                    "steps_per_contact": all_pass["steps_per_contact_min"] if all_pass else None,
                                    "per_quantity": per_q}
            if all_pass:
                lines.append(f"impacts, {prec}: every error below {IMPACT_THRESHOLD:.0%} up to dt_factor "
                             f"{all_pass['dt_factor']:g} ({all_pass['steps_per_contact_min']:.0f} steps per shortest "
                             f"contact); per quantity: " + ", ".join(
                                 f"{lab.split(' (')[0]} {per_q[k] if per_q[k] is not None else '<' + str(pts[0]['dt_factor'])}"
                                 for k, lab in A_QUANTITIES))
            else:
                lines.append(f"impacts, {prec}: no dt_factor tried keeps every error below {IMPACT_THRESHOLD:.0%}")
        for dflt in (LIBRARY_DEFAULT_DT_FACTOR, LAB_DT_FACTOR):
            p = next((p for p in a["points"] if p["precision"] == "float64" and p["dt_factor"] == dflt), None)
            if p:
                lines.append(f"impacts at dt_factor {dflt:g} (float64): worst error {p['worst']:+.2%} "
                             f"({p['steps_per_contact_min']:.1f} steps per contact)")
    if b:
        grid = [v for v in b["variants"] if v["replica"] is None]
        rec["triaxial"] = {}
        default = next(v for v in grid if v["precision"] == "float64" and v["dt_factor"] == b["default_dt_factor"]
                       and v["strain_rate"] == b["default_strain_rate"])
        pick = lambda v: {k: v[k] for k in ("dt_factor", "strain_rate", "precision", "cost_s", "run_time_s",
                                             "ms_per_step", "err_peak_angle_deg", "err_smoothed_peak_deg",
                                             "err_early_deg")}
        f32 = b["float32_minus_float64"]
        for key, err, label in B_QUANTITIES:
            sens = one_run_scatter(b, key, err)
            good = [v for v in grid if abs(v[err]) < ANGLE_THRESHOLD and not v["reference"]]
            best = min(good, key=lambda v: v["cost_s"]) if good else None
            per = {}
            for prec in PRECISIONS:
                for rate in sorted({v["strain_rate"] for v in grid}, reverse=True):
                    ok = [v["dt_factor"] for v in grid if v["precision"] == prec and v["strain_rate"] == rate
                          and abs(v[err]) < ANGLE_THRESHOLD]
                    per[f"{prec}, {rate:g}/s"] = max(ok) if ok else None
            rec["triaxial"][key] = {"cheapest_within_threshold": pick(best) if best else None,
                                    "largest_dt_factor_within_threshold": per, "one_run_scatter_deg": sens["std"]}
            noise = (f"; replicas of the default nudged by {b['replicas']['perturbation_fractional']:g} spread by "
                     f"{sens['range']:.2f} deg, float32 - float64 pairs give a one-run scatter of "
                     f"{sens['pair_std']:.2f} deg" if sens["range"] is not None else "")
            lines.append(f"triaxial {label}: default (dt_factor {default['dt_factor']:g}, {default['strain_rate']:g}/s, "
                         f"float64) {default[err]:+.2f} deg from the reference{noise}")
            if best:
                lines.append(f"triaxial {label}: cheapest variant within {ANGLE_THRESHOLD} deg: dt_factor "
                             f"{best['dt_factor']:g}, {best['strain_rate']:g}/s, {best['precision']} "
                             f"({best[err]:+.2f} deg, shear {best['cost_s']:.0f} s vs reference "
                             f"{next(v for v in grid if v['reference'])['cost_s']:.0f} s at the median ms/step)")
            else:
                lines.append(f"triaxial {label}: no variant other than the reference is within {ANGLE_THRESHOLD} deg")
            lines.append(f"triaxial {label}: largest dt_factor within {ANGLE_THRESHOLD} deg: " + ", ".join(
                f"{k}: {v if v is not None else 'none'}" for k, v in per.items()))
            if sens["std"] is not None and 2.0 * sens["std"] > ANGLE_THRESHOLD:
                resolved = 2.0 * sens["std"]
                within = [v for v in grid if abs(v[err]) < resolved and not v["reference"]]
                cheap = min(within, key=lambda v: v["cost_s"]) if within else None
                rec["triaxial"][key]["resolution_deg"] = resolved
                rec["triaxial"][key]["cheapest_within_resolution"] = pick(cheap) if cheap else None
                lines.append(
                    f"triaxial {label}: CAUTION the {ANGLE_THRESHOLD} deg criterion is below what one sample resolves "
                    f"(2 x one-run scatter = {resolved:.2f} deg); {len(within)} of {len(grid) - 1} variants are within it"
                    + (f", the cheapest dt_factor {cheap['dt_factor']:g}, {cheap['strain_rate']:g}/s, "
                       f"{cheap['precision']}" if cheap else ""))
        # combined: the smoothed peak within max(threshold, what one sample resolves) and the
        # (deterministic) pre-peak angle within the threshold; the cheapest such variant
        sens = rec["triaxial"]["smoothed_peak_friction_angle_deg"]["one_run_scatter_deg"] or 0.0
        tol_peak = max(ANGLE_THRESHOLD, 2.0 * sens)
        both = [v for v in grid if not v["reference"] and abs(v["err_smoothed_peak_deg"]) < tol_peak
                and abs(v["err_early_deg"]) < ANGLE_THRESHOLD]
        pick_both = min(both, key=lambda v: v["cost_s"]) if both else None
        rec["triaxial"]["combined"] = {"peak_tolerance_deg": tol_peak, "choice": pick(pick_both) if pick_both else None}
        if pick_both:
            lines.append(f"triaxial, combined (smoothed peak within {tol_peak:.2f} deg and pre-peak within "
                         f"{ANGLE_THRESHOLD} deg): cheapest dt_factor {pick_both['dt_factor']:g}, "
                         f"{pick_both['strain_rate']:g}/s, {pick_both['precision']} "
                         f"(cost {pick_both['cost_s']:.0f} s vs default {default['cost_s']:.0f} s)")
        else:
            lines.append("triaxial, combined: only the reference passes")
        if f32:
            speed = b["median_ms_per_step"]["float64"] / b["median_ms_per_step"]["float32"]
            diffs = [abs(r["err_smoothed_peak_deg"]) for r in f32]
            rec["triaxial"]["float32"] = {"speedup_median_ms_per_step": speed, "mean_abs_smoothed_peak_diff_deg":
                                          float(np.mean(diffs))}
            lines.append(f"triaxial float32: {speed:.2f}x faster per step than float64 (median ms/step of each); smoothed peak "
                         f"differs from float64 at the same dt and rate by {np.mean(diffs):.2f} deg on average "
                         f"(max {np.max(diffs):.2f})")
    rec["lines"] = lines
    return rec


def table_a(a: dict) -> str:
    head = ("| dt_factor | precision | steps/contact (shortest–longest) | µs/step (3 spheres) | wall µs/contact "
            "| contact time | peak overlap | peak force | restitution e = 1 | restitution e = 0.5 "
            "| oblique Δv_t (= Δω), e = 1 | oblique Δv_t (= Δω), e = 0.5 |\n"
            "|---|---|---|---|---|---|---|---|---|---|---|---|\n")
    body = ""
    obl = {(r["precision"], r["dt_factor"], r["restitution"]): r for r in a["rows"] if r["target"] == "oblique_wall"}
    for p in sorted(a["points"], key=lambda p: (p["precision"] != "float64", p["dt_factor"])):
        o1, o5 = obl[(p["precision"], p["dt_factor"], 1.0)], obl[(p["precision"], p["dt_factor"], 0.5)]
        ob = lambda r: (f"{r['err_dv_t']:+.1e}" if abs(r["err_dw"] - r["err_dv_t"]) < 0.1 * abs(r["err_dv_t"]) + 1e-12
                        else f"{r['err_dv_t']:+.1e} ({r['err_dw']:+.1e})")
        body += (f"| {p['dt_factor']:g} | {p['precision']} | {p['steps_per_contact_min']:.1f}–"
                 f"{p['steps_per_contact_max']:.1f} | {1e6 * p['wall_s_per_step_normal']:.1f} | "
                 f"{1e6 * p['wall_s_per_contact']:.0f} | {p['err_contact_time']:+.1e} | {p['err_peak_overlap']:+.1e} | "
                 f"{p['err_peak_force']:+.1e} | {p['err_restitution_e1']:+.1e} | {p['err_restitution_e05']:+.1e} | "
                 f"{ob(o1)} | {ob(o5)} |\n")
    return head + body


def table_b(b: dict) -> str:
    head = ("| dt_factor | strain rate (1/s) | precision | steps | shear wall time (s) | compile (s) | ms/step "
            "| cost (s) | peak φ (°) | ε1 at peak | Δ peak φ (°) | smoothed peak φ (°) | Δ smoothed (°) "
            "| φ̄ pre-peak (°) | Δ pre-peak (°) | curve RMS Δφ (°) | mean UFI |\n"
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n")
    body = ""
    for v in sorted(b["variants"], key=lambda v: (v["precision"] != "float64", -v["strain_rate"], -v["dt_factor"],
                                                  v["replica"] or 0)):
        tag = " (ref)" if v["reference"] else (f" (replica {v['replica']})" if v["replica"] is not None else "")
        body += (f"| {v['dt_factor']:g}{tag} | {v['strain_rate']:g} | {v['precision']} | {v['steps']} | "
                 f"{v['run_time_s']:.1f} | {v['compile_time_s']:.1f} | {v['ms_per_step']:.3f} | {v['cost_s']:.1f} | "
                 f"{v['peak_friction_angle_deg']:.2f} | {v['axial_strain_at_peak']:.4f} | "
                 f"{v['err_peak_angle_deg']:+.2f} | {v['smoothed_peak_friction_angle_deg']:.2f} | "
                 f"{v['err_smoothed_peak_deg']:+.2f} | {v['early_friction_angle_deg']:.2f} | {v['err_early_deg']:+.2f} | "
                 f"{v['curve_rms_deg']:.2f} | "
                 f"{v['mean_unbalanced_force_index']:.3f} |\n")
    return head + body


def figure(a: dict | None, b: dict | None, path: Path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.ticker import NullFormatter
    colours = {"float64": "tab:blue", "float32": "tab:orange"}
    panels = ([(k, lab) for k, lab in A_QUANTITIES] if a else []) + ([(("B",) + q) for q in B_QUANTITIES]
                                                                       if b else [])
    ncol = 3 if len(panels) > 2 else len(panels)
    nrow = math.ceil(len(panels) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(5.0 * ncol, 4.0 * nrow), squeeze=False)
    for ax in axes.flat[len(panels):]:
        ax.axis("off")
    for ax, panel in zip(axes.flat, panels):
        if panel[0] != "B":
            key, label = panel
            floor = 1e-9
            for prec in PRECISIONS:
                pts = sorted((p for p in a["points"] if p["precision"] == prec), key=lambda p: p["dt_factor"])
                x = [1e6 * (p["wall_s_per_contact_oblique"] if key == "err_dv_t" else p["wall_s_per_contact"])
                     for p in pts]
                y = [max(abs(p[key]), floor) for p in pts]
                ax.plot(x, y, "o-", color=colours[prec], label=prec, ms=6)
                for xi, yi, p in zip(x, y, pts):
                    steps = p["steps_per_contact_oblique"] if key == "err_dv_t" else p["steps_per_contact_min"]
                    ax.annotate(f"{p['dt_factor']:g} ({steps:.0f})", (xi, yi), textcoords="offset points",
                                xytext=(4, 4), fontsize=7, color=colours[prec])
                    if p["dt_factor"] in (LIBRARY_DEFAULT_DT_FACTOR, LAB_DT_FACTOR) and prec == "float64":
                        ax.plot([xi], [yi], "o", ms=14, mfc="none", mec="k", mew=1.2)
            ax.axhline(IMPACT_THRESHOLD, color="grey", ls="--", lw=0.8)
            ax.set_xlabel("wall time per contact (µs, 3-sphere scene); labels: dt_factor (steps per contact)",
                          fontsize=8)
            ax.set_ylabel("|relative error| (worst case)")
            ax.set_title(label, fontsize=10)
        else:
            _, vkey, err, blabel = panel
            vs = [v for v in b["variants"] if v["replica"] is None]
            rates = sorted({v["strain_rate"] for v in vs}, reverse=True)
            markers = dict(zip(rates, ("o", "s", "^", "D")))
            errs = [abs(v[err]) for v in vs if not v["reference"]]
            floor = max(min([e for e in errs if e > 0] or [1e-2]) / 3, 0.05)
            sens = one_run_scatter(b, vkey, err)
            spread = 2.0 * (sens["std"] or 0.0)
            if spread > 0:
                floor = min(floor, spread / 2)
            for prec in PRECISIONS:
                for rate in rates:
                    sel = sorted((v for v in vs if v["precision"] == prec and v["strain_rate"] == rate
                                  and not v["reference"]), key=lambda v: v["dt_factor"])
                    x = [v["cost_s"] for v in sel]
                    y = [max(abs(v[err]), floor) for v in sel]
                    ax.plot(x, y, markers[rate] + "-", color=colours[prec], ms=6, lw=0.8)
                    for xi, yi, v in zip(x, y, sel):
                        # a value below the log axis' floor is drawn at the floor, labelled "<"
                        below = abs(v[err]) < floor
                        ax.annotate(f"{v['dt_factor']:g}" + (f" (<{floor:.2g}°)" if below else ""), (xi, yi),
                                    textcoords="offset points", xytext=(4, 4), fontsize=7, color=colours[prec])
                        if (v["dt_factor"] == b["default_dt_factor"] and v["strain_rate"] == b["default_strain_rate"]
                                and prec == "float64"):
                            ax.plot([xi], [yi], "o", ms=14, mfc="none", mec="k", mew=1.2)
            ymax = max([abs(v[err]) for v in vs] + [ANGLE_THRESHOLD, spread]) * 2.0
            ax.set_ylim(floor / 2.0, ymax)
            if spread > 0:
                ax.axhspan(floor / 2.0, spread, color="grey", alpha=0.15, lw=0)
                ax.text(0.98, 0.02, f"2 x one-run scatter ({spread:.2f}°)", transform=ax.transAxes,
                        ha="right", va="bottom", fontsize=7, color="dimgrey")
            ref = next(v for v in vs if v["reference"])
            ax.axvline(ref["cost_s"], color="k", ls=":", lw=0.8)
            ax.text(ref["cost_s"], 0.98, " reference", transform=ax.get_xaxis_transform(), fontsize=7, va="top")
            ax.axhline(ANGLE_THRESHOLD, color="grey", ls="--", lw=0.8)
            ax.set_xlabel("shear wall time at the best measured ms/step (s); labels: dt_factor", fontsize=8)
            ax.set_ylabel("|Δ| vs reference (°)")
            ax.set_title(f"triaxial {blabel}\n{b['n_particles']} spheres to {b['axial_strain']:.0%}; reference dt_factor "
                         f"{b['reference']['dt_factor']:g}, {b['reference']['strain_rate']:g}/s", fontsize=9)
            handles = [Line2D([], [], color="k", marker=markers[r], ls="", label=f"{r:g}/s") for r in rates]
            ax.legend(handles=handles, fontsize=7, loc="best")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.grid(True, which="both", alpha=0.3)
    handles = [Line2D([], [], color=c, marker="o", label=p) for p, c in colours.items()]
    handles.append(Line2D([], [], color="k", marker="o", ms=12, mfc="none", ls="",
                          label=f"current default (A: {LIBRARY_DEFAULT_DT_FACTOR:g} library, {LAB_DT_FACTOR:g} lab configs)"))
    handles.append(Line2D([], [], color="grey", ls="--", label=f"threshold ({IMPACT_THRESHOLD:.0%} / {ANGLE_THRESHOLD}°)"))
    fig.legend(handles=handles, loc="upper center", ncol=4, fontsize=8, frameon=False,
               title="dt_factor: fraction of the Rayleigh (critical) time step", title_fontsize=8)
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    fig.savefig(path, dpi=100)
    plt.close(fig)


def markdown(result: dict) -> str:
    a, b, rec = result.get("part_a"), result.get("part_b"), result["recommendation"]
    env = result["environment"]
    md = (f"# Accuracy against cost\n\n`{result['command']}` — {env['date']}, {env['machine']}, "
          f"jax {env['versions']['jax']}, {env['cpus']} CPUs, load average at start {env['load_average_start']}, "
          f"at end {env['load_average_end']}; total {result['wall_time_s']:.0f} s.\n\n")
    if a:
        md += (f"## A. Impacts against analytic answers\n\nRelative errors, worst case over the pair and the wall at "
               f"{', '.join(f'{v:g}' for v in a['speeds_m_s'])} m/s (Hertz quantities elastic; restitution requested "
               f"e = 1 and 0.5); oblique gross-sliding impact v_t/v_n = {a['oblique']['v_t_over_v_n']:g}, "
               f"μ = {a['oblique']['friction']:g}, e = 1 and 0.5. Critical (Rayleigh) step "
               f"{a['critical_dt_s']:.3e} s. Steps per contact: shortest contact (wall, fastest) – longest "
               f"(pair, slowest).\n\n" + table_a(a) + "\n")
    if b:
        p = b["preparation"]
        md += (f"## B. Triaxial shear from one prepared sample\n\n`{b['config']}` with {b['n_particles']} spheres, "
               f"prepared once (float64, dt_factor {p['dt_factor']:g}): e = {p['void_ratio']:.3f}, "
               f"Z = {p['coordination_number']:.2f}, {np.mean(p['stress_pa']) / 1e3:.1f} kPa, {p['steps']} steps, "
               f"{p['wall_time_s']:.0f} s. Shear stage only, to {b['axial_strain']:.0%} axial strain; reference "
               f"dt_factor {b['reference']['dt_factor']:g}, {b['reference']['strain_rate']:g}/s, float64.\n\n"
               + table_b(b) + "\n")
    md += "## Recommendation (computed from the data)\n\n" + "".join(f"* {line}\n" for line in rec["lines"])
    return md


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--part", choices=["A", "B", "both"], default="both")
    ap.add_argument("--quick", action="store_true", help="tiny sweep (smoke run)")
    ap.add_argument("--dt-factors", type=float, nargs="+", help="Part A dt factors")
    ap.add_argument("--speeds", type=float, nargs="+", default=[1.0, 10.0], help="Part A impact speeds (m/s)")
    ap.add_argument("--config", default=str(ROOT / "configs" / "triaxial_3d_dense.toml"))
    ap.add_argument("--n-particles", type=int, help="Part B sample size (default 300, quick 100)")
    ap.add_argument("--shear-dt-factors", type=float, nargs="+", help="Part B dt factors (default: config's /1,/2,/4)")
    ap.add_argument("--rate-factors", type=float, nargs="+", default=[1.0, 0.5], help="Part B rates / config's")
    ap.add_argument("--axial-strain", type=float, help="Part B shear strain (default 0.06, quick 0.02)")
    ap.add_argument("--replicas", type=int, help="Part B: nudged float64 replicas of the default (default 2, quick 1)")
    ap.add_argument("--fresh", action="store_true", help="prepare the triaxial sample again (ignore the cache)")
    ap.add_argument("--from-json", help="redo the recommendation, table and figure of an earlier result (no runs)")
    ap.add_argument("--out", help="output prefix (default experiments/results/accuracy; quick: out/bench_accuracy/quick)")
    ap.add_argument("--worker", choices=["A", "prep", "B"], help=argparse.SUPPRESS)
    ap.add_argument("--job", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        job = json.loads(a.job)
        # a float64 worker (and the preparation, in float64) turns 64-bit mode on for its process
        jax.config.update("jax_enable_x64", job.get("precision", "float64") == "float64")
        if a.worker == "A":
            r = impacts_worker(job["dt_factors"], job["speeds"], job["precision"])
        elif a.worker == "prep":
            cfg = _lab_cfg(Path(job["config"]), job["n_particles"])
            r = prepare_sample(cfg, Path(job["cache_dir"]), job["fresh"])[1]
        else:
            r = shear_worker(job)
        print(json.dumps(_json_safe(r)))
        return
    cache = ROOT / "out" / "bench_accuracy"
    out = Path(a.out) if a.out else (cache / "quick" if a.quick else HERE / "results" / "accuracy")
    out.parent.mkdir(parents=True, exist_ok=True)
    if a.from_json:
        result = json.loads(Path(a.from_json).read_text())
        if result.get("part_b"):
            result["part_b"]["median_ms_per_step"] = step_costs(result["part_b"]["variants"])
        result["recommendation"] = recommend(result.get("part_a"), result.get("part_b"))
        for v in (result.get("part_b") or {}).get("variants", []):
            v["smoothed_curve"], v["curve"] = _thin(v["smoothed_curve"]), _thin(v["curve"])
        out = Path(a.out) if a.out else Path(a.from_json).with_suffix("")
        write_outputs(result, out)
        return
    dt_factors = a.dt_factors or ([0.05, 0.2, 0.8] if a.quick else [0.025, 0.05, 0.1, 0.2, 0.4, 0.8])
    dt_factors = sorted(dt_factors)
    t0 = time.perf_counter()
    env = {"date": time.strftime("%Y-%m-%d %H:%M"), "machine": f"{platform.machine()} {platform.processor()}".strip(),
           "cpus": os.cpu_count(), "load_average_start": load_average(), "versions": jaxdem.versions()}
    result = {"command": "python experiments/bench_accuracy.py " + " ".join(sys.argv[1:]), "environment": env,
              "thresholds": {"impact_relative": IMPACT_THRESHOLD, "peak_angle_deg": ANGLE_THRESHOLD}}
    if a.part in ("A", "both"):
        result["part_a"] = part_a(dt_factors, sorted(a.speeds))
        print(table_a(result["part_a"]))
    if a.part in ("B", "both"):
        config = Path(a.config).resolve()
        n = a.n_particles or (100 if a.quick else 300)
        strain = a.axial_strain or (0.02 if a.quick else 0.06)
        cfg = _lab_cfg(config, n)
        base = cfg["run"]["dt_factor"]
        shear_dt = a.shear_dt_factors or ([base, base / 4] if a.quick else [base, base / 2, base / 4])
        result["part_b"] = part_b(config, n, sorted(shear_dt, reverse=True), a.rate_factors, strain, cache, a.fresh,
                                   a.replicas if a.replicas is not None else (1 if a.quick else 2))
        print(table_b(result["part_b"]))
    result["recommendation"] = recommend(result.get("part_a"), result.get("part_b"))
    result["wall_time_s"] = time.perf_counter() - t0
    env["load_average_end"] = load_average()
    write_outputs(result, out)


def write_outputs(result, out: Path):
    print("Recommendation (from the data):")
    for line in result["recommendation"]["lines"]:
        print("  " + line)
    text = json.dumps(_json_safe(result), indent=1, allow_nan=False)
    # lists of numbers on one line each
    text = re.sub(r"\[\s+([-+0-9eE.,\snul]+?)\s+\]", lambda m: "[" + re.sub(r"\s+", " ", m.group(1)) + "]", text)
    Path(str(out) + ".json").write_text(text + "\n")
    Path(str(out) + ".md").write_text(markdown(result))
    figure(result.get("part_a"), result.get("part_b"), Path(str(out) + ".png"))
    print(f"wrote {out}.json, {out}.md, {out}.png ({result['wall_time_s']:.0f} s)")


if __name__ == "__main__":
    main()
