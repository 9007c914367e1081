"""The tables of README.md and docs/*.md, printed from the committed result files.

Every table of measured numbers in the README and in docs/ is a block printed by this
script from ``experiments/results/`` (HDF5 summaries, JSON, JSONL, the pair-time lines),
never typed by hand:

    .venv/bin/python experiments/docs_tables.py             # every block, with the file it belongs to
    .venv/bin/python experiments/docs_tables.py lab_table_2d perf_peers   # some blocks
    .venv/bin/python experiments/docs_tables.py --list      # block names and files

After a rerun of an experiment, paste the printed block (its first line is an HTML comment
naming the block) over the old one. ``tests/test_docs.py`` checks that each block appears
unchanged in its file and, independently of the formatting, that every number of the
Table I/II rows equals the HDF5 summary's value rounded as printed.

No simulation runs here and nothing imports JAX: only h5py, json and the standard library.
"""
from __future__ import annotations

import argparse
import json
import math
import re
import statistics
import sys
import tomllib
from pathlib import Path

import h5py
import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
RESULTS = HERE / "results"
RES = "experiments/results"  # as cited from the repository root

# Table I (2D) and Table II (3D) of the reference paper (the same numbers as reproduce_tables.PAPER).
PAPER = {
    "biaxial_2d_dense": {"isotropic_stress_pa": 550e3, "initial_void_ratio": 0.197, "initial_coordination_number": 3.774},
    "biaxial_2d_loose": {"isotropic_stress_pa": 535e3, "initial_void_ratio": 0.25, "initial_coordination_number": 3.162},
    "triaxial_3d_dense": {"isotropic_stress_pa": 76e3, "initial_void_ratio": 0.64, "initial_coordination_number": 5.05},
    "triaxial_3d_loose": {"isotropic_stress_pa": 70e3, "initial_void_ratio": 0.73, "initial_coordination_number": 4.25},
}
LAB = list(PAPER)
LABEL = {
    "biaxial_2d_dense": ("Table I, dense", "2D biaxial test, 1000 discs (paper §3)"),
    "biaxial_2d_loose": ("Table I, loose", "2D biaxial test, 1000 discs (paper §3)"),
    "triaxial_3d_dense": ("Table II, dense", "3D triaxial test, 1000 spheres (paper §4)"),
    "triaxial_3d_loose": ("Table II, loose", "3D triaxial test, 1000 spheres (paper §4)"),
}


# ---------------------------------------------------------------------------------------------
# reading the result files

def summary(name: str) -> dict:
    """The ``summary`` attribute (JSON) of experiments/results/<name>.h5."""
    with h5py.File(RESULTS / f"{name}.h5", "r") as f:
        s = f.attrs["summary"]
    return json.loads(s.decode() if isinstance(s, bytes) else s)


def config(name: str) -> dict:
    """The resolved TOML config stored with experiments/results/<name>.h5."""
    with h5py.File(RESULTS / f"{name}.h5", "r") as f:
        c = f.attrs["config"]
    return tomllib.loads(c.decode() if isinstance(c, bytes) else c)


def history(name: str, *keys: str) -> dict:
    with h5py.File(RESULTS / f"{name}.h5", "r") as f:
        return {k: f["history"][k][()] for k in keys}


def load_json(name: str) -> dict:
    return json.loads((RESULTS / name).read_text())


def pair_times() -> dict:
    """{'biaxial_2d_dense + biaxial_2d_loose': (date, seconds), ...} from pair_times.md."""
    out = {}
    pat = re.compile(r"Wall time of the pair (\S+ \+ \S+) \(.*?, (\d{4}-\d\d-\d\d \d\d:\d\d)\): (\d+) s\.")
    for line in (RESULTS / "pair_times.md").read_text().splitlines():
        m = pat.match(line.strip())
        if m:
            out[m.group(1)] = (m.group(2), int(m.group(3)))
    return out


# ---------------------------------------------------------------------------------------------
# formatting

def fmt(value: float, decimals: int) -> str:
    return f"{value:.{decimals}f}"


_SUP = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")


def sci(x: float, digits: int = 2) -> str:
    """1.23 × 10⁷"""
    if x == 0:
        return "0"
    e = int(math.floor(math.log10(abs(x))))
    m = x / 10 ** e
    if round(m, digits) >= 10:
        m, e = m / 10, e + 1
    return f"{m:.{digits}f} × 10{str(e).translate(_SUP)}"


def date_of(text: str) -> str:
    """'2026-12-15T03:35:29+00:00' -> '2026-12-15 03:35'"""
    return text.replace("T", " ")[:16]


def marker(name: str) -> str:
    return f"<!-- experiments/docs_tables.py {name} -->"


def table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def span(values, decimals: int) -> str:
    """'a–b', or 'a' when both ends print the same."""
    lo, hi = fmt(min(values), decimals), fmt(max(values), decimals)
    return lo if lo == hi else f"{lo}–{hi}"


def ms(x: float) -> str:
    return f"{x:,.0f}" if x >= 100 else f"{x:.3g}"


def versions_line(v: dict) -> str:
    return (f"jaxdem {v['jaxdem']}, jax {v['jax']}, jax-md {v['jax_md']}, Python {v['python']}, "
            f"{v['machine']} {v['device']}")


# ---------------------------------------------------------------------------------------------
# Tables I and II. The numbers of a row, as (what, value, decimals): the formatting below and
# tests/test_docs.py both use these lists; the values come from the HDF5 summary (and PAPER).

def lab_row_values(name: str, s: dict) -> list[tuple[str, float, int]]:
    """The numbers of a full Table I/II row (docs/laboratory.md), in the order printed."""
    p = PAPER[name]
    return [
        ("isotropic stress (kPa)", s["isotropic_stress_pa"] / 1e3, 1),
        ("paper isotropic stress (kPa)", p["isotropic_stress_pa"] / 1e3, 0),
        ("e0", s["initial_void_ratio"], 3),
        ("paper e0", p["initial_void_ratio"], 3),
        ("Z", s["initial_coordination_number"], 3),
        ("paper Z", p["initial_coordination_number"], 3),
        ("Z without rattlers", s["initial_coordination_number_no_rattlers"], 3),
        ("peak friction angle (deg)", s["peak_friction_angle_deg"], 1),
        ("residual friction angle (deg)", s["residual_friction_angle_deg"], 1),
        ("axial strain at peak", s["axial_strain_at_peak"], 3),
        ("final void ratio", s["final_void_ratio"], 3),
        ("max unbalanced-force index in shear", s["max_unbalanced_force_index"], 3),
        ("wall time (s)", s["wall_time_s"], 0),
    ]


LAB_HEADER = ["test", "isotropic stress (kPa) ours / paper", "e0 ours / paper", "Z ours / paper (no rattlers)",
              "peak φ (°)", "residual φ (°)", "ε1 at peak", "final e", "max UFI (shear)", "wall time (s)"]


def lab_row(name: str, s: dict) -> str:
    v = [fmt(x, d) for _, x, d in lab_row_values(name, s)]
    cells = [name, f"{v[0]} / {v[1]}", f"{v[2]} / {v[3]}", f"{v[4]} / {v[5]} ({v[6]})", *v[7:]]
    return "| " + " | ".join(cells) + " |"


def overview_values(name: str, s: dict) -> tuple[list[tuple[str, float, int]], list[tuple[str, float, int]]]:
    """The numbers of a README results row: (ours, paper), in the order printed."""
    p = PAPER[name]
    ours = [("e0", s["initial_void_ratio"], 3), ("Z", s["initial_coordination_number"], 3),
            ("isotropic stress (kPa)", s["isotropic_stress_pa"] / 1e3, 1),
            ("peak friction angle (deg)", s["peak_friction_angle_deg"], 1),
            ("residual friction angle (deg)", s["residual_friction_angle_deg"], 1)]
    paper = [("paper e0", p["initial_void_ratio"], 3), ("paper Z", p["initial_coordination_number"], 3),
             ("paper isotropic stress (kPa)", p["isotropic_stress_pa"] / 1e3, 0)]
    return ours, paper


def overview_lab_row(name: str, s: dict) -> list[str]:
    ours, paper = overview_values(name, s)
    o = [fmt(x, d) for _, x, d in ours]
    q = [fmt(x, d) for _, x, d in paper]
    label, what = LABEL[name]
    return [label, f"{what}: prepared state, then shear",
            f"e₀ {o[0]}, Z {o[1]}, σ₀ {o[2]} kPa; peak φ {o[3]}°, residual φ {o[4]}°",
            f"e₀ {q[0]}, Z {q[1]}, σ₀ {q[2]} kPa", f"`jaxdem run configs/{name}.toml`",
            f"[curves]({RES}/{name}_curves.png)"]


# ---------------------------------------------------------------------------------------------
# README

def readme_results() -> str:
    acc = load_json("accuracy.json")
    pts = {(p["precision"], p["dt_factor"]): p for p in acc["part_a"]["points"]}
    worst = {f: max(abs(pts[("float64", f)][k]) for k in ("err_contact_time", "err_peak_overlap", "err_peak_force",
                                                            "err_restitution_e1", "err_restitution_e05", "err_dv_t"))
             for f in (0.1, 0.2)}
    lat = load_json("peers_jaxdem_liggghts_lammps_yade.json")
    ran = load_json("peers_random_jaxdem_liggghts_lammps_yade.json")
    rate = lambda d, code: next(r for r in d["rows"] if r["code"] == code)["particle_steps_per_s"]
    rows = [["quickstart", "a 300-disc version of the Table I dense test",
             "its summary JSON, printed on stdout (not a committed result)", "—",
             "`jaxdem run configs/quickstart.toml`", "—"]]
    rows += [overview_lab_row(n, summary(n)) for n in LAB]
    for names in (("friction_sweep_2d",), ("friction_sweep_3d_free", "friction_sweep_3d_blocked")):
        names = tuple(n for n in names if (RESULTS / f"{n}.h5").exists())
        if names:
            rows.append(sweep_overview_row(names))
    if (RESULTS / "true_triaxial_3d.h5").exists():
        rows.append(true_triaxial_overview_row("true_triaxial_3d"))
    if any((RESULTS / f"{silo_name(b, w)}.h5").exists() for b, w in SILO_CASES):
        rows.append(silo_overview_row())
    if recoveries():
        rows.append(calibration_overview_row())
    rows.append(["analytic impacts", "Hertz normal impact, restitution, Mindlin/Coulomb oblique impact against "
                 "their closed forms",
                 f"worst relative error {100 * worst[0.1]:.2f} % at `dt_factor` 0.1, {100 * worst[0.2]:.1f} % at "
                 "the explicit-scene default 0.2", "analytic solution",
                 "`.venv/bin/python experiments/bench_accuracy.py`", f"[error vs cost]({RES}/accuracy.png)"])
    rows.append(["speed against peers", f"8,000 Hertz–Mindlin spheres, 2 cores, float64; particle-steps/s, "
                 f"median of {lat['meta']['rounds']} rounds (lattice / random packing)",
                 f"{sci(rate(lat, 'jaxdem'))} / {sci(rate(ran, 'jaxdem'))}",
                 f"LIGGGHTS {sci(rate(lat, 'liggghts'))} / {sci(rate(ran, 'liggghts'))}, "
                 f"LAMMPS {sci(rate(lat, 'lammps'))} / {sci(rate(ran, 'lammps'))}, "
                 f"YADE {sci(rate(lat, 'yade'))} / {sci(rate(ran, 'yade'))}",
                 "`.venv/bin/python experiments/bench_peers.py --rounds 2 --only jaxdem liggghts lammps yade` "
                 "(and `--scene random`)", f"[peers]({RES}/peers_jaxdem_liggghts_lammps_yade.png)"])
    if (RESULTS / "throughput_1e7_f64.json").exists():
        big = load_json("throughput_1e7_f64.json")["rows"][0]
        builds = {(r["n"], r["neighbor_build"]): r for name, _, rows in build_parts() if "random" not in name
                  for r in rows}
        mb = {b: builds[(1_000_000, b)]["peak_rss_mb"] for b in ("jax_md", "binned")}
        rows.append(["scale", "the periodic lattice of the peer benchmark, 3D, float64, 2 cores, 23.5 GiB",
                     f"{big['n'] / 1e6:.1f} million spheres: peak {big['peak_rss_mb'] / 1024:.1f} GiB, "
                     f"{big['ms_per_step'] / 1e3:.1f} s/step; 10⁶: {mb['binned'] / 1024:.1f} GiB",
                     f"10⁶ on jax-md's neighbor build: {mb['jax_md'] / 1024:.1f} GiB",
                     "`.venv/bin/python experiments/bench_throughput.py --dims 3 --sizes 10000000 --precisions float64 "
                     "--builds binned`", f"[builds]({RES}/throughput_builds.png)"])
    return table(["experiment", "what it reproduces", "ours", "paper / analytic / peers", "command", "figure"], rows)


# ---------------------------------------------------------------------------------------------
# docs/laboratory.md

def _lab_table(names) -> str:
    return "\n".join(["| " + " | ".join(LAB_HEADER) + " |", "|" + "---|" * len(LAB_HEADER)]
                     + [lab_row(n, summary(n)) for n in names])


def lab_table_2d() -> str:
    return _lab_table(LAB[:2])


def lab_table_3d() -> str:
    return _lab_table(LAB[2:])


def _shear_index(s: dict) -> int:
    return next(st["index"] for st in s["stages"] if st["kind"] == "shear")


def lab_after_shear() -> str:
    rows = []
    for n in LAB:
        s = summary(n)
        h = history(n, "stage", "sliding_ratio")
        sr = h["sliding_ratio"][h["stage"] == _shear_index(s)]
        tail = sr[int(0.8 * len(sr)):]
        rows.append([n, fmt(s["final_axial_strain"], 3), f"{100 * s['final_volumetric_strain']:+.1f}",
                     fmt(s["final_void_ratio"], 3), fmt(s["final_coordination_number"], 2),
                     f"{sr[0]:.3f}", f"{sr.mean():.3f}", f"{tail.mean():.3f}"])
    return table(["test", "final ε1", "final ε_v (%)", "final e", "final Z",
                  "sliding ratio: first shear record", "mean over shear", "mean over the last 20 %"], rows)


def _target(st: dict) -> str:
    if st["kind"] == "compaction":
        if "target_stress" in st:
            return f"servo to σ = {st['target_stress'] / 1e3:g} kPa"
        return f"shrink to e = {st['target_void_ratio']:g}"
    if st["kind"] == "equilibrate":
        return f"until UFI < {st.get('unbalanced_force_tol', 0):g}"
    if st["kind"] == "shear":
        return f"to ε1 = {st['axial_strain']:g} along axis {st.get('axis', 0)}, lateral stress held"
    if st["kind"] == "unload":
        return "back to the isotropic state"
    return ""


def lab_protocol(name: str) -> str:
    c, s = config(name), summary(name)
    rows = []
    friction = c["materials"][c["sample"]["material"]]["friction"]
    for st, done in zip(c["stages"], s["stages"]):
        friction = st.get("friction", friction)
        rate = st.get("strain_rate")
        rows.append([str(done["index"] + 1), st["kind"], f"{friction:g}", "—" if rate is None else f"{rate:g}",
                     _target(st), f"{done['steps']:,}", f"{done['wall_time_s']:.1f}",
                     f"{done['final_void_ratio']:.4f}", "yes" if done["reached"] else "**no**"])
    return table(["stage", "kind", "friction", "strain rate (1/s)", "goal", "steps", "wall (s)", "e at the end",
                  "reached"], rows)


def lab_protocol_biaxial_2d_dense() -> str:
    return lab_protocol("biaxial_2d_dense")


def lab_protocol_biaxial_2d_loose() -> str:
    return lab_protocol("biaxial_2d_loose")


def lab_protocol_triaxial_3d_dense() -> str:
    return lab_protocol("triaxial_3d_dense")


def lab_protocol_triaxial_3d_loose() -> str:
    return lab_protocol("triaxial_3d_loose")


def _inertial_number(c: dict, s: dict) -> tuple[float, float]:
    """Shear rate and I = rate d sqrt(rho / p), d the number-mean diameter, p the isotropic stress."""
    shear = next(st for st in c["stages"] if st["kind"] == "shear")
    d = float(np.dot(c["sample"]["diameters"], c["sample"]["number_fractions"]))
    rho = c["materials"][c["sample"]["material"]]["density"]
    return shear["strain_rate"], shear["strain_rate"] * d * math.sqrt(rho / s["isotropic_stress_pa"])


def lab_quasi_static() -> str:
    rows = []
    for n in [LAB[0], LAB[0] + "_half_rate", LAB[1], LAB[2], LAB[2] + "_half_rate", LAB[3]]:
        s, c = summary(n), config(n)
        rate, inertial = _inertial_number(c, s)
        rows.append([n, f"{rate:g}", sci(inertial, 1), f"{100 * s['mean_unbalanced_force_index']:.2f}",
                     f"{100 * s['max_unbalanced_force_index']:.2f}", f"{100 * s['lateral_stress_mean_deviation']:.2f}",
                     f"{s['peak_friction_angle_deg']:.2f}", f"{s['residual_friction_angle_deg']:.2f}"])
    return table(["test", "shear rate (1/s)", "inertial number I", "mean UFI in shear (%)", "max UFI in shear (%)",
                  "lateral stress off target, mean (%)", "peak φ (°)", "residual φ (°)"], rows)


def lab_half_rate() -> str:
    lines = []
    for n in (LAB[0], LAB[2]):
        full, half = summary(n), summary(n + "_half_rate")
        d = half["peak_friction_angle_deg"] - full["peak_friction_angle_deg"]
        r = half["residual_friction_angle_deg"] - full["residual_friction_angle_deg"]
        lines.append(f"- `{n}` at half the shear rate: peak φ {half['peak_friction_angle_deg']:.2f}° against "
                     f"{full['peak_friction_angle_deg']:.2f}° ({d:+.2f}°), residual φ "
                     f"{half['residual_friction_angle_deg']:.2f}° against {full['residual_friction_angle_deg']:.2f}° "
                     f"({r:+.2f}°).")
    return "\n".join(lines)


def lab_seeds() -> str:
    d = load_json("prep_seeds.json")
    rows = []
    for n in LAB:
        rs = sorted((r for r in d["rows"] if r["config"] == n), key=lambda r: r["seed"])
        e = np.array([r["void_ratio"] for r in rs])
        z = np.array([r["coordination_number"] for r in rs])
        rows.append([n, ", ".join(str(r["seed"]) for r in rs), ", ".join(f"{x:.4f}" for x in e),
                     f"{e.mean():.4f} ± {e.std(ddof=1):.4f}", f"{PAPER[n]['initial_void_ratio']:.3f}",
                     f"{z.min():.2f}–{z.max():.2f}", f"{PAPER[n]['initial_coordination_number']:.3f}"])
    m = d["meta"]
    return (table(["config", "seeds", "e0 per seed", "e0 mean ± sd", "paper e0", "Z range", "paper Z"], rows)
            + f"\n\nSource: `{RES}/prep_seeds.json` (run {date_of(m['date'])}, {m['machine']}, {m['cpus']} CPUs, "
              f"Python {m['python']}).")


def _probe_rows(path: str) -> list[dict]:
    return [json.loads(line) for line in (RESULTS / path).read_text().splitlines() if line.strip()]


def lab_probes() -> str:
    out = []
    for dim, path in ((2, "compaction_friction_probe_2d.jsonl"), (3, "compaction_friction_probe_3d.jsonl")):
        rows = []
        for r in sorted(_probe_rows(path), key=lambda r: r["mu"]):
            stress = r.get("target_stress") or float(np.mean(r["stress"]))
            rows.append([f"{dim}D", f"{r['mu']:g}", f"{r['e']:.3f}", f"{r['Z']:.2f}", f"{r['Znr']:.2f}",
                         f"{stress / 1e3:.0f}"])
        out.append((path, rows))
    body = table(["cell", "compaction friction μ", "e at the target stress", "Z", "Z without rattlers",
                  "stress (kPa)"], out[0][1] + out[1][1])
    return body + f"\n\nSources: `{RES}/{out[0][0]}`, `{RES}/{out[1][0]}` (preparation stages only)."


# ---------------------------------------------------------------------------------------------
# docs/performance.md

def perf_lab() -> str:
    rows = []
    for n in [LAB[0], LAB[1], LAB[0] + "_half_rate", LAB[2], LAB[3], LAB[2] + "_half_rate"]:
        s = summary(n)
        shear = next(st for st in s["stages"] if st["kind"] == "shear")
        rows.append([n, f"{s['steps']:,}", f"{s['wall_time_s']:.0f}", f"{s['total_wall_time_s']:.0f}",
                     f"{shear['wall_time_s']:.1f}", f"{1e3 * shear['wall_time_s'] / shear['steps']:.3f}",
                     sci(s["particle_steps_per_s"])])
    v = summary(LAB[0])["versions"]
    pt = pair_times()
    lines = [f"- pair {k}: **{sec} s** ({date})" for k, (date, sec) in pt.items()]
    return (table(["test", "steps", "stages (s)", "run with set-up (s)", "shear stage (s)", "shear ms/step",
                   "particle-steps/s"], rows)
            + "\n\nWhole processes, two at a time (one per core), start-up, compiling and figures included "
              f"(`{RES}/pair_times.md`):\n\n" + "\n".join(lines)
            + f"\n\nVersions (from the HDF5 summaries): {versions_line(v)}.")


def perf_rebuilds() -> str:
    rows = []
    for n in LAB:
        s = summary(n)
        h = history(n, "stage", "neighbor_rebuilds", "step")
        cells = [n]
        for st in s["stages"]:
            if st["kind"] != "shear":
                continue
            m = h["stage"] == st["index"]
            rebuilds = int(h["neighbor_rebuilds"][m][-1] - h["neighbor_rebuilds"][m][0])
            steps = int(h["step"][m][-1] - h["step"][m][0])
            cells += [f"{rebuilds}", f"{steps:,}", f"{steps / max(rebuilds, 1):,.0f}"]
        total = int(h["neighbor_rebuilds"][-1])
        cells += [f"{total}", f"{s['steps'] / max(total, 1):,.0f}"]
        rows.append(cells)
    return table(["test", "rebuilds in shear", "shear steps recorded", "steps per rebuild in shear",
                  "rebuilds in the whole test", "steps per rebuild, whole test"], rows)


def _throughput_rows(d: dict) -> list[list[str]]:
    rows = []
    for r in d["rows"]:
        rows.append([f"{r['dim']}D", f"{r['n']:,}", r["precision"], f"{r['compile_s']:.1f}", f"{r['ms_per_step']:.3g}",
                     f"{r['particle_steps_per_s'] / 1e6:.2f}", f"{r['contact_steps_per_s'] / 1e6:.2f}",
                     f"{ms(r['rebuild_ms'])} ({r['rebuild_ms'] / r['ms_per_step']:.0f})", f"{r['peak_rss_mb']:,.0f}"])
    return rows


THROUGHPUT_HEADER = ["dim", "N", "precision", "compile (s)", "ms/step", "M particle-steps/s", "M contact-steps/s",
                     "one rebuild, ms (steps)", "peak RSS (MB)"]


def _throughput_source(path: str, d: dict) -> str:
    m = d["meta"]
    return (f"`{RES}/{path}` ({date_of(m['date'])}, {m['machine']}, {m['cpus']} CPUs, Python {m['python']}, "
            f"jax {m['jax']}, {m['device']})")


def perf_throughput() -> str:
    a, b = load_json("throughput_fused.json"), load_json("throughput_fused_1e6.json")
    rows = _throughput_rows(a) + _throughput_rows(b)
    rows.sort(key=lambda r: (r[0], int(r[1].replace(",", "")), r[2] != "float64"))
    return (table(THROUGHPUT_HEADER, rows) + "\n\nSources: " + _throughput_source("throughput_fused.json", a)
            + "; N = 10⁶: " + _throughput_source("throughput_fused_1e6.json", b) + ".")


def build_parts() -> list:
    """The neighbor-build benchmark's files and their rows: the binned build on the lattice
    (throughput_builds.json), jax-md's (the jax_md rows of throughput_builds_jax_md.json, an older
    run: jax-md's build at 10⁶ needs most of the machine's memory) and the binned build on the dense
    random packing (throughput_random_1e6.json), each ``(name, json, rows)``."""
    parts = []
    for name, build in (("throughput_builds.json", None), ("throughput_builds_jax_md.json", "jax_md"),
                        ("throughput_random_1e6.json", None)):
        if (RESULTS / name).exists():
            d = load_json(name)
            parts.append((name, d, [r for r in d["rows"] if build is None or r["neighbor_build"] == build]))
    return parts


def perf_builds() -> str:
    """The two neighbor builds side by side (bench_throughput.py --builds jax_md binned), and the
    binned build on the dense random packing (--scene random) when its result file is there."""
    parts = [(name, d) for name, d, _ in build_parts()]
    rows = []
    for _, _, part_rows in build_parts():
        for r in sorted(part_rows, key=lambda r: (r["dim"], r["n"], r["precision"], r["neighbor_build"])):
            rows.append([r.get("scene", "lattice"), f"{r['dim']}D", f"{r['n']:,}", r["precision"], r["neighbor_build"],
                         f"{r['build_s']:.1f}", f"{r['ms_per_step']:.3g}", f"{r['particle_steps_per_s'] / 1e6:.2f}",
                         f"{ms(r['rebuild_ms'])} ({r['rebuild_ms'] / r['ms_per_step']:.1f})",
                         f"{r['peak_rss_mb']:,.0f}", f"{r['peak_rss_mb'] * 1024 / r['n']:,.1f}"])
    sources = []
    for name, part in parts:
        git = part["meta"].get("git", {})
        sources.append(f"{_throughput_source(name, part)}; {part['meta'].get('cpu_model', '')}; "
                       f"commit {str(git.get('commit'))[:10]} (dirty: {git.get('dirty')})")
    return (table(["scene", "dim", "N", "precision", "build", "scene set-up (s)", "ms/step", "M particle-steps/s",
                   "one rebuild, ms (steps)", "peak RSS (MiB)", "KiB per particle"], rows)
            + "\n\nSources: " + "; ".join(sources) + ".")


def perf_precision() -> str:
    """float32 against float64 (bench_throughput.py --rounds 3): median time per step of each
    precision and the float64/float32 ratio of each round, run round after round."""
    d = load_json("throughput_precision.json")
    med = {}
    for r in d["rows"]:
        med.setdefault((r["dim"], r["n"], r["precision"]), []).append(r["ms_per_step"])
    rows = []
    for q in d["precision_ratios"]:
        t64, t32 = (sorted(med[(q["dim"], q["n"], p)]) for p in ("float64", "float32"))
        rows.append([f"{q['dim']}D", f"{q['n']:,}", f"{t64[(len(t64) - 1) // 2]:.3g}", f"{t32[(len(t32) - 1) // 2]:.3g}",
                     f"{q['median']:.2f}", span(q["per_round"], 2)])
    git = d["meta"].get("git", {})
    return (table(["dim", "N", "float64 ms/step", "float32 ms/step", "float64/float32", "per round"], rows)
            + f"\n\nSource: {_throughput_source('throughput_precision.json', d)}; {d['meta'].get('cpu_model', '')}; "
              f"commit {str(git.get('commit'))[:10]} (dirty: {git.get('dirty')}); {d['meta']['rounds']} rounds, "
              "medians.")


def perf_precision_split() -> str:
    """Where float32 pays (profile_precision.py): the step, its fused pair pass, the rest of the step,
    and loop 2 of the pair pass alone, float64 and float32 medians and their ratio."""
    d = load_json("profile_precision.json")
    parts = (("step_us", "step"), ("pair_pass_us", "pair pass"), ("rest_us", "rest of the step"),
             ("loop2_us", "loop 2 alone, 1 thread"))
    rows = []
    for e in d["table"]:
        row = [f"{e['dim']}D", f"{e['n']:,}"]
        for key, _ in parts:
            c = e[key]
            row.append(f"{c['float64']:,.0f} / {c['float32']:,.0f} ({c['ratio']:.2f}×)")
        rows.append(row)
    m, git = d["meta"], d["meta"].get("git", {})
    return (table(["dim", "N"] + [f"{label}: µs, float64 / float32" for _, label in parts], rows)
            + f"\n\nSource: `experiments/results/profile_precision.json` ({m['date'].replace('T', ' ')}, "
              f"{m['machine']}, {m['cpus']} CPUs, Python {m['python']}, jax {m['jax']}); {m.get('cpu_model', '')}; "
              f"commit {str(git.get('commit'))[:10]} (dirty: {git.get('dirty')}); {m['rounds']} rounds, medians.")


def perf_startup() -> str:
    """Start-up of a whole `jaxdem run` process (bench_startup.py): medians per case and part."""
    d = load_json("startup.json")
    m, git = d["meta"], d["meta"].get("git", {})
    names = {"cold": "first run on the machine (no cache)",
             "cold_serial": "the same, the fused pass's driver compiled in the process (no helper)",
             "first": "first run of this scene (Numba's cache warm)", "second": "every later run (both caches warm)"}
    parts = ("imports_s", "config_s", "setup_s", "compile_s", "run_s", "rest_s")
    rows = []
    for case in [c for c in names if c in d["medians"]]:
        med = d["medians"][case]
        walls = [r["wall_s"] for r in d["rows"] if r["case"] == case]
        rows.append([names[case], f"{med['wall_s']:.1f}", span(walls, 1)] + [f"{med[p]:.1f}" for p in parts])
    return (table(["case", "whole process (s)", "per round", "imports", "config", "scene set-up", "compile",
                   f"run ({m['steps']} steps)", "write, exit"], rows)
            + f"\n\nSource: `experiments/results/startup.json` ({m['date'].replace('T', ' ')}, {m['machine']}, "
              f"{m['cpus']} CPUs, Python {m['python']}, jax {m['jax']}); {m.get('cpu_model', '')}; commit "
              f"{str(git.get('commit'))[:10]} (dirty: {git.get('dirty')}); {m['rounds']} rounds, medians; the parts "
              "in seconds.")


def perf_1e7() -> str:
    """Ten million spheres (bench_throughput.py --sizes 10000000, binned build), float32 and float64."""
    rows, sources = [], []
    for name in ("throughput_1e7.json", "throughput_1e7_f64.json", "throughput_random_1e7.json",
                 "throughput_random_1e7_f64.json"):
        if not (RESULTS / name).exists():
            continue
        d = load_json(name)
        for r in d["rows"]:
            rows.append([r.get("scene", "lattice"), f"{r['dim']}D", f"{r['n']:,}", r["precision"], r["neighbor_build"],
                         f"{r['build_s']:.0f}",
                         f"{r['compile_s']:.1f}", f"{r['ms_per_step'] / 1e3:.2f}",
                         f"{r['particle_steps_per_s'] / 1e6:.2f}",
                         f"{r['rebuild_ms'] / 1e3:.1f} ({r['rebuild_ms'] / r['ms_per_step']:.1f})",
                         f"{r['peak_rss_mb'] / 1024:.1f}", f"{r['peak_rss_mb'] * 1024 / r['n']:,.2f}"])
        git = d["meta"].get("git", {})
        sources.append(f"{_throughput_source(name, d)}; {d['meta'].get('cpu_model', '')}; commit "
                       f"{str(git.get('commit'))[:10]} (dirty: {git.get('dirty')})")
    return (table(["scene", "dim", "N", "precision", "build", "scene set-up (s)", "compile (s)", "s/step",
                   "M particle-steps/s", "one rebuild, s (steps)", "peak RSS (GiB)", "KiB per particle"], rows)
            + "\n\nSources: " + "; ".join(sources) + ".")


def perf_throughput_xla() -> str:
    d = load_json("throughput.json")
    return table(THROUGHPUT_HEADER, _throughput_rows(d)) + "\n\nSource: " + _throughput_source("throughput.json", d) + "."


def perf_features() -> str:
    d = load_json("features.json")
    by = {(r["dim"], r["case"]): r for r in d["rows"]}
    cases = [r["case"] for r in d["rows"] if r["dim"] == 3]
    rows = []
    for c in cases:
        cells = [c]
        for dim in (3, 2):
            r = by[(dim, c)]
            if not r.get("implemented", True):
                cells += ["2D only" if r.get("note", "").startswith("2D only") else "not implemented", "—"]
                continue
            rel = r["relative_to_baseline"] - 1
            cells += [f"{r['ms_per_step']:.3f}", "—" if c == "baseline" else f"{100 * rel:+.0f} %"]
        rows.append(cells)
    m = d["meta"]
    n3 = next(r["n"] for r in d["rows"] if r["dim"] == 3)
    n2 = next(r["n"] for r in d["rows"] if r["dim"] == 2)
    git = m["git"]["commit"][:7] + (" with uncommitted changes" if m["git"]["dirty"] else "")
    return (table(["case", f"3D, {n3:,} spheres: ms/step", "vs baseline", f"2D, {n2:,} discs: ms/step",
                   "vs baseline"], rows)
            + f"\n\nSource: `{RES}/features.json` ({date_of(m['date'])}, commit {git}, {m['machine']}, "
              f"{m['cpus']} CPUs, {versions_line(m['versions'])}; median of {m['repeats']} interleaved repeats of "
              f"{m['steps_per_call']} steps, load average {m['load_average_start'][0]:.2f} → "
              f"{m['load_average_end'][0]:.2f}).")


PEER_FILES = [("lattice", "peers_jaxdem_liggghts_lammps_yade.json"),
              ("random", "peers_random_jaxdem_liggghts_lammps_yade.json"),
              ("lattice", "peers_jaxdem_liggghts_lammps.json"),
              ("random", "peers_random_jaxdem_liggghts_lammps.json")]
PEERS = [("liggghts", "LIGGGHTS"), ("lammps", "LAMMPS"), ("yade", "YADE")]


def perf_peers() -> str:
    rows = []
    versions = {}
    for scene, path in PEER_FILES:
        d = load_json(path)
        by = {r["code"]: r for r in d["rows"]}
        cells = [scene, f"{date_of(d['meta']['date'])} (`{RES}/{path}`)", str(d["meta"]["rounds"]),
                 sci(by["jaxdem"]["particle_steps_per_s"])]
        cells += [sci(by[c]["particle_steps_per_s"]) if c in by else "—" for c, _ in PEERS]
        cells += [", ".join(f"{x:.2f}" for x in by[c]["jaxdem_over_peer_rounds"]) if c in by else "—"
                  for c, _ in PEERS]
        cpp = [r["contacts_per_particle"] for r in d["rows"]]
        pr = [r["pressure_over_reference"] for r in d["rows"]]
        cells.append(f"{span(cpp, 3)}, {span(pr, 4)}")
        rows.append(cells)
        for r in d["rows"]:
            versions[r["code"]] = r.get("debian_package", r.get("version"))
            if "mpi" in r:
                versions["mpi"] = r["mpi"]
        machine = d["meta"]["machine"]
        git = d["meta"]["jaxdem_git"]
        rows[-1][1] += f", jaxdem {git[:7]}{' with local changes' if git.endswith('+dirty') else ''}"
    header = ["scene", "run", "rounds", "jaxdem", "LIGGGHTS", "LAMMPS", "YADE", "× LIGGGHTS per round",
              "× LAMMPS per round", "× YADE per round", "contacts/particle, p/p_ref (all codes)"]
    return (table(header, rows)
            + f"\n\nMachine: {machine['model_name']}, {machine['cpus']} cores, {machine['memory_gib']} GiB, "
              f"{machine['platform']}. Versions: {versions['jaxdem']}; LIGGGHTS {versions['liggghts']} (Debian); "
              f"LAMMPS {versions['lammps']} (Debian); YADE {versions['yade']} (Debian); {versions['mpi']}.")


NUMBERING_FILES = [("lattice", "shuffled", "peers_shuffled_jaxdem_jaxdem-input_liggghts_lammps.json"),
                   ("random", "shuffled", "peers_random_shuffled_jaxdem_jaxdem-input_liggghts_lammps.json"),
                   ("lattice", "row by row (x-major)", "peers_xmajor_jaxdem_jaxdem-input_liggghts_lammps.json")]


def perf_numbering() -> str:
    """Explicit scenes in the numbering they were given: jaxdem renumbered along space inside the
    engine (the default) and not (neighbors.order = "input"), beside the peers, per round."""
    rows = []
    for scene, numbering, path in NUMBERING_FILES:
        d = load_json(path)
        by = {r["code"]: r for r in d["rows"]}
        jx, given = by["jaxdem"], by["jaxdem-input"]
        per_round = [a / b for a, b in zip(jx["rounds_particle_steps_per_s"], given["rounds_particle_steps_per_s"])]
        git = d["meta"]["jaxdem_git"]
        rows.append([scene, numbering, f"{date_of(d['meta']['date'])} (`{RES}/{path}`), jaxdem {git[:7]}"
                     f"{' with local changes' if git.endswith('+dirty') else ''}", str(d["meta"]["rounds"]),
                     sci(jx["particle_steps_per_s"]), sci(given["particle_steps_per_s"]),
                     ", ".join(f"{x:.2f}" for x in per_round),
                     sci(by["liggghts"]["particle_steps_per_s"]), sci(by["lammps"]["particle_steps_per_s"]),
                     ", ".join(f"{x:.2f}" for x in by["liggghts"]["jaxdem_over_peer_rounds"]),
                     ", ".join(f"{x:.2f}" for x in by["lammps"]["jaxdem_over_peer_rounds"])])
        machine = d["meta"]["machine"]
    header = ["scene", "numbering given", "run", "rounds", "jaxdem (renumbered)", "jaxdem, given numbering",
              "renumbered / given per round", "LIGGGHTS", "LAMMPS", "× LIGGGHTS per round", "× LAMMPS per round"]
    return (table(header, rows)
            + f"\n\nSource: the result files named in each row; rates in particle-steps/s. Machine: {machine['model_name']}, {machine['cpus']} cores, "
              f"{machine['memory_gib']} GiB. LIGGGHTS and LAMMPS sort their atoms themselves (`atom_modify sort`, "
              f"their default).")


# ---------------------------------------------------------------------------------------------
# docs/validation.md

def val_impacts() -> str:
    a = load_json("accuracy.json")
    obl = {(r["precision"], r["dt_factor"], r["restitution"]): r for r in a["part_a"]["rows"]
           if r["target"] == "oblique_wall"}
    rows = []
    for p in sorted(a["part_a"]["points"], key=lambda p: (p["precision"] != "float64", p["dt_factor"])):
        o1, o5 = obl[(p["precision"], p["dt_factor"], 1.0)], obl[(p["precision"], p["dt_factor"], 0.5)]
        ob = lambda r: f"{max(r['err_dv_t'], r['err_dw'], key=abs):+.1e}"
        rows.append([f"{p['dt_factor']:g}", p["precision"],
                     f"{p['steps_per_contact_min']:.1f}–{p['steps_per_contact_max']:.1f}",
                     f"{p['err_contact_time']:+.1e}", f"{p['err_peak_overlap']:+.1e}", f"{p['err_peak_force']:+.1e}",
                     f"{p['err_restitution_e1']:+.1e}", f"{p['err_restitution_e05']:+.1e}", ob(o1), ob(o5)])
    env = a["environment"]
    return (table(["dt_factor", "precision", "steps per contact", "contact time", "peak overlap", "peak force",
                   "restitution e = 1", "restitution e = 0.5", "oblique Δv_t, Δω (e = 1)",
                   "oblique Δv_t, Δω (e = 0.5)"], rows)
            + f"\n\nSource: `{RES}/accuracy.json` (also `{RES}/accuracy.md`; {env['date']}, {env['machine']}, "
              f"{env['cpus']} CPUs, {versions_line(env['versions'])}).")


def val_triaxial() -> str:
    a = load_json("accuracy.json")
    b = a["part_b"]
    ref = next(v for v in b["variants"] if v["dt_factor"] == b["reference"]["dt_factor"]
               and v["strain_rate"] == b["reference"]["strain_rate"] and v["precision"] == b["reference"]["precision"]
               and v.get("replica") is None)
    best = b["median_ms_per_step"]
    rows = []
    for v in b["variants"]:
        tag = f"{v['dt_factor']:g}" + (f" (replica {v['replica']})" if v.get("replica") else "")
        tag += " (reference)" if v is ref else ""
        cost = v["steps"] * best[v["precision"]] / 1e3
        rows.append([tag, f"{v['strain_rate']:g}", v["precision"], f"{v['steps']:,}", f"{cost:.1f}",
                     f"{v['peak_friction_angle_deg'] - ref['peak_friction_angle_deg']:+.2f}",
                     f"{v['smoothed_peak_friction_angle_deg'] - ref['smoothed_peak_friction_angle_deg']:+.2f}",
                     f"{v['early_friction_angle_deg'] - ref['early_friction_angle_deg']:+.2f}",
                     f"{v['mean_unbalanced_force_index']:.3f}"])
    p = b["preparation"]
    sens = b["replicas"]["sensitivity"]
    return (table(["dt_factor", "strain rate (1/s)", "precision", "steps", "cost (s)", "Δ peak φ (°)",
                   "Δ smoothed peak φ (°)", "Δ pre-peak φ (°)", "mean UFI"], rows)
            + f"\n\nOne {b['n_particles']}-sphere sample of `{b['config']}` prepared once (e = {p['void_ratio']:.3f}, "
              f"Z = {p['coordination_number']:.2f}), sheared to {100 * b['axial_strain']:g} % axial strain; Δ against "
              f"the reference (dt_factor {b['reference']['dt_factor']:g}, {b['reference']['strain_rate']:g} s⁻¹, "
              f"{b['reference']['precision']}); cost = steps × the median ms/step of the precision. Replicas of the "
              f"default nudged by {b['replicas']['perturbation_fractional']:g} of the cell spread by "
              f"{sens['peak_friction_angle_deg']['range']:.2f}° (peak), "
              f"{sens['smoothed_peak_friction_angle_deg']['range']:.2f}° (smoothed peak) and "
              f"{sens['early_friction_angle_deg']['range']:.2f}° (pre-peak). Source: `{RES}/accuracy.json`.")


def _stability_source(d: dict, part: str) -> str:
    r = d["meta"]["runs"][part]
    git = r["git_commit"][:7] + (" with local changes" if r["git_dirty"] else "")
    return f"`{RES}/stability.json` (part `{part}`, {date_of(r['date'])}, commit {git})"


def val_stability_dt() -> str:
    d = load_json("stability.json")
    groups = {}
    for r in d["results"]["dt"]["rows"]:
        groups.setdefault((r["packing"], r["model"]), []).append(r)
    rows = []
    for (packing, model), rs in groups.items():
        rs.sort(key=lambda r: r["factor"])
        stable = [r["factor"] for r in rs if r["outcome"].startswith("stable")]
        grew = [r for r in rs if r["outcome"].startswith("completed")]
        stopped = [r for r in rs if r["outcome"] == "SimulationError"]
        warns = [r["factor"] for r in rs if r["api_warns"]]
        rows.append([packing, model, f"{rs[0]['median_overlap_d'] * 100:.1f}",
                     f"{min(stable):g}–{max(stable):g}",
                     ", ".join(f"{r['factor']:g} (energy up to {r['e_max_over_e0']:.2f} E₀)" for r in grew) or "—",
                     f"{min(r['factor'] for r in stopped):g}–{max(r['factor'] for r in stopped):g}, at step "
                     + "/".join(sorted({str(r['error_step']) for r in stopped})) if stopped else "—",
                     f"from {min(warns):g}" if warns else "—"])
    return (table(["packing", "contact law", "median overlap (% d)", "Δt / critical: stable, energy bounded",
                   "completed, energy grew (no guard)", "stopped by a guard", "`jaxdem.run` warns"], rows)
            + f"\n\nSource: {_stability_source(d, 'dt')}.")


def val_stability_impact() -> str:
    d = load_json("stability.json")
    imp = d["results"]["impact"]
    rows = []
    for r in imp["pair_rows"]:
        what = (f"pair, {r['relative_speed_m_s']:g} m/s" if r["kind"] == "speed"
                else f"pair at rest, initial overlap {100 * r['initial_overlap_d']:.0f} % d")
        if r["outcome"] == "SimulationError":
            res = "refused: " + r["message"].split(":")[0]
        else:
            res = f"{r['outcome']}, KE after / energy in = {r['ke_end_over_e_in']:.3f}, max overlap {100 * r['max_overlap_ratio']:.1f} % d"
        rows.append([what, res])
    for r in imp["wall_rows"]:
        what = f"sphere on a wall, {r['relative_speed_m_s']:g} m/s"
        res = ("refused: " + r["message"].split(":")[0] if r["outcome"] == "SimulationError"
               else f"{r['outcome']}, v_out/v_in = {r['v_out_over_v_in']:.4f}")
        rows.append([what, res])
    return table(["case", "outcome"], rows) + f"\n\nSource: {_stability_source(d, 'impact')}."


def val_stability_compaction() -> str:
    d = load_json("stability.json")
    c = d["results"]["compaction"]
    rows = []
    for r in c["rows"]:
        codes = ", ".join(str(x["code"]) for x in r["reallocations"])
        rows.append([f"{r['dim']}D", str(r["n"]), f"{r['phi0']:g} → {r['phi1']:g}", f"{r['steps']:,}",
                     f"{r['n_reallocations']} (codes {codes})", f"{r['contacts_first_last'][0]} → {r['contacts_first_last'][1]}",
                     "yes" if r["equal_at_every_record"] else "**no**", str(r["records_with_lost_contacts"])])
    return (table(["cell", "particles", "solid fraction", "steps", "reallocations (error codes)", "contacts",
                   "equals the all-pairs count at every record", "records with lost contacts"], rows)
            + f"\n\nError codes: {c['codes']}. Source: {_stability_source(d, 'compaction')}.")


def val_stability_drift() -> str:
    d = load_json("stability.json")
    dr = d["results"]["drift"]
    prec = {p["dt_factor"]: p for p in dr["precision"]}
    rows = []
    for r in dr["drift"]:
        p = prec[r["dt_factor"]]
        rows.append([f"{r['dt_factor']:g}", r["precision"], f"{r['n']}", f"{r['steps']:,}",
                     sci(r["max_abs_rel_energy_error"], 1), sci(abs(r["trend_per_1e4_steps"]), 1),
                     sci(p["max_rel_energy_difference"], 1), f"{p['first_step_rms_above_1pct_d']:,}"])
    return (table(["Δt / Rayleigh", "precision", "spheres", "steps", "largest relative energy error",
                   "energy trend per 10⁴ steps (abs.)",
                   "float32 vs float64: max energy difference", "float32 vs float64: first step with RMS position "
                   "difference > 1 % d"], rows)
            + f"\n\nFrictionless elastic periodic packing, no damping; energy = {dr['energy']}. "
              f"Source: {_stability_source(d, 'drift')}.")


# ---------------------------------------------------------------------------------------------
# the friction study (ensembles)

SWEEP_COLUMNS = [("peak_friction_angle_deg", "φ_peak (°)", 1), ("residual_friction_angle_deg", "φ_res (°)", 1),
                 ("dilatancy_angle_deg", "ψ_max (°)", 1), ("critical_void_ratio", "e_crit", 3),
                 ("mean_unbalanced_force_index", "mean UFI", 4), ("max_unbalanced_force_index", "max UFI", 4)]


def sweep_table(name: str, by: str = "friction") -> str:
    """The ``by_point`` table of experiments/results/<name>.h5, with the share of unbalanced shear
    records and the largest peak of each point, and its source line."""
    s = summary(name)
    share, top = sweep_unbalanced(name, by)
    low = sweep_confinement(name, by)
    extra = {k: [f"{100 * share[k]:.1f} %", fmt(top[k], 1), f"{min(low[k]):.2f} ({sum(v < CONFINEMENT_LOST for v in low[k])})"]
             for k in share}
    wall = s.get("stages_wall_time_s", s["wall_time_s"])
    return (sweep_points(s, by, extra, ["UFI > 2 % (share)", "largest φ_peak (°)", "lowest σ_lat / σ_lat,0 (seeds < ½)"])
            + f"\n\n{s['n_members']} members of {s['n_particles']} particles in one batched program, "
            f"{wall / 3600:.1f} h of wall time over its stages (niced, beside other work on the 2 cores"
            f"{', resumed from checkpoints' if 'resumed_in_stage' in s else ''}). UFI after the first 1 % of axial strain; \"UFI > 2 %\": the share of "
            "those shear records above the paper's 2 % bound, seed mean; \"largest φ_peak\": the largest peak "
            "of the point's seeds; \"lowest σ_lat\": the smallest lateral normal stress of any record of the shear "
            "over the confining stress, worst seed, and in brackets the seeds whose lateral stress fell below half "
            f"of it (confinement lost, if only for a record). Source: `{RES}/{name}.h5` (commit {str(s['versions'].get('commit'))[:10]}, "
            f"{versions_line(s['versions'])}).")


#: The summary's rule (jaxdem.lab.report.CONFINEMENT_LOST, not imported: these tables read result files only):
#: a lateral stress below this fraction of the confining stress is a lost confinement.
CONFINEMENT_LOST = 0.5


def sweep_confinement(name: str, by: str = "friction") -> dict:
    """Per point of a sweep, one number per seed: the smallest lateral normal stress of any shear record
    over the confining stress (the member's isotropic stress at the end of its preparation), as the
    summary's ``lateral_stress_min_ratio`` of later runs. Near 1: the servo held the confinement; below
    ½ (:data:`jaxdem.lab.report.CONFINEMENT_LOST`): the sample lost it, if only for a record."""
    s, c = summary(name), config(name)
    shear = next(k for k, st in enumerate(c["stages"]) if st["kind"] == "shear")
    axis = c["stages"][shear].get("axis", c["dim"] - 1)
    lateral = [a for a in range(c["dim"]) if a != axis]
    h = history(name, "member", "stage", "stress")
    out = {}
    for m in s["members"]:
        st = h["stress"][(h["member"] == m["member"]) & (h["stage"] == shear)]
        lat = np.stack([st[:, a, a] for a in lateral], axis=1)
        out.setdefault((m[by], bool(m["rotation_blocked"])), []).append(float(lat.min() / m["isotropic_stress_pa"]))
    return out


def sweep_unbalanced(name: str, by: str = "friction") -> tuple[dict, dict]:
    """Per point of a sweep: the seed-mean share of its shear records (after the first 1 % of axial
    strain) whose unbalanced-force index exceeds 2 %, and the largest peak angle of its seeds."""
    s, c = summary(name), config(name)
    shear = next(k for k, st in enumerate(c["stages"]) if st["kind"] == "shear")
    axis = c["stages"][shear].get("axis", c["dim"] - 1)
    h = history(name, "member", "stage", "strain", "unbalanced_force_index")
    shares, tops = {}, {}
    for m in s["members"]:
        sel = (h["member"] == m["member"]) & (h["stage"] == shear)
        eps = np.abs(h["strain"][sel][:, axis, axis] - h["strain"][sel][0, axis, axis])
        ufi = h["unbalanced_force_index"][sel][eps > 0.01]
        key = (m[by], bool(m["rotation_blocked"]))
        shares.setdefault(key, []).append(float(np.mean(ufi > 0.02)))
        tops[key] = max(tops.get(key, -np.inf), m["peak_friction_angle_deg"])
    return {k: float(np.mean(v)) for k, v in shares.items()}, tops


def sweep_points(s: dict, by: str = "friction", extra: dict | None = None, extra_head=()) -> str:
    """The ``by_point`` rows of an ensemble's summary ``s``: seed means ± standard errors (and the
    cells of ``extra``, keyed by (value, rotation blocked), under ``extra_head``)."""
    pts = sorted(s["by_point"], key=lambda p: (bool(p["rotation_blocked"]), p[by]))
    rows = []
    for p in pts:
        cells = [f"{p[by]:g}", "blocked" if p["rotation_blocked"] else "free"]
        for key, _, d in SWEEP_COLUMNS:
            v, se = p.get(key), p.get(f"{key}_se")
            cells.append("–" if v is None else fmt(v, d) + ("" if se is None else " ± " + fmt(se, d)))
        if extra is not None:
            cells += extra[(p[by], bool(p["rotation_blocked"]))]
        cells.append(str(p["n"]))
        rows.append(cells)
    head = ["μ" if by == "friction" else "μ_r", "rotations"] + [c[1] for c in SWEEP_COLUMNS] + list(extra_head)
    return table(head + ["seeds"], rows)


def sweep_overview_row(names: tuple[str, ...]) -> list[str]:
    """The README results row of a friction sweep run as one or more result files (the 3D sweep's two
    halves): the ranges of the seed-mean angles over μ, and where the tests were not valid."""
    sums = [summary(n) for n in names]
    points = [p for s in sums for p in s["by_point"]]
    members = [m for s in sums for m in s["members"]]
    text = []
    for blocked in (False, True):
        pts = sorted([p for p in points if bool(p["rotation_blocked"]) == blocked], key=lambda p: p["friction"])
        if pts:
            lo, hi = pts[0], pts[-1]
            text.append(f"{'blocked' if blocked else 'free'}: peak φ {fmt(lo['peak_friction_angle_deg'], 1)}° → "
                        f"{fmt(hi['peak_friction_angle_deg'], 1)}°, residual {fmt(lo['residual_friction_angle_deg'], 1)}° "
                        f"→ {fmt(hi['residual_friction_angle_deg'], 1)}° (μ {lo['friction']:g} → {hi['friction']:g})")
    dynamic = sorted({mu for n in names for (mu, _), v in sweep_unbalanced(n)[0].items() if v > 0.01})
    if dynamic:
        text.append(f"not quasi-static from μ {dynamic[0]:g} on (more than 1 % of the shear records above the "
                    "2 % unbalanced-force bound)")
    lost = {k: sum(v < CONFINEMENT_LOST for v in vs) for n in names for k, vs in sweep_confinement(n).items()}
    lost_at = sorted(k for k, c in lost.items() if c)
    if lost_at:
        first = min(mu for mu, _ in lost_at)
        text.append("confinement lost (lateral stress below half, if only for a record) in "
                    f"{sum(lost[k] for k in lost_at)} of {len(members)} members, from μ {first:g}")
    dim = config(names[0])["dim"]
    mus = sorted({m["friction"] for m in members})
    modes = sorted({bool(m["rotation_blocked"]) for m in members})
    seeds = sorted({m["seed"] for m in members})
    rot = "rotations free/blocked" if len(modes) == 2 else f"rotations {'blocked' if modes[0] else 'free'}"
    programs = "one batched program" if len(names) == 1 else f"in {len(names)} batched programs"
    command = f"`jaxdem run configs/friction_sweep_{dim}d.toml`"
    if len(names) > 1:
        command += " (in halves: `--set 'ensemble.rotation=[\"free\"]'`, then `[\"blocked\"]`)"
    elif len(modes) == 1:
        command += f" `--set 'ensemble.rotation=[\"{rot[10:]}\"]'`"
    return [f"friction study, {dim}D", f"paper §3.2, Figs. 6–7: {len(members)} members of {sums[0]['n_particles']} "
            f"{'discs' if dim == 2 else 'spheres'} ({len(mus)} μ × {rot} × {len(seeds)} seeds), "
            + programs,
            "; ".join(text),
            ("" if dim == 2 else "in 2D: ") + "peak rises with μ, non-linearly; residual angles come together; "
            "blocking rotations raises both",
            command, ", ".join(f"[trends{'' if len(names) == 1 else ' (' + n.rsplit('_', 1)[1] + ')'}]({RES}/{n}_trends.png)"
                               for n in names)]


def perf_ensemble() -> str:
    """Per stage of the 2D friction sweep: groups run, steps, and how often the batch rebuilt lists."""
    s = summary("friction_sweep_2d")
    wall = s.get("stages_wall_time_s", s["wall_time_s"])   # every session of a resumed run
    rate = s["n_particles"] * s["member_steps"] / wall
    rows = []
    for st in s["stages"]:
        if not st.get("batch_steps"):
            continue
        share_batch = st["refresh_steps"] / st["batch_steps"]
        share_member = st["member_rebuilds_mean"] / st["member_steps_mean"]
        rows.append([f"{st['index']} {st['kind']}", str(st["groups"]), f"{st['batch_steps']:,}",
                     f"{st['member_steps_mean']:,.0f}", f"{st['refresh_steps']:,}", f"{st['member_rebuilds_mean']:,.1f}",
                     f"{100 * share_batch:.2f} %", f"{100 * share_member:.2f} %", f"{st['wall_time_s']:.0f}",
                     f"{st['compile_time_s']:.0f}"])
    return (table(["stage", "runs (groups)", "batch steps", "steps per member (mean)", "steps that rebuilt",
                   "rebuilds per member (mean)", "rebuild share, batch", "rebuild share, member", "wall (s)",
                   "compiling (s)"], rows)
            + f"\n\n{s['n_members']} members of {s['n_particles']} discs, {s['member_steps']:,} member-steps in "
              f"{wall / 3600:.1f} h of the stages' wall time: {sci(rate)} particle-steps/s of the members' own "
              "protocols, niced beside other work on the 2 cores (`ensemble_bench.json` above is the measurement "
              "on a quiet machine). Source: `{RES}/friction_sweep_2d.h5` (commit {str(s['versions'].get('commit'))[:10]}, "
              f"{versions_line(s['versions'])}).")


def lab_friction_2d() -> str:
    return sweep_table("friction_sweep_2d")


#: the sweep's high-friction points rerun at half the shear rate, one file per friction
SWEEP_SLOW = tuple(n for n in ("friction_sweep_2d_mu0.7_half_rate", "friction_sweep_2d_mu0.9_half_rate")
                   if (RESULTS / f"{n}.h5").exists())


def sweep_rate_check(base: str = "friction_sweep_2d", slow: tuple = SWEEP_SLOW) -> str:
    """The points of the ``slow`` results (the sweep's config at a lower shear rate) against the same
    points of ``base``: peak and residual angles, their change and its standard error (both runs' seed
    SEs in quadrature), the unbalanced-force index and the share of shear records above 2 %."""
    sb = summary(base)
    rate = lambda name: next(st["strain_rate"] for st in config(name)["stages"] if st["kind"] == "shear")
    rb, rs = rate(base), {rate(n) for n in slow}
    assert len(rs) == 1, f"the slow runs have shear rates {sorted(rs)}"
    rs = rs.pop()
    share_b, _ = sweep_unbalanced(base)
    key = lambda p: (p["friction"], bool(p["rotation_blocked"]))
    by_base = {key(p): p for p in sb["by_point"]}
    same_prep = {(m["seed"], m["friction"], bool(m["rotation_blocked"])): m["initial_void_ratio"] for m in sb["members"]}
    rows, equal_e0, sources = [], [], []
    member = lambda m: (m["seed"], m["friction"], bool(m["rotation_blocked"]))
    base_members = {member(m): m for m in sb["members"]}
    for name in slow:
        ss = summary(name)
        share_s, _ = sweep_unbalanced(name)
        for p in sorted(ss["by_point"], key=lambda p: (bool(p["rotation_blocked"]), p["friction"])):
            q = by_base[key(p)]
            cells = [f"{p['friction']:g}", "blocked" if p["rotation_blocked"] else "free"]
            pairs = [(m, base_members[member(m)]) for m in ss["members"] if key(m) == key(p)]
            for k in ("peak_friction_angle_deg", "residual_friction_angle_deg"):
                d, se = p[k] - q[k], math.hypot(p[f"{k}_se"], q[f"{k}_se"])
                dk = np.array([a[k] - b[k] for a, b in pairs])
                paired = float(np.std(dk, ddof=1) / math.sqrt(len(dk))) if len(dk) > 1 else math.nan
                cells += [f"{fmt(q[k], 1)} / {fmt(p[k], 1)}", f"{d:+.1f} ± {se:.1f} (paired ± {paired:.1f})"]
            cells += [f"{100 * q['mean_unbalanced_force_index']:.2f} / {100 * p['mean_unbalanced_force_index']:.2f} %",
                      f"{100 * share_b[key(p)]:.1f} / {100 * share_s[key(p)]:.1f} %"]
            rows.append(cells)
        for m in ss["members"]:
            e0 = same_prep.get((m["seed"], m["friction"], bool(m["rotation_blocked"])))
            equal_e0.append(e0 is not None and e0 == m["initial_void_ratio"])
        v = ss["versions"]
        sources.append(f"`{RES}/{name}.h5` ({ss['n_members']} members, "
                       f"{ss.get('stages_wall_time_s', ss['wall_time_s']) / 60:.0f} min of wall time over its stages; "
                       f"commit {str(v.get('commit'))[:10]}, {'dirty' if v.get('dirty') else 'clean'})")
    head = ["μ", "rotations", f"φ_peak (°) at {rb:g} / {rs:g} s⁻¹", "change ± SE", f"φ_res (°) at {rb:g} / {rs:g} s⁻¹",
            "change ± SE", "mean UFI", "UFI > 2 % (share)"]
    return table(head, rows) + (
        f"\n\nSeed means over {len(sb['by_point'][0]['seeds'])} seeds; SE of a change: the two runs' standard errors "
        f"in quadrature, and in brackets that of the seed-by-seed changes (each seed's packing is the same at both "
        f"rates). The members' initial void ratios equal those of `{base}` exactly in "
        f"{sum(equal_e0)} of {len(equal_e0)} (the same preparations). Sources: {', '.join(sources)}, against "
        f"`{RES}/{base}.h5`.")


# ---------------------------------------------------------------------------------------------

# ---------------------------------------------------------------------------------------------
# calibration

def _point_max(summary: dict, point: dict, key: str) -> float:
    """The largest ``key`` of a limit point's members' stress paths (the point's own value if stored)."""
    if point.get(key) is not None:
        return point[key]
    return max(m["stress_path"][key] for m in summary["members"]
               if m.get("stress_path") and abs(m["stress_path"]["direction_deg"] - point["direction_deg"]) < 1e-9)


def limit_table(summary: dict) -> str:
    """The limit points and the criterion fits of a true-triaxial ensemble, as Markdown."""
    def pm(x, se, scale=1.0, d=3):
        return f"{x * scale:.{d}f}" + ("" if se is None else f" ± {se * scale:.{d}f}")

    rows = ["| b | seeds | S_II/I_1 at the limit | Lode angle (°) | p (kPa) | σ_I, σ_II, σ_III (kPa) | max b dev. "
            "(records / smoothed) | max p dev. | mean / max UFI |", "|---|---|---|---|---|---|---|---|---|"]
    for p in sorted(summary["limit_points"], key=lambda p: p["direction_deg"]):
        s = ", ".join(f"{x / 1e3:.1f}" for x in p["principal_stresses_pa"])
        rows.append(f"| {p['path_b']:g} | {p['n']} | {pm(p['s_ii_over_i1'], p['s_ii_over_i1_se'])} | "
                    f"{pm(p['lode_angle_deg'], p['lode_angle_deg_se'], d=1)} | "
                    f"{pm(p['mean_stress_pa'], p['mean_stress_pa_se'], 1e-3, 1)} | {s} | {p['b_max_deviation']:.3f} / "
                    f"{_point_max(summary, p, 'b_max_deviation_smoothed'):.3f} | "
                    f"{100 * p['mean_stress_max_deviation']:.1f} % | {100 * p['mean_unbalanced_force_index']:.2f} / "
                    f"{100 * p['max_unbalanced_force_index']:.2f} % |")
    fit = summary.get("criterion_fit", {})
    names = {"mohr_coulomb": "Mohr–Coulomb", "lade_duncan": "Lade–Duncan", "cjs": "CJS"}
    params = {"mohr_coulomb": lambda f: f"φ = {f['phi_deg']:.2f}°", "lade_duncan": lambda f: f"k₁ = {f['k1']:.2f}",
              "cjs": lambda f: f"R_c = {f['r_c']:.4f}, γ = {f['gamma']:.3f}"}
    rows += ["", "| criterion | fitted parameters | rms error of S_II/I_1 | largest error |", "|---|---|---|---|"]
    for k, f in fit.items():
        rows.append(f"| {names[k]} | {params[k](f)} | {100 * f['rms_relative_error']:.2f} % | "
                    f"{100 * f['max_relative_error']:.2f} % |")
    return "\n".join(rows)


def true_triaxial_overview_row(name: str) -> list[str]:
    """The README results row of the true-triaxial paths: the limit points' range and the criteria's fit errors."""
    s = summary(name)
    pts = sorted(s["limit_points"], key=lambda p: p["direction_deg"])
    err = s["criterion_fit_error"]
    seeds = len(pts[0]["seeds"])
    bs = ", ".join(f"{p['path_b']:g}" for p in pts)
    row = ["true triaxial, 3D", f"paper §4.2.1, Figs. 10–12: radial paths b = {bs} at constant mean stress from the Table II dense "
           f"sample, {seeds} seeds; limit points fitted by three criteria",
           f"S_II/I₁ at the limit {fmt(pts[0]['s_ii_over_i1'], 3)} (b = {pts[0]['path_b']:g}) → "
           f"{fmt(pts[-1]['s_ii_over_i1'], 3)} (b = {pts[-1]['path_b']:g}); rms fit error Mohr–Coulomb "
           f"{100 * err['mohr_coulomb']:.1f} %, Lade–Duncan {100 * err['lade_duncan']:.1f} %, CJS {100 * err['cjs']:.1f} %",
           "Lade–Duncan and CJS fit well; Mohr–Coulomb underestimates the limit for b between 0.25 and 0.75",
           f"`jaxdem run configs/{name}.toml`", f"[criterion]({RES}/{name}_plane.png)"]
    if (RESULTS / "induced_anisotropy_3d.h5").exists():
        # §4.2.2 in the same row (the README keeps one line per experiment family)
        ind = {round(r["direction_deg"]) % 360: r for r in induced_rows()}
        same, opposite = ind[0], ind[180]
        row[1] += (f"; §4.2.2, Figs. 13–18: {len(ind)} paths after compression to ε₁ = 10 % and unloading "
                   "(induced anisotropy)")
        row[2] += (f"; induced: S_II/I₁ at e_II = 1 % {fmt(same['at_0.01'][0], 3)} along the first loading, "
                   f"{fmt(opposite['at_0.01'][0], 3)} opposite it (virgin {fmt(opposite['virgin_at_0.01'][0], 3)}), "
                   f"contraction {fmt(100 * same['contraction'][0], 2)} % and {fmt(100 * opposite['contraction'][0], 2)} %")
        row[3] += ("; induced: initial slopes fall and contraction grows as the path turns away from the first "
                   "loading, loading surfaces shifted towards it")
        row[4] += " and `configs/induced_anisotropy_3d.toml`"
        row[5] += f", [loading surfaces]({RES}/induced_anisotropy_3d_plane.png)"
    return row


def lab_true_triaxial() -> str:
    """The failure criterion of the true-triaxial paths: limit points and the fitted criteria."""
    s = summary("true_triaxial_3d")
    v = s["versions"]
    return limit_table(s) + (f"\n\nSource: `{RES}/true_triaxial_3d.h5` ({s['n_members']} members of "
                             f"{s['n_particles']} spheres, one batched program, wall {s['wall_time_s'] / 60:.1f} min "
                             f"on 2 cores; commit {str(v.get('commit'))[:10]}, {'dirty' if v.get('dirty') else 'clean'}).")


def _path_rows(h: dict, member: int, stage: int, key: str = "s_ii_over_i1"):
    sel = (h["member"] == member) & (h["stage"] == stage)
    return h["deviatoric_strain"][sel], h[key][sel]


def _dilatancy_slope(e, ev, lo: float, hi: float) -> float:
    """Least-squares slope dε_v/de_II over lo ≤ e_II ≤ hi (contraction positive: < 0 dilates)."""
    sel = (e >= lo) & (e <= hi)
    return float(np.polyfit(e[sel], ev[sel], 1)[0]) if sel.sum() >= 3 else math.nan


def _ratio_at(e, r, level: float) -> float:
    """S_II/I_1 where a path first reaches e_II = ``level`` (linear between records); NaN if it does not."""
    k = int(np.argmax(e >= level)) if e.size else 0
    if e.size == 0 or e[k] < level:
        return math.nan
    return float(r[0]) if k == 0 else float(r[k - 1] + (r[k] - r[k - 1]) * (level - e[k - 1]) / (e[k] - e[k - 1]))


def _mean_se(xs) -> tuple[float, float]:
    xs = np.asarray([x for x in xs if np.isfinite(x)], float)
    if xs.size == 0:
        return math.nan, math.nan
    return float(xs.mean()), float(xs.std(ddof=1) / np.sqrt(xs.size)) if xs.size > 1 else math.nan


def _pm(x: float, se: float, d: int = 3) -> str:
    x = 0.0 if abs(x) < 0.5 * 10.0 ** -d else x      # no "-0.00"
    return "—" if not np.isfinite(x) else f"{x:.{d}f}" + ("" if not np.isfinite(se) else f" ± {se:.{d}f}")


def _direction_name(theta: float) -> str:
    """The loading of a direction of the deviatoric plane (θ from axis 0 towards axis 1)."""
    names = {0: "compression along axis 0", 60: "extension along axis 2", 120: "compression along axis 1",
             180: "extension along axis 0", 240: "compression along axis 2", 300: "extension along axis 1"}
    k = int(round(theta)) % 360
    return names.get(k, f"between {(k - 30) % 360}° and {(k + 30) % 360}°")


def _fabric_norm(f) -> np.ndarray:
    """The deviatoric norm of fabric tensors ``(..., d, d)`` (as ``deviatoric_invariants`` gives it)."""
    d = f.shape[-1]
    dev = f - np.trace(f, axis1=-2, axis2=-1)[..., None, None] / d * np.eye(d)
    return np.sqrt(np.sum(dev * dev, axis=(-2, -1)))


INDUCED_LEVELS = (0.01, 0.02)
INDUCED_DILATANCY = (0.04, 0.08)   # the e_II range of the dilatancy slope


def induced_rows(induced: str = "induced_anisotropy_3d", virgin: str = "true_triaxial_3d") -> list[dict]:
    """Per direction of the induced-anisotropy ensemble: the limit point (seed mean ± SE), the virgin
    limit of the same b, and S_II/I_1 at e_II = 1 and 2 % from the unloaded sample and from the virgin
    one (seed means ± SE), the fabric's deviatoric norm at the path's start and its mean UFI."""
    si, sv = summary(induced), summary(virgin)
    keys = ("member", "stage", "deviatoric_strain", "s_ii_over_i1", "volumetric_strain")
    hi, hv = history(induced, *keys, "fabric"), history(virgin, *keys)
    virgin_by_b = {}
    for m in sv["members"]:
        virgin_by_b.setdefault(round(m["stress_path"]["b"], 6), []).append(m)
    vlimit = {round(p["path_b"], 6): p for p in sv["limit_points"]}
    out = []
    for p in sorted(si["limit_points"], key=lambda p: p["direction_deg"]):
        mem = [m for m in si["members"] if abs(m["stress_path"]["direction_deg"] - p["direction_deg"]) < 1e-6]
        b = round(p["path_b"], 6)
        row = {"direction_deg": p["direction_deg"], "b": p["path_b"], "n": p["n"], "limit": p["s_ii_over_i1"],
               "limit_se": p["s_ii_over_i1_se"], "limit_e_ii": p["deviatoric_strain"],
               "limit_e_ii_se": p["deviatoric_strain_se"], "mean_ufi": p["mean_unbalanced_force_index"],
               "virgin_limit": vlimit[b]["s_ii_over_i1"] if b in vlimit else math.nan,
               "virgin_limit_se": vlimit[b]["s_ii_over_i1_se"] if b in vlimit else math.nan}
        for key, h, ms in (("", hi, mem), ("virgin_", hv, virgin_by_b.get(b, []))):
            stages = [(m["member"], m["stress_path"]["stage"]) for m in ms]
            ratios = [_path_rows(h, *st) for st in stages]
            volumes = [_path_rows(h, *st, "volumetric_strain") for st in stages]
            for lev in INDUCED_LEVELS:
                row[f"{key}at_{lev}"] = _mean_se([_ratio_at(e, r, lev) for e, r in ratios])
            row[f"{key}contraction"] = _mean_se([float(np.max(ev)) for _, ev in volumes])
            row[f"{key}dilatancy"] = _mean_se([_dilatancy_slope(e, ev, *INDUCED_DILATANCY) for e, ev in volumes])
        starts = [(hi["member"] == m["member"]) & (hi["stage"] == m["stress_path"]["stage"]) for m in mem]
        row["fabric_start"] = _mean_se([float(_fabric_norm(hi["fabric"][sel][:1])[0]) for sel in starts])
        out.append(row)
    return out


def lab_induced() -> str:
    """The induced-anisotropy paths against the virgin ones (docs/laboratory.md)."""
    rows = []
    for r in induced_rows():
        rows.append([f"{r['direction_deg']:.0f}", f"{r['b']:g}", _direction_name(r["direction_deg"]),
                     _pm(r["limit"], r["limit_se"]), _pm(100 * r["limit_e_ii"], 100 * r["limit_e_ii_se"], 1),
                     _pm(r["virgin_limit"], r["virgin_limit_se"]),
                     *[f"{_pm(*r[f'at_{lev}'])} / {_pm(*r[f'virgin_at_{lev}'])}" for lev in INDUCED_LEVELS],
                     f"{_pm(100 * r['contraction'][0], 100 * r['contraction'][1], 2)} / "
                     f"{_pm(100 * r['virgin_contraction'][0], 100 * r['virgin_contraction'][1], 2)}",
                     f"{_pm(*r['dilatancy'], 2)} / {_pm(*r['virgin_dilatancy'], 2)}",
                     f"{100 * r['mean_ufi']:.2f} %"])
    s, v = summary("induced_anisotropy_3d"), summary("induced_anisotropy_3d")["versions"]
    head = ["θ (°)", "b", "loading", "S_II/I_1 at the limit", "e_II at the limit (%)", "virgin limit, same b",
            "S_II/I_1 at e_II = 1 %: from B / virgin", "at e_II = 2 %: from B / virgin",
            "largest contraction ε_v (%): from B / virgin", "dε_v/de_II at e_II = 4–8 %: from B / virgin", "mean UFI"]
    return table(head, rows) + (f"\n\nSource: `{RES}/induced_anisotropy_3d.h5` ({s['n_members']} members of "
                                f"{s['n_particles']} spheres, one batched program, wall {s['wall_time_s'] / 60:.1f} min "
                                f"on 2 cores; commit {str(v.get('commit'))[:10]}, {'dirty' if v.get('dirty') else 'clean'}); "
                                f"virgin paths from `{RES}/true_triaxial_3d.h5`. Seed means ± standard errors; UFI "
                                f"after e_II = 1 %, seed mean.")


def recoveries() -> list[dict]:
    """The gradient calibrations under experiments/results/calibration/ whose targets were measured
    by ``--evaluate`` (a stored evaluation whose angles are the targets, to the 0.01° of a target
    typed with two decimals): what each was not told (the evaluation's parameters) beside what it
    found."""
    evals = [summary(f"calibration/{p.stem}") for p in sorted((RESULTS / "calibration").glob("evaluate_*.h5"))]
    out = []
    for path in sorted((RESULTS / "calibration").glob("calibrate_*.h5")):
        s = summary(f"calibration/{path.stem}")
        truth = next((e["parameters"] for e in evals if e["dim"] == s["dim"] and s["targets"]
                      and all(abs(e.get(m, math.inf) - v) < 0.01 for m, v in s["targets"].items())), None)
        if truth is not None:
            out.append({"name": path.stem, "summary": s, "truth": truth})
    return out


def calibration_overview_row() -> list[str]:
    """The README results row of the calibrations: the parameters recovered from --evaluate targets."""
    parts, files, labels = [], [], []
    short = lambda k: k.replace("rolling_friction", "μ_r").replace("friction", "μ")
    for r in recoveries():
        s, truth = r["summary"], r["truth"]
        off = lambda k, v: (f"off by {abs(s['calibrated'][k] - v):.3f}" if k == "friction"
                            else f"off by {abs(s['calibrated'][k] - v) / v:.0%}")
        got = ", ".join(f"{short(k)} {s['calibrated'][k]:.3f} (not told: {v:g}; {off(k, v)})" for k, v in truth.items())
        tests = "".join(f" + {t}" for t in (s.get("tests") or {}))
        parts.append(f"{s['dim']}D: {got}: {len(s['seeds'])} packings{' per test, dense' + tests if tests else ''}, "
                     f"{s['iterations']} iterations, {s['forward_equivalents']:g} "
                     f"forward runs, {s['wall_time_s'] / 60:.0f} min{'' if s['converged'] else ', not converged'}")
        files.append(r["name"])
        labels.append(f"iterates ({s['dim']}D" + ("" if len(s["calibrated"]) == 1 else ", two")
                      + "".join(f" + {t}" for t in (s.get("tests") or {})) + ")")
    dims = sorted({r["summary"]["dim"] for r in recoveries()})
    return [f"calibration, {' and '.join(f'{d}D' for d in dims)}", "recovers contact frictions from target angles "
            "measured by `--evaluate` at values it is not told (packings of 400 discs in 2D, 500 spheres in 3D, "
            "Gauss–Newton on CRN differences)", "; ".join(parts),
            "target: μ within ±0.02 (one parameter), μ within ±0.03 and μ_r within ±30 % (two)",
            "`jaxdem calibrate configs/calibrate_friction_2d.toml` (or `_3d`); two parameters: "
            "`jaxdem calibrate configs/calibrate_friction_rolling_2d.toml`",
            ", ".join(f"[{label}]({RES}/calibration/{f}_iterates.png)" for label, f in zip(labels, files))]


def cal_measured() -> str:
    """The calibration runs committed under experiments/results/calibration/: what each did and gave."""
    def angles(prefix, s, targets):   # the peak, and the residual where it was a target
        out = f"peak {s[prefix + 'peak_friction_angle_deg']:.2f} ± {s[prefix + 'peak_friction_angle_deg_se']:.2f}°"
        if "residual_friction_angle_deg" in targets:
            out += (f", residual {s[prefix + 'residual_friction_angle_deg']:.2f} ± "
                    f"{s[prefix + 'residual_friction_angle_deg_se']:.2f}°")
        return out

    memory = lambda s: f"{s['peak_memory_mb'] / 1024:.1f}" if s.get("peak_memory_mb") else "–"
    rows = []
    for path in sorted((RESULTS / "calibration").glob("*.h5")):
        name = f"calibration/{path.stem}"
        s = summary(name)
        c = "dirty" if s["versions"].get("dirty") else "clean"
        commit = f"{str(s['versions'].get('commit'))[:10]} ({c})"
        if s.get("calibration") == "evaluate":
            what = ", ".join(f"{k} = {v:g}" for k, v in s["parameters"].items())
            both = {"residual_friction_angle_deg": None}
            tests = [""] + sorted({k.split(".")[0] + "." for k in s if k.endswith(".peak_friction_angle_deg")})
            got = "; ".join((f"{t[:-1]}: " if t else "") + angles(t, s, both) for t in tests)
            rows.append([f"`{path.name}`", f"evaluate at {what}", str(len(s["seeds"])) + (
                f" per test ({len(tests)} tests)" if len(tests) > 1 else ""), got,
                         "1", f"{s['wall_time_s'] / 60:.1f}", memory(s), commit])
        else:
            tg = ", ".join(f"{k.split('_friction')[0]} {v:.2f}°" for k, v in s["targets"].items())
            got = ", ".join(f"{k} = {v:.4f}" for k, v in s["calibrated"].items())
            ver = s.get("verification") or {}
            rows.append([f"`{path.name}`", f"{s['optimizer']}" + (f" + {s['estimator']}" if s.get("estimator") else "")
                         + f" to {tg}", str(len(s["seeds"])) + (" per test" if s.get("tests") else ""),
                         f"{got} after {s['iterations']} iterations ({'converged' if s['converged'] else 'not converged'}); "
                         + angles("final_", s, s["targets"])
                         + "".join(f"; {t}: " + angles("final_", v, {}) for t, v in (s.get("tests") or {}).items())
                         + (f"; fresh seeds: {angles('', ver, s['targets'])}" if ver else ""),
                         f"{s['forward_equivalents']:g}", f"{s['wall_time_s'] / 60:.1f}", memory(s), commit])
    return table(["result", "run", "packings", "result", "forward runs", "wall (min)", "peak memory (GB)", "commit"],
                 rows) + (f"\n\nSource: `{RES}/calibration/*.h5` (wall times on the 2-core machine; peak resident "
                          "memory of the process, where the run recorded it).")


# ---------------------------------------------------------------------------------------------
# docs/silo.md

#: The six silo cases of the reference paper §5 and what the paper reports for each.
SILO_CASES = [("4", "dry"), ("4", "wet"), ("6.5", "dry"), ("6.5", "wet"), ("8.33", "dry"), ("8.33", "wet")]
SILO_PAPER = {
    ("4", "dry"): "blocked (a stable arch, Fig. 20a)", ("4", "wet"): "blocked (Fig. 20b)",
    ("6.5", "dry"): "flows (Fig. 23a)", ("6.5", "wet"): "blocked (Fig. 23b)",
    ("8.33", "dry"): "flows: funnel, dead zones, grains left on the 15° bottom (Figs. 21–22)",
    ("8.33", "wet"): "flows; more grains left than dry",
}


def cal_gradients(name: str = "validate_gradients") -> str:
    """A gradient-validation table (experiments/validate_gradients.py), with its source line."""
    d = load_json(f"calibration/{name}.json")
    v = d["versions"]
    table_md = (RESULTS / "calibration" / f"{name}.md").read_text().strip()
    alphas = ", ".join(f"{a:g}" for a in (d["alpha"] if isinstance(d["alpha"], list) else [d["alpha"]]))
    pairs = f"{d['pairs']} antithetic pairs, " if d["pairs"] else ""
    pathwise = f"α = {alphas}" if alphas else "no pathwise column"
    done = "" if d.get("complete", True) else (f"; stopped after {len(d['rows'])} of the frictions asked, "
                                               "the rows it finished")
    command = re.sub(r"--out \S+", f"--out {RES}/calibration/{name}", d["command"])
    if len(d.get("runs", [])) > 1:   # resumed (--resume): the frictions each run measured
        by_run = []
        for run in d["runs"]:
            mus = [f"{r['mu']:g}" for r in d["rows"] if r.get("commit") == run["commit"]]
            by_run.append(f"μ = {', '.join(mus)} at commit {str(run['commit'])[:10]} ({run['date']}, its own "
                          f"preparation of the packings: {run['preparation_s'] / 60:.0f} min)")
        when = "; ".join(by_run) + f"; {versions_line(v)}"
    else:
        when = (f"{d['date']}, commit {str(v.get('commit'))[:10]}{' (dirty)' if v.get('dirty') else ''}, "
                f"{versions_line(v)}")
    return (table_md + f"\n\n{d['packings']} packings of `{d['config']}`, h = {d['h']}, {pairs}"
            f"{pathwise}{done}; ✗: disagrees, ?: undecided (the reference's standard error exceeds half "
            f"its value). Command: `{command}`. Source: `{RES}/calibration/{name}.json` ({when}).")


def perf_renumber() -> str:
    """The step on tiled sheared lab states, kept numbering against renumbered (experiments/bench_renumber.py)."""
    rows, notes = [], []
    for name in ("bench_renumber", "bench_renumber_2d"):
        if not (RESULTS / f"{name}.json").exists():
            continue
        d = load_json(f"{name}.json")
        v, lo, r = d["versions"], d["locality"], sorted(d["kept_over_renumbered"])
        q = lambda f: r[min(len(r) - 1, int(f * len(r)))]
        rows.append([f"`{d['case']}` tiled {d['tile']}×", f"{d['particles']:,}",
                     f"{lo['kept']['median']:.0f} / {lo['renumbered']['median']:.0f}",
                     f"{100 * lo['kept']['within_64']:.0f} / {100 * lo['renumbered']['within_64']:.0f} %",
                     f"{d['ms_per_step']['kept']:.2f} / {d['ms_per_step']['renumbered']:.2f}",
                     f"{statistics.median(r):.3f} ({q(0.25):.2f}–{q(0.75):.2f})", f"{d['rounds']} × {d['steps']}"])
        notes.append(f"`{RES}/{name}.json` ({d['date'].replace('T', ' ')}, commit {str(v.get('commit'))[:10]}"
                     f"{' (dirty)' if v.get('dirty') else ''}; command `{d['command'].strip()}`)")
    head = ["final state", "particles", "partners' id gap, median: kept / renumbered",
            "pairs within 64 ids: kept / renumbered", "ms per step (medians): kept / renumbered",
            "kept / renumbered, paired median (quartiles)", "rounds × steps"]
    return table(head, rows) + "\n\nSources: " + "; ".join(notes) + f". {versions_line(v)}."


def _command_source(d: dict, name: str) -> str:
    """The closing 'Command: … Source: …' sentence of a calibration experiment's JSON block."""
    v = d["versions"]
    return (f"Command: `{d['command'].strip()}`. Source: `{RES}/calibration/{name}.json` ({d['date']}, commit "
            f"{str(v.get('commit'))[:10]}{' (dirty)' if v.get('dirty') else ''}, {versions_line(v)}).")


def cal_smoothing(name: str = "validate_smoothing_2d") -> str:
    """The antithetic smoothing in two parameters against central differences (experiments/validate_smoothing.py)."""
    d = load_json(f"calibration/{name}.json")
    se = lambda e: f"{fmt(e['mean'], 1)} ± {fmt(e['se'], 1)}"
    mark = lambda a: "?" if a is None else ("✓" if a else "✗")
    rows = [[f"`{r['parameter']}`", se(r["reference_h2"]), f"{se(r['fd_h'])} {mark(r['fd_h_agrees'])}",
             f"{se(r['smoothing'])} {mark(r['smoothing_agrees'])}"] for r in d["rows"]]
    runs = d["runs"]
    head = ["d φ_peak / d", f"reference: central differences at h/2 ({runs['reference_h2']} runs)",
            f"central differences at h ({runs['central_differences_h']} runs)",
            f"smoothing, {d['pairs']} antithetic pairs, σ = h ({runs['smoothing']} runs)"]
    at = ", ".join(f"{k} = {x:g}" for k, x in d["theta"].items())
    return (table(head, rows)
            + f"\n\nAt {at} (peak {d['peak_deg']:.2f}°), h = {d['h']:g}, {d['packings']} packings of "
            f"`{d['config']}` sheared to {100 * d['axial_strain']:g} %, {d['members']} members in one batch, "
            f"{d['wall_time_s'] / 60:.0f} min. ✓: agrees by the rule of `validate_gradients.py`. " + _command_source(d, name))


def cal_sensitivity(name: str = "contact_sensitivity_2d") -> str:
    """The sensitivity of the angles to each contact parameter (experiments/contact_sensitivity.py)."""
    d = load_json(f"calibration/{name}.json")
    rows = []
    z = lambda e: f"{abs(e['mean']) / e['se']:.1f}" if e["se"] > 0 else "–"
    for r in d["rows"]:
        rows.append([f"`{r['parameter']}`", f"{r['at']:g}", f"{r['h']:g}",
                     f"{fmt(r['peak']['mean'], 2)} ± {fmt(r['peak']['se'], 2)}", z(r["peak"]),
                     f"{fmt(r['residual']['mean'], 2)} ± {fmt(r['residual']['se'], 2)}", z(r["residual"])])
    head = ["parameter", "at", "h", "d φ_peak / dθ (° per unit)", "\\|slope\\| / SE", "d φ_res / dθ (° per unit)",
            "\\|slope\\| / SE"]
    point = ", ".join(f"{k} = {x:g}" for k, x in d["point"].items())
    return (table(head, rows)
            + f"\n\nAt {point}: peak {d['value'][0]:.2f} ± {d['value_se'][0]:.2f}°, residual "
            f"{d['value'][1]:.2f} ± {d['value_se'][1]:.2f}° ({d['packings']} packings of `{d['config']}`). "
            f"Central differences on the same packings, {d['members']} members in one batch, "
            f"{d['wall_time_s'] / 60:.0f} min ({d['preparation_s'] / 60:.0f} of them preparing). "
            + _command_source(d, name))


def silo_jamming() -> str:
    """The jamming series (experiments/silo_series.py jamming): per opening, jams, grains out and the
    mean avalanche, with the fit ln s̄ = a + c (b/D0)² and the source line."""
    d = load_json("silo_jamming.json")
    f, v = d["fit"], d["versions"]
    law = lambda b: 1.0 - math.exp(-f["n_particles"] / math.exp(f["a"] + f["c"] * b * b))
    rows = [[f"{r['opening_ratio']:g}", f"{r['jams']} of {r['members']}", str(r["grains_out"]),
             "–" if r["mean_avalanche"] is None else fmt(r["mean_avalanche"], 1),
             "–" if "c" not in f else fmt(law(r["opening_ratio"]), 2)] for r in f["by_opening"]]
    fit = f"ln s̄ = {f['a']:.2f} + {f['c']:.3f} (b/D0)²" if "c" in f else "no fit (fewer than two openings jammed)"
    head = ["b/D0", "jams", "grains out (all seeds)", "mean avalanche s̄", "J = 1 − exp(−N/s̄), fitted s̄"]
    return (table(head, rows)
            + f"\n\n{f['n_particles']} grains per silo; {fit}. Command: `{d['command']}`, "
            f"{d['wall_time_s'] / 60:.0f} min. Source: `{RES}/silo_jamming.json` ({d['date'][:16].replace('T', ' ')}, "
            f"commit {str(v.get('commit'))[:10]}{' (dirty)' if v.get('dirty') else ''}, {versions_line(v)}).")


def silo_hopper_3d() -> str:
    """The 3D hopper of triangle walls (experiments/hopper_3d.py): the discharge and the walls' cost."""
    d = load_json("hopper_3d.json")
    m, t = d["meta"], {r["case"]: r for r in d["timing"]}
    tri, none = t["triangle walls"], t["no walls"]
    spread = lambda r: f"{min(r['per_round_ms']):.3f}–{max(r['per_round_ms']):.3f}"
    rows = [[str(d["n"]), f"{d['triangles']} ({d['candidate_slots']} slots)", f"{d['opening_ratio']:g}",
             f"{d['discharged']} of {d['n']} in {d['discharge_time_s']:g} s", fmt(1e3 * d["mass_flow_rate_kg_s"], 2),
             f"{tri['ms_per_step']:.3f} ({spread(tri)})", f"{none['ms_per_step']:.3f} ({spread(none)})",
             f"{100 * d['walls_share']:+.0f} %", f"{d['wall_time_s'] / 60:.1f} min"]]
    head = ["spheres", "triangles", "b/D0", "discharged", "steady rate (g/s)", "ms/step, triangle walls (rounds)",
            "ms/step, no walls (rounds)", "walls' share", "fill + discharge, wall time"]
    v = m["versions"]
    return (table(head, rows) + f"\n\nSource: `{RES}/hopper_3d.json` ({m['date'][:16].replace('T', ' ')}, "
            f"{m['machine']}, {m['cpus']} CPUs, commit {str(m['git'].get('commit'))[:10]}"
            f"{' (dirty)' if m['git'].get('dirty') else ''}, {versions_line(v)}); command "
            f"`{m['command'].strip()}`; step times: medians of interleaved rounds from the mid-flow state.")


def silo_name(b: str, w: str) -> str:
    return f"silo_2d_b{b}_{w}"


def silo_outcome(s: dict) -> str:
    if s["jammed"]:
        return f"blocked: an arch after {s['discharged']} of {s['n_particles']} grains"
    if s["outcome"] in ("emptied", "stopped"):
        return f"flows: {100 * s['discharged_fraction']:.1f} % out, {s['grains_left']} grains left"
    return f"still flowing at the time limit ({100 * s['discharged_fraction']:.1f} % out)"


def silo_cases() -> str:
    """The six cases: outcome beside the paper's, flow rate, grains left, cost."""
    rows = []
    for b, w in SILO_CASES:
        name = silo_name(b, w)
        if not (RESULTS / f"{name}.h5").exists():
            continue
        s = summary(name)
        rate = s.get("mass_flow_rate")
        # a jammed silo has no steady flow: the summary's rate is that of the grains out before the arch
        rate_txt = "—" if s["jammed"] or rate is None or not math.isfinite(rate) else fmt(rate, 2)
        rows.append([b, "0" if w == "dry" else f"{100 * s['water_content']:.2f} %", silo_outcome(s),
                     SILO_PAPER[(b, w)], rate_txt, str(s["n_particles"]),
                     f"{s['wall_time_s'] / 60:.1f} min ({fmt(s['fill_time_s'], 2)} s fill + "
                     f"{fmt(s['discharge_time_s'], 2)} s discharge, {s['steps']:,} steps)",
                     f"`jaxdem run configs/{name}.toml`", f"[figure](../{RES}/{name}_silo.png)"])
    done = [summary(silo_name(*c)) for c in SILO_CASES if (RESULTS / f"{silo_name(*c)}.h5").exists()]
    dates = sorted(date_of(s["date"]) for s in done)
    commits = sorted({str(s["versions"].get("commit"))[:10] + (" (dirty)" if s["versions"].get("dirty") else "")
                      for s in done})
    return table(["b/D0", "w", "ours", "paper", "W (kg/(s·m))", "N", "wall time, 2 cores", "command", "figure"],
                 rows) + (f"\n\nSource: `{RES}/silo_2d_b*_{{dry,wet}}.h5`, run {dates[0]} to {dates[-1]} (UTC) on 2 cores, "
                          f"commit {', '.join(commits)}; {versions_line(done[0]['versions'])}.")


def silo_overview_row() -> list[str]:
    """The README results row of the silo: the six outcomes against the paper's."""
    done = [(b, w) for b, w in SILO_CASES if (RESULTS / f"{silo_name(b, w)}.h5").exists()]
    ours = {c: summary(silo_name(*c)) for c in done}
    agree = sum((ours[c]["jammed"]) == SILO_PAPER[c].startswith("blocked") for c in done)
    txt = "; ".join(f"{b} {w}: {'blocked' if ours[(b, w)]['jammed'] else 'flows'}" for b, w in done)
    return ["silo discharge, 2D", "paper §5, Figs. 19–23: b/D0 = 4, 6.5, 8.33, dry and wet (w = 0.30 %)",
            txt, f"{agree} of {len(done)} outcomes as in the paper (4: blocked dry and wet; 6.5: flows dry, "
            f"blocked wet; 8.33: flows)", "`jaxdem run configs/silo_2d_b8.33_dry.toml`",
            f"[discharge]({RES}/silo_2d_b8.33_dry_silo.png)"]


BLOCKS = {
    "readme_results": ("README.md", readme_results),
    "lab_table_2d": ("docs/laboratory.md", lab_table_2d),
    "lab_table_3d": ("docs/laboratory.md", lab_table_3d),
    "lab_after_shear": ("docs/laboratory.md", lab_after_shear),
    "lab_protocol_biaxial_2d_dense": ("docs/laboratory.md", lab_protocol_biaxial_2d_dense),
    "lab_protocol_biaxial_2d_loose": ("docs/laboratory.md", lab_protocol_biaxial_2d_loose),
    "lab_protocol_triaxial_3d_dense": ("docs/laboratory.md", lab_protocol_triaxial_3d_dense),
    "lab_protocol_triaxial_3d_loose": ("docs/laboratory.md", lab_protocol_triaxial_3d_loose),
    "lab_quasi_static": ("docs/laboratory.md", lab_quasi_static),
    "lab_half_rate": ("docs/laboratory.md", lab_half_rate),
    "lab_seeds": ("docs/laboratory.md", lab_seeds),
    "lab_probes": ("docs/laboratory.md", lab_probes),
    "perf_lab": ("docs/performance.md", perf_lab),
    "perf_rebuilds": ("docs/performance.md", perf_rebuilds),
    "perf_throughput": ("docs/performance.md", perf_throughput),
    "perf_throughput_xla": ("docs/performance.md", perf_throughput_xla),
    "perf_builds": ("docs/performance.md", perf_builds),
    "perf_1e7": ("docs/performance.md", perf_1e7),
    "perf_precision": ("docs/performance.md", perf_precision),
    "perf_precision_split": ("docs/performance.md", perf_precision_split),
    "perf_startup": ("docs/performance.md", perf_startup),
    "perf_features": ("docs/performance.md", perf_features),
    "perf_peers": ("docs/performance.md", perf_peers),
    "perf_numbering": ("docs/performance.md", perf_numbering),
    "val_impacts": ("docs/validation.md", val_impacts),
    "val_triaxial": ("docs/validation.md", val_triaxial),
    "val_stability_dt": ("docs/validation.md", val_stability_dt),
    "val_stability_impact": ("docs/validation.md", val_stability_impact),
    "val_stability_compaction": ("docs/validation.md", val_stability_compaction),
    "val_stability_drift": ("docs/validation.md", val_stability_drift),
    "cal_measured": ("docs/calibration.md", cal_measured),
    "lab_true_triaxial": ("docs/laboratory.md", lab_true_triaxial),
}
if any((RESULTS / f"{silo_name(b, w)}.h5").exists() for b, w in SILO_CASES):
    BLOCKS["silo_cases"] = ("docs/silo.md", silo_cases)
if (RESULTS / "silo_jamming.json").exists():
    BLOCKS["silo_jamming"] = ("docs/silo.md", silo_jamming)
if (RESULTS / "hopper_3d.json").exists():
    BLOCKS["silo_hopper_3d"] = ("docs/silo.md", silo_hopper_3d)
if (RESULTS / "friction_sweep_3d_blocked.h5").exists():
    BLOCKS["lab_friction_3d_blocked"] = ("docs/laboratory.md", lambda: sweep_table("friction_sweep_3d_blocked"))
if (RESULTS / "calibration" / "validate_gradients.json").exists():
    BLOCKS["cal_gradients"] = ("docs/calibration.md", lambda: cal_gradients())
if (RESULTS / "calibration" / "validate_gradients_m32.json").exists():
    BLOCKS["cal_gradients_m32"] = ("docs/calibration.md", lambda: cal_gradients("validate_gradients_m32"))
if (RESULTS / "bench_renumber.json").exists():
    BLOCKS["perf_renumber"] = ("docs/performance.md", perf_renumber)
if (RESULTS / "calibration" / "validate_smoothing_2d.json").exists():
    BLOCKS["cal_smoothing"] = ("docs/calibration.md", cal_smoothing)
if (RESULTS / "calibration" / "contact_sensitivity_2d.json").exists():
    BLOCKS["cal_sensitivity"] = ("docs/calibration.md", cal_sensitivity)
if (RESULTS / "friction_sweep_2d.h5").exists():
    BLOCKS["lab_friction_2d"] = ("docs/laboratory.md", lab_friction_2d)
if (RESULTS / "friction_sweep_3d_blocked_servo40.h5").exists():
    BLOCKS["lab_friction_3d_blocked_servo40"] = ("docs/laboratory.md",
                                                 lambda: sweep_table("friction_sweep_3d_blocked_servo40"))
if (RESULTS / "friction_sweep_2d_blocked_mu0.9_servo40.h5").exists():
    BLOCKS["lab_friction_2d_blocked_servo40"] = ("docs/laboratory.md",
                                                 lambda: sweep_table("friction_sweep_2d_blocked_mu0.9_servo40"))
if (RESULTS / "friction_sweep_2d_blocked_mu0.9_servo80_gain5.h5").exists():
    BLOCKS["lab_friction_2d_blocked_servo80"] = ("docs/laboratory.md",
                                                 lambda: sweep_table("friction_sweep_2d_blocked_mu0.9_servo80_gain5"))
if (RESULTS / "friction_sweep_3d_free.h5").exists():
    BLOCKS["lab_friction_3d"] = ("docs/laboratory.md", lambda: sweep_table("friction_sweep_3d_free"))
    BLOCKS["perf_ensemble"] = ("docs/performance.md", perf_ensemble)
if SWEEP_SLOW:
    BLOCKS["lab_friction_2d_half_rate"] = ("docs/laboratory.md", sweep_rate_check)
if (RESULTS / "friction_sweep_2d_mu0.5_free_half_rate.h5").exists():
    BLOCKS["lab_rate_seeds_2d"] = ("docs/laboratory.md", lambda: sweep_rate_check(
        "friction_sweep_2d", ("friction_sweep_2d_mu0.5_free_half_rate",)))
if (RESULTS / "friction_sweep_3d_mu0.5_free_half_rate.h5").exists():
    BLOCKS["lab_rate_seeds_3d"] = ("docs/laboratory.md", lambda: sweep_rate_check(
        "friction_sweep_3d_free", ("friction_sweep_3d_mu0.5_free_half_rate",)))
if (RESULTS / "induced_anisotropy_3d.h5").exists():
    BLOCKS["lab_induced"] = ("docs/laboratory.md", lab_induced)
if (RESULTS / "rolling_sweep_2d.h5").exists():
    BLOCKS["lab_rolling_2d"] = ("docs/laboratory.md", lambda: sweep_table("rolling_sweep_2d", "rolling_friction"))


def block(name: str) -> str:
    """A block as it is pasted: the marker line, then the table (and its source line)."""
    return marker(name) + "\n" + BLOCKS[name][1]()


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("names", nargs="*", help="blocks to print (default: all)")
    ap.add_argument("--list", action="store_true", help="list the blocks and their files")
    a = ap.parse_args(argv)
    if a.list:
        for n, (path, _) in BLOCKS.items():
            print(f"{n:34s} {path}")
        return
    for n in a.names or BLOCKS:
        if n not in BLOCKS:
            raise SystemExit(f"unknown block {n!r}; --list shows them")
        print(f"## {n} -> {BLOCKS[n][0]}\n\n{block(n)}\n")


if __name__ == "__main__":
    sys.exit(main())
