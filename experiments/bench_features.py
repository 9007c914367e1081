"""What a scene doesn't need costs nothing: step cost with each feature compiled in and out.

The benchmark scene of ``configs/bench/periodic_{2,3}d.toml`` (periodic square/cubic
lattice of quartz spheres, each overlapping its neighbours by 0.1 % of d, Hertz–Mindlin,
μ = 0.5 with tangential history and rotation, no damping, dt = 0.25 Rayleigh step) is
the *baseline*. Each case switches one ``Features`` flag relative to it
(``scene.with_features``), on a scene whose parameters are all set, so that a feature
switched on has real numbers to work with:

* normal dashpot: restitution 0.5 (β of the Tsuji dashpot);
* global damping α = 100 s⁻¹; local damping 0.1; gravity 9.81 m/s² along −y (2D) / −z (3D);
* walls: 2·dim planes outside the cell (their contact code runs, they touch nothing);
* segment walls (2D): 4 segments along the cell's sides, just outside it: their candidate list
  is rebuilt with the neighbor list and holds the spheres of the outer rows, so the force pass
  runs over those slots;
* liquid bridges: water content 0.3 % (every lattice contact is a bridge); they run in the
  ``jax.numpy`` pair pass, so compare them with the case "baseline, jax.numpy pass";
* deforming cell: every axis under the stress servo (target 100 kPa, gain 20, ε̇ ≤ 1 s⁻¹);
* linear law: k_n = the Hertz tangent stiffness 2E*√(R*δ) at the lattice overlap, so the
  time step stays stable;
* rolling resistance: μ_r = 0.1, on a scene of its own (built with ``rolling=True``: its state
  carries the rolling moments, which a scene without rolling does not have), in the fused and
  in the ``jax.numpy`` pass.

A scene without walls gets empty wall arrays, as ``make_scene`` gives it. Each case is
the scene's own compiled step in a ``lax.fori_loop`` of ``--steps`` steps (compile
excluded, one warm-up call), timed ``--repeats`` times in interleaved rounds (every case
once per round, so that a change in machine load spreads over all cases); the median is
reported (wall time; ``min`` and the process CPU time per step beside it, which a busy
machine disturbs less). The number of jaxpr equations of one step (sub-jaxprs included) is reported
beside it.

    .venv/bin/python experiments/bench_features.py                      # 2D and 3D, N = 8000
    .venv/bin/python experiments/bench_features.py --dims 3 --n 4000 --steps 50 --repeats 3

Prints the table; writes experiments/results/features.json and features.png.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import time
from dataclasses import replace
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent

#: (name, what changes, Features changes relative to the baseline); None = not implemented.
#: "n_segments" and "capillary" cases exist in 2D only (segment walls are 2D walls).
CASES = [
    ("baseline", "Hertz–Mindlin, μ = 0.5, tangential history, rotation (the bench scene)", {}),
    ("- rotation", "no torques or angular velocities (tangential springs kept)", {"rotation": False}),
    ("- tangential (frictionless)", "no tangential springs/history/Coulomb (and so no rotation)",
     {"tangential": False, "rotation": False}),
    ("+ normal dashpot", "Tsuji dashpot, restitution 0.5", {"normal_damping": True}),
    ("+ global damping", "Cundall mass-proportional damping α", {"global_damping": True}),
    ("+ local damping", "Cundall local non-viscous damping", {"local_damping": True}),
    ("+ walls", "2·dim planes (dense sphere–plane contacts)", {"n_walls": "all"}),
    ("+ gravity", "body force m g", {"gravity": True}),
    ("+ deforming cell", "stress servo on every axis, B ← (I + LΔt)B, stress each step", {"deforming": True}),
    ("linear law", "linear spring instead of Hertz (k_n = Hertz tangent at the lattice overlap)",
     {"law": "linear"}),
    ("everything on", "all of the above switched on", {"normal_damping": True, "global_damping": True,
                                                       "local_damping": True, "n_walls": "all", "gravity": True,
                                                       "deforming": True}),
    ("bare", "linear, frictionless, no rotation: the least a contact step can do",
     {"tangential": False, "rotation": False, "law": "linear"}),
    ("baseline, jax.numpy pass", "the baseline with the jax.numpy pair pass instead of the fused one",
     {"fused_pairs": False}),
    ("+ segment walls", "4 segments along the cell (candidate list of the spheres near them)",
     {"n_segments": "all"}),
    ("+ capillarity", "liquid bridges (Willett) in the fused pair pass", {"capillary": "willett"}),
    ("+ capillarity, jax.numpy pass", "liquid bridges (Willett), in the jax.numpy pair pass",
     {"capillary": "willett", "fused_pairs": False}),
    ("+ rolling resistance", "elastic-plastic rolling spring, mu_r = 0.1 (its own history and moment sum)",
     {"rolling": True}),
    ("+ rolling, jax.numpy pass", "rolling resistance with the jax.numpy pair pass",
     {"rolling": True, "fused_pairs": False}),
]


def git_state() -> dict:
    from jaxdem.app.run import source_revision
    return source_revision()


def build(dim: int, n: int, precision: str, rolling: bool = False):
    """(full scene with every feature's parameters set, baseline Features, config); with
    ``rolling``, rolling resistance compiled in (μ_r = 0.1) and in the baseline Features."""
    import jax.numpy as jnp
    import numpy as np

    import jaxdem
    from jaxdem.app.scenes import sample_arrays, scene_kwargs
    from jaxdem.engine import Wall, make_scene
    from jaxdem.engine.state import Control

    cfg = jaxdem.load_config(ROOT / "configs" / "bench" / f"periodic_{dim}d.toml",
                             [f"sample.n_particles={n}", f"precision=\"{precision}\""])
    box_rows, position, radius = sample_arrays(cfg)
    kw = scene_kwargs(cfg)
    kw["materials"] = {k: replace(m, restitution=0.5, rolling_friction=0.1 if rolling else 0.0)
                       for k, m in kw["materials"].items()}
    kw["rolling"] = rolling
    kw["dashpot"] = True   # a restitution below 1 needs the dashpot compiled in; the cases switch it
    side = np.diag(np.asarray(box_rows))
    walls = []
    for axis in range(dim):
        for sign in (1.0, -1.0):
            point, normal = np.zeros(dim), np.zeros(dim)
            point[axis] = -side[axis] if sign > 0 else 2.0 * side[axis]
            normal[axis] = sign
            walls.append(Wall(tuple(point), tuple(normal)))
    mat = next(iter(kw["materials"].values()))
    e_star = mat.young_modulus / (2.0 * (1.0 - mat.poisson_ratio**2))
    r_star = 0.25 * cfg["sample"]["diameters"][0]
    delta = cfg["sample"]["lattice_overlap"] * cfg["sample"]["diameters"][0]
    kw.update(damping=100.0, local_damping=0.1, gravity=[0.0] * (dim - 1) + [-9.81], walls=walls,
              linear_stiffness=2.0 * e_star * np.sqrt(r_star * delta))
    species = np.zeros(len(radius), np.int32)
    extra = {}
    if dim == 2:
        from jaxdem.engine.scene import Capillary, Segment
        lo, hi = -0.01 * side, 1.01 * side   # just outside the cell: the outer rows are candidates
        corners = [(lo[0], lo[1]), (hi[0], lo[1]), (hi[0], hi[1]), (lo[0], hi[1])]
        extra = dict(segments=[Segment(tuple(corners[k]), tuple(corners[(k + 1) % 4])) for k in range(4)],
                     capillary=Capillary(0.003))
        kw["pair_kernel"] = "auto"
    scene = make_scene(position=position, radius=radius, species=species, box_rows=box_rows, deforming=True,
                       thickness=cfg["sample"].get("thickness"), **kw, **extra)
    if dim == 2:   # the baseline: the fused pass where it exists, dry
        from jaxdem.engine.scene import use_fused_pairs
        scene = replace(scene, features=replace(scene.features, fused_pairs=use_fused_pairs(kw["pair_kernel"]),
                                                capillary=""))
    dt = scene.dtype
    ones = jnp.ones(dim, dt)
    control = Control(ones, 1.0e5 * ones, jnp.zeros(dim, dt), jnp.asarray(20.0, dt), jnp.asarray(1.0, dt),
                      jnp.zeros((dim, dim), dt))
    scene = replace(scene, params=scene.params.set(control=control))
    base = replace(scene.features, normal_damping=False, n_walls=0, gravity=False, deforming=False,
                   global_damping=False, local_damping=False, n_segments=0, capillary="")
    return scene, base, cfg


def case_scene(scene, base, changes: dict):
    """The scene of one case: baseline Features with ``changes``; no walls = empty wall arrays."""
    import jax
    import jax.numpy as jnp

    from jaxdem.physics.contact import NormalLaw
    ch = dict(changes)
    if ch.get("n_walls") == "all":
        ch["n_walls"] = scene.features.n_walls
    if ch.get("n_segments") == "all":
        ch["n_segments"] = scene.features.n_segments
    if ch.get("law") == "linear":
        ch["law"] = NormalLaw.LINEAR
    features = replace(base, **ch)
    sc = replace(scene, features=features)
    if features.n_walls == 0:
        p, s = sc.params, sc.state
        params = p.set(wall_point=p.wall_point[:0], wall_normal=p.wall_normal[:0],
                       walls=jax.tree.map(lambda a: a[:, :0], p.walls))
        state = s.set(wall_history=jnp.zeros(s.wall_history.shape[:1] + (0,) + s.wall_history.shape[2:],
                                              s.wall_history.dtype))
        sc = replace(sc, params=params, state=state)
    return sc


def n_equations(scene) -> int:
    import jax
    from jax.extend import core as jcore

    def count(jaxpr):
        return sum(1 + sum(count(s) for s in jcore.jaxprs_in_params(e.params)) for e in jaxpr.eqns)
    return count(jax.make_jaxpr(scene.step_fn())(scene.params, scene.state).jaxpr)


def bench_dim(dim: int, n: int, precision: str, steps: int, repeats: int) -> list[dict]:
    import jax
    import numpy as np
    from jax import lax

    from jaxdem.space.neighbors import LOSSY_BITS
    t0 = time.perf_counter()
    scene, base, cfg = build(dim, n, precision)
    print(f"{dim}D: N = {scene.n}, dt = {float(scene.params.dt):.3e} s, built in {time.perf_counter() - t0:.1f} s",
          flush=True)
    rolling_scene = None
    prepared = []
    for name, what, changes in CASES:
        row = {"dim": dim, "n": scene.n, "precision": precision, "case": name, "what": what}
        if changes is None or (dim == 3 and ("n_segments" in changes or "capillary" in changes)):
            row.update(implemented=False, note="2D only (segment walls and this benchmark's liquid bridges)")
            prepared.append((row, None, None, None))
            continue
        if changes.get("rolling"):   # a scene of its own (its state has the rolling moments)
            if rolling_scene is None:
                rolling_scene = build(dim, n, precision, rolling=True)[:2]
            sc = case_scene(*rolling_scene, {k: v for k, v in changes.items() if k != "rolling"})
        else:
            sc = case_scene(scene, base, changes)
        step = sc.step_fn()
        loop = jax.jit(lambda p, s, step=step: lax.fori_loop(0, steps, lambda _, st: step(p, st), s))
        t = time.perf_counter()
        compiled = loop.lower(sc.params, sc.state).compile()
        row["compile_s"] = time.perf_counter() - t
        out = jax.block_until_ready(compiled(sc.params, sc.state))  # warm-up
        finite = bool(np.all(np.isfinite(np.asarray(out.position))) and np.all(np.isfinite(np.asarray(out.velocity))))
        row.update(implemented=True, features={k: (v.value if hasattr(v, "value") else v)
                                               for k, v in vars(sc.features).items()},
                   jaxpr_equations=n_equations(sc), rebuilds_per_call=int(out.rebuilds) - int(sc.state.rebuilds),
                   neighbor_error=int(np.asarray(out.neighbors.error.code)) & LOSSY_BITS, finite=finite, times_s=[],
                   cpu_times_s=[])
        prepared.append((row, compiled, sc.params, sc.state))
        print(f"  compiled {name:<28} in {row['compile_s']:5.1f} s, {row['jaxpr_equations']} equations", flush=True)
    for _ in range(repeats):
        for row, compiled, params, state in prepared:
            if compiled is None:
                continue
            t, c = time.perf_counter(), time.process_time()
            jax.block_until_ready(compiled(params, state))
            row["times_s"].append(time.perf_counter() - t)
            row["cpu_times_s"].append(time.process_time() - c)
    rows = [r for r, *_ in prepared]
    base_ms = None
    for r in rows:
        if r["implemented"]:
            r["ms_per_step"] = 1e3 * statistics.median(r["times_s"]) / steps
            r["ms_per_step_min"] = 1e3 * min(r["times_s"]) / steps
            r["cpu_ms_per_step"] = 1e3 * statistics.median(r["cpu_times_s"]) / steps
            if r["case"] == "baseline":
                base_ms = r["ms_per_step"]
    for r in rows:
        if r["implemented"]:
            r["relative_to_baseline"] = r["ms_per_step"] / base_ms
    return rows


def print_table(rows: list[dict]) -> None:
    print(f"\n{'dim':>3} {'N':>6}  {'case':<28} {'ms/step':>8} {'min':>8} {'vs base':>8} {'cpu ms':>8} "
          f"{'eqns':>6} {'rebuilds':>8}  note")
    for r in rows:
        if not r["implemented"]:
            print(f"{r['dim']:>3} {r['n']:>6}  {r['case']:<28} {'—':>8} {'—':>8} {'—':>8} {'—':>8} {'—':>6} {'—':>8}  "
                  f"{r['note']}")
            continue
        warn = "" if r["finite"] and r["neighbor_error"] == 0 else "  (non-finite or neighbor error!)"
        print(f"{r['dim']:>3} {r['n']:>6}  {r['case']:<28} {r['ms_per_step']:>8.3f} {r['ms_per_step_min']:>8.3f} "
              f"{100 * (r['relative_to_baseline'] - 1):>+7.1f}% {r['cpu_ms_per_step']:>8.3f} {r['jaxpr_equations']:>6} "
              f"{r['rebuilds_per_call']:>8}  {r['what']}{warn}")


def plot(rows: list[dict], meta: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    dims = sorted({r["dim"] for r in rows})
    fig, axes = plt.subplots(1, len(dims), figsize=(6.5 * len(dims), 5.0), squeeze=False)
    for ax, dim in zip(axes[0], dims):
        sel = [r for r in rows if r["dim"] == dim]
        names = [r["case"] for r in sel][::-1]
        vals = [r.get("ms_per_step", 0.0) for r in sel][::-1]
        base = next(r["ms_per_step"] for r in sel if r["case"] == "baseline")
        colors = ["0.6" if not r["implemented"] else ("C0" if r["case"] == "baseline" else "C1") for r in sel][::-1]
        ax.barh(names, vals, color=colors)
        mins = [r.get("ms_per_step_min", 0.0) for r in sel][::-1]
        ax.plot(mins, range(len(mins)), "k|", ms=10, label="fastest repeat")
        ax.legend(loc="lower right", fontsize=8)
        ax.axvline(base, color="C0", ls="--", lw=1)
        for y, (r, v) in enumerate(zip(sel[::-1], vals)):
            label = ("2D only" if r.get("note", "").startswith("2D only") else "not implemented") \
                if not r["implemented"] else f"{100 * (v / base - 1):+.0f}%"
            ax.text(v + 0.01 * base, y, label, va="center", fontsize=8)
        ax.set_xlabel("ms per step (bar: median of repeats)")
        ax.set_title(f"{dim}D periodic Hertz–Mindlin packing, N = {sel[0]['n']}, {sel[0]['precision']}")
        ax.set_xlim(0, 1.3 * max(vals))
    load = meta["load_average_start"][0]
    fig.suptitle(f"jaxdem step cost per feature ({meta['cpus']} CPU cores, jax {meta['versions']['jax']}, "
                 f"load average {load:.1f})", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dims", type=int, nargs="+", default=[2, 3])
    ap.add_argument("--n", type=int, default=8000, help="particles (rounded to k^dim by the lattice)")
    ap.add_argument("--precision", default="float64", choices=("float64", "float32"))
    ap.add_argument("--steps", type=int, default=100, help="steps per timed call")
    ap.add_argument("--repeats", type=int, default=5, help="timed calls per case (median reported)")
    ap.add_argument("--out", default=str(HERE / "results" / "features"))
    a = ap.parse_args()
    if a.precision == "float64":
        import jax
        jax.config.update("jax_enable_x64", True)
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    revision = git_state()   # at the start: the code that runs
    rows = []
    for dim in a.dims:
        rows += bench_dim(dim, a.n, a.precision, a.steps, a.repeats)
    print_table(rows)
    from jaxdem.app.run import versions
    meta = {"date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
            "machine": platform.processor() or platform.machine(), "platform": platform.platform(),
            "cpus": os.cpu_count(), "versions": versions(), "git": revision,
            "load_average_start": list(load0), "load_average_end": list(os.getloadavg()),
            "wall_time_s": time.perf_counter() - t0,
            "steps_per_call": a.steps, "repeats": a.repeats, "statistic": "median over repeats of wall time (compile excluded); min and median process CPU time too",
            "scene": "configs/bench/periodic_{dim}d.toml: periodic lattice, overlap 0.1 % d, Hertz-Mindlin, mu 0.5, "
                     "dt 0.25 Rayleigh; baseline = its features; each case switches Features relative to it",
            "parameters_when_on": {"restitution": 0.5, "damping_alpha_per_s": 100.0, "local_damping": 0.1,
                                   "gravity_m_s2": 9.81, "walls": "2*dim planes outside the cell",
                                   "servo": "all axes stress-controlled, 100 kPa, gain 20, max rate 1/s",
                                   "linear_stiffness": "2 E* sqrt(R* delta) at the lattice overlap"},
            "segments_and_capillarity": "2D only: 4 segment walls just outside the cell; water content 0.003"}
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    plot(rows, meta, out.with_suffix(".png"))
    print(f"\nload average {load0[0]:.2f} (start) / {meta['load_average_end'][0]:.2f} (end); "
          f"wrote {out.with_suffix('.json')} and {out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
