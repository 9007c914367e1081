"""The ``jaxdem`` command: ``run``, ``calibrate``, ``plot`` and ``config``.

``jaxdem calibrate CONFIG [--set KEY=VALUE ...] [--out PATH.h5]`` calibrates the parameters of
the config's ``[calibration]`` to its ``[target]``; with ``--evaluate NAME=VALUE`` (several
allowed) it runs the forward objective once at those values instead. Both print the summary
JSON as the last stdout line.

``jaxdem config [KEY]`` prints the configuration reference of one key (``run.dt``), one
table (``run``) or one stage kind (``stages.shear``); without KEY, the list of tables.

Exit codes: 0 success, 2 invalid input (nothing written), 1 runtime failure (a guard
fired: the last good state is in the checkpoint, the result file says ``"complete": false``),
130 / 143 interrupted by SIGINT / SIGTERM (checkpoint and partial result written; the
message on stderr gives the command that resumes the run).
"""
from __future__ import annotations

import argparse
import shlex
import sys


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="jaxdem", description="Differentiable DEM for granular materials.")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run an experiment from a TOML config")
    r.add_argument("config")
    r.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value (dotted key), validated like the file")
    r.add_argument("--out", default=None, help="output HDF5 path (default: out/<config name>.h5)")
    r.add_argument("--no-plot", action="store_true", help="do not draw figures after a lab test")
    r.add_argument("--resume", nargs="?", const=True, default=None, metavar="CKPT",
                   help="continue an interrupted run (explicit scene or lab protocol) from a checkpoint (default: "
                        "the one beside --out, <out>.ckpt.h5); the result is bitwise that of an uninterrupted run")
    cal = sub.add_parser("calibrate", help="calibrate contact parameters to target friction angles")
    cal.add_argument("config")
    cal.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                     help="override a config value (dotted key), e.g. target.peak_friction_angle_deg=24")
    cal.add_argument("--evaluate", action="append", default=None, metavar="NAME=VALUE",
                     help="run the objective once at these parameter values (e.g. friction=0.37) and print its "
                          "summary, without calibrating")
    cal.add_argument("--out", default=None, help="output HDF5 path (default: out/<config name>.h5)")
    cal.add_argument("--no-verify", action="store_true", help="skip the verification run on fresh seeds")
    cal.add_argument("--no-plot", action="store_true", help="do not draw the iterates' figure")
    pl = sub.add_parser("plot", help="draw the figures of a result file")
    pl.add_argument("result")
    pl.add_argument("--outdir", default=None)
    c = sub.add_parser("config", help="print the reference of a config key, table or stage kind")
    c.add_argument("key", nargs="?", default=None,
                   help="a dotted key (run.dt), a table (run) or a stage kind (stages.shear); none: list the tables")
    return p


def _resume_command(args, out, checkpoint) -> str:
    """The command line that resumes an interrupted run."""
    words = ["jaxdem", "run", args.config]
    for o in args.overrides:
        words += ["--set", o]
    words += ["--out", str(out), "--resume", str(checkpoint)]
    return " ".join(shlex.quote(w) for w in words)


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    from jaxdem.io.config import ConfigError
    if args.command in ("run", "calibrate"):
        from jaxdem.app.cache import enable_compilation_cache
        enable_compilation_cache()
    if args.command == "run":
        from pathlib import Path
        cfg = _load(args)
        if cfg is None:
            return 2
        out = Path(args.out) if args.out else Path("out") / (Path(args.config).stem + ".h5")
        from jaxdem.api import run, summary_line
        from jaxdem.io.checkpoint import CheckpointError
        from jaxdem.engine.runner import RunInterrupted, SimulationError
        try:
            summary = run(cfg, out=out, resume=args.resume)
        except CheckpointError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        except RunInterrupted as err:
            print(f"{err}.", file=sys.stderr)
            if err.result:
                print(f"partial result (\"complete\": false) written to {err.result}", file=sys.stderr)
            if err.checkpoint:
                print(f"checkpoint written to {err.checkpoint}; resume with:\n  {_resume_command(args, out, err.checkpoint)}",
                      file=sys.stderr)
            if getattr(err, "partial_summary", None) is not None:
                print(summary_line(err.partial_summary))
            return err.exit_code
        except SimulationError as err:
            print(f"simulation failed: {err}", file=sys.stderr)
            if err.checkpoint:
                print(f"last good state (step {err.snapshot.step}) saved to {err.checkpoint}", file=sys.stderr)
            if getattr(err, "result", None):
                print(f"partial result (\"complete\": false) written to {err.result}", file=sys.stderr)
            return 1
        except ValueError as err:
            print(f"error: {err}", file=sys.stderr)
            return 1
        if cfg["experiment"] != "explicit" and not args.no_plot:
            from jaxdem.plot import plot_result
            for f in plot_result(out):
                print(f"figure: {f}", file=sys.stderr)
        print(summary_line(summary))
        return 0
    if args.command == "calibrate":
        return _calibrate(args)
    if args.command == "config":
        from jaxdem.io.config import describe
        try:
            text = describe(args.key)
        except ConfigError as err:
            print(str(err), file=sys.stderr)
            return 2
        sys.stdout.write(text)
        return 0
    if args.command == "plot":
        from jaxdem.plot import plot_result
        for f in plot_result(args.result, args.outdir):
            print(f)
        return 0
    return 2


def _load(args, check=None):
    """The config of ``args`` (``check(cfg)`` may raise a ConfigError too), or None after printing
    why not (the caller exits 2: nothing was run or written)."""
    from jaxdem.io.config import ConfigError, load_config
    try:
        cfg = load_config(args.config, args.overrides)
        if check is not None:
            check(cfg)
        return cfg
    except ConfigError as err:
        print(str(err), file=sys.stderr)
    except (OSError, ValueError) as err:
        print(f"config error: {args.config}: {err}", file=sys.stderr)
    return None


def _calibrate(args) -> int:
    from pathlib import Path
    from jaxdem.io.config import ConfigError
    from jaxdem.io.config.calibration import check_tests, parse_values
    point = []

    def check(cfg):
        if cfg.get("calibration") is None:
            raise ConfigError("calibration", "required by jaxdem calibrate: add a [calibration] table (and [target])")
        check_tests(cfg)
        point.append(parse_values(cfg, args.evaluate) if args.evaluate is not None else None)

    cfg = _load(args, check)
    if cfg is None:
        return 2
    theta = point[0]
    out = Path(args.out) if args.out else Path("out") / (Path(args.config).stem + ".h5")
    from jaxdem.api import summary_line
    from jaxdem.app import calibrate as app
    from jaxdem.engine.runner import RunInterrupted, SimulationError, catch_signals
    try:
        with catch_signals():
            summary = app.evaluate(cfg, theta, out) if theta is not None else \
                app.calibrate(cfg, out, verify=not args.no_verify)
    except RunInterrupted as err:
        print(f"{err}; a calibration keeps no checkpoint: nothing was written.", file=sys.stderr)
        return err.exit_code
    except SimulationError as err:
        print(f"simulation failed: {err}", file=sys.stderr)
        return 1
    if theta is None and not args.no_plot:
        from jaxdem.plot import plot_result
        for f in plot_result(out):
            print(f"figure: {f}", file=sys.stderr)
    print(summary_line(summary))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
