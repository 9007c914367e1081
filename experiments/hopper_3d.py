"""A 3D hopper of triangle walls: fill by gravity, open the gate, discharge; and what its walls cost.

The hopper is built from convex polygons (``jaxdem.geometry.triangles.polygon_triangles``, as
``[[facets]]`` would be): four vertical sides of a square shaft L = ``--width`` D0 wide, four
trapezoids sloping at ``--angle`` degrees from the horizontal down to a square orifice b =
``--opening`` D0 wide, and a square gate under the orifice: 18 triangles in one mesh. Spheres of
diameters uniform in [0.8, 1.2] D0 start on a loose lattice in the shaft (no overlap, small random
velocities), fall and settle on the closed gate for ``--fill-time``; then the gate is switched off
(a traced value: the same compiled step) and the grains flow out for ``--discharge-time``. A grain
whose centre falls 3 D0 below the orifice leaves: it is parked at rest on a site of its own below
the hopper, out of every contact.

Then the step is timed from the mid-flow state, with the hopper's triangles and with the walls
compiled out (the grains then fall freely: only the step's cost is meaningful there), each in a
``lax.fori_loop`` of ``--steps`` steps, in ``--repeats`` interleaved rounds (medians).

    .venv/bin/python experiments/hopper_3d.py

Prints the discharge and the timing; writes experiments/results/hopper_3d.json and hopper_3d.png.
"""
from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import statistics
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def hopper(d0: float, width: float, opening: float, angle_deg: float, height: float, base: float):
    """(polygons, gate polygon indices, orifice height): the hopper's polygons in metres, the shaft
    centred on x = y = c, the orifice at z = base."""
    c = 0.5 * width * d0 + 1.0 * d0
    a, b = 0.5 * width * d0, 0.5 * opening * d0
    h_funnel = (a - b) * math.tan(math.radians(angle_deg))
    z0, z1, z2 = base, base + h_funnel, base + h_funnel + height * d0
    sq = lambda half, z: [(c - half, c - half, z), (c + half, c - half, z), (c + half, c + half, z),
                          (c - half, c + half, z)]
    bottom, top, rim = sq(b, z0), sq(a, z1), sq(a, z2)
    polys = []
    for k in range(4):
        k1 = (k + 1) % 4
        polys.append([top[k], top[k1], rim[k1], rim[k]])        # a vertical side
        polys.append([bottom[k], bottom[k1], top[k1], top[k]])  # a sloping side of the funnel
    polys.append(bottom)                                         # the gate
    return polys, [len(polys) - 1], c, a, z0, z1, z2


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--width", type=float, default=12.0, help="shaft width L / D0")
    ap.add_argument("--opening", type=float, default=5.0, help="orifice width b / D0")
    ap.add_argument("--angle", type=float, default=60.0, help="funnel walls against the horizontal (deg)")
    ap.add_argument("--fill-time", type=float, default=0.35)
    ap.add_argument("--discharge-time", type=float, default=1.0)
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default=str(HERE / "results" / "hopper_3d"))
    a = ap.parse_args()
    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    from jax import lax

    from jaxdem.engine import Material, Triangle, make_scene, run
    from jaxdem.geometry.triangles import polygon_triangles

    d0, g = 0.002, 9.81
    rng = np.random.default_rng(a.seed)
    diam = d0 * rng.uniform(0.8, 1.2, a.n)
    base = 12 * d0                                             # room below for the parked grains
    height = 8.0 + 1.25 * 1.3 * a.n / max(1, int((a.width - 1.5) / 1.3)) ** 2
    polys, gate, c, half, z0, z1, z2 = hopper(d0, a.width, a.opening, a.angle, height, base)
    tris, on_gate = [], []
    for k, p in enumerate(polys):
        for t in polygon_triangles(p):
            tris.append(Triangle(tuple(t[0]), tuple(t[1]), tuple(t[2]), "rigid"))
            on_gate.append(k in gate)
    # a loose lattice in the shaft, above the funnel
    step_l = 1.3 * d0
    m = int((2 * half - 1.5 * d0) / step_l)
    sites = [(c - half + 0.9 * d0 + i * step_l, c - half + 0.9 * d0 + j * step_l, z1 + 0.8 * d0 + k * step_l)
             for k in range(10 ** 6) for i in range(m) for j in range(m)][: a.n]
    pos = np.asarray(sites) + 0.05 * d0 * rng.uniform(-1, 1, (a.n, 3))
    vel = 0.05 * rng.normal(size=(a.n, 3))
    side = int(math.ceil(math.sqrt(a.n)))
    spacing = 2.6 * d0
    park = np.array([(0.5 * d0 + spacing * (k % side), 0.5 * d0 + spacing * (k // side), 0.5 * d0) for k in range(a.n)])
    extent = [max(spacing * side, 2 * c) + d0, max(spacing * side, 2 * c) + d0, z2 + 2 * d0]
    glass = Material(5.0e7, 0.25, 2500.0, 0.5, 0.5)
    t_build = time.perf_counter()
    sc = make_scene(dim=3, position=pos, radius=0.5 * diam, species=np.zeros(a.n, int), materials={"glass": glass},
                    species_names=["glass"], velocity=vel, triangles=tris, gravity=[0.0, 0.0, -g], dt_factor=0.2,
                    domain=extent, exit_level=z0 - 3 * d0, park_position=park, pair_kernel="auto")
    t_build = time.perf_counter() - t_build
    dt = float(sc.params.dt)
    mass = np.asarray(sc.params.mass)
    print(f"{a.n} spheres, {len(tris)} triangles ({sc.features.segment_capacity} candidate slots), dt {dt:.2e} s")

    rec = max(1, int(round(0.01 / dt)))
    t0 = time.perf_counter()
    fill = run(sc, int(round(a.fill_time / dt)), rec, progress=True, label="fill")
    ke_fill = float(fill.history["kinetic_energy"][-1])
    frames = {"fill": np.asarray(fill.scene.state.position)}
    on = fill.scene.params.segment_on.at[jnp.asarray(np.flatnonzero(on_gate))].set(0.0)
    opened = replace(fill.scene, params=replace(fill.scene.params, segment_on=on))
    n_dis = int(round(a.discharge_time / dt))
    third = run(opened, n_dis // 3, rec, progress=True, label="discharge")
    frames["flow"] = np.asarray(third.scene.state.position)
    rest = run(third.scene, n_dis - n_dis // 3, rec, progress=True, label="discharge")
    frames["end"] = np.asarray(rest.scene.state.position)
    wall = time.perf_counter() - t0
    hist_t = np.concatenate([third.history["time"], rest.history["time"]]) - float(fill.scene.state.time)
    out_mass = np.concatenate([third.history["discharged_mass"], rest.history["discharged_mass"]])
    out_n = np.concatenate([third.history["discharged"], rest.history["discharged"]])
    total = float(mass.sum())
    # steady rate: a line through the discharged mass between 20 % and 70 % of the grains out
    sel = (out_mass > 0.2 * total) & (out_mass < 0.7 * total)
    rate = float(np.polyfit(hist_t[sel], out_mass[sel], 1)[0]) if sel.sum() >= 3 else float("nan")
    print(f"fill: kinetic energy at its end {ke_fill:.2e} J; discharge: {int(out_n[-1])}/{a.n} out after "
          f"{a.discharge_time} s, steady rate {1e3 * rate:.2f} g/s; {wall:.0f} s of wall time "
          f"({fill.compile_time_s + third.compile_time_s + rest.compile_time_s:.0f} s compiling)")

    # --- what the walls cost, from the mid-flow state
    cases = [("triangle walls", third.scene),
             ("no walls", replace(third.scene, features=replace(third.scene.features, n_segments=0)))]
    prepared = []
    for name, s in cases:
        step = s.step_fn()
        loop = jax.jit(lambda p, st, step=step: lax.fori_loop(0, a.steps, lambda _, x: step(p, x), st))
        fn = loop.lower(s.params, s.state).compile()
        jax.block_until_ready(fn(s.params, s.state))
        prepared.append((name, fn, s, []))
    for _ in range(a.repeats):
        for name, fn, s, times in prepared:
            t = time.perf_counter()
            jax.block_until_ready(fn(s.params, s.state))
            times.append(time.perf_counter() - t)
    timing = [{"case": name, "ms_per_step": 1e3 * statistics.median(times) / a.steps,
               "per_round_ms": [1e3 * t / a.steps for t in times]} for name, _, _, times in prepared]
    share = timing[0]["ms_per_step"] / timing[1]["ms_per_step"] - 1.0
    for r in timing:
        print(f"  {r['case']:<15} {r['ms_per_step']:.3f} ms/step")
    print(f"  the walls cost {100 * share:+.0f} % of a step")

    from jaxdem.app.run import source_revision, versions
    result = {"meta": {"date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
                       "command": "python experiments/hopper_3d.py " + " ".join(os.sys.argv[1:]),
                       "machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
                       "versions": versions(), "git": source_revision(), "load_average": list(os.getloadavg())},
              "n": a.n, "triangles": len(tris), "candidate_slots": int(sc.features.segment_capacity),
              "width_ratio": a.width, "opening_ratio": a.opening, "angle_deg": a.angle, "dt_s": dt,
              "fill_time_s": a.fill_time, "discharge_time_s": a.discharge_time, "fill_end_kinetic_energy_j": ke_fill,
              "discharged": int(out_n[-1]), "mass_flow_rate_kg_s": rate, "wall_time_s": wall,
              "scene_build_s": t_build, "timing": timing, "walls_share": share,
              "time_s": hist_t.tolist(), "discharged_mass_kg": out_mass.tolist(), "total_mass_kg": total}
    out = Path(a.out)
    out.with_suffix(".json").write_text(json.dumps(result, indent=1))

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 4, figsize=(12, 4.2), gridspec_kw={"width_ratios": [1, 1, 1, 1.4]})
    outline_x = [c - half, c - half, c - 0.5 * a.opening * d0, c + 0.5 * a.opening * d0, c + half, c + half]
    outline_z = [z2, z1, z0, z0, z1, z2]
    for ax, (name, x) in zip(axes, frames.items()):
        inside = x[:, 2] > z0 - 3 * d0
        sel_y = inside & (np.abs(x[:, 1] - c) < 2 * d0)    # a slab through the hopper's axis
        ax.plot([1e3 * v for v in outline_x], [1e3 * v for v in outline_z], "k-", lw=1)
        ax.scatter(1e3 * x[sel_y, 0], 1e3 * x[sel_y, 2], s=9, c=x[sel_y, 1] - c, cmap="coolwarm", vmin=-2 * d0,
                   vmax=2 * d0, edgecolors="none")
        ax.set_aspect("equal")
        ax.set_xlim(1e3 * (c - half - d0), 1e3 * (c + half + d0))
        ax.set_ylim(1e3 * (z0 - 4 * d0), 1e3 * (z2 + d0))
        ax.set_title({"fill": "filled, gate shut", "flow": f"t = {a.discharge_time / 3:.2f} s",
                      "end": f"t = {a.discharge_time:.2f} s"}[name] + f"\n{int(inside.sum())} in the hopper",
                     fontsize=9)
        ax.set_xlabel("x (mm)")
    axes[0].set_ylabel("z (mm), a slab |y − c| < 2 D0")
    ax = axes[3]
    ax.plot(hist_t, 1e3 * out_mass, "C0-")
    if math.isfinite(rate):
        ax.plot(hist_t[sel], 1e3 * (out_mass[sel].mean() + rate * (hist_t[sel] - hist_t[sel].mean())), "C1--",
                label=f"steady {1e3 * rate:.1f} g/s")
        ax.legend(fontsize=8)
    ax.axhline(1e3 * total, color="0.6", lw=0.8)
    ax.set_xlabel("time since the gate opened (s)")
    ax.set_ylabel("discharged mass (g)")
    ax.set_title(f"{a.n} spheres, b = {a.opening:g} D0, {len(tris)} triangles;\nwalls {100 * share:+.0f} % of a step "
                 f"({timing[0]['ms_per_step']:.2f} ms)", fontsize=9)
    fig.suptitle(f"3D hopper of triangle walls ({result['meta']['date'][:10]}, {os.cpu_count()} CPUs)", fontsize=10)
    fig.tight_layout()
    fig.savefig(out.with_suffix(".png"), dpi=110)
    print(f"wrote {out.with_suffix('.json')} and {out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
