"""Reproduce Tables I (2D) and II (3D) of the reference paper, side by side, with figures.

Runs the four named configs (each a whole test: generation, compaction, shear, unloading),
writes their HDF5 and figures to experiments/results/, and prints/writes a markdown
table comparing our numbers with the paper's. ``--half-rate`` also reruns the dense
tests at half the shearing rate (quasi-static check: the peak angle must not move).

    .venv/bin/python experiments/reproduce_tables.py                 # all four
    .venv/bin/python experiments/reproduce_tables.py --only biaxial_2d_dense --half-rate
    .venv/bin/python experiments/reproduce_tables.py --reuse         # only rebuild the table
"""
from __future__ import annotations

import argparse
import json
import platform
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


def run_one(name: str, overrides=(), tag: str = "") -> dict:
    import jaxdem
    from jaxdem.plot import plot_result
    cfg = jaxdem.load_config(ROOT / "configs" / f"{name}.toml", list(overrides) + ["run.progress=false"])
    out = RESULTS / f"{name}{tag}.h5"
    summary = jaxdem.run(cfg, out=out)
    plot_result(out, RESULTS)
    return summary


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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", nargs="+", default=list(PAPER))
    ap.add_argument("--half-rate", action="store_true")
    ap.add_argument("--reuse", action="store_true", help="do not run; tabulate existing results")
    a = ap.parse_args()
    RESULTS.mkdir(parents=True, exist_ok=True)
    summaries, half = {}, {}
    for name in a.only:
        summaries[name] = load(name) if a.reuse else run_one(name)
        if a.half_rate and "dense" in name:
            import jaxdem
            cfg = jaxdem.load_config(ROOT / "configs" / f"{name}.toml")
            k = [i for i, s in enumerate(cfg["stages"]) if s["kind"] == "shear"][0]
            rate = cfg["stages"][k]["strain_rate"]
            half[name] = load(name, "_half_rate") if a.reuse else run_one(
                name, [f"stages[{k}].strain_rate={rate / 2}"], "_half_rate")
    for name in PAPER:
        summaries.setdefault(name, load(name))
        if "dense" in name:
            half.setdefault(name, load(name, "_half_rate"))
    text = table(summaries, half)
    print(text)
    (RESULTS / "tables.md").write_text(
        f"Machine: {platform.machine()}, Python {platform.python_version()}.\n\n" + text + "\n")


if __name__ == "__main__":
    main()
