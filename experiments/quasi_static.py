"""What buys a quasi-static shear at the least cost: a slower rate, more global damping, or local damping.

The paper keeps the unbalanced-force index (UFI) below 1 % while loading. Each variant is the
shipped dense test (``configs/biaxial_2d_dense.toml`` or ``configs/triaxial_3d_dense.toml``,
seed 1) with ``--set`` overrides of the shear rate, Cundall's global damping ``run.damping``
(on the fluctuating velocity) or Cundall's local damping ``run.local_damping``. Reported per
variant: the shear stage's mean and max UFI after the first 1 % of axial strain, its steps and
wall time (the cost), and the peak and residual friction angles. Runs two processes at a time,
each pinned to its own core.

    .venv/bin/python experiments/quasi_static.py                  # all variants (~20 min on 2 cores)
    .venv/bin/python experiments/quasi_static.py --only 3d        # the 3D variants only
    .venv/bin/python experiments/quasi_static.py --reuse          # tabulate existing results

Writes ``experiments/results/quasi_static/<variant>.h5`` and ``experiments/results/quasi_static.{json,md,png}``.
"""
from __future__ import annotations

import argparse
import datetime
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
OUT = HERE / "results" / "quasi_static"

# name: (config, overrides); the shear is stage 3 in both configs (checked at run time)
VARIANTS = {
    "2d_rate20": ("biaxial_2d_dense", {"stages[3].strain_rate": 20.0}),
    "2d_rate10": ("biaxial_2d_dense", {"stages[3].strain_rate": 10.0}),
    "2d_rate5": ("biaxial_2d_dense", {"stages[3].strain_rate": 5.0}),
    "2d_rate20_global1e5": ("biaxial_2d_dense", {"stages[3].strain_rate": 20.0, "run.damping": 1.0e5}),
    "2d_rate20_local0.3": ("biaxial_2d_dense", {"stages[3].strain_rate": 20.0, "run.local_damping": 0.3}),
    "2d_rate20_local0.7": ("biaxial_2d_dense", {"stages[3].strain_rate": 20.0, "run.local_damping": 0.7}),
    "3d_rate10": ("triaxial_3d_dense", {"stages[3].strain_rate": 10.0}),
    "3d_rate5": ("triaxial_3d_dense", {"stages[3].strain_rate": 5.0}),
    "3d_rate2.5": ("triaxial_3d_dense", {"stages[3].strain_rate": 2.5}),
    "3d_rate10_global1e5": ("triaxial_3d_dense", {"stages[3].strain_rate": 10.0, "run.damping": 1.0e5}),
    "3d_rate10_local0.3": ("triaxial_3d_dense", {"stages[3].strain_rate": 10.0, "run.local_damping": 0.3}),
    "3d_rate10_local0.7": ("triaxial_3d_dense", {"stages[3].strain_rate": 10.0, "run.local_damping": 0.7}),
}

#: variants that are Table runs of experiments/reproduce_tables.py (the same config at the same rate):
#: read from there, not run again. The Table runs made before the shipped rates became 5 1/s (2D) and
#: 2.5 1/s (3D) are kept under quasi_static/: 2d_rate20.h5 and 2d_rate10.h5, 3d_rate10.h5 and 3d_rate5.h5
#: (the 3D dense Table II run and its half-rate run at 10 and 5 1/s).
TABLE_RUNS: dict[str, str] = {}

_CORES: "queue.Queue[int]" = queue.Queue()


def run_variant(name: str) -> dict:
    config, sets = VARIANTS[name]
    out = OUT / f"{name}.h5"
    cmd = [sys.executable, "-m", "jaxdem", "run", str(ROOT / "configs" / f"{config}.toml"), "--out", str(out),
           "--set", "run.progress=false"]
    for k, v in sets.items():
        cmd += ["--set", f"{k}={v}"]
    core = _CORES.get()
    try:
        t0 = time.time()
        with open(OUT / f"{name}.log", "w") as f:
            rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, cwd=ROOT,
                                preexec_fn=lambda: os.sched_setaffinity(0, {core})).returncode
        wall = time.time() - t0
    finally:
        _CORES.put(core)
    if rc != 0:  # the stability guard stopped it: the partial result says where (see summarise)
        print(f"{name} failed (exit {rc}); see {OUT / (name + '.log')}")
    row = summarise(name)
    row["process_wall_s"] = wall
    return row


def _stage_kind(config: str, index) -> str:
    import tomllib
    stages = tomllib.loads((ROOT / "configs" / f"{config}.toml").read_text())["stages"]
    return stages[index]["kind"] if isinstance(index, int) and index < len(stages) else "?"


def summarise(name: str) -> dict | None:
    from jaxdem.io import read_result
    p = HERE / "results" / TABLE_RUNS[name] if name in TABLE_RUNS else OUT / f"{name}.h5"
    if not p.exists():
        return None
    s = read_result(p)["summary"]
    s = s if isinstance(s, dict) else json.loads(s)
    config, sets = VARIANTS[name]
    if not s.get("complete", True):
        return {"variant": name, "config": config, "overrides": sets, "dim": s["dim"], "failed": f"in stage {s.get('running_stage')} ({_stage_kind(config, s.get('running_stage'))}; last good "
                          f"state {s.get('steps_in_stage')} steps into it), {s.get('error', '')}",
                "file": str(p.relative_to(ROOT))}
    shear = [st for st in s["stages"] if st["kind"] == "shear"][0]
    return {"variant": name, "config": config, "overrides": sets, "dim": s["dim"],
            "mean_unbalanced_force_index": s["mean_unbalanced_force_index"],
            "max_unbalanced_force_index": s["max_unbalanced_force_index"],
            "peak_friction_angle_deg": s["peak_friction_angle_deg"],
            "residual_friction_angle_deg": s["residual_friction_angle_deg"],
            "initial_void_ratio": s["initial_void_ratio"],
            "shear_steps": shear["steps"], "shear_wall_s": shear["wall_time_s"], "file": str(p.relative_to(ROOT)),
            "commit": s["versions"].get("commit"), "dirty": s["versions"].get("dirty")}


def table(rows: list[dict]) -> str:
    lines = ["| variant | overrides | e0 | mean UFI | max UFI | shear steps | shear wall (s) | peak φ (°) | residual φ (°) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ov = ", ".join(f"`{k}={v}`" for k, v in r["overrides"].items()) or "shipped"
        if "failed" in r:
            lines.append(f"| {r['variant']} | {ov} | stopped by the stability guard: {r['failed']} |||||||")
            continue
        lines.append(f"| {r['variant']} | {ov} | {r['initial_void_ratio']:.3f} "
                     f"| {100 * r['mean_unbalanced_force_index']:.2f} % | {100 * r['max_unbalanced_force_index']:.2f} % "
                     f"| {r['shear_steps']} | {r['shear_wall_s']:.0f} "
                     f"| {r['peak_friction_angle_deg']:.2f} | {r['residual_friction_angle_deg']:.2f} |")
    return "\n".join(lines)


def figure(rows: list[dict], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, dim in zip(axes, (2, 3)):
        for r in (r for r in rows if r["dim"] == dim and "failed" not in r):
            kind = "local" if "local" in r["variant"] else "global" if "global" in r["variant"] else "rate"
            ax.scatter(r["shear_steps"], 100 * r["mean_unbalanced_force_index"], marker="o",
                       color={"rate": "C0", "global": "C1", "local": "C2"}[kind])
            ax.scatter(r["shear_steps"], 100 * r["max_unbalanced_force_index"], marker="^",
                       color={"rate": "C0", "global": "C1", "local": "C2"}[kind])
            ax.annotate(r["variant"].split("_", 1)[1], (r["shear_steps"], 100 * r["mean_unbalanced_force_index"]),
                        fontsize=7, xytext=(3, -8), textcoords="offset points")
        ax.axhline(1.0, color="k", lw=0.8, ls="--")
        ax.axhline(2.0, color="k", lw=0.8, ls=":")
        ax.set_xscale("log")
        ax.set_xlabel("shear steps (cost)")
        ax.set_ylabel("unbalanced-force index (%)  ● mean  ▲ max")
        ax.set_title(f"{dim}D dense, seed 1 (blue: rate, orange: global, green: local damping)", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", choices=["2d", "3d"], nargs="+", default=["2d", "3d"])
    ap.add_argument("--variants", nargs="+", help="run only these variants (the table lists all that exist)")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--reuse", action="store_true")
    a = ap.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    names = a.variants or [n for n in VARIANTS if n[:2] in a.only and n not in TABLE_RUNS]
    for n in names:  # the overrides address the shear as stages[3]
        if _stage_kind(VARIANTS[n][0], 3) != "shear":
            raise SystemExit(f"{n}: stage 3 of configs/{VARIANTS[n][0]}.toml is not the shear stage")
    if not a.reuse:
        for c in sorted(os.sched_getaffinity(0))[:a.jobs]:
            _CORES.put(c)
        # longest first, so the pool does not end on one long run
        order = sorted(names, key=lambda n: -(VARIANTS[n][1].get("stages[3].strain_rate", 100.0) ** -1
                                              * (3 if n.startswith("3d") else 1)))
        with ThreadPoolExecutor(max_workers=a.jobs) as pool:
            list(pool.map(run_variant, order))
    rows = [r for r in (summarise(n) for n in VARIANTS) if r is not None]
    text = table(rows)
    import jax
    head = (f"{datetime.date.today().isoformat()}, {platform.machine()} ({os.cpu_count()} cores), "
            f"Python {platform.python_version()}, jax {jax.__version__}; two processes at a time, one core each.")
    print(head + "\n\n" + text)
    (HERE / "results" / "quasi_static.md").write_text(head + "\n\n" + text + "\n")
    (HERE / "results" / "quasi_static.json").write_text(json.dumps({"header": head, "rows": rows}, indent=1))
    figure(rows, HERE / "results" / "quasi_static.png")


if __name__ == "__main__":
    main()
