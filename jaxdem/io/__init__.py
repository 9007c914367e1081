"""Input and output: TOML configurations (:mod:`.config`) and HDF5 results (:mod:`.output`).

:mod:`.config` needs only the standard library, numpy and pydantic (no JAX); :mod:`.output`
(h5py) is imported on first use of :func:`write_result` / :func:`read_result`.
"""

from typing import TYPE_CHECKING

from .config import ConfigError, apply_overrides, dump_toml, load_config, validate_config

if TYPE_CHECKING:  # pragma: no cover
    from .output import read_result, write_result

__all__ = [
    "ConfigError",
    "apply_overrides",
    "dump_toml",
    "load_config",
    "read_result",
    "validate_config",
    "write_result",
]


def __getattr__(name: str):
    if name in ("read_result", "write_result"):
        from . import output

        return getattr(output, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
