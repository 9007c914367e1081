"""How much the prepared states of Tables I and II vary with the random sample (the seed).

Runs only the preparation stages (every stage before the first ``shear``) of the lab
configs for several seeds and reports, for each, the isotropic stress, the void ratio e0
and the coordination numbers at the end of preparation, with mean and standard
deviation over the seeds next to the paper's values. Two processes at a time, each
pinned to its own core. Writes experiments/results/prep_seeds.json and prep_seeds.md.

    .venv/bin/python experiments/prep_seeds.py                                   # 2D and 3D, seeds 1-4
    .venv/bin/python experiments/prep_seeds.py --only biaxial_2d_loose --seeds 1 2 3 4 5 6
    .venv/bin/python experiments/prep_seeds.py --only biaxial_2d_loose --set "stages[0].target_void_ratio=0.34" \
        --out /tmp/probe                                                         # probe a preparation
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from queue import Queue

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))

from reproduce_tables import PAPER  # noqa: E402


def one_case(name: str, seed: int, overrides=()) -> dict:
    """Prepare ``configs/<name>.toml`` with ``seed`` (and ``--set`` overrides) in this process;
    the state at the end."""
    import numpy as np

    import jaxdem
    from jaxdem.app.scenes import build_lab_scene
    from jaxdem.lab.protocol import Protocol
    cfg = jaxdem.load_config(ROOT / "configs" / f"{name}.toml", [f"seed={seed}", "run.progress=false", *overrides])
    kinds = [s["kind"] for s in cfg["stages"]]
    cfg["stages"] = cfg["stages"][:kinds.index("shear")] if "shear" in kinds else cfg["stages"]
    t0 = time.perf_counter()
    p = Protocol(cfg, build_lab_scene(cfg), progress=False).run_all()
    h = p.history()
    last = -1
    return {"config": name, "seed": seed, "steps": int(p.steps), "wall_s": time.perf_counter() - t0,
            "isotropic_stress_pa": float(np.mean(np.diagonal(h["stress"][last]))),
            "void_ratio": float(h["void_ratio"][last]),
            "coordination_number": float(h["coordination_number"][last]),
            "coordination_number_no_rattlers": float(h["coordination_number_no_rattlers"][last]),
            "stages_reached": all(i.get("reached", True) for i in p.stage_info)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", nargs="+", default=list(PAPER))
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4])
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", default=str(HERE / "results" / "prep_seeds"))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="config override for every case (e.g. a compaction friction to probe)")
    ap.add_argument("--case", nargs=2, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.case:
        print(json.dumps(one_case(a.case[0], int(a.case[1]), a.set)))
        return
    import numpy as np
    cores: Queue = Queue()
    for c in sorted(os.sched_getaffinity(0))[:a.jobs]:
        cores.put(c)

    def launch(name, seed):
        core = cores.get()
        try:
            sets = [x for o in a.set for x in ("--set", o)]
            p = subprocess.run([sys.executable, __file__, "--case", name, str(seed), *sets], capture_output=True, text=True,
                               preexec_fn=lambda: os.sched_setaffinity(0, {core}))
        finally:
            cores.put(core)
        if p.returncode != 0:
            raise SystemExit(f"{name} seed {seed} failed:\n{p.stderr[-2000:]}")
        r = json.loads(p.stdout.strip().splitlines()[-1])
        print(f"{name:<18} seed {seed}: e0 {r['void_ratio']:.4f}, p {r['isotropic_stress_pa'] / 1e3:.1f} kPa, "
              f"Z {r['coordination_number']:.3f} ({r['coordination_number_no_rattlers']:.3f}), "
              f"{r['steps']} steps, {r['wall_s']:.0f} s", flush=True)
        return r

    with ThreadPoolExecutor(max_workers=a.jobs) as pool:
        futures = [pool.submit(launch, name, seed) for name in a.only for seed in a.seeds]
        rows = [f.result() for f in futures]
    lines = ["| config | seeds | e0 mean ± sd (min–max) | paper e0 | Z mean ± sd | Z no rattlers | paper Z | "
             "stress kPa (mean) |", "|---|---|---|---|---|---|---|---|"]
    for name in a.only:
        sel = [r for r in rows if r["config"] == name]
        e = np.array([r["void_ratio"] for r in sel])
        z = np.array([r["coordination_number"] for r in sel])
        znr = np.array([r["coordination_number_no_rattlers"] for r in sel])
        p = np.array([r["isotropic_stress_pa"] for r in sel])
        ref = PAPER[name]
        lines.append(f"| {name} | {len(sel)} | {e.mean():.4f} ± {e.std(ddof=1) if len(e) > 1 else 0:.4f} "
                     f"({e.min():.4f}–{e.max():.4f}) | {ref['initial_void_ratio']} | "
                     f"{z.mean():.3f} ± {z.std(ddof=1) if len(z) > 1 else 0:.3f} | {znr.mean():.3f} | "
                     f"{ref['initial_coordination_number']} | {p.mean() / 1e3:.1f} |")
    table = "\n".join(lines)
    print("\n" + table)
    meta = {"date": datetime.datetime.now().isoformat(timespec="seconds"), "load_average": os.getloadavg(),
            "overrides": a.set,
            "machine": platform.machine(), "cpus": os.cpu_count(), "python": platform.python_version()}
    out = Path(a.out)
    out.with_suffix(".json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    extra = f", overrides {a.set}" if a.set else ""
    out.with_suffix(".md").write_text(f"Preparation only, seeds {a.seeds}{extra} ({meta['date']}).\n\n{table}\n")
    print(f"wrote {out.with_suffix('.json')} and {out.with_suffix('.md')}")


if __name__ == "__main__":
    import importlib
    importlib.import_module("jaxdem")  # first: it sets XLA_FLAGS before jax starts its backend
    import jax
    jax.config.update("jax_enable_x64", True)  # float64 scenes: 64-bit JAX is this program's choice
    main()
