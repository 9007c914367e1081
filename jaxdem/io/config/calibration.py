"""The values of ``jaxdem calibrate --evaluate NAME=VALUE``: checked before anything is imported
that simulates (so a bad value exits 2 at once)."""
from __future__ import annotations

import math

from .errors import ConfigError


def parse_values(cfg: dict, pairs: list[str]) -> list[float]:
    """``["friction=0.37", ...]`` → the trial point (parameters not named keep ``calibration.initial``).

    Raises:
        ConfigError: a name that is not a calibrated parameter, or a value outside its range
            (:func:`jaxdem.physics.parameters.bounds`).
    """
    from jaxdem.physics.parameters import bounds
    c = cfg["calibration"]
    theta = dict(zip(c["parameters"], map(float, c["initial"])))
    for p in pairs:
        name, sep, text = p.partition("=")
        if not sep or name not in theta:
            raise ConfigError("--evaluate", f"takes NAME=VALUE with NAME one of calibration.parameters "
                              f"({', '.join(c['parameters'])})", p)
        try:
            v = float(text)
        except ValueError:
            raise ConfigError("--evaluate", f"{name}: the value must be a number", text) from None
        lo, hi = bounds(name, cfg["contact"]["model"])
        if not math.isfinite(v) or v <= lo or (hi is not None and v > hi):
            raise ConfigError("--evaluate", f"{name}: must be > {lo:.6g}" + ("" if hi is None else f" and <= {hi:g}"), v)
        theta[name] = v
    return [theta[k] for k in c["parameters"]]


def _base(cfg: dict) -> dict:
    return {k: v for k, v in cfg.items() if k not in ("calibration", "target")}


def tests(cfg: dict) -> list[tuple[str | None, dict]]:
    """The calibration's lab tests: the config's own (name None) and each ``[[target.tests]]``
    (name, its ``set``)."""
    return [(None, {})] + [(t["name"], t.get("set") or {}) for t in (cfg.get("target") or {}).get("tests", [])]


def targets_of(cfg: dict) -> dict:
    """Every target of a resolved config, by measure name: the config's own test's as
    ``peak_friction_angle_deg`` …, a test's as ``NAME.peak_friction_angle_deg`` …."""
    from .schema import TARGET_MEASURES
    t = cfg.get("target") or {}
    out = {m: t[m] for m in TARGET_MEASURES if t.get(m) is not None}
    for test in t.get("tests", []):
        out.update({f"{test['name']}.{m}": test[m] for m in TARGET_MEASURES if test.get(m) is not None})
    return out


def config_at(cfg: dict):
    """``cfg_at(test, seed, values)``: the lab config of one packing of one test (an entry of
    :func:`tests`, by index) at parameter values, set as the ensemble's keys of the same names
    are (:mod:`.ensemble`), the test's ``set`` after them."""
    from .ensemble import members
    base, sets = _base(cfg), [s for _, s in tests(cfg)]

    def cfg_at(test: int, seed: int, values: dict) -> dict:
        ens = {"seed": [int(seed)], **{k: [float(v)] for k, v in values.items()}}
        if sets[test]:
            ens["set"] = {k: [v] for k, v in sets[test].items()}
        return members({**base, "ensemble": ens})[0].cfg

    return cfg_at


def check_tests(cfg: dict) -> None:
    """Every ``[[target.tests]]`` makes a valid config that batches with the config's own test.

    Raises:
        ConfigError: naming ``target.tests[i].set`` (the key of the config it broke, or what differs).
    """
    named = tests(cfg)
    if len(named) == 1:
        return
    c = cfg["calibration"]
    cfg_at, values = config_at(cfg), dict(zip(c["parameters"], c["initial"]))
    own = cfg_at(0, c["seeds"][0], values)
    for i in range(1, len(named)):
        where = f"target.tests[{i - 1}].set"
        try:
            got = cfg_at(i, c["seeds"][0], values)
        except ConfigError as err:
            key = err.key.split(": ", 1)[-1]
            raise ConfigError(f"{where}: {key}", err.message, *((err.value,) if err.has_value else ())) from None
        if [st["kind"] for st in got["stages"]] != [st["kind"] for st in own["stages"]]:
            raise ConfigError(where, "must keep the config's stage kinds (the tests run as one batch)")
        size = lambda c: ((c.get("sample") or {}).get("n_particles"), (c.get("particles") or {}).get("file"))
        if size(got) != size(own):
            raise ConfigError(where, "must keep the config's particles (sample.n_particles, particles.file): "
                              "the tests run as one batch")
