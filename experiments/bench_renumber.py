"""Would renumbering at rebuilds pay after a long shear? The step on a sheared state, numbered as the
run kept it against renumbered.

    .venv/bin/python experiments/bench_renumber.py                  # 3D, tiled 4 x 4 x 4: 64,000 spheres

A generated sample is numbered along a Z-order curve once, at generation; a run keeps that
numbering. After a shear the particles have moved relative to the cell's homogeneous deformation
(non-affine motion) and contact partners may sit further apart in id. This benchmark takes the
final state of a committed lab test (``--case``, 1000 particles sheared to 25 % axial strain) and
tiles it ``--tile`` times along every axis of its periodic cell (a periodic state of a larger cell;
the contacts across the tiles' faces are those across the periodic faces). Two numberings of that
state:

* **kept**: what a run of the large sample would have kept: the Z-order of the *generated*
  positions (the same ids' positions at generation, regenerated from the config's seed, tiled the
  same way), on the generation's grid, as ``jaxdem.lab.sample.generate_sample`` numbers a sample;
* **renumbered**: the Z-order of the final positions (what a renumbering at a rebuild would give).

Both scenes run the same compiled step (same shapes, frozen cell, the test's materials and contact
law); each is timed over ``--steps`` steps per call, the two taking turns for ``--rounds`` rounds, and
the table gives the median time per step and the paired ratios. Contact partners' id distances
(median, share within 64 ids) are printed beside. Writes ``experiments/results/bench_renumber.json``.
"""
from __future__ import annotations

import argparse
import datetime
import json
import platform
import statistics
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def tiled(frac: np.ndarray, t: int) -> np.ndarray:
    """Fractional positions of ``t``^d copies of a unit cell's ``frac`` in a cell ``t`` times larger,
    copy after copy."""
    d = frac.shape[1]
    offsets = np.stack(np.meshgrid(*[np.arange(t)] * d, indexing="ij"), -1).reshape(-1, d)
    return ((frac[None, :, :] + offsets[:, None, :]) / t).reshape(-1, d)


def rank_of(order: np.ndarray) -> np.ndarray:
    rank = np.empty(len(order), np.int64)
    rank[order] = np.arange(len(order))
    return rank


def main(argv=None):
    import h5py
    import jax

    from jaxdem.app.run import versions
    from jaxdem.app.scenes import sample_arrays, scene_kwargs
    from jaxdem.engine import make_scene
    from jaxdem.io.config import validate_config
    from jaxdem.space.order import spatial_order
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="triaxial_3d_dense")
    ap.add_argument("--tile", type=int, default=4)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--out", default="experiments/results/bench_renumber")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)

    with h5py.File(ROOT / "experiments" / "results" / f"{args.case}.h5") as f:
        pos, rad, cell = f["final/position"][()], f["final/radius"][()], f["final/cell"][()]   # cell: rows
        cfg = validate_config(tomllib.loads(f.attrs["config"]))
    box0, pos0, rad0 = sample_arrays(cfg)
    if not np.array_equal(rad0, rad):
        raise SystemExit("the regenerated sample's radii differ from the result's: not the same ids")
    t, dim, n1 = args.tile, pos.shape[1], len(rad)
    frac = np.linalg.solve(cell.T, pos.T).T % 1.0
    frac0 = np.linalg.solve(box0.T, pos0.T).T % 1.0
    big_cell, big_box0 = cell * t, box0 * t
    x = tiled(frac, t) @ big_cell
    x0 = tiled(frac0, t) @ big_box0
    r = np.tile(rad, t**dim)
    d_max = 2.0 * float(r.max())
    numberings = {"kept": spatial_order(x0, d_max, big_box0), "renumbered": spatial_order(x, d_max, big_cell)}

    kw = scene_kwargs(cfg)
    kw.update(pair_kernel="auto")
    names = list(cfg["materials"])
    species = np.full(len(r), names.index(cfg["sample"]["material"]), np.int32)
    scenes, locality = {}, {}
    for name, order in numberings.items():
        scenes[name] = make_scene(position=x[order], radius=r[order], species=species, box_rows=big_cell, **kw)
        st = scenes[name].state
        idx = np.asarray(st.neighbors.idx)
        i, j = idx[0], idx[1]
        real = j < len(r)
        gap = np.abs(i[real] - j[real])
        locality[name] = {"median": float(np.median(gap)), "within_64": float(np.mean(gap <= 64)),
                          "pairs": int(real.sum())}
    steps = args.steps
    runners = {}
    for name, sc in scenes.items():
        step = sc.step_fn()
        runners[name] = jax.jit(lambda p, s: jax.lax.fori_loop(0, steps, lambda _, v: step(p, v), s))
        jax.block_until_ready(runners[name](sc.params, sc.state))        # compile (once: same shapes)
    times = {k: [] for k in scenes}
    for _ in range(args.rounds):
        for name, sc in scenes.items():
            t0 = time.perf_counter()
            jax.block_until_ready(runners[name](sc.params, sc.state))
            times[name].append((time.perf_counter() - t0) / steps)
    ratios = [a / b for a, b in zip(times["kept"], times["renumbered"])]
    result = {"date": datetime.datetime.now().isoformat(timespec="minutes"), "machine": platform.node(),
              "versions": versions(), "case": args.case, "tile": t, "particles": len(r), "steps": steps,
              "rounds": args.rounds, "ms_per_step": {k: 1e3 * statistics.median(v) for k, v in times.items()},
              "all_ms_per_step": {k: [1e3 * x for x in v] for k, v in times.items()},
              "kept_over_renumbered": ratios, "locality": locality,
              "command": "python experiments/bench_renumber.py " + " ".join(argv or sys.argv[1:])}
    (ROOT / args.out).with_suffix(".json").write_text(json.dumps(result, indent=1))
    print(f"{args.case} tiled {t}^{dim}: {len(r)} particles ({n1} per tile)")
    for k in scenes:
        lo = locality[k]
        print(f"  {k:10s}: {result['ms_per_step'][k]:.3f} ms/step (median of {args.rounds}); partners' id gap "
              f"median {lo['median']:.0f}, {100 * lo['within_64']:.0f} % within 64 ids ({lo['pairs']} pairs)")
    print(f"  kept / renumbered per round: {', '.join(f'{q:.3f}' for q in ratios)} "
          f"(median {statistics.median(ratios):.3f})")


if __name__ == "__main__":
    main()
