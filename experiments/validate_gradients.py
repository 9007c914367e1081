"""Each gradient estimator of the calibration against a reference central difference on many packings.

    .venv/bin/python experiments/validate_gradients.py                       # mu = 0.1 ... 0.9, M = 32
    .venv/bin/python experiments/validate_gradients.py --mu 0.2 0.4 --packings 8   # a smaller check

For every friction μ the same M packings (prepared once, ``configs/calibrate_friction_2d.toml``)
are sheared at every trial point of every estimator in one batched ensemble: the reference
central differences at h and h/2 (common random numbers), the antithetic smoothing (σ = h,
``--pairs`` pairs along the estimator's orthogonal directions, which for one parameter are ±1, so
that its estimate is the central difference at h; results before that change used Gaussian
directions), and the truncated pathwise derivative (α = ``--alpha``). Each estimate of
d(peak angle)/dμ gets a bootstrap 95 % interval over the packings. An estimator agrees at a μ when
|estimate − reference| ≤ 15 % of |reference| + 2 standard errors (of both) and its own standard
error is at most half of |reference| (:func:`agrees`: an estimate too noisy to tell the slope from
zero agrees with nothing; with a reference that noisy the comparison is undecided, "?"). Writes ``experiments/results/calibration/validate_gradients.{json,md,png}``
and prints the table; ``--rescore`` rewrites them from the stored rows with the current rule;
``--resume`` keeps the rows of the stored JSON (same config, packings, h and columns) and runs only the
frictions it lacks, each row naming the commit that measured it.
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


def bootstrap(per_packing: np.ndarray, n: int = 2000, seed: int = 0) -> tuple[float, float]:
    """95 % bootstrap interval of the mean over packings."""
    rng = np.random.default_rng(seed)
    means = per_packing[rng.integers(0, len(per_packing), (n, len(per_packing)))].mean(axis=1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def agrees(est: dict, ref: dict) -> bool | None:
    """Whether an estimate ``{"mean", "se"}`` agrees with the reference ``{"mean", "se"}``; None
    (undecided) when the reference itself is too noisy (its standard error above half its mean)."""
    scale = abs(ref["mean"])
    if ref["se"] > 0.5 * scale:
        return None
    return bool(est["se"] <= 0.5 * scale
                and abs(est["mean"] - ref["mean"]) <= 0.15 * scale + 2 * np.hypot(est["se"], ref["se"]))


def columns(result: dict) -> list[tuple[str, str]]:
    """The estimates of a result, (row key, label), in table order: the two differences, the
    smoothing if it was run, and one pathwise column per α (results from before several α were
    allowed hold one, under ``pathwise``)."""
    alphas = result["alpha"] if isinstance(result["alpha"], list) else [result["alpha"]]
    keys = [("fd_h", "FD h (°/μ)"), ("fd_h2", "FD h/2 (reference)")]
    if "smoothing" in result["rows"][0]:
        keys.append(("smoothing", "smoothing"))
    if "pathwise" in result["rows"][0]:
        return keys + [("pathwise", f"pathwise α = {alphas[0]:g}")]
    return keys + [(f"pathwise_{a:g}", f"pathwise α = {a:g}") for a in alphas]


def write(result: dict, out: Path) -> None:
    """The JSON, the Markdown table and the figure of a validation ``result``, scored by :func:`agrees`."""
    cols = columns(result)
    for row in result["rows"]:
        for name, _ in cols:
            row[name]["agrees"] = agrees(row[name], row["fd_h2"])
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=1))
    rows = result["rows"]
    lines = ["| μ | peak φ (°) | " + " | ".join(label for _, label in cols) + " |",
             "|---|---|" + "---|" * len(cols)]
    mark = {True: "", False: " ✗", None: " ?"}
    cell = lambda r, k: f"{r[k]['mean']:.3g} ± {r[k]['se']:.2g}" + mark[r[k]["agrees"]]
    for r in rows:
        lines.append(f"| {r['mu']:.2f} | {r['peak_deg']:.2f} | " + " | ".join(cell(r, k) for k, _ in cols) + " |")
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6.5, 4))
    mus = [r["mu"] for r in rows]
    ref = np.array([r["fd_h2"]["mean"] for r in rows])
    order = [cols[1], cols[0], *cols[2:]]
    for k, (name, label) in enumerate(order):
        label = label.replace(" (°/μ)", "")   # the axis says the unit
        m = np.array([r[name]["mean"] for r in rows])
        ci = np.array([r[name]["ci95"] for r in rows])
        shown = np.abs(m) < 10 * np.max(np.abs(ref))     # a diverged estimate is listed, not drawn
        x = np.array(mus) + 0.008 * (k - 0.5 * (len(order) - 1))
        if shown.any():
            ax.errorbar(x[shown], m[shown], yerr=[(m - ci[:, 0])[shown], (ci[:, 1] - m)[shown]], fmt="o",
                        capsize=3, label=label + ("" if shown.all() else " (diverged points not drawn)"))
        else:
            ax.plot([], [], "o", label=label + " (diverged: not drawn)")
    ax.axhline(0.0, color="0.7", lw=0.8)
    ax.set_xlabel("friction μ")
    ax.set_ylabel("d φ_peak / d μ (° per unit μ)")
    ax.set_title(f"{result['packings']} packings, bootstrap 95 % intervals", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out.with_suffix(".png"), dpi=120)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/calibrate_friction_2d.toml")
    ap.add_argument("--mu", type=float, nargs="+", default=[0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9])
    ap.add_argument("--packings", type=int, default=32)
    ap.add_argument("--h", type=float, default=0.04)
    ap.add_argument("--pairs", type=int, default=0,
                    help="antithetic smoothing pairs (0: none; with one parameter its directions are ±1 and it "
                         "is the FD h column)")
    ap.add_argument("--alpha", type=float, nargs="*", default=[0.5, 0.2, 0.0],
                    help="truncations of the pathwise derivative, one column each (none: differences only)")
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--out", default="experiments/results/calibration/validate_gradients")
    ap.add_argument("--rescore", action="store_true", help="rewrite the outputs from the stored JSON's rows")
    ap.add_argument("--resume", action="store_true",
                    help="keep the stored JSON's rows and run only the frictions it lacks")
    args = ap.parse_args(argv)
    out = ROOT / args.out
    if args.rescore:
        write(json.loads(out.with_suffix(".json").read_text()), out)
        return
    kept, runs = [], []
    if args.resume:
        old = json.loads(out.with_suffix(".json").read_text())
        same = {"config": args.config, "packings": args.packings, "h": args.h, "pairs": args.pairs,
                "alpha": args.alpha}
        wrong = {k: (old[k], v) for k, v in same.items() if old[k] != v}
        if wrong:
            sys.exit(f"--resume: the stored run differs in {wrong} (stored, asked)")
        kept = old["rows"]
        for r in kept:
            r.setdefault("commit", old["versions"].get("commit"))
        runs = old.get("runs", [{"commit": old["versions"].get("commit"), "date": old["date"],
                                 "preparation_s": old["preparation_s"], "command": old["command"]}])
        done = {round(r["mu"], 9) for r in kept}
        args.mu = [mu for mu in args.mu if round(mu, 9) not in done]
        print(f"resuming: {len(kept)} frictions kept, {len(args.mu)} to run: {args.mu}", flush=True)
        if not args.mu:
            return

    import jax
    from jaxdem.app.calibrate import packings
    from jaxdem.calibrate.estimators import orthogonal_directions
    from jaxdem.app.run import versions
    from jaxdem.io.config import load_config
    cfg = load_config(ROOT / args.config, [f"calibration.seeds={list(range(1, args.packings + 1))}",
                                           "run.progress=false", *args.set])
    stack = versions()
    rows = list(kept)
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        t0 = time.perf_counter()
        model = packings(cfg)
        prep = time.perf_counter() - t0
        for mu in args.mu:
            h = args.h
            eps = orthogonal_directions(args.pairs, 1, rng)[:, 0] if args.pairs else np.zeros(0)   # ±1 in 1D
            points = [mu + h, mu - h, mu + h / 2, mu - h / 2, *(mu + h * eps), *(mu - h * eps)]
            t0 = time.perf_counter()
            resp = model.evaluate(np.array(points)[:, None])[:, :, 0]           # (K, M): the peak
            t_eval = time.perf_counter() - t0
            fd_h = (resp[0] - resp[1]) / (2 * h)
            fd_h2 = (resp[2] - resp[3]) / h
            k = args.pairs
            estimates = {"fd_h": fd_h, "fd_h2": fd_h2}
            if k:
                estimates["smoothing"] = np.einsum("km,k->m", (resp[4:4 + k] - resp[4 + k:]) / 2.0, eps / h) / k
            row = {"mu": mu, "peak_deg": float(np.mean(resp[:4])), "eval_s": t_eval, "jvp_s": {},
                   "commit": stack.get("commit")}
            for alpha in args.alpha:
                t0 = time.perf_counter()
                _, tangent = model.jvp(np.array([mu]), np.array([1.0]), alpha=alpha)
                row["jvp_s"][f"{alpha:g}"] = time.perf_counter() - t0
                estimates[f"pathwise_{alpha:g}"] = tangent[:, 0]
            for name, g in estimates.items():
                lo, hi = bootstrap(g)
                row[name] = {"mean": float(np.mean(g)), "se": float(np.std(g, ddof=1) / np.sqrt(len(g))),
                             "ci95": [lo, hi]}
            rows.append(row)
            print(json.dumps(row), flush=True)
            # the outputs are rewritten after every friction, so that a run stopped early leaves the
            # frictions it finished (``complete`` says whether every asked friction is in)
            command = "python experiments/validate_gradients.py " + " ".join(argv or sys.argv[1:])
            this = {"commit": stack.get("commit"), "date": datetime.date.today().isoformat(),
                    "preparation_s": prep, "command": command}
            result = {"date": datetime.date.today().isoformat(), "machine": platform.node(), "versions": stack,
                      "config": args.config, "packings": args.packings, "h": args.h, "pairs": args.pairs,
                      "alpha": args.alpha, "preparation_s": prep, "rows": sorted(rows, key=lambda r: r["mu"]),
                      "complete": len(rows) == len(kept) + len(args.mu), "runs": [*runs, this],
                      "command": command.replace(" --resume", "")}
            write(result, out)


if __name__ == "__main__":
    main()
