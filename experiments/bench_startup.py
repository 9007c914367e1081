"""Start-up: the whole `jaxdem run` process of a small explicit scene, as a new user meets it.

The scene: the 8,000-sphere periodic lattice of the peer benchmark written out as an explicit scene
(every sphere's position, radius and velocity in the TOML, the material, law and time step of
configs/bench/periodic_3d.toml), 100 steps. Three cases, each a fresh process, in
rounds:

* ``cold``: nothing cached (a fresh Numba cache and a fresh compilation cache): the first run on a
  machine; and ``cold_serial``, the same with the fused pass's driver compiled in the process itself
  (``JAXDEM_COMPILE_ASIDE=0``) instead of by a helper process on the other core, the two taking turns
  in each round;
* ``first``: the fused pass's Numba kernels cached, the compilation cache empty: the first run of
  this kind of scene;
* ``second``: both caches warm: every later run.

Breakdown of each process: imports (``import jaxdem`` and JAX's CPU client) and reading the config
(TOML and validation), both timed in a separate process with the same caches; scene set-up (the
summary's total wall time less its run); compiling and running (the summary's); and the rest
(writing the result file, start and exit of the interpreter: the process's wall time less all of
the above).

    .venv/bin/python experiments/bench_startup.py                 # 3 rounds
    .venv/bin/python experiments/bench_startup.py --rounds 1 --steps 600
    .venv/bin/python experiments/bench_startup.py --compiles      # XLA compiles of one run, by module

Prints a table and writes experiments/results/startup.json and .png.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
CASES = ("cold", "cold_serial", "first", "second")
PARTS = ("imports_s", "config_s", "setup_s", "compile_s", "run_s", "rest_s")


def _scene_toml(steps: int) -> str:
    """The peer benchmark's lattice (configs/bench/periodic_3d.toml, :func:`jaxdem.lab.sample.cubic_lattice`)
    written out sphere by sphere: a ``[particles]`` table and its periodic ``[cell]``."""
    import tomllib

    import tomli_w

    from jaxdem.lab.sample import cubic_lattice
    base = tomllib.loads((ROOT / "configs" / "bench" / "periodic_3d.toml").read_text())
    smp = base["sample"]
    box, position, radius = cubic_lattice(smp["n_particles"], smp["diameters"][0], base["dim"], smp["lattice_overlap"])
    cfg = {k: v for k, v in base.items() if k != "sample"}
    cfg["particles"] = {"material": "quartz", "radius": radius.tolist(), "position": position.tolist(),
                        "velocity": [[0.0] * base["dim"]] * len(radius)}
    cfg["cell"] = {"box": box.tolist()}
    cfg["run"] = dict(base["run"], steps=steps, record_every=min(steps, 50), progress=False)
    return tomli_w.dumps(cfg)


def _env(numba_dir: Path, xla_dir: Path) -> dict:
    env = dict(os.environ)
    env.update(NUMBA_CACHE_DIR=str(numba_dir), JAXDEM_CACHE_DIR=str(xla_dir))
    return env


def one(case: str, work: Path, steps: int, numba_dir: Path, xla_dir: Path) -> dict:
    env = _env(numba_dir, xla_dir)
    if case == "cold_serial":
        env["JAXDEM_COMPILE_ASIDE"] = "0"
    cfg = work / "lattice.toml"
    cfg.write_text(_scene_toml(steps))
    jaxdem = [sys.executable, "-m", "jaxdem"]
    t0 = time.perf_counter()
    p = subprocess.run(jaxdem + ["run", str(cfg), "--out", str(work / f"{case}.h5")], env=env, capture_output=True,
                       text=True, cwd=work)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise RuntimeError(f"{case}: jaxdem run failed:\n{p.stderr[-2000:]}")
    summary = json.loads(p.stdout.strip().splitlines()[-1])
    t0 = time.perf_counter()
    probe = ("import time, jaxdem, jax; jax.devices(); t = time.perf_counter(); "
             f"jaxdem.load_config({str(cfg)!r}); print(time.perf_counter() - t)")
    p = subprocess.run([sys.executable, "-c", probe], env=env, check=True, capture_output=True, text=True)
    config_s = float(p.stdout.strip().splitlines()[-1])
    imports = time.perf_counter() - t0 - config_s
    setup = summary["total_wall_time_s"] - summary["wall_time_s"]
    return {"case": case, "wall_s": wall, "imports_s": imports, "config_s": config_s, "setup_s": setup,
            "compile_s": summary["compile_time_s"], "run_s": summary["wall_time_s"] - summary["compile_time_s"],
            "rest_s": wall - imports - config_s - summary["total_wall_time_s"], "steps": summary["steps"],
            "n_particles": summary["n_particles"]}


def count_compiles(steps: int) -> None:
    """Run the scene in this process, the compilation cache off, and print every XLA compilation
    by the jaxdem function that asked for it (the innermost jaxdem frame), with its seconds."""
    import collections
    import logging
    import traceback
    with tempfile.TemporaryDirectory() as d:
        cfg = Path(d) / "lattice.toml"
        cfg.write_text(_scene_toml(steps))
        os.environ["JAXDEM_CACHE_DIR"] = "off"
        import jax
        count, secs = collections.Counter(), collections.Counter()

        class Compiles(logging.Handler):
            def emit(self, record):
                msg = record.getMessage()
                if not msg.startswith("Finished XLA compilation"):
                    return
                frames = [f for f in traceback.extract_stack() if f"{os.sep}jaxdem{os.sep}" in f.filename]
                key = f"{Path(frames[-1].filename).name}:{frames[-1].name}" if frames else "(outside jaxdem)"
                count[key] += 1
                secs[key] += float(msg.rsplit(" in ", 1)[-1].split(" sec")[0])

        log = logging.getLogger("jax")
        log.addHandler(Compiles())
        log.setLevel(logging.DEBUG)
        log.propagate = False
        jax.config.update("jax_log_compiles", True)
        from jaxdem.cli import main as cli
        sys.argv = ["jaxdem", "run", str(cfg), "--out", str(Path(d) / "out.h5")]
        try:
            cli()
        except SystemExit:
            pass
    print(f"\n{sum(count.values())} XLA compilations, {sum(secs.values()):.1f} s:")
    for key, c in sorted(count.items(), key=lambda kv: -secs[kv[0]]):
        print(f"{c:5d} {secs[key]:6.2f} s  {key}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--out", default=str(HERE / "results" / "startup"))
    ap.add_argument("--compiles", action="store_true", help="count the XLA compilations of one run and stop")
    a = ap.parse_args()
    sys.path.insert(0, str(ROOT))
    if a.compiles:
        return count_compiles(a.steps)
    from jaxdem.app.run import source_revision
    revision = source_revision()
    rows = []
    for r in range(a.rounds):
        with tempfile.TemporaryDirectory() as d:
            d = Path(d)
            numba_dir, xla_dir = d / "numba", d / "xla"
            colds = ["cold", "cold_serial"] if r % 2 == 0 else ["cold_serial", "cold"]
            for case in colds + ["first", "second"]:
                if case == "first":   # Numba's kernels stay, the compilation cache goes
                    import shutil
                    shutil.rmtree(xla_dir, ignore_errors=True)
                if case == "cold_serial":   # caches of its own, left aside
                    row = one(case, d, a.steps, d / "numba_serial", d / "xla_serial")
                else:
                    row = one(case, d, a.steps, numba_dir, xla_dir)
                row["round"] = r
                rows.append(row)
                print(f"round {r} {case:>11}: {row['wall_s']:5.1f} s = imports {row['imports_s']:.1f} + config "
                      f"{row['config_s']:.1f} + set-up "
                      f"{row['setup_s']:.1f} + compile {row['compile_s']:.1f} + run {row['run_s']:.1f} + rest "
                      f"{row['rest_s']:.1f}", flush=True)
    med = {c: {k: statistics.median(r[k] for r in rows if r["case"] == c) for k in ("wall_s",) + PARTS}
           for c in CASES}
    print(f"\n{'case':>11} {'wall (s)':>9} " + " ".join(f"{p[:-2]:>9}" for p in PARTS) + "   (medians)")
    for c in CASES:
        print(f"{c:>11} {med[c]['wall_s']:>9.1f} " + " ".join(f"{med[c][p]:>9.1f}" for p in PARTS))
    import jax
    import numpy as np
    from bench_throughput import _cpu_model
    meta = {"date": datetime.now().isoformat(timespec="minutes"), "machine": platform.machine(),
            "cpu_model": _cpu_model(), "cpus": os.cpu_count(), "load_average": os.getloadavg(),
            "python": platform.python_version(), "jax": jax.__version__, "numpy": np.__version__, "git": revision,
            "rounds": a.rounds, "steps": a.steps, "scene": "configs/bench/periodic_3d.toml lattice, 8,000 spheres written out in [particles]"}
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps({"meta": meta, "medians": med, "rows": rows}, indent=1))
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6.5, 3.2))
    left = np.zeros(len(CASES))
    for p in PARTS:
        vals = np.array([med[c][p] for c in CASES])
        ax.barh(CASES, vals, left=left, label=p[:-2])
        left += vals
    ax.axvline(10, color="grey", ls="--", lw=0.8)
    ax.axvline(20, color="grey", ls=":", lw=0.8)
    ax.invert_yaxis()
    ax.set_xlabel("seconds, whole process (medians)")
    ax.set_title(f"jaxdem run, 8,000-sphere lattice, {a.steps} steps ({meta['date'][:10]}, {meta['cpus']} CPUs)",
                 fontsize=9)
    ax.legend(fontsize=8, ncol=6, loc="lower right")
    fig.tight_layout()
    fig.savefig(out.with_suffix(".png"), dpi=120)
    print(f"wrote {out.with_suffix('.json')} and {out.with_suffix('.png')}")


if __name__ == "__main__":
    sys.path.insert(0, str(HERE))
    main()
