"""An ensemble as one batched program against its members run as separate processes.

    .venv/bin/python experiments/bench_ensemble.py                 # 8 members of the 2D sweep
    .venv/bin/python experiments/bench_ensemble.py --friction 0.1 0.3 0.5 0.7 0.9 --seeds 1 2 3 4   # all 40

A: ``jaxdem run configs/friction_sweep_2d.toml`` restricted to the chosen members (one
process, one batched program). B: the same members, each its own config without
``[ensemble]`` (written by :mod:`jaxdem.io.config.ensemble`), run as separate ``jaxdem run``
processes two at a time (the machine's two cores). A and B alternate ``--repeats`` times.
Measured: wall time (A: the process; B: the pool), the largest resident memory of a process
(``/usr/bin/time``), the particle-steps of the members' own protocols per second, and the
rebuild share of the batch (steps that ran the neighbor-list rebuild, against the members' own
rebuild counts). Writes ``experiments/results/ensemble_bench.{json,png}`` and prints a table.
"""
from __future__ import annotations

import argparse
import concurrent.futures as cf
import datetime
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
PY = str(ROOT / ".venv" / "bin" / "python") if (ROOT / ".venv" / "bin" / "python").exists() else sys.executable


def timed(cmd: list[str]) -> dict:
    """Run ``cmd`` under /usr/bin/time -v: wall seconds, max RSS (MiB), the summary (last stdout line)."""
    t0 = time.perf_counter()
    res = subprocess.run(["/usr/bin/time", "-v", *cmd], capture_output=True, text=True, cwd=ROOT)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{res.stderr[-3000:]}")
    rss = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", res.stderr).group(1)) / 1024
    return {"wall_s": wall, "max_rss_mib": rss, "summary": json.loads(res.stdout.strip().splitlines()[-1])}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/friction_sweep_2d.toml")
    ap.add_argument("--friction", type=float, nargs="+", default=[0.1, 0.5])
    ap.add_argument("--rotation", nargs="+", default=["free", "blocked"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--set", action="append", default=[], help="further --set overrides for every run")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--out", default="experiments/results/ensemble_bench")
    args = ap.parse_args(argv)

    from jaxdem.io.config import dump_toml, load_config
    from jaxdem.io.config.ensemble import members
    sets = [f"ensemble.friction={json.dumps(args.friction)}", f"ensemble.rotation={json.dumps(args.rotation)}",
            f"ensemble.seed={json.dumps(args.seeds)}", *args.set]
    cfg = load_config(ROOT / args.config, sets)
    ms = members(cfg)
    tmp = Path(tempfile.mkdtemp(prefix="bench_ensemble_"))
    member_files = []
    for m in ms:
        f = tmp / f"member{m.index:03d}.toml"
        c = dict(m.cfg)
        c["run"] = dict(c["run"], progress=False)
        f.write_text(dump_toml(c))
        member_files.append(f)
    batched_cmd = [PY, "-m", "jaxdem", "run", str(ROOT / args.config), *sum((["--set", s] for s in sets), []),
                   "--set", "run.progress=false", "--out", str(tmp / "batched.h5")]

    rows = []
    for rep in range(args.repeats):
        a = timed(batched_cmd)
        t0 = time.perf_counter()
        with cf.ThreadPoolExecutor(2) as pool:
            singles = list(pool.map(lambda f: timed([PY, "-m", "jaxdem", "run", str(f), "--out",
                                                      str(f.with_suffix(".h5"))]), member_files))
        b_wall = time.perf_counter() - t0
        s = a["summary"]
        n = s["n_particles"]
        member_steps = s["member_steps"]
        shear = [st for st in s["stages"] if st["kind"] == "shear"][0]
        rows.append({
            "repeat": rep, "members": len(ms), "n_particles": n,
            "batched_wall_s": a["wall_s"], "separate_wall_s": b_wall,
            "batched_max_rss_mib": a["max_rss_mib"],
            "single_max_rss_mib": max(x["max_rss_mib"] for x in singles),
            "batched_particle_steps_per_s": n * member_steps / a["wall_s"],
            "separate_particle_steps_per_s": n * sum(x["summary"]["steps"] for x in singles) / b_wall,
            "single_process_particle_steps_per_s": sum(x["summary"]["particle_steps_per_s"] for x in singles)
            / len(singles),
            "shear_batch_steps": shear["batch_steps"], "shear_refresh_steps": shear["refresh_steps"],
            "shear_member_rebuilds_mean": shear["member_rebuilds_mean"],
            "shear_member_steps_mean": shear["member_steps_mean"],
            "steps_equal": [x["summary"]["steps"] for x in singles] == [e["steps"] for e in s["members"]],
        })
    import jax
    meta = {"date": datetime.date.today().isoformat(), "machine": platform.machine(), "cpus": os.cpu_count(),
            "processor": platform.processor() or platform.machine(), "python": platform.python_version(),
            "jax": jax.__version__, "config": args.config, "sets": sets,
            "commit": a["summary"]["versions"].get("commit"), "dirty": a["summary"]["versions"].get("dirty")}
    out = {"meta": meta, "rows": rows}
    Path(args.out + ".json").write_text(json.dumps(out, indent=1))

    print(f"# {len(ms)} members of {n} particles ({args.config}), {meta['date']}, {meta['cpus']} CPUs, jax "
          f"{meta['jax']}, commit {meta['commit']} (dirty {meta['dirty']})")
    print("| repeat | batched wall (s) | separate, 2 at a time (s) | ratio | batched RSS (MiB) | single RSS (MiB) | "
          "batch Mparticle-steps/s | separate | refresh share (batch) | rebuild share (member) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['repeat']} | {r['batched_wall_s']:.0f} | {r['separate_wall_s']:.0f} | "
              f"{r['separate_wall_s'] / r['batched_wall_s']:.2f} | {r['batched_max_rss_mib']:.0f} | "
              f"{r['single_max_rss_mib']:.0f} | {r['batched_particle_steps_per_s'] / 1e6:.2f} | "
              f"{r['separate_particle_steps_per_s'] / 1e6:.2f} | "
              f"{r['shear_refresh_steps'] / r['shear_batch_steps']:.4f} | "
              f"{r['shear_member_rebuilds_mean'] / r['shear_member_steps_mean']:.4f} |")

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (x, y) = plt.subplots(1, 2, figsize=(9, 3.6))
    r = rows[-1]
    x.bar(["batched\n(1 process)", "separate\n(2 at a time)"], [r["batched_wall_s"], r["separate_wall_s"]],
          color=["C0", "C1"])
    x.set_ylabel("wall time (s)")
    y.bar(["batched\n(1 process)", "one member\n(largest)"], [r["batched_max_rss_mib"], r["single_max_rss_mib"]],
          color=["C0", "C1"])
    y.set_ylabel("max resident memory (MiB)")
    fig.suptitle(f"{len(ms)} members x {n} particles, {meta['cpus']} CPUs, {meta['date']}", fontsize=10)
    fig.tight_layout()
    fig.savefig(args.out + ".png", dpi=120)


if __name__ == "__main__":
    main()
