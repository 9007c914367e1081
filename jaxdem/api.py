"""The Python face of jaxdem: the same operations as the command line.

    >>> import jaxdem
    >>> cfg = jaxdem.load_config("configs/quickstart.toml", ["run.steps=1000"])
    >>> summary = jaxdem.run(cfg, out="out/quick.h5")

Loading and validating a config needs no JAX; the functions that simulate import the
layers below (:mod:`jaxdem.app`) on first use.
"""
from __future__ import annotations

from pathlib import Path

from jaxdem.io.config import ConfigError, load_config, validate_config

__all__ = ["ConfigError", "build_scene", "calibrate", "evaluate", "load_config", "run", "summary_line", "validate_config", "versions"]


def run(cfg: dict | str | Path, out: str | Path | None = None, overrides=(), *, resume=None,
        checkpoint: str | Path | None = None) -> dict:
    """Run any experiment from a validated config (or a path); see :func:`jaxdem.app.run.run`."""
    from jaxdem.app.run import run as run_app
    return run_app(cfg, out, overrides, resume=resume, checkpoint=checkpoint)


def calibrate(cfg: dict | str | Path, out: str | Path | None = None, overrides=(), *, verify: bool = True) -> dict:
    """Calibrate a config's ``[calibration]`` parameters to its ``[target]``
    (:func:`jaxdem.app.calibrate.calibrate`); returns the summary."""
    from jaxdem.app.calibrate import calibrate as calibrate_app
    if not isinstance(cfg, dict):
        cfg = load_config(cfg, overrides)
    return calibrate_app(cfg, out, verify=verify)


def evaluate(cfg: dict | str | Path, values: dict, out: str | Path | None = None, overrides=()) -> dict:
    """The calibration objective of a config once at ``values`` (parameter name → value), e.g.
    ``{"friction": 0.37}``, over its ``calibration.seeds`` (:func:`jaxdem.app.calibrate.evaluate`)."""
    from jaxdem.app.calibrate import evaluate as evaluate_app
    from jaxdem.io.config.calibration import parse_values
    if not isinstance(cfg, dict):
        cfg = load_config(cfg, overrides)
    return evaluate_app(cfg, parse_values(cfg, [f"{k}={v}" for k, v in values.items()]), out)


def build_scene(cfg: dict):
    """The scene of a config's ``[particles]`` or ``[sample]`` (:func:`jaxdem.app.scenes.build_scene`).

    A float64 config needs JAX's 64-bit mode, which is the calling program's choice:
    ``jax.config.update("jax_enable_x64", True)`` first, or build inside
    ``with jax.enable_x64(True):`` (:func:`run` does this for the run itself)."""
    from jaxdem.app.scenes import build_scene as build
    return build(cfg)


def versions() -> dict:
    """Versions of the software stack, the device and the code's commit, recorded in every output."""
    from jaxdem.app.run import versions as v
    return v()


def summary_line(summary: dict) -> str:
    """The summary JSON as one line (NaN/inf as null)."""
    from jaxdem.app.run import summary_line as line
    return line(summary)
