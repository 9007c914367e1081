"""What the silo's walls cost: the segment candidate list against a dense particles × walls pass.

The scene is a silo config's (default ``configs/silo_2d_b8.33_dry.toml``) at the flow snapshot of
its committed result (``experiments/results/<name>.h5``, ``/snapshot``: a third of the grains out,
the gate open), so that grains press on the walls and flow through the orifice. Three variants of
one step, each timed in a ``lax.fori_loop`` of ``--steps`` steps from the same state, in
interleaved rounds (every variant once per round; the median over ``--repeats`` rounds is reported):

* **candidate list** (what jaxdem runs): the segment force pass over the candidates within reach;
* **dense**: the same force pass over every sphere × every segment (the candidate list given every
  combination), which is what a plane-wall pass does;
* **no walls**: the segments compiled out (the grains then fall freely: only the step's cost is
  meaningful here).

The neighbor list and the candidate list are rebuilt inside the loop when the step needs it, as in
a run. The table gives ms per step, and the walls' share against "no walls".

    .venv/bin/python experiments/bench_silo_walls.py
    .venv/bin/python experiments/bench_silo_walls.py --config configs/silo_2d_b8.33_wet.toml --repeats 7

Prints the table; writes experiments/results/silo_walls.json and silo_walls.png.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import time
from dataclasses import replace
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


def variants(config: str):
    import h5py
    import jax.numpy as jnp

    from jaxdem.app.silo import build_silo
    from jaxdem.engine import segments
    from jaxdem.engine.reallocation import reallocate
    from jaxdem.io.config import load_config

    cfg = load_config(ROOT / config, ["run.progress=false"])
    scene, geom, _ = build_silo(cfg)
    result = HERE / "results" / (Path(config).stem + ".h5")
    with h5py.File(result) as f:
        pos, vel = f["snapshot/position"][...], f["snapshot/velocity"][...]
    p = scene.params
    p = replace(p, segment_on=p.segment_on.at[geom.GATE].set(0.0))
    st = replace(scene.state, position=jnp.asarray(pos), velocity=jnp.asarray(vel),
                 reference_position=jnp.asarray(pos))
    scene = replace(scene, params=p)
    scene, st = reallocate(scene, st, 0)
    st = segments.refresh(scene.features, scene.space, p, st)
    listed = replace(scene, state=st)

    n, w = scene.n, int(p.segment_start.shape[0])
    f_dense = replace(scene.features, segment_capacity=n * w)
    p_dense = replace(p, segment_reach=jnp.asarray(1e3, p.dt.dtype))
    lst = segments.build(p_dense, st.position, n * w)
    zeros = lambda a: None if a is None else jnp.zeros((n * w,) + a.shape[1:], a.dtype)
    st_dense = replace(st, segments=lst, segment_history=zeros(st.segment_history),
                       segment_bridge=zeros(st.segment_bridge), segment_rolling=zeros(st.segment_rolling))
    dense = replace(scene, features=f_dense, params=p_dense, state=st_dense)

    none = replace(scene, features=replace(scene.features, n_segments=0), state=st)
    return cfg, [("candidate list", listed), ("dense", dense), ("no walls", none)], result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="configs/silo_2d_b8.33_dry.toml")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=str(HERE / "results" / "silo_walls"))
    a = ap.parse_args()
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    from jax import lax

    load0 = os.getloadavg()
    cfg, cases, result = variants(a.config)
    prepared = []
    for name, sc in cases:
        step = sc.step_fn()
        loop = jax.jit(lambda p, s, step=step: lax.fori_loop(0, a.steps, lambda _, x: step(p, x), s))
        compiled = loop.lower(sc.params, sc.state).compile()
        out = jax.block_until_ready(compiled(sc.params, sc.state))
        slots = int(sc.features.segment_capacity) if sc.features.n_segments else 0
        prepared.append({"case": name, "fn": compiled, "sc": sc, "times_s": [], "slots": slots,
                         "rebuilds": int(out.rebuilds) - int(sc.state.rebuilds),
                         "finite": bool(np.all(np.isfinite(np.asarray(out.position))))})
    for _ in range(a.repeats):
        for r in prepared:
            t = time.perf_counter()
            jax.block_until_ready(r["fn"](r["sc"].params, r["sc"].state))
            r["times_s"].append(time.perf_counter() - t)
    rows = []
    for r in prepared:
        rows.append({"case": r["case"], "ms_per_step": 1e3 * statistics.median(r["times_s"]) / a.steps,
                     "ms_per_step_min": 1e3 * min(r["times_s"]) / a.steps, "segment_slots": r["slots"],
                     "rebuilds_per_call": r["rebuilds"], "finite": r["finite"], "times_s": r["times_s"]})
    base = next(r["ms_per_step"] for r in rows if r["case"] == "no walls")
    n = cases[0][1].n
    print(f"\n{a.config}: N = {n}, {a.steps} steps per call, median of {a.repeats} interleaved rounds")
    print(f"{'case':<16} {'ms/step':>8} {'min':>8} {'walls':>8} {'slots':>7} {'rebuilds':>8}")
    for r in rows:
        r["walls_share"] = r["ms_per_step"] / base - 1.0
        print(f"{r['case']:<16} {r['ms_per_step']:>8.3f} {r['ms_per_step_min']:>8.3f} "
              f"{100 * r['walls_share']:>+7.0f}% {r['segment_slots']:>7} {r['rebuilds_per_call']:>8}")
    from jaxdem.app.run import source_revision, versions
    meta = {"date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"), "config": a.config,
            "state": f"{result.relative_to(ROOT)} /snapshot", "n": n, "steps_per_call": a.steps,
            "repeats": a.repeats, "machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
            "versions": versions(), "git": source_revision(), "load_average_start": list(load0),
            "load_average_end": list(os.getloadavg())}
    out = Path(a.out)
    out.with_suffix(".json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6.5, 2.8))
    ax.barh([r["case"] for r in rows][::-1], [r["ms_per_step"] for r in rows][::-1], color=["0.6", "C1", "C0"])
    for y, r in enumerate(rows[::-1]):
        ax.text(r["ms_per_step"], y, f"  {r['ms_per_step']:.3f} ms ({100 * r['walls_share']:+.0f} %)", va="center",
                fontsize=8)
    ax.set_xlim(0, 1.35 * max(r["ms_per_step"] for r in rows))
    ax.set_xlabel("ms per step (median)")
    ax.set_title(f"silo walls, N = {n}, {meta['cpus']} cores, {meta['date'][:10]}", fontsize=10)
    fig.tight_layout()
    fig.savefig(out.with_suffix(".png"), dpi=120)
    print(f"wrote {out.with_suffix('.json')} and {out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
