"""The antithetic smoothing estimator with two parameters against central differences, on the same packings.

    .venv/bin/python experiments/validate_smoothing.py        # (μ, μ_r) = (0.3, 0.05), 8 packings

With d parameters the smoothing (``calibration.estimator = "antithetic_smoothing"``) estimates the
whole gradient from K antithetic pairs along orthogonal directions, whatever d; the central
differences (the default) take 2d runs. This experiment checks the smoothing's gradient of the peak
angle in (μ, μ_r) against the reference central difference at h/2, beside the central difference at
h, all on the same packings (common random numbers) and in one batched ensemble: 4 + 4 + 2K trial
points × M packings. The rule is that of ``experiments/validate_gradients.py`` (:func:`agrees`:
within 15 % of the reference plus 2 standard errors, and the estimate's SE at most half the
reference). The test is ``configs/calibrate_friction_rolling_2d.toml`` sheared to ``--strain``
(6 % by default: past the peak, which is what is differentiated; the residual angle of so short a
shear is not a residual and is not scored). Writes
``experiments/results/calibration/validate_smoothing_2d.json`` and prints the table.
"""
from __future__ import annotations

import argparse
import datetime
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/calibrate_friction_rolling_2d.toml")
    ap.add_argument("--theta", type=float, nargs=2, default=[0.3, 0.05])
    ap.add_argument("--h", type=float, default=0.03)
    ap.add_argument("--pairs", type=int, default=2)
    ap.add_argument("--packings", type=int, default=8)
    ap.add_argument("--strain", type=float, default=0.06)
    ap.add_argument("--out", default="experiments/results/calibration/validate_smoothing_2d")
    args = ap.parse_args(argv)

    import jax
    from validate_gradients import agrees, bootstrap

    from jaxdem.app.calibrate import packings
    from jaxdem.app.run import versions
    from jaxdem.calibrate.estimators import orthogonal_directions
    from jaxdem.io.config import load_config
    cfg = load_config(ROOT / args.config, [f"calibration.seeds={list(range(1, args.packings + 1))}",
                                           "run.progress=false", f"stages[3].axial_strain={args.strain!r}"])
    names = cfg["calibration"]["parameters"]
    theta, h = np.asarray(args.theta, float), args.h
    d = theta.size
    eps = orthogonal_directions(args.pairs, d, np.random.default_rng(0))            # (K, d), length √d
    e = np.eye(d)
    points = np.concatenate([theta + h * e, theta - h * e, theta + h / 2 * e, theta - h / 2 * e,
                             theta + h * eps, theta - h * eps])
    started = time.perf_counter()
    with jax.enable_x64(True):
        model = packings(cfg)
        resp = model.evaluate(points)[:, :, 0]                                      # (points, M): the peak
    wall = time.perf_counter() - started
    k = args.pairs
    fd_h = (resp[:d] - resp[d:2 * d]) / (2 * h)                                     # (d, M)
    fd_h2 = (resp[2 * d:3 * d] - resp[3 * d:4 * d]) / h
    diff = (resp[4 * d:4 * d + k] - resp[4 * d + k:]) / 2.0                         # (K, M)
    smooth = np.einsum("km,kd->dm", diff, eps / h) / k                              # (d, M)
    stat = lambda g: {"mean": float(np.mean(g)), "se": float(np.std(g, ddof=1) / np.sqrt(len(g))),
                      "ci95": list(bootstrap(g))}
    rows = []
    for i, name in enumerate(names):
        ref = stat(fd_h2[i])
        row = {"parameter": name, "reference_h2": ref, "fd_h": stat(fd_h[i]), "smoothing": stat(smooth[i])}
        row["fd_h_agrees"] = agrees(row["fd_h"], ref)
        row["smoothing_agrees"] = agrees(row["smoothing"], ref)
        rows.append(row)
    stack = versions()
    result = {"date": datetime.date.today().isoformat(), "machine": platform.node(), "versions": stack,
              "config": args.config, "theta": dict(zip(names, theta.tolist())), "h": h, "pairs": k,
              "directions": eps.tolist(), "packings": args.packings, "axial_strain": args.strain,
              "peak_deg": float(np.mean(resp[:4 * d])), "rows": rows, "members": int(resp.size),
              "runs": {"central_differences_h": 2 * d, "reference_h2": 2 * d, "smoothing": 2 * k},
              "preparation_s": model.preparation_s, "wall_time_s": wall,
              "command": "python experiments/validate_smoothing.py " + " ".join(argv or sys.argv[1:])}
    out = ROOT / args.out
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=1))
    mark = lambda a: "?" if a is None else ("✓" if a else "✗")
    print(f"d peak / d θ at {result['theta']} ({args.packings} packings, h = {h}, {k} antithetic pairs):")
    for r in rows:
        print(f"  {r['parameter']:18s} reference (h/2) {r['reference_h2']['mean']:.2f} ± {r['reference_h2']['se']:.2f}; "
              f"FD h {r['fd_h']['mean']:.2f} ± {r['fd_h']['se']:.2f} {mark(r['fd_h_agrees'])}; "
              f"smoothing {r['smoothing']['mean']:.2f} ± {r['smoothing']['se']:.2f} {mark(r['smoothing_agrees'])}")
    print(f"  {result['members']} members, {wall / 60:.1f} min ({model.preparation_s / 60:.1f} preparing)")


if __name__ == "__main__":
    main()
