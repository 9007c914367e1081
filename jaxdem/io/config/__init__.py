"""TOML run configurations, validated on load.

A configuration is a TOML file (SPEC §5). :func:`load_config` reads it, applies
``--set dotted.key=value`` overrides, validates it against the typed schema of
:mod:`.schema` (one pydantic model per table and per stage kind) and returns a plain
nested ``dict`` with every default filled in. Any problem raises :class:`ConfigError`,
whose message is one line naming the dotted key, the offending value and the allowed
range, e.g.::

    config error: run.dt = -1.0: must be > 0
    config error: run.dtt: unknown key (did you mean 'run.dt'?)
    config error: stages[0].target_stress: required key is missing: a compaction needs ...

All quantities are SI. Every rule that a run would otherwise trip over later is checked
here, before anything runs: a compaction without a target, a shear with no confining
stress to hold, a restitution below what the normal dashpot reaches. The reference of
every key (``docs/configuration.md``, ``jaxdem config KEY``) is generated from the same
schema by :mod:`.reference`: ``python -m jaxdem.io.config --write docs/configuration.md``.

This package imports the standard library, numpy and pydantic only (``h5py`` and
``tomli_w`` are imported lazily where needed), so that configs can be checked without
importing JAX.
"""

from .core import apply_overrides, dump_toml, load_config, validate_config
from .errors import ConfigError
from .reference import describe, reference_markdown
from .schema import STAGE_KINDS, STAGE_MODELS, TABLES, Range

__all__ = [
    "ConfigError",
    "Range",
    "STAGE_KINDS",
    "STAGE_MODELS",
    "TABLES",
    "apply_overrides",
    "describe",
    "dump_toml",
    "load_config",
    "reference_markdown",
    "validate_config",
]
