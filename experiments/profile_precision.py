"""Where float32 pays and where it does not: the step of the bench lattice in both precisions,
split into the fused CPU pair pass (the FFI call: its share of an XLA profile of the compiled step
applied to the step's unprofiled time), the
rest of the step (XLA's own operations), and loop 2 of the pair pass alone (the per-particle sums
over the slot map, `jaxdem.engine.fused.particle_pass`, called from Python on one thread with the
scene's slot map). Rounds interleave the precisions, so the machine's drift spreads over both.

    .venv/bin/python experiments/profile_precision.py                      # 2D and 3D, 10,000 particles
    .venv/bin/python experiments/profile_precision.py --dims 3 --sizes 10000 100000 --rounds 3

Prints a table of medians and float64/float32 ratios; writes experiments/results/profile_precision.json
and .png.
"""
from __future__ import annotations

import argparse
import collections
import json
import platform
import statistics
import sys
import time
from datetime import datetime
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(HERE))

PARTS = ("step_us", "pair_pass_us", "rest_us", "loop2_us")


def measure(dim: int, n: int, precision: str, steps: int) -> dict:
    """One case: µs per step of the step, of its FFI call(s), of the rest; µs of loop 2 alone."""
    import jax
    import numpy as np
    from jax import lax

    import jaxdem
    from jaxdem.app.scenes import build_scene
    from jaxdem.engine import fused
    from profile_step import _hlo_kinds, trace_events
    cfg = jaxdem.load_config(ROOT / "configs" / "bench" / f"periodic_{dim}d.toml",
                             [f"sample.n_particles={n}", f"precision=\"{precision}\""])
    scene = build_scene(cfg)
    step = scene.step_fn()
    loop = jax.jit(lambda p, s: lax.fori_loop(0, steps, lambda _, st: step(p, st), s))
    compiled = loop.lower(scene.params, scene.state).compile()
    kinds = _hlo_kinds(compiled.as_text())
    state = jax.block_until_ready(compiled(scene.params, scene.state))
    t0 = time.perf_counter()
    state = jax.block_until_ready(compiled(scene.params, state))
    wall = time.perf_counter() - t0
    state, events, profiled = trace_events(lambda: compiled(scene.params, state))
    # the FFI calls' share of the profiled run, applied to the unprofiled one (tracing slows the rest)
    share = 1e-6 * sum(e["dur"] for e in events if e.get("ph") == "X" and kinds.get(e.get("name")) == "custom-call") \
        / profiled
    ffi = 1e6 * share * wall
    # loop 2 alone: the scene's slot map, packed rows of the list's capacity, one thread
    real = np.dtype(scene.dtype)
    slots = np.asarray(state.neighbors.slots)
    cap = int(state.neighbors.idx.shape[1])
    a = 1 if dim == 2 else 3
    radius = np.asarray(scene.params.radius).astype(real)
    packed = np.random.default_rng(0).random((cap, fused.packed_width(dim))).astype(real)
    mr, force, torque = np.zeros((1, a), real), np.zeros((scene.n, dim), real), np.zeros((scene.n, a), real)
    fused.particle_pass(0, scene.n, cap, True, False, slots, radius, packed, mr, force, torque)
    calls = max(20, int(2e6 / scene.n))
    t0 = time.perf_counter()
    for _ in range(calls):
        fused.particle_pass(0, scene.n, cap, True, False, slots, radius, packed, mr, force, torque)
    loop2 = (time.perf_counter() - t0) / calls
    return {"dim": dim, "n": scene.n, "precision": precision, "steps": steps, "capacity": cap,
            "step_us": 1e6 * wall / steps, "pair_pass_us": ffi / steps, "rest_us": (1e6 * wall - ffi) / steps,
            "loop2_us": 1e6 * loop2}


def _median_rows(rows):
    groups = collections.defaultdict(list)
    for r in rows:
        groups[(r["dim"], r["n"], r["precision"])].append(r)
    out = {}
    for key, rs in groups.items():
        out[key] = {p: statistics.median(r[p] for r in rs) for p in PARTS}
        out[key]["rounds"] = {p: [round(r[p], 1) for r in rs] for p in PARTS}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dims", type=int, nargs="+", default=[2, 3])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10000])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--particle-steps", type=float, default=1e7, help="work per case (sets the step count)")
    ap.add_argument("--out", default=str(HERE / "results" / "profile_precision"))
    a = ap.parse_args()
    import jax
    from bench_throughput import _cpu_model
    from jaxdem.app.run import source_revision
    revision = source_revision()   # at the start: the code that runs
    rows = []
    for r in range(a.rounds):
        for dim in a.dims:
            for n in a.sizes:
                for precision in ("float64", "float32"):
                    steps = max(50, int(a.particle_steps / n))
                    with jax.enable_x64(precision == "float64"):
                        row = measure(dim, n, precision, steps)
                    row["round"] = r
                    rows.append(row)
                    print(f"round {r}: {dim}D {row['n']:,} {precision}: step {row['step_us']:.0f} us, pair pass "
                          f"{row['pair_pass_us']:.0f} us, rest {row['rest_us']:.0f} us, loop 2 alone "
                          f"{row['loop2_us']:.0f} us", flush=True)
    med = _median_rows(rows)
    print(f"\n{'dim':>3} {'N':>9} | {'step f64/f32 (us)':>18} {'ratio':>6} | {'pair pass f64/f32':>18} {'ratio':>6} | "
          f"{'rest f64/f32':>14} {'ratio':>6} | {'loop 2 f64/f32':>15} {'ratio':>6}")
    table = []
    for (dim, n, precision) in sorted(k for k in med if k[2] == "float64"):
        d64, d32 = med[(dim, n, "float64")], med.get((dim, n, "float32"))
        if d32 is None:
            continue
        cells = []
        entry = {"dim": dim, "n": n}
        for p in PARTS:
            ratio = d64[p] / d32[p] if d32[p] > 0 else float("nan")
            entry[p] = {"float64": d64[p], "float32": d32[p], "ratio": ratio,
                        "rounds": {"float64": d64["rounds"][p], "float32": d32["rounds"][p]}}
            cells.append(f"{d64[p]:>8.0f}/{d32[p]:<8.0f} {ratio:>6.2f}")
        table.append(entry)
        print(f"{dim:>3} {n:>9,} | " + " | ".join(cells))
    import numpy as np
    import jaxdem
    meta = {"date": datetime.now().isoformat(timespec="minutes"), "machine": platform.machine(),
            "cpus": __import__("os").cpu_count(), "cpu_model": _cpu_model(), "git": revision, "python": platform.python_version(), "jax": jax.__version__,
            "numpy": np.__version__, "jaxdem": jaxdem.__version__, "rounds": a.rounds,
            "particle_steps": a.particle_steps}
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps({"meta": meta, "table": table, "rows": rows}, indent=1))
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 3.6))
    labels = ["step", "pair pass", "rest of the step", "loop 2 alone"]
    width = 0.8 / max(1, len(table))
    for k, entry in enumerate(table):
        ax.bar(np.arange(len(PARTS)) + k * width, [entry[p]["ratio"] for p in PARTS], width,
               label=f"{entry['dim']}D, {entry['n']:,}")
    ax.axhline(1.0, color="k", lw=0.8)
    ax.axhline(1.3, color="grey", lw=0.8, ls="--")
    ax.set_xticks(np.arange(len(PARTS)) + 0.4 - width / 2, labels)
    ax.set_ylabel("float64 time / float32 time")
    ax.set_title(f"float32 against float64, medians of {a.rounds} rounds ({meta['date'][:10]}, "
                 f"{meta['machine']}, {meta['cpus']} CPUs)", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out.with_suffix(".png"), dpi=120)
    print(f"wrote {out.with_suffix('.json')} and {out.with_suffix('.png')}")


if __name__ == "__main__":
    import importlib
    importlib.import_module("jaxdem")  # first: it sets XLA_FLAGS before jax starts its backend
    main()
