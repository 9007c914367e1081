"""The values of ``jaxdem calibrate --evaluate NAME=VALUE``: checked before anything is imported
that simulates (so a bad value exits 2 at once)."""
from __future__ import annotations

import math

from .errors import ConfigError


def parse_values(cfg: dict, pairs: list[str]) -> list[float]:
    """``["friction=0.37", ...]`` → the trial point (parameters not named keep ``calibration.initial``).

    Raises:
        ConfigError: a name that is not a calibrated parameter, or a value that is not a positive number.
    """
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
        if not math.isfinite(v) or v <= 0:
            raise ConfigError("--evaluate", f"{name}: must be > 0", v)
        theta[name] = v
    return [theta[k] for k in c["parameters"]]
