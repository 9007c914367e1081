"""The one error of configuration handling, and how keys and values are written in it."""

from __future__ import annotations

import difflib
import json
import re
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np


class ConfigError(ValueError):
    """An invalid configuration value, key or file.

    Attributes:
        key: Dotted key of the offending entry, e.g. ``"run.dt"``,
            ``"materials.glass.poisson_ratio"`` or ``"particles.position[1]"``. Never empty.
        message: The reason, e.g. ``"must be > 0"``.
        value: The offending value (only meaningful when :attr:`has_value` is true).
        has_value: Whether a value is part of the message.

    ``str(err)`` is a single line: ``"config error: <key> = <value>: <message>"`` or, when
    there is no value to show (unknown or missing keys), ``"config error: <key>: <message>"``.
    """

    def __init__(self, key: str, message: str, *value: Any) -> None:
        if len(value) > 1:
            raise TypeError("ConfigError takes at most one value")
        self.key = str(key) if key else "config"
        self.message = str(message)
        self.has_value = bool(value)
        self.value = value[0] if value else None
        text = f"config error: {self.key}"
        if self.has_value:
            text += f" = {fmt_value(self.value)}"
        text += f": {self.message}"
        super().__init__(" ".join(text.splitlines()))

    def __reduce__(self):  # keep the exception picklable (multiprocessing, pytest-xdist)
        args = (self.key, self.message) + ((self.value,) if self.has_value else ())
        return (ConfigError, args)


def fmt_value(value: Any, limit: int = 80) -> str:
    """Formats a value for an error message: one line, TOML-like, truncated."""
    try:
        if isinstance(value, bool):
            text = "true" if value else "false"
        elif isinstance(value, str):
            text = json.dumps(value)
        elif isinstance(value, (int, float, np.integer, np.floating)):
            text = repr(value.item() if isinstance(value, np.generic) else value)
        elif isinstance(value, np.ndarray):
            text = f"array(shape={value.shape}, dtype={value.dtype})"
        elif isinstance(value, (list, tuple)):
            parts, size = [], 2
            for item in value:
                part = fmt_value(item, limit)
                parts.append(part)
                size += len(part) + 2
                if size > limit:
                    break
            text = "[" + ", ".join(parts) + "]"
        elif isinstance(value, Mapping):
            text = "{" + ", ".join(f"{key_repr(k)} = {fmt_value(v, limit)}" for k, v in list(value.items())[:8]) + "}"
        else:
            text = repr(value)
    except Exception:  # pragma: no cover - a value whose repr fails
        text = f"<{type(value).__name__}>"
    text = " ".join(str(text).splitlines())
    return text if len(text) <= limit else text[: limit - 3] + "..."


_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def key_repr(key: Any) -> str:
    """A key as it appears in a dotted key: bare if TOML allows it, else JSON-quoted (one line)."""
    if isinstance(key, str) and _BARE_KEY.fullmatch(key):
        return key
    return json.dumps(key if isinstance(key, str) else repr(key))


def join(prefix: str, key: Any) -> str:
    """``prefix.key`` (``key`` quoted where TOML needs it); ``key`` alone at the top level."""
    return f"{prefix}.{key_repr(key)}" if prefix else key_repr(key)


def join_sub(prefix: str, sub: str) -> str:
    """``prefix`` followed by an already written relative key (``"box[0][1]"``, ``"[2]"``, ``""``)."""
    if not sub:
        return prefix
    if not prefix or sub.startswith("["):
        return prefix + sub
    return f"{prefix}.{sub}"


def did_you_mean(prefix: str, key: Any, allowed: Sequence[str]) -> str:
    """``"did you mean 'run.dt'?"`` for a close match among ``allowed``, else the allowed list."""
    guess = difflib.get_close_matches(str(key), list(allowed), n=1, cutoff=0.6) if isinstance(key, str) else []
    if guess:
        return f"did you mean '{join(prefix, guess[0])}'?"
    return "allowed: " + ", ".join(allowed)


def count(n: int, one: str, many: str) -> str:
    return f"{n} {one if n == 1 else many}"
