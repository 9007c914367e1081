"""How strongly each traced contact parameter moves a lab test's peak and residual angles.

    .venv/bin/python experiments/contact_sensitivity.py          # 2D, 8 packings, four parameters

The Jacobian d(peak, residual)/d(parameter) at one point, by central differences on the same
packings (common random numbers: the estimator ``crn_differences`` of the calibration), for every
parameter a calibration may name (:data:`jaxdem.physics.parameters.CONTACT_PARAMETERS`), each with
its standard error over the packings. A calibration against angles alone can determine only parameters
whose column stands out of its standard error. The packings are those of ``--config`` (prepared
once, then every trial point forks them, as a calibration does); all 2d trial points run as one
batched ensemble. Writes ``experiments/results/calibration/contact_sensitivity_2d.json`` and prints
the table (``experiments/docs_tables.py cal_sensitivity`` prints it for the docs).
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

#: (value at which the derivative is taken, step h). The stiffness ratio's 0.889 is Mindlin's
#: 2(1 − ν)/(2 − ν) at ν = 0.2, the configs' own value.
POINT = {"friction": (0.3, 0.03), "rolling_friction": (0.05, 0.03), "restitution": (0.5, 0.1),
         "tangential_stiffness_ratio": (0.889, 0.1)}


def table(result: dict) -> str:
    lines = ["| parameter | at | h | d peak / d θ (° per unit) | d residual / d θ (° per unit) |", "|---|---|---|---|---|"]
    for row in result["rows"]:
        lines.append(f"| {row['parameter']} | {row['at']:g} | {row['h']:g} | {row['peak']['mean']:.3g} ± "
                     f"{row['peak']['se']:.2g} | {row['residual']['mean']:.3g} ± {row['residual']['se']:.2g} |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/calibrate_friction_rolling_2d.toml")
    ap.add_argument("--packings", type=int, default=8)
    ap.add_argument("--parameters", nargs="+", default=list(POINT))
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--out", default="experiments/results/calibration/contact_sensitivity_2d")
    args = ap.parse_args(argv)

    import jax
    from jaxdem.app.calibrate import scene_of
    from jaxdem.app.run import versions
    from jaxdem.calibrate.estimators import crn_differences
    from jaxdem.calibrate.packings import PreparedPackings
    from jaxdem.io.config import load_config
    from jaxdem.io.config.calibration import config_at
    from jaxdem.io.config.schema import shearing_stages

    cfg = load_config(ROOT / args.config, [f"calibration.seeds={list(range(1, args.packings + 1))}",
                                           "run.progress=false", *args.set])
    stack = versions()
    names = list(args.parameters)
    theta = np.array([POINT[n][0] for n in names])
    steps = np.array([POINT[n][1] for n in names])
    started = time.perf_counter()
    with jax.enable_x64(cfg["precision"] == "float64"):
        model = PreparedPackings(config_at(cfg), scene_of, cfg["calibration"]["seeds"], names, theta,
                                 shearing_stages(cfg["stages"])[0], temperature=cfg["calibration"]["temperature_deg"],
                                 residual_fraction=cfg["output"]["residual_fraction"], progress=False)
        est = crn_differences(model, theta, steps)
    wall = time.perf_counter() - started
    rows = []
    for i, n in enumerate(names):
        rows.append({"parameter": n, "at": float(theta[i]), "h": float(steps[i]),
                     "peak": {"mean": float(est.jacobian[0, i]), "se": float(est.jacobian_se[0, i])},
                     "residual": {"mean": float(est.jacobian[1, i]), "se": float(est.jacobian_se[1, i])}})
    result = {"date": datetime.date.today().isoformat(), "machine": platform.node(), "versions": stack,
              "config": args.config, "packings": args.packings, "point": dict(zip(names, theta.tolist())),
              "value": est.value.tolist(), "value_se": est.value_se.tolist(), "rows": rows,
              "preparation_s": model.preparation_s, "wall_time_s": wall,
              "members": model.evaluations[-1]["members"],
              "command": "python experiments/contact_sensitivity.py " + " ".join(argv or sys.argv[1:])}
    out = ROOT / args.out
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=1))
    text = table(result)
    source = (f"\n\nAt {', '.join(f'{k} = {v:g}' for k, v in result['point'].items())}: peak "
              f"{result['value'][0]:.2f} ± {result['value_se'][0]:.2f}°, residual {result['value'][1]:.2f} ± "
              f"{result['value_se'][1]:.2f}°. {args.packings} packings of `{args.config}`, {result['members']} members "
              f"in one batch, {wall / 60:.1f} min ({model.preparation_s / 60:.1f} preparing). Source: "
              f"`{args.out}.json` (commit {stack.get('commit')}, {result['date']}).")
    print(text + source)


if __name__ == "__main__":
    main()
