"""Where a step's time goes: an XLA profile of the compiled step, summed per operation.

Builds a config's scene (default: the peer-comparison scene configs/bench/periodic_3d.toml),
runs ``--steps`` steps in one compiled ``fori_loop`` under ``jax.profiler``, and prints
the XLA operations (fusions, scatters, gathers, sorts, ...) that took the most time,
with their share of the loop and the HLO kinds they contain.

    .venv/bin/python experiments/profile_step.py
    .venv/bin/python experiments/profile_step.py --config configs/bench/periodic_3d.toml \
        --set sample.n_particles=8000 --steps 300 --top 25
    .venv/bin/python experiments/profile_step.py --packing experiments/results/peers_random_packing.npz
"""
from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import re
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def _hlo_kinds(hlo_text: str) -> dict[str, str]:
    """fusion/computation name -> short description of the ops it contains."""
    kinds: dict[str, str] = {}
    comps = re.split(r"\n(?=\S)", hlo_text)
    bodies = {}
    for c in comps:
        m = re.match(r"(?:ENTRY )?%?([\w.\-]+)", c)
        if m:
            bodies[m.group(1)] = c
    for c in comps:
        for line in c.splitlines():
            # the shape is one token, or a tuple "(f64[..], ..)" for multi-output ops (FFI calls)
            m = re.match(r"\s*(?:ROOT )?%?([\w.\-]+) = (?:\(.*?\)|\S+) (\w[\w\-]*)\(", line)
            if not m:
                continue
            name, op = m.groups()
            if op == "fusion":
                called = re.search(r"calls=%?([\w.\-]+)", line)
                body = bodies.get(called.group(1), "") if called else ""
                ops = collections.Counter(re.findall(r"= \S+ (\w[\w\-]*)\(", body))
                interesting = [k for k in ("scatter", "gather", "sort", "reduce", "dot", "sqrt", "select",
                                           "dynamic-slice", "dynamic-update-slice", "concatenate")
                               if ops.get(k)]
                kinds[name] = "fusion[" + ",".join(interesting) + "]"
            else:
                kinds[name] = op
    return kinds


def trace_events(call):
    """``(result, trace events, wall seconds)`` of ``call()`` run under ``jax.profiler`` (waited for)."""
    import jax
    with tempfile.TemporaryDirectory() as d:
        jax.profiler.start_trace(d)
        t0 = time.perf_counter()
        out = jax.block_until_ready(call())
        wall = time.perf_counter() - t0
        jax.profiler.stop_trace()
        files = glob.glob(f"{d}/**/*.trace.json.gz", recursive=True)
        return out, json.load(gzip.open(files[0]))["traceEvents"], wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(ROOT / "configs" / "bench" / "periodic_3d.toml"))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--top", type=int, default=20)
    ap.add_argument("--packing", default=None, metavar="NPZ",
                    help="run the config's material and law on a saved packing instead (an .npz with position, "
                         "radius and cell, e.g. experiments/results/peers_random_packing.npz), numbered along a "
                         "Z-order curve (jaxdem.space.order) as bench_peers.py does")
    ap.add_argument("--file-order", action="store_true", help="with --packing: keep the file's numbering")
    a = ap.parse_args()

    import jax
    from jax import lax

    import jaxdem
    from jaxdem.app.scenes import build_scene
    cfg = jaxdem.load_config(a.config, a.set)
    if a.packing:
        import numpy as np
        from jaxdem.app.scenes import scene_kwargs
        from jaxdem.engine import make_scene
        from jaxdem.space.order import spatial_order
        data = np.load(a.packing)
        cell = np.asarray(data["cell"], float)
        position, radius = np.mod(np.asarray(data["position"], float), np.diag(cell)), np.asarray(data["radius"], float)
        if not a.file_order:   # as bench_peers.py numbers it
            order = spatial_order(position, 2.0 * radius.max(), cell)
            position, radius = position[order], radius[order]
        scene = make_scene(position=position, radius=radius, species=np.zeros(len(radius), np.int32),
                           box_rows=cell, **scene_kwargs(cfg))
    else:
        scene = build_scene(cfg)
    step = scene.step_fn()

    @jax.jit
    def loop(params, state):
        return lax.fori_loop(0, a.steps, lambda _, s: step(params, s), state)

    compiled = loop.lower(scene.params, scene.state).compile()
    kinds = _hlo_kinds(compiled.as_text())
    state = compiled(scene.params, scene.state)
    jax.block_until_ready(state)
    t0 = time.perf_counter()
    state = compiled(scene.params, state)
    jax.block_until_ready(state)
    wall = time.perf_counter() - t0
    state, events, _ = trace_events(lambda: compiled(scene.params, state))
    total = collections.Counter()
    count = collections.Counter()
    for e in events:
        if e.get("ph") == "X" and "dur" in e:
            name = e["name"]
            if name in kinds or re.match(r"[\w.\-]+$", name):
                total[name] += e["dur"]
                count[name] += 1
    ops = {k: v for k, v in total.items() if k in kinds}
    loop_us = 1e6 * wall
    print(f"scene: {scene.n} particles, dim {scene.features.dim}, {scene.dtype}, capacity "
          f"{int(scene.state.neighbors.idx.shape[1])} slots; {a.steps} steps in {wall:.3f} s "
          f"= {1e3 * wall / a.steps:.3f} ms/step (unprofiled); {len(ops)} XLA ops seen")
    print(f"{'op':<28} {'kind':<34} {'calls':>7} {'us/step':>9} {'share':>6}")
    for name, us in sorted(ops.items(), key=lambda kv: -kv[1])[:a.top]:
        print(f"{name:<28} {kinds[name][:34]:<34} {count[name]:>7} {us / a.steps:>9.1f} {us / loop_us:>6.1%}")
    by_kind = collections.Counter()
    for name, us in ops.items():
        k = kinds[name]
        by_kind["scatter" if "scatter" in k else "gather" if "gather" in k else "sort" if "sort" in k
                else "fusion (elementwise/reduce)" if k.startswith("fusion") else k] += us
    print("\nby kind:")
    for k, us in by_kind.most_common():
        print(f"  {k:<30} {us / a.steps:>9.1f} us/step {us / loop_us:>6.1%}")


if __name__ == "__main__":
    import importlib
    importlib.import_module("jaxdem")  # first: it sets XLA_FLAGS before jax starts its backend
    import jax
    jax.config.update("jax_enable_x64", True)  # float64 scenes: 64-bit JAX is this program's choice
    main()
