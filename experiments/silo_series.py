"""Silo series beyond the paper's six cases: the flow rate against the opening (the 2D Beverloo
law) and jamming against the opening over seeds (To, Lai & Pak 2001; Zuriguel et al. 2005).

    .venv/bin/python experiments/silo_series.py beverloo    # -> experiments/results/silo_beverloo.{json,png}
    .venv/bin/python experiments/silo_series.py jamming     # -> experiments/results/silo_jamming.{json,png}

Every member is the dry silo of ``configs/silo_2d_b8.33_dry.toml`` (same grains, walls, contact
law, time step) with a smaller grain count, run by the same protocol as ``jaxdem run``, one after
the other, each in a fresh process. Each member is a scene of its own and compiles its own step
(the silo's host-side protocol is not batched: see ``docs/silo.md``); in one process their
compiled programs piled up (about 2,000 memory maps per member even with ``jax.clear_caches()``,
against the kernel's ``vm.max_map_count`` of 65,530: a 30-member series died in LLVM at the 27th).

* **beverloo**: openings b/D0 = 8 ... 16 in a silo of width 40 D0, one seed each. W is the slope of
  the discharged mass over the steady part (``jaxdem.silo.measure``). The fit is
  W = C ρ_b √g (b − k D0)^{3/2} by least squares in (C, k), with ρ_b = φ ρ_s and φ the solid
  (area) fraction of the filled bed, measured per member.
* **jamming**: openings b/D0 = 2.5 ... 5 in a silo of width 20 D0, several seeds each. A member
  counts the grains out before the flow jams (an avalanche) or, if it empties, all of them. With
  avalanche sizes exponentially distributed (Zuriguel et al. 2005) the mean size per opening is
  s̄ = (grains out, all members) / (jams), the censored estimate; ln s̄ is fitted by a + c (b/D0)²
  (Janda et al. 2008), and the probability that N grains jam before emptying is
  J(b) = 1 − exp(−N / s̄(b)), drawn beside the jammed fraction measured at each opening.
"""
from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
RESULTS = ROOT / "experiments" / "results"
BASE = ROOT / "configs" / "silo_2d_b8.33_dry.toml"

SERIES = {
    "beverloo": dict(openings=[8.0, 10.0, 12.0, 14.0, 16.0], seeds=[1],
                     overrides=["silo.n_particles=1200", "silo.width_ratio=40", "silo.height_ratio=60",
                                "silo.discharge_time=4.0"]),
    "jamming": dict(openings=[2.5, 3.0, 3.5, 4.0, 4.5, 5.0], seeds=[1, 2, 3, 4, 5],
                    overrides=["silo.n_particles=300", "silo.width_ratio=20", "silo.height_ratio=40",
                               "silo.discharge_time=4.0"]),
}


def run_member(opening: float, seed: int, overrides: list[str]) -> dict:
    import jax
    from jaxdem.app.silo import build_silo
    from jaxdem.io.config import load_config
    from jaxdem.silo.protocol import run_silo
    cfg = load_config(BASE, overrides + [f"silo.opening_ratio={opening}", f"seed={seed}", "run.progress=false"])
    with jax.enable_x64(True):
        scene, geom, settings = build_silo(cfg)
        res = run_silo(scene, geom, settings)
    s = res.summary
    radius = np.asarray(scene.params.radius)
    phi = bed_solid_fraction(res.frames, geom, radius, s["fill_time_s"])
    return {"opening_ratio": opening, "seed": seed, "outcome": s["outcome"], "jammed": s["jammed"],
            "discharged": s["discharged"], "grains_left": s["grains_left"], "mass_flow_rate": s["mass_flow_rate"],
            "solid_fraction": phi, "n_particles": scene.n, "wall_time_s": s["wall_time_s"],
            "compile_time_s": s["compile_time_s"], "discharge_time_s": s["discharge_time_s"],
            "density": float(cfg["materials"]["glass"]["density"]), "mean_diameter_m": settings.mean_diameter,
            "gravity": abs(cfg["run"]["gravity"][-1])}


def bed_solid_fraction(frames: dict, geom, radius, fill_time: float) -> float:
    """Area fraction of the grains in a band of the bed, from 3 D0 above the bottom's highest point
    to 3 D0 below the bed's top, on the frame nearest to the gate's opening (the scene starts at t = 0)."""
    t = np.asarray(frames["time"])
    x = np.asarray(frames["position"][int(np.argmin(np.abs(t - fill_time)))], float)
    d0 = 2.0 * float(np.mean(radius))
    lo, hi = float(geom.floor_height(np.array([0.0]))[0]) + 3 * d0, np.max(x[:, 1]) - 3 * d0
    if hi <= lo:
        return float("nan")
    inside = (x[:, 1] > lo) & (x[:, 1] < hi)
    return float(np.sum(math.pi * radius[inside] ** 2) / (geom.width * (hi - lo)))


def fit_beverloo(members: list[dict]) -> dict:
    from scipy.optimize import curve_fit
    ok = [m for m in members if m["mass_flow_rate"] == m["mass_flow_rate"]]
    b = np.array([m["opening_ratio"] * m["mean_diameter_m"] for m in ok])
    w = np.array([m["mass_flow_rate"] for m in ok])
    d0 = ok[0]["mean_diameter_m"]
    rho_b = float(np.nanmean([m["solid_fraction"] for m in ok])) * ok[0]["density"]
    g = ok[0]["gravity"]

    def law(bb, c, k):
        return c * rho_b * math.sqrt(g) * np.clip(bb - k * d0, 0.0, None) ** 1.5

    (c, k), cov = curve_fit(law, b, w, p0=(0.6, 1.5))
    err = np.sqrt(np.diag(cov))
    resid = w - law(b, c, k)
    return {"C": float(c), "C_std": float(err[0]), "k": float(k), "k_std": float(err[1]), "bulk_density": rho_b,
            "rms_residual_rel": float(np.sqrt(np.mean((resid / w) ** 2))), "n_points": len(ok)}


def fit_jamming(members: list[dict]) -> dict:
    openings = sorted({m["opening_ratio"] for m in members})
    n = members[0]["n_particles"]
    rows = []
    for b in openings:
        ms = [m for m in members if m["opening_ratio"] == b]
        jams = sum(m["jammed"] for m in ms)
        out = sum(m["discharged"] for m in ms)
        rows.append({"opening_ratio": b, "members": len(ms), "jams": jams, "jammed_fraction": jams / len(ms),
                     "mean_avalanche": (out / jams) if jams else None, "grains_out": out})
    fit = [r for r in rows if r["mean_avalanche"]]
    res = {"by_opening": rows, "n_particles": n}
    if len(fit) >= 2:
        x = np.array([r["opening_ratio"] ** 2 for r in fit])
        y = np.log([r["mean_avalanche"] for r in fit])
        c, a = np.polyfit(x, y, 1)
        res.update({"a": float(a), "c": float(c)})
    return res


def draw(kind: str, data: dict, path: Path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(5.2, 3.8))
    ms = data["members"]
    if kind == "beverloo":
        f = data["fit"]
        b = np.array([m["opening_ratio"] for m in ms])
        w = np.array([m["mass_flow_rate"] for m in ms])
        ax.plot(b, w, "o", label="jaxdem, dry, one seed each")
        bb = np.linspace(max(f["k"], 0) + 0.05, b.max() * 1.05, 200)
        d0, g = ms[0]["mean_diameter_m"], ms[0]["gravity"]
        ax.plot(bb, f["C"] * f["bulk_density"] * math.sqrt(g) * ((bb - f["k"]) * d0) ** 1.5, "-",
                label=f"Beverloo 2D: C = {f['C']:.2f}, k = {f['k']:.2f}")
        ax.set_xlabel("opening b / D0")
        ax.set_ylabel("mass flow rate W (kg/(s m))")
    else:
        f = data["fit"]
        rows = f["by_opening"]
        b = np.array([r["opening_ratio"] for r in rows])
        ax.plot(b, [r["jammed_fraction"] for r in rows], "o",
                label=f"jammed fraction ({rows[0]['members']} seeds each)")
        if "c" in f:
            bb = np.linspace(b.min() - 0.25, b.max() + 0.5, 200)
            s = np.exp(f["a"] + f["c"] * bb ** 2)
            ax.plot(bb, 1 - np.exp(-f["n_particles"] / s), "-",
                    label=rf"$1-\exp(-N/\bar s)$, $\ln \bar s$ = {f['a']:.2f} + {f['c']:.3f} $(b/D_0)^2$")
        ax.set_xlabel("opening b / D0")
        ax.set_ylabel(f"probability of a jam before {f['n_particles']} grains are out")
        ax.set_ylim(-0.05, 1.05)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    v = data["versions"]
    ax.set_title(f"{data['date'][:10]}, jax {v.get('jax')}, {v.get('device')}", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("series", choices=sorted(SERIES))
    ap.add_argument("--openings", type=float, nargs="*", help="override the series' openings (b/D0)")
    ap.add_argument("--seeds", type=int, nargs="*", help="override the series' seeds")
    ap.add_argument("--out", type=Path, help="result file (default experiments/results/silo_<series>.json)")
    ap.add_argument("--set", dest="extra", action="append", default=[], metavar="KEY=VALUE",
                    help="further config overrides for every member")
    args = ap.parse_args(argv)
    from jaxdem.api import versions
    spec = SERIES[args.series]
    openings, seeds = args.openings or spec["openings"], args.seeds or spec["seeds"]
    t0 = time.perf_counter()
    members = []
    total = len(openings) * len(seeds)
    # one fresh process per member (spawned: no JAX state is inherited), one at a time
    pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"), max_tasks_per_child=1)
    with pool:
        jobs = [pool.submit(run_member, b, seed, spec["overrides"] + args.extra) for b in openings for seed in seeds]
        for (b, seed), job in zip([(b, seed) for b in openings for seed in seeds], jobs):
            m = job.result()
            members.append(m)
            print(f"[{len(members)}/{total}] b/D0 {b:g} seed {seed}: {m['outcome']}, {m['discharged']} out, "
                  f"W {m['mass_flow_rate']:.3g} kg/(s m), phi {m['solid_fraction']:.3f}, "
                  f"{m['wall_time_s']:.0f} s (compile {m['compile_time_s']:.0f} s)", flush=True)
    fit = fit_beverloo(members) if args.series == "beverloo" else fit_jamming(members)
    data = {"series": args.series, "base_config": str(BASE.relative_to(ROOT)), "overrides": spec["overrides"] + args.extra,
            "command": f".venv/bin/python experiments/silo_series.py {args.series}", "members": members, "fit": fit,
            "wall_time_s": time.perf_counter() - t0, "versions": versions(),
            "date": datetime.now(timezone.utc).isoformat(timespec="seconds")}
    out = args.out or RESULTS / f"silo_{args.series}.json"
    out.write_text(json.dumps(data, indent=1))
    draw(args.series, data, out.with_suffix(".png"))
    print(json.dumps(fit, indent=1))
    print("wrote", out, out.with_suffix(".png"))


if __name__ == "__main__":
    main()
