"""``jaxdem calibrate``: contact parameters from target friction angles, from a lab config.

A calibration config is a lab config (``experiment = "biaxial"|"triaxial"`` with its stages)
plus ``[calibration]`` (the parameters, the packings' seeds, the estimator, the optimiser) and
``[target]`` (the peak and/or residual friction angle, and further tests matched at once:
``[[target.tests]]``, e.g. a loose sample beside the dense one). The packings are prepared once
(:class:`~jaxdem.calibrate.packings.PreparedPackings`); every iteration evaluates the
estimator's trial points on all of them as one batched ensemble; the loop is
:func:`~jaxdem.calibrate.loop.calibrate`. At the result a verification run on as many fresh
seeds (the seeds shifted past the calibration's) says what the parameters give on packings the
calibration never saw.

The result file: ``/calibration/*`` (one row per iteration: ``theta`` (I, d), ``value`` (I, n),
``value_se``, ``jacobian`` (I, n, d), ``jacobian_se``, ``loss``, ``forward_equivalents``,
``wall_time_s``), ``/evaluations/*`` (per evaluation of the ensemble: trial points, wall time,
the softmax peak's bias), and the summary (``calibrated``, ``iterations``, ``converged``,
``forward_equivalents``, ``final_peak_friction_angle_deg``,
``final_residual_friction_angle_deg`` with their standard errors (the config's own test),
``measures`` (the names of a row of ``value``), ``tests`` (every further test's final
measures), ``verification``, ``wall_time_s``).
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from jaxdem.app.budget import check_time_step, default_ke_limit, energy_budget
from jaxdem.app.scenes import build_lab_scene
from jaxdem.calibrate.estimators import estimator, mean_se
from jaxdem.calibrate.loop import calibrate as calibrate_loop, conditioning, nelder_mead, secant
from jaxdem.calibrate.objective import MEASURES
from jaxdem.calibrate.packings import PreparedPackings
from jaxdem.io.config import dump_toml
from jaxdem.io.config.calibration import check_tests, config_at, targets_of, tests
from jaxdem.io.config.schema import shearing_stages
from jaxdem.physics.parameters import bounds as parameter_bounds
from jaxdem.io.output import write_result


#: Optimisers that need no gradient estimator (the baselines): one forward run per point.
DERIVATIVE_FREE = ("secant", "nelder_mead")


def scene_of(cfg: dict):
    scene, _, _ = check_time_step(cfg, build_lab_scene(cfg))
    return scene, default_ke_limit(cfg, energy_budget(cfg, scene, 0))


def packings(cfg: dict, seeds=None, *, progress: bool | None = None) -> PreparedPackings:
    """The config's packings prepared (``seeds`` default ``calibration.seeds``)."""
    c = cfg["calibration"]
    return PreparedPackings(config_at(cfg), scene_of, c["seeds"] if seeds is None else seeds, c["parameters"],
                            c["initial"], shearing_stages(cfg["stages"])[0], temperature=c["temperature_deg"],
                            residual_fraction=cfg["output"]["residual_fraction"],
                            progress=cfg["run"]["progress"] if progress is None else progress,
                            tests=[name for name, _ in tests(cfg)])


def bounds_of(cfg: dict) -> list[tuple[float, float | None]]:
    """``(lower, upper)`` of each calibrated parameter under the config's contact model."""
    return [parameter_bounds(name, cfg["contact"]["model"]) for name in cfg["calibration"]["parameters"]]


def peak_memory_mb() -> float:
    """This process's peak resident memory so far (MB), as the kernel counts it (``ru_maxrss``)."""
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _stats(values: np.ndarray, names) -> dict:
    """Ensemble mean and standard error of each measure ``names``, from (M, n) per-packing values."""
    out = {}
    for j, name in enumerate(names):
        x = values[:, j]
        out[name] = float(np.mean(x))
        out[f"{name}_se"] = float(np.std(x, ddof=1) / np.sqrt(len(x))) if len(x) > 1 else None
        out[f"{name}_per_packing"] = x.tolist()
    return out


def evaluate(cfg: dict, theta, out: str | Path | None = None) -> dict:
    """The forward objective once at ``theta``: the ensemble-mean measures and each packing's
    (every test's, :attr:`~jaxdem.calibrate.packings.PreparedPackings.measure_names`)."""
    import jax
    check_tests(cfg)
    started = time.perf_counter()
    from jaxdem.app.run import versions
    stack = versions()
    with jax.enable_x64(cfg["precision"] == "float64"):
        model = packings(cfg)
        values = model.evaluate(np.asarray(theta)[None])[0]
    c = cfg["calibration"]
    summary = {"experiment": cfg["experiment"], "dim": cfg["dim"], "calibration": "evaluate",
               "parameters": dict(zip(c["parameters"], map(float, theta))), "seeds": c["seeds"],
               **_stats(values, model.measure_names), "temperature_deg": c["temperature_deg"],
               "peak_bias_deg_mean": model.evaluations[-1]["peak_bias_deg_mean"],
               "stages_reached": model.evaluations[-1]["stages_reached"],
               "preparation_s": model.preparation_s, "wall_time_s": time.perf_counter() - started,
               "peak_memory_mb": peak_memory_mb(), "versions": stack}
    if out is not None:
        write_result(out, history={}, final={}, config_toml=dump_toml(cfg), summary=summary,
                     extra={"evaluation": {"values": values, "theta": np.asarray(theta)}})
        summary["output"] = str(out)
    return summary


def _progress_line(entry, names, targets, measures_sel) -> str:
    theta = ", ".join(f"{n} {v:.4f}" for n, v in zip(names, entry.theta))
    parts = [f"{m.split('_friction')[0]} {entry.value[j]:.2f} ± {entry.value_se[j]:.2f}° (target {targets[m]:.2f})"
             for j, m in measures_sel]
    return (f"calibrate: iteration {entry.iteration}: {theta}; " + "; ".join(parts)
            + f"; {entry.forward_equivalents:.0f} forward runs, {entry.wall_time_s:.0f} s"
            + ("; converged" if entry.extra.get("converged") else ""))


def _conditioning(final, sel, names) -> dict | None:
    """:func:`~jaxdem.calibrate.loop.conditioning` at the result, for the matched measures,
    each parameter's SE by name."""
    rows = [i for i, _ in sel]
    got = conditioning(np.asarray(final.jacobian, float)[rows], np.asarray(final.value_se, float)[rows])
    if got is None:
        return None
    return {**got, "parameter_se": dict(zip(names, got["parameter_se"])), "measures": [m for _, m in sel]}


def _per_test(final, names, cfg) -> dict:
    """The result's measures of every ``[[target.tests]]`` test, by name."""
    out = {}
    for name, _ in tests(cfg)[1:]:
        row = {}
        for m in MEASURES:
            j = names.index(f"{name}.{m}")
            row[f"final_{m}"], row[f"final_{m}_se"] = final.value[j], final.value_se[j]
        out[name] = row
    return out


def calibrate(cfg: dict, out: str | Path | None = None, *, verify: bool = True) -> dict:
    """Calibrate the config's parameters to its targets; write the result file; the summary."""
    import jax
    from jaxdem.app.run import versions
    check_tests(cfg)
    started = time.perf_counter()
    stack = versions()
    c, targets = cfg["calibration"], targets_of(cfg)
    show = cfg["run"]["progress"]
    with jax.enable_x64(cfg["precision"] == "float64"):
        model = packings(cfg)
        names = model.measure_names
        tolerances = {m: c["tolerance_deg"] for m in names}
        sel = [(names.index(m), m) for m in names if m in targets]
        box = bounds_of(cfg)
        est = estimator(c["estimator"], step=c["step"], sigma=c["sigma"], pairs=c["pairs"], seed=cfg["seed"],
                        alpha=c["alpha"], bounds=box)

        def on_iterate(entry):
            if show:
                print(_progress_line(entry, c["parameters"], targets, sel), file=sys.stderr, flush=True)

        def mean_of(theta):   # one forward run of the ensemble: the mean measures and their SE over the packings
            return mean_se(model.evaluate(np.asarray(theta)[None])[0])

        if c["optimizer"] == "nelder_mead":
            result = nelder_mead(mean_of, c["parameters"], c["initial"], targets, tolerances, names,
                                 edge=c["secant_step"], max_iterations=c["max_iterations"],
                                 se_factor=c["se_factor"], on_iterate=on_iterate, bounds=box)
        elif c["optimizer"] == "secant":
            result = secant(mean_of, c["parameters"], c["initial"], targets, tolerances, names,
                            second=c["initial"][0] + c["secant_step"], max_iterations=c["max_iterations"],
                            se_factor=c["se_factor"], on_iterate=on_iterate, bounds=box)
        else:
            result = calibrate_loop(lambda th: est(model, th), c["parameters"], c["initial"], targets, tolerances,
                                    names, optimizer=c["optimizer"], learning_rate=c["learning_rate"],
                                    max_step=c["max_step"], max_iterations=c["max_iterations"],
                                    se_factor=c["se_factor"], on_iterate=on_iterate, bounds=box)
        verification = None
        if verify:
            fresh = [int(max(c["seeds"])) + 1 + k for k in range(len(c["seeds"]))]
            check = packings(cfg, fresh)
            values = check.evaluate(result.theta[None])[0]
            verification = {"seeds": fresh, **_stats(values, names), "preparation_s": check.preparation_s,
                            "wall_time_s": check.evaluations[-1]["wall_time_s"]}
    final = result.final
    summary = {
        "experiment": cfg["experiment"], "dim": cfg["dim"], "calibration": "calibrate",
        "parameters": c["parameters"], "estimator": None if c["optimizer"] in DERIVATIVE_FREE else c["estimator"],
        "optimizer": c["optimizer"],
        "seeds": c["seeds"], "targets": targets,
        "calibrated": dict(zip(c["parameters"], map(float, result.theta))),
        "converged": result.converged, "iterations": len(result.iterations),
        "forward_equivalents": result.forward_equivalents,
        "final_peak_friction_angle_deg": final.value[0], "final_peak_friction_angle_deg_se": final.value_se[0],
        "final_residual_friction_angle_deg": final.value[1],
        "final_residual_friction_angle_deg_se": final.value_se[1],
        "measures": names,
        "tests": _per_test(final, names, cfg),
        "conditioning": _conditioning(final, sel, c["parameters"]),
        "preparation_s": model.preparation_s, "verification": verification,
        "peak_bias_deg_mean": float(np.mean([e["peak_bias_deg_mean"] for e in model.evaluations
                                             if "peak_bias_deg_mean" in e] or [np.nan])),
        "stages_reached": all(e.get("stages_reached", True) for e in model.evaluations),
        "wall_time_s": time.perf_counter() - started, "peak_memory_mb": peak_memory_mb(), "versions": stack,
    }
    if out is not None:
        its = result.iterations
        log = {"theta": np.array([e.theta for e in its]), "value": np.array([e.value for e in its]),
               "value_se": np.array([e.value_se for e in its]), "jacobian": np.array([e.jacobian for e in its]),
               "jacobian_se": np.array([e.jacobian_se for e in its]), "loss": np.array([e.loss for e in its]),
               "forward_equivalents": np.array([e.forward_equivalents for e in its]),
               "wall_time_s": np.array([e.wall_time_s for e in its])}
        evals = {"wall_time_s": np.array([e.get("wall_time_s", np.nan) for e in model.evaluations]),
                 "members": np.array([e["members"] for e in model.evaluations]),
                 "peak_bias_deg_mean": np.array([e.get("peak_bias_deg_mean", np.nan) for e in model.evaluations])}
        write_result(out, history={}, final={}, config_toml=dump_toml(cfg), summary=summary,
                     extra={"calibration": log, "evaluations": evals})
        summary["output"] = str(out)
    return summary
