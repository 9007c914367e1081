"""Reproduce Tables I (2D) and II (3D) of the reference paper, side by side, with figures.

Runs the four named configs (each a whole test: generation, compaction, shear, unloading),
writes their HDF5 and figures to experiments/results/, and prints/writes a markdown
table comparing our numbers with the paper's. ``--half-rate`` also reruns the dense
tests at half the shearing rate (quasi-static check: the peak angle must not move).

Each test runs as its own ``jaxdem run`` process; ``--jobs 2`` runs the dense and the
loose test of a pair at the same time, each process pinned to a core of its own (a
1000-particle step runs as fast on one core as on two), and the table reports the wall
time of each pair as well as of each test. (An earlier version passed malformed
XLA_FLAGS to the processes instead, which made each step 3x slower.)

    .venv/bin/python experiments/reproduce_tables.py --jobs 2        # all four, two at a time
    .venv/bin/python experiments/reproduce_tables.py --only biaxial_2d_dense --half-rate
    .venv/bin/python experiments/reproduce_tables.py --reuse         # only rebuild the table
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import queue
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
RESULTS = HERE / "results"

PAPER = {  # Table I (2D) and Table II (3D) of the reference paper
    "biaxial_2d_dense": {"isotropic_stress_pa": 550e3, "initial_void_ratio": 0.197, "initial_coordination_number": 3.774},
    "biaxial_2d_loose": {"isotropic_stress_pa": 535e3, "initial_void_ratio": 0.25, "initial_coordination_number": 3.162},
    "triaxial_3d_dense": {"isotropic_stress_pa": 76e3, "initial_void_ratio": 0.64, "initial_coordination_number": 5.05},
    "triaxial_3d_loose": {"isotropic_stress_pa": 70e3, "initial_void_ratio": 0.73, "initial_coordination_number": 4.25},
}


_FREE_CORES: "queue.Queue[int]" = queue.Queue()


def run_one(name: str, overrides=(), tag: str = "", pin: bool = False) -> dict:
    """One whole test as a ``jaxdem run`` process; returns its summary (plus start/end times)."""
    out = RESULTS / f"{name}{tag}.h5"
    cmd = [sys.executable, "-m", "jaxdem", "run", str(ROOT / "configs" / f"{name}.toml"), "--out", str(out),
           "--set", "run.progress=false"]
    for o in overrides:
        cmd += ["--set", o]
    core = _FREE_CORES.get() if pin else None
    pin_to = (lambda: os.sched_setaffinity(0, {core})) if core is not None else None
    t0 = time.time()
    log = RESULTS / f"{name}{tag}.log"
    try:
        with open(log, "w") as f:
            rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, preexec_fn=pin_to).returncode
    finally:
        if core is not None:
            _FREE_CORES.put(core)
    t1 = time.time()
    if rc != 0:
        raise SystemExit(f"{name}{tag} failed (exit {rc}); see {log}")
    s = load(name, tag)
    s["process_start"], s["process_end"] = t0, t1  # the CLI drew the figures beside the HDF5
    return s


def load(name: str, tag: str = "") -> dict | None:
    from jaxdem.io import read_result
    p = RESULTS / f"{name}{tag}.h5"
    if not p.exists():
        return None
    s = read_result(p)["summary"]
    return s if isinstance(s, dict) else json.loads(s)


def table(summaries: dict, half: dict) -> str:
    lines = ["| test | isotropic stress (kPa) ours / paper | e0 ours / paper | Z ours / paper (no rattlers) | "
             "peak φ (°) | residual φ (°) | ε1 at peak | final e | max UFI (shear) | wall time (s) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, s in summaries.items():
        if s is None:
            continue
        p = PAPER[name]
        lines.append(
            f"| {name} | {s['isotropic_stress_pa'] / 1e3:.1f} / {p['isotropic_stress_pa'] / 1e3:.0f} "
            f"| {s['initial_void_ratio']:.3f} / {p['initial_void_ratio']:.3f} "
            f"| {s['initial_coordination_number']:.3f} / {p['initial_coordination_number']:.3f} "
            f"({s['initial_coordination_number_no_rattlers']:.3f}) "
            f"| {s['peak_friction_angle_deg']:.1f} | {s['residual_friction_angle_deg']:.1f} "
            f"| {s['axial_strain_at_peak']:.3f} | {s['final_void_ratio']:.3f} "
            f"| {s['max_unbalanced_force_index']:.3f} | {s['wall_time_s']:.0f} |")
    for name, s in half.items():
        if s is None or summaries.get(name) is None:
            continue
        full = summaries[name]
        lines.append(f"\nHalf shearing rate, {name}: peak φ {s['peak_friction_angle_deg']:.2f}° vs "
                     f"{full['peak_friction_angle_deg']:.2f}° (difference "
                     f"{s['peak_friction_angle_deg'] - full['peak_friction_angle_deg']:+.2f}°), residual "
                     f"{s['residual_friction_angle_deg']:.2f}° vs {full['residual_friction_angle_deg']:.2f}°.")
    return "\n".join(lines)


def wall_end(summaries) -> float:
    return max(s["process_end"] for s in summaries)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", nargs="+", default=list(PAPER))
    ap.add_argument("--half-rate", action="store_true")
    ap.add_argument("--jobs", type=int, default=1, help="tests run at the same time (one per core)")
    ap.add_argument("--reuse", action="store_true", help="do not run; tabulate existing results")
    a = ap.parse_args()
    RESULTS.mkdir(parents=True, exist_ok=True)
    jobs = [(name, (), "") for name in a.only]
    if a.half_rate:
        import jaxdem
        for name in a.only:
            if "dense" in name:
                cfg = jaxdem.load_config(ROOT / "configs" / f"{name}.toml")
                k = [i for i, s in enumerate(cfg["stages"]) if s["kind"] == "shear"][0]
                jobs.append((name, (f"stages[{k}].strain_rate={cfg['stages'][k]['strain_rate'] / 2}",), "_half_rate"))
    results = {}
    if a.reuse:
        results = {(n, t): load(n, t) for n, _, t in jobs}
    else:
        cores = sorted(os.sched_getaffinity(0))
        if a.jobs > len(cores):
            raise SystemExit(f"--jobs {a.jobs}: this process may use only {len(cores)} cores")
        for c in cores[:a.jobs]:
            _FREE_CORES.put(c)
        with ThreadPoolExecutor(max_workers=a.jobs) as pool:
            futures = {(n, t): pool.submit(run_one, n, o, t, a.jobs > 1) for n, o, t in jobs}
            results = {k: f.result() for k, f in futures.items()}
    summaries = {n: results.get((n, ""), None) for n in PAPER}
    half = {n: results.get((n, "_half_rate"), None) for n in PAPER if "dense" in n}
    for name in PAPER:
        summaries[name] = summaries[name] or load(name)
        if "dense" in name:
            half[name] = half[name] or load(name, "_half_rate")
    text = table(summaries, half)
    lines = []
    for pair in (("biaxial_2d_dense", "biaxial_2d_loose"), ("triaxial_3d_dense", "triaxial_3d_loose")):
        ss = [results.get((n, "")) for n in pair]
        if all(s is not None and "process_start" in s for s in ss):
            wall = max(s["process_end"] for s in ss) - min(s["process_start"] for s in ss)
            lines.append(f"Wall time of the pair {pair[0]} + {pair[1]} ({a.jobs} at a time, whole processes "
                         f"including start-up and compiling, {time.strftime('%Y-%m-%d %H:%M', time.localtime(wall_end(ss)))}): "
                         f"{wall:.0f} s.")
    # keep the lines of the pairs that were not run this time
    path = RESULTS / "pair_times.md"
    old = path.read_text().splitlines() if path.exists() else []
    ran = {line.split(" (")[0] for line in lines}
    lines = [line for line in old if line.strip() and line.split(" (")[0] not in ran] + lines
    if lines:
        text += "\n\n" + "\n".join(lines)
        path.write_text("\n".join(lines) + "\n")
    print(text)
    (RESULTS / "tables.md").write_text(
        f"Machine: {platform.machine()} ({os.cpu_count()} cores), Python {platform.python_version()}.\n\n"
        + text + "\n")


if __name__ == "__main__":
    main()
