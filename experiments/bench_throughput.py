"""Throughput of a dense periodic frictional Hertz–Mindlin packing (configs/bench/periodic_{2,3}d.toml).

Each case runs in its own process (so peak memory is per case): N spheres on a
periodic cubic/square lattice, each overlapping its neighbours by 0.1 % of d,
friction 0.5 with tangential history, dt = 0.25 Rayleigh step; each case with the
neighbor builds asked for (``neighbors.build``). Prints a table (with the peak resident
memory of the case's process and one rebuild's cost in steps), writes
experiments/results/throughput.json and throughput.png.

    .venv/bin/python experiments/bench_throughput.py                 # default sizes
    .venv/bin/python experiments/bench_throughput.py --dims 3 --sizes 10000 --precisions float32 float64
    .venv/bin/python experiments/bench_throughput.py --dims 3 --sizes 10000 100000 1000000 \
        --precisions float64 --builds jax_md binned --out experiments/results/throughput_builds
    .venv/bin/python experiments/bench_throughput.py --scene random --dims 3 --sizes 1000000 \
        --precisions float64 --builds binned --out experiments/results/throughput_random_1e6
    .venv/bin/python experiments/bench_throughput.py --dims 2 3 --sizes 10000 100000 --rounds 3 \
        --out experiments/results/throughput_precision      # float32 against float64, interleaved
    .venv/bin/python experiments/bench_throughput.py --from-json experiments/results/throughput_fused.json \
        experiments/results/throughput_fused_1e6.json --out experiments/results/throughput_fused_all
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


def random_packing_scene(n: int, cfg):
    """The committed dense random packing of 8,000 spheres (experiments/results/
    peers_random_packing.npz, configs/bench/random_3d.toml) tiled k × k × k, k = round((n / 8000)^⅓):
    a dense random packing of about n spheres in its periodic cell, numbered along space."""
    import numpy as np
    from jaxdem.app.scenes import scene_kwargs
    from jaxdem.engine import make_scene
    from jaxdem.space.order import spatial_order
    data = np.load(HERE / "results" / "peers_random_packing.npz")
    lengths = np.diag(data["cell"])
    k = max(1, round((n / len(data["radius"])) ** (1.0 / 3.0)))
    shifts = np.stack(np.meshgrid(*[np.arange(k)] * 3, indexing="ij"), -1).reshape(-1, 3) * lengths
    position = (np.mod(data["position"], lengths)[None] + shifts[:, None]).reshape(-1, 3)
    radius = np.tile(data["radius"], len(shifts))
    box = np.diag(lengths * k)
    order = spatial_order(position, 2.0 * float(radius.max()), box)
    return make_scene(position=position[order], radius=radius[order], species=np.zeros(len(radius), np.int32),
                      box_rows=box, **scene_kwargs(cfg))


def one_case(dim: int, n: int, precision: str, steps: int, build: str = "auto", scene_kind: str = "lattice") -> dict:
    """Run one case in this process and return its measurements (``scene_kind``: ``lattice``, or
    ``random``: :func:`random_packing_scene`, 3D only)."""
    import resource
    import time

    import jaxdem
    from jaxdem.app.scenes import build_scene
    from jaxdem.engine import run
    cfg = jaxdem.load_config(ROOT / "configs" / "bench" / f"periodic_{dim}d.toml",
                             [f"sample.n_particles={n}", f"precision=\"{precision}\"", f"run.steps={steps}",
                              f"neighbors.build=\"{build}\""])
    t0 = time.perf_counter()
    scene = build_scene(cfg) if scene_kind == "lattice" else random_packing_scene(n, cfg)
    build_s = time.perf_counter() - t0
    out = run(scene, steps, record_every=steps, chunk_steps=steps, progress=False, donate=True)
    contacts = float(out.history["contacts"][-1])
    # cost of one neighbor-list rebuild (jax-md cell list + our per-pair pruning), compiled alone
    import jax
    st = out.scene.state
    rebuild = jax.jit(lambda pos, nb, box: out.scene.neighbor_fns.update(pos, nb, box=box))
    jax.block_until_ready(rebuild(st.position, st.neighbors, st.box))
    times = []
    for _ in range(5 if scene.n < 500_000 else 3):
        t1 = time.perf_counter()
        jax.block_until_ready(rebuild(st.position, st.neighbors, st.box))
        times.append(time.perf_counter() - t1)
    rebuild_ms = 1e3 * sorted(times)[len(times) // 2]
    from jaxdem.space.neighbors import resolve_neighbor_build
    return {"dim": dim, "n": scene.n, "scene": scene_kind, "precision": precision,
            "neighbor_build": resolve_neighbor_build(build, scene.n),
            "steps": out.steps, "build_s": build_s,
            "compile_s": out.compile_time_s, "run_s": out.run_time_s,
            "ms_per_step": 1e3 * out.run_time_s / out.steps,
            "particle_steps_per_s": scene.n * out.steps / out.run_time_s,
            "contacts": contacts, "contact_steps_per_s": contacts * out.steps / out.run_time_s,
            "neighbor_capacity": int(out.scene.state.neighbors.idx.shape[1]),
            "rebuilds": int(out.scene.state.rebuilds), "rebuild_ms": rebuild_ms,
            "rebuild_share": int(out.scene.state.rebuilds) * rebuild_ms / (1e3 * out.run_time_s),
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            "device_peak_mb": _device_peak_mb()}


def _device_peak_mb():
    """The accelerator's peak memory in use (MiB) where its runtime reports it (a GPU), else None."""
    import jax
    stats = jax.devices()[0].memory_stats() or {}
    peak = stats.get("peak_bytes_in_use")
    return None if peak is None else peak / 2**20


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dims", type=int, nargs="+", default=[2, 3])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 100000])
    ap.add_argument("--precisions", nargs="+", default=["float64", "float32"])
    ap.add_argument("--builds", nargs="+", default=["auto"], choices=["auto", "jax_md", "binned"],
                    help="neighbor builds (neighbors.build) to run each case with")
    ap.add_argument("--particle-steps", type=float, default=2e7, help="work per case (sets the step count)")
    ap.add_argument("--out", default=str(HERE / "results" / "throughput"))
    ap.add_argument("--from-json", nargs="+", metavar="JSON",
                    help="no runs: draw the rows of these result files in one figure (--out: its name)")
    ap.add_argument("--scene", choices=("lattice", "random"), default="lattice",
                    help="lattice: the cubic lattice of configs/bench/periodic_{2,3}d.toml; random: the 8,000-sphere "
                         "dense random packing of experiments/results/peers_random_packing.npz tiled to about N "
                         "(3D only)")
    ap.add_argument("--rounds", type=int, default=1,
                    help="run every case this many times, one round of all cases after another (interleaved: "
                         "the machine's drift spreads over all cases); the figure and the summary give medians, "
                         "and the float64/float32 time ratio of each (dim, N) per round")
    ap.add_argument("--case", nargs=6, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.case:
        print(json.dumps(one_case(int(a.case[0]), int(a.case[1]), a.case[2], int(a.case[3]), a.case[4], a.case[5])))
        return
    if a.from_json:
        parts = [json.loads(Path(f).read_text()) for f in a.from_json]
        rows = sorted((r for part in parts for r in part["rows"]), key=lambda r: (r["dim"], r["precision"], r["n"]))
        _plot(rows, parts[0]["meta"], Path(a.out).with_suffix(".png"),
              note="runs: " + ", ".join(f"{Path(f).stem} ({part['meta']['date'][:16]})"
                                         for f, part in zip(a.from_json, parts)))
        print(f"wrote {Path(a.out).with_suffix('.png')}")
        return
    if a.scene == "random" and a.dims != [3]:
        ap.error("--scene random is a 3D packing: give --dims 3")
    import jax
    from jaxdem.app.run import source_revision
    revision = source_revision()   # at the start: the code that runs
    rows = []
    header = f"{'dim':>3} {'N':>8} {'precision':>9} {'build':>6} {'steps':>6} {'scene s':>7} {'compile s':>9} " \
             f"{'ms/step':>9} {'Mpart-steps/s':>13} {'Mcontact-steps/s':>16} {'rebuilds':>8} {'rebuild ms':>10} " \
             f"{'rebuild/step':>12} {'peak MB':>8}"
    print(header)
    cases = [(dim, n, prec, build) for dim in a.dims for n in a.sizes for prec in a.precisions for build in a.builds]
    for rnd in range(a.rounds):
        for dim, n, prec, build in cases:
            steps = int(max(50, min(5000, a.particle_steps / n)))
            env = dict(os.environ)
            p = subprocess.run([sys.executable, __file__, "--case", str(dim), str(n), prec, str(steps), build,
                                a.scene],
                               capture_output=True, text=True, env=env)
            if p.returncode != 0:
                print(f"{dim:>3} {n:>8} {prec:>9} {build:>6}  failed: {p.stderr.strip().splitlines()[-1:]}")
                continue
            r = json.loads(p.stdout.strip().splitlines()[-1])
            r["round"] = rnd
            rows.append(r)
            print(f"{r['dim']:>3} {r['n']:>8} {r['precision']:>9} {r['neighbor_build']:>6} {r['steps']:>6} "
                  f"{r['build_s']:>7.1f} {r['compile_s']:>9.1f} "
                  f"{r['ms_per_step']:>9.3f} {r['particle_steps_per_s'] / 1e6:>13.2f} "
                  f"{r['contact_steps_per_s'] / 1e6:>16.2f} {r['rebuilds']:>8} {r['rebuild_ms']:>10.2f} "
                  f"{r['rebuild_ms'] / r['ms_per_step']:>12.1f} {r['peak_rss_mb']:>8.0f}",
                  flush=True)
    import datetime
    meta = {"date": datetime.datetime.now().isoformat(timespec="seconds"), "load_average": os.getloadavg(),
            "machine": platform.processor() or platform.machine(), "cpu_model": _cpu_model(), "cpus": os.cpu_count(),
            "git": revision,
            "python": platform.python_version(), "jax": jax.__version__, "device": str(jax.devices()[0]),
            "scene": ("periodic cubic lattice, overlap 0.1 % d" if a.scene == "lattice" else
                      "dense random packing (peers_random_packing.npz) tiled k^3") +
                     ", Hertz-Mindlin, mu = 0.5, dt = 0.25 Rayleigh"}
    meta["rounds"] = a.rounds
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    ratios = precision_ratios(rows)
    for (dim, n), per_round in sorted(ratios.items()):
        print(f"{dim}D N={n}: float64/float32 time per step {_median(per_round):.2f} (rounds: "
              f"{', '.join(f'{x:.2f}' for x in per_round)})")
    out.with_suffix(".json").write_text(json.dumps(
        {"meta": meta, "rows": rows, "precision_ratios": [{"dim": d, "n": n, "per_round": v, "median": _median(v)}
                                                          for (d, n), v in sorted(ratios.items())]}, indent=1))
    _plot(median_rows(rows), meta, out.with_suffix(".png"))
    print(f"wrote {out.with_suffix('.json')} and {out.with_suffix('.png')}")


def _median(values):
    v = sorted(values)
    return 0.5 * (v[(len(v) - 1) // 2] + v[len(v) // 2])


def _key(r):
    return r["dim"], r["n"], r["precision"], r.get("neighbor_build", "jax_md"), r.get("scene", "lattice")


def median_rows(rows):
    """One row per case: the round of median time per step (rows without rounds pass through)."""
    groups = {}
    for r in rows:
        groups.setdefault(_key(r), []).append(r)
    return [sorted(g, key=lambda r: r["ms_per_step"])[(len(g) - 1) // 2] for g in groups.values()]


def precision_ratios(rows):
    """(dim, N) -> the float64/float32 ratio of the time per step in each round that ran both."""
    at = {(r["dim"], r["n"], r["precision"], r.get("round", 0)): r["ms_per_step"] for r in rows}
    out = {}
    for (dim, n, prec, rnd), t in at.items():
        if prec == "float64" and (dim, n, "float32", rnd) in at:
            out.setdefault((dim, n), []).append(t / at[(dim, n, "float32", rnd)])
    return out


def _cpu_model() -> str:
    """The CPU's model name (Linux), or the platform's machine type."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.machine()


def _plot(rows, meta, path: Path, note: str = "") -> None:
    """Against N, one line per dimension, precision and neighbor build: particle-steps/s, peak
    resident memory, and a rebuild's cost in steps."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    for dim in sorted({r["dim"] for r in rows}):
        for prec in sorted({r["precision"] for r in rows}, reverse=True):
            for build in sorted({r.get("neighbor_build", "jax_md") for r in rows}):
                sel = sorted((r for r in rows if r["dim"] == dim and r["precision"] == prec
                              and r.get("neighbor_build", "jax_md") == build), key=lambda r: r["n"])
                if not sel:
                    continue
                n = [r["n"] for r in sel]
                style = dict(marker="o", ls="-" if build == "binned" else "--", label=f"{dim}D {prec} {build}")
                kinds = sorted({r.get("scene", "lattice") for r in sel})
                if kinds != ["lattice"]:
                    style["label"] += " " + "/".join(kinds)
                axes[0].loglog(n, [r["particle_steps_per_s"] for r in sel], **style)
                axes[1].loglog(n, [r["peak_rss_mb"] / 1024 for r in sel], **style)
                axes[2].loglog(n, [r["rebuild_ms"] / r["ms_per_step"] for r in sel], **style)
    for ax, label in zip(axes, ("particle-steps per second", "peak resident memory (GiB)",
                                "one rebuild, in steps")):
        ax.set_xlabel("particles N")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3, which="both")
    axes[2].axhline(10, color="k", lw=0.8, ls=":")
    axes[0].legend(fontsize=7)
    fig.suptitle(f"jaxdem throughput, {meta['cpus']} CPU cores, jax {meta['jax']}, {meta['date'][:10]}")
    if note:
        axes[0].text(0.01, 0.01, note, transform=axes[0].transAxes, fontsize=6, color="dimgrey", va="bottom")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    import importlib
    importlib.import_module("jaxdem")  # first: it sets XLA_FLAGS before jax starts its backend
    import jax
    jax.config.update("jax_enable_x64", True)  # float64 scenes: 64-bit JAX is this program's choice
    main()
