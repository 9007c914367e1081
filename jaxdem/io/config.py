"""TOML run configurations, validated on load.

A configuration is a TOML file (SPEC §5). :func:`load_config` reads it, applies
``--set dotted.key=value`` overrides, checks every key against a small declarative
schema (:data:`SCHEMA`, built from :class:`Field` and :class:`Section`), runs the
cross-field checks and returns a plain nested ``dict`` with every default filled in.
Any problem raises :class:`ConfigError`, whose message is one line naming the dotted
key, the offending value and the allowed range, e.g.::

    config error: run.dt = -1.0: must be > 0
    config error: run.dtt: unknown key (did you mean 'run.dt'?)

All quantities are SI. The resolved dict always has the keys ``dim``, ``precision``,
``seed``, ``experiment``, ``materials``, ``contact``, ``run``, ``neighbors``, ``servo``,
``output``, ``walls`` (a list, maybe empty), ``stages`` (a list, maybe empty) and exactly
one of ``particles`` / ``sample``; ``title`` and ``cell`` only when given. Optional keys
without a default (e.g. ``run.gravity``, ``contact.normal_stiffness``) are absent from
the resolved dict when not given.

This module imports only the standard library and numpy (``h5py`` and ``tomli_w`` are
imported lazily where needed), so that configs can be checked without importing JAX.
"""

from __future__ import annotations

import copy
import difflib
import json
import math
import re
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "ConfigError",
    "Field",
    "Range",
    "SCHEMA",
    "Section",
    "apply_overrides",
    "dump_toml",
    "load_config",
    "validate_config",
]


# --------------------------------------------------------------------------- errors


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
            text += f" = {_fmt(self.value)}"
        text += f": {self.message}"
        super().__init__(" ".join(text.splitlines()))

    def __reduce__(self):  # keep the exception picklable (multiprocessing, pytest-xdist)
        args = (self.key, self.message) + ((self.value,) if self.has_value else ())
        return (ConfigError, args)


def _fmt(value: Any, limit: int = 80) -> str:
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
                part = _fmt(item, limit)
                parts.append(part)
                size += len(part) + 2
                if size > limit:
                    break
            text = "[" + ", ".join(parts) + "]"
        elif isinstance(value, Mapping):
            text = "{" + ", ".join(f"{_key_repr(k)} = {_fmt(v, limit)}" for k, v in list(value.items())[:8]) + "}"
        else:
            text = repr(value)
    except Exception:  # pragma: no cover - a value whose repr fails
        text = f"<{type(value).__name__}>"
    text = " ".join(str(text).splitlines())
    return text if len(text) <= limit else text[: limit - 3] + "..."


_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")
_IDENTIFIER = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def _key_repr(key: Any) -> str:
    """A key as it appears in a dotted key: bare if TOML allows it, else JSON-quoted (one line)."""
    if isinstance(key, str) and _BARE_KEY.match(key):
        return key
    return json.dumps(key if isinstance(key, str) else repr(key))


def _count(n: int, one: str, many: str) -> str:
    return f"{n} {one if n == 1 else many}"


def _join(prefix: str, key: Any) -> str:
    return f"{prefix}.{_key_repr(key)}" if prefix else _key_repr(key)


# --------------------------------------------------------------------------- schema


@dataclass(frozen=True)
class Range:
    """An allowed numeric range, written the way error messages show it.

    Args:
        text: ``"> 0"``, ``">= 1"``, ``"< 1"``, ``"<= 1"`` or an interval such as
            ``"[0, 0.5)"`` or ``"(0, 1]"``.
    """

    text: str
    lo: float = field(init=False, default=-math.inf)
    hi: float = field(init=False, default=math.inf)
    lo_open: bool = field(init=False, default=False)
    hi_open: bool = field(init=False, default=False)

    def __post_init__(self) -> None:
        t = self.text.strip()
        lo, hi, lo_open, hi_open = -math.inf, math.inf, False, False
        if t[:1] in ("[", "("):
            lo, hi = (float(x) for x in t[1:-1].split(","))
            lo_open, hi_open = t[0] == "(", t[-1] == ")"
        else:
            m = re.match(r"^(>=|<=|>|<)\s*(\S+)$", t)
            if m is None:
                raise ValueError(f"bad range {self.text!r}")
            op, num = m.group(1), float(m.group(2))
            if op[0] == ">":
                lo, lo_open = num, op == ">"
            else:
                hi, hi_open = num, op == "<"
        for name, value in (("lo", lo), ("hi", hi), ("lo_open", lo_open), ("hi_open", hi_open)):
            object.__setattr__(self, name, value)  # frozen dataclass

    def __contains__(self, x: float) -> bool:
        above = x > self.lo if self.lo_open else x >= self.lo
        below = x < self.hi if self.hi_open else x <= self.hi
        return above and below

    def describe(self) -> str:
        """Returns e.g. ``"> 0"`` or ``"in [0, 0.5)"``."""
        return f"in {self.text}" if self.text.strip()[0] in "[(" else self.text


_MISSING = object()

# Kinds of value a Field can hold (see _check_value).
_KINDS = ("int", "float", "bool", "str", "path", "floats", "vector", "vectors", "matrix", "names", "spins")


@dataclass(frozen=True)
class Field:
    """One key of a configuration table.

    Args:
        kind: What the value is: ``"int"``, ``"float"``, ``"bool"``, ``"str"``, ``"path"``,
            ``"floats"`` (non-empty list of numbers), ``"vector"`` (``dim`` numbers),
            ``"vectors"`` (non-empty list of ``dim``-vectors), ``"matrix"`` (``dim`` x ``dim``),
            ``"names"`` (a string or a non-empty list of strings) or ``"spins"`` (angular
            velocities: list of 3-vectors in 3D, list of numbers in 2D).
        doc: What the key means, with its unit.
        default: Value filled in when the key is absent; a callable ``default(dim)`` for
            dimension-dependent defaults. Absent keys without a default stay absent.
        required: Whether the key must be given.
        range: Allowed range of a number (or of each number of a ``"floats"`` list), as
            :class:`Range` text; a callable ``range(dim)`` for dimension-dependent ranges.
        choices: Allowed values of a string or integer.
    """

    kind: str
    doc: str = ""
    default: Any = _MISSING
    required: bool = False
    range: str | Callable[[int], str] | None = None
    choices: tuple = ()

    def __post_init__(self) -> None:
        if self.kind not in _KINDS:
            raise ValueError(f"unknown field kind {self.kind!r}")

    def range_for(self, dim: int) -> Range | None:
        """The allowed :class:`Range` in ``dim`` dimensions, or ``None``."""
        if self.range is None:
            return None
        return Range(self.range(dim) if callable(self.range) else self.range)

    def default_for(self, dim: int) -> Any:
        """The default value in ``dim`` dimensions (a fresh copy), or the missing marker."""
        if self.default is _MISSING:
            return _MISSING
        return self.default(dim) if callable(self.default) else copy.deepcopy(self.default)


@dataclass(frozen=True)
class Section:
    """A configuration table: its fields and, for the top level, its sub-tables.

    Args:
        name: Dotted name of the table (``""`` for the top level, ``"materials.*"`` for any
            material, ``"walls[]"`` / ``"stages[]"`` for an entry of an array of tables).
        fields: Keys of the table, in the order of the resolved output.
        doc: What the table describes.
        tables: Names of sub-tables allowed besides ``fields`` (only the top level has them).
    """

    name: str
    fields: dict[str, Field]
    doc: str = ""
    tables: tuple[str, ...] = ()

    def allowed(self) -> tuple[str, ...]:
        """All keys allowed in the table."""
        return tuple(self.fields) + self.tables


F = Field

TOP = Section(
    "",
    {
        "dim": F("int", "Spatial dimension.", required=True, choices=(2, 3)),
        "precision": F("str", "Floating point precision.", default="float64", choices=("float32", "float64")),
        "seed": F("int", "Random seed (sample generation).", default=0, range=">= 0"),
        "title": F("str", "Free text describing the run."),
        "experiment": F(
            "str",
            "Which protocol runs: explicit dynamics or a lab test. Default 'explicit' with [particles]; "
            "required with [sample].",
            choices=("explicit", "biaxial", "triaxial"),
        ),
    },
    "Top level of a run configuration.",
    tables=("materials", "contact", "particles", "sample", "cell", "walls", "run", "neighbors", "servo",
            "stages", "output"),
)

MATERIAL = Section(
    "materials.*",
    {
        "young_modulus": F("float", "Young's modulus E (Pa); give it or shear_modulus.", range="> 0"),
        "shear_modulus": F("float", "Shear modulus G (Pa); give it or young_modulus.", range="> 0"),
        "poisson_ratio": F("float", "Poisson's ratio nu.", required=True, range="[0, 0.5)"),
        "density": F("float", "Solid density (kg/m^3).", required=True, range="> 0"),
        "friction": F("float", "Interparticle (Coulomb) friction coefficient.", default=0.0, range=">= 0"),
        "restitution": F("float", "Requested normal coefficient of restitution.", default=1.0, range="(0, 1]"),
    },
    "A named material. E and G are related by E = 2 G (1 + nu).",
)

CONTACT = Section(
    "contact",
    {
        "model": F("str", "Contact law.", default="hertz_mindlin", choices=("hertz_mindlin", "linear")),
        "normal_stiffness": F("float", "Normal spring stiffness k_n (N/m), linear model only.", range="> 0"),
        "tangential_stiffness_ratio": F("float", "k_t / k_n.", range="> 0"),
        "rotation": F("bool", "Integrate particle rotations.", default=True),
        "tangential": F("bool", "Compile in the tangential spring and Coulomb slider.", default=True),
    },
    "Contact law options.",
)

PARTICLES = Section(
    "particles",
    {
        "material": F("names", "Material name, or one name per particle.", required=True),
        "radius": F("floats", "Radii (m).", range="> 0"),
        "position": F("vectors", "Centres (m), one dim-vector per particle."),
        "velocity": F("vectors", "Velocities (m/s); default zeros."),
        "angular_velocity": F("spins", "Angular velocities (rad/s): 3-vectors in 3D, numbers in 2D; default zeros."),
        "file": F("path", ".npz or .h5 file with arrays position, radius (, velocity, angular_velocity); "
                          "relative to the config file's folder."),
    },
    "Explicit particles, inline or from a file.",
)

SAMPLE = Section(
    "sample",
    {
        "n_particles": F("int", "Number of particles.", default=1000, range=">= 2"),
        "diameters": F("floats", "Diameters of the size classes (m).", default=[4e-4, 5e-4, 6e-4], range="> 0"),
        "number_fractions": F("floats", "Number fraction of each size class (sums to 1).",
                              default=[0.5, 0.3, 0.2], range="(0, 1]"),
        "solid_fraction": F("float", "Solid fraction of the initial gas of particles.",
                            default=lambda dim: 0.3 if dim == 3 else 0.4,
                            range=lambda dim: "(0, 0.5]" if dim == 3 else "(0, 0.6]"),
        "material": F("str", "Material of all particles; default the only material."),
        "thickness": F("float", "2D only: out-of-plane thickness for stresses (m); default the "
                                "number-weighted mean diameter.", range="> 0"),
        "arrangement": F("str", "'random' (RSA gas at solid_fraction) or 'cubic' (simple cubic/square "
                                "lattice of diameters[0], n rounded to k^dim, neighbours overlapping by "
                                "lattice_overlap * d).", default="random", choices=("random", "cubic")),
        "lattice_overlap": F("float", "Overlap of lattice neighbours as a fraction of the diameter.",
                             default=1e-3, range="[0, 0.05)"),
    },
    "Generated sample (lab experiments and benchmark scenes).",
)

CELL = Section(
    "cell",
    {"box": F("matrix", "Rows are the periodic cell vectors (m); box[i][j] == 0 for j > i.", required=True)},
    "Periodic cell; absent means free space.",
)

WALL = Section(
    "walls[]",
    {
        "point": F("vector", "A point of the plane (m).", required=True),
        "normal": F("vector", "Normal pointing into the particle side (normalised on load).", required=True),
        "material": F("str", "'rigid' or a material name.", default="rigid"),
    },
    "An infinite plane (a line in 2D).",
)

RUN = Section(
    "run",
    {
        "dt": F("float", "Time step (s); or give dt_factor.", range="> 0"),
        "dt_factor": F("float", "Time step as a fraction of the critical time step; default 0.2.", range="(0, 1]"),
        "duration": F("float", "Simulated time (s); or give steps.", range="> 0"),
        "steps": F("int", "Number of time steps; or give duration.", range=">= 1"),
        "record_every": F("int", "Steps between history records.", default=100, range=">= 1"),
        "trajectory": F("bool", "Write /trajectory frames.", default=False),
        "trajectory_every": F("int", "Steps between trajectory frames; default record_every.", range=">= 1"),
        "damping": F("float", "Cundall global mass-proportional damping alpha (1/s).", default=0.0, range=">= 0"),
        "local_damping": F("float", "Cundall local non-viscous damping coefficient.", default=0.0, range="[0, 1)"),
        "gravity": F("vector", "Gravitational acceleration (m/s^2)."),
        "chunk_steps": F("int", "Steps per compiled chunk between host interactions.", default=2000, range=">= 1"),
        "pair_kernel": F("str", "Sphere-sphere pass: 'fused' (one compiled CPU loop, numba), 'xla' (jax.numpy, "
                         "any device), or 'auto' (fused on the CPU, xla elsewhere). Same forces to round-off "
                         "and the same gradients.", default="auto", choices=("auto", "fused", "xla")),
        "progress": F("bool", "Show a progress bar.", default=True),
        "checkpoint_every": F("int", "Steps between checkpoints (0 = off).", default=0, range=">= 0"),
        "ke_limit": F("float", "Kinetic energy (J) above which a run (explicit or lab) stops as unstable; default "
                      "1000 x the energy the scene can hold (initial kinetic + elastic + gravity work + an "
                      "elastic scale); 0 = no limit.", range=">= 0"),
    },
    "Time integration and recording.",
)

NEIGHBORS = Section(
    "neighbors",
    {
        "skin": F("float", "Verlet skin as a fraction of the largest particle diameter.", default=0.1, range="> 0"),
        "capacity_multiplier": F("float", "Neighbor buffer over-allocation factor.", default=1.5, range=">= 1"),
        "format": F("str", "Neighbor list format.", default="ordered_sparse", choices=("ordered_sparse",)),
    },
    "Neighbor list options.",
)

SERVO = Section(
    "servo",
    {
        "gain": F("float", "Dimensionless gain: full max rate at 1/gain relative stress error.", default=20.0,
                  range="> 0"),
        "max_strain_rate": F("float", "Largest servo strain rate (1/s).", default=1.0, range="> 0"),
    },
    "Stress servo controlling the periodic cell.",
)

STAGE = Section(
    "stages[]",
    {
        "kind": F("str", "What the stage does.", required=True,
                  choices=("compaction", "equilibrate", "shear", "unload", "set_friction")),
        "friction": F("float", "Friction coefficient used in the stage.", range=">= 0"),
        "strain_rate": F("float", "Strain rate (1/s).", range="> 0"),
        "target_void_ratio": F("float", "Void ratio to reach.", range="> 0"),
        "target_stress": F("float", "Confining stress to reach (Pa).", range="> 0"),
        "axial_strain": F("float", "Axial strain at which the stage ends.", range="(0, 1)"),
        "max_steps": F("int", "Largest number of steps.", range=">= 1"),
        "unbalanced_force_tol": F("float", "Unbalanced force index under which the stage ends.", range="> 0"),
        "record_every": F("int", "Steps between history records in this stage.", range=">= 1"),
        "axis": F("int", "Loading axis.", range=lambda dim: f"[0, {dim - 1}]"),
        "damping": F("float", "Global damping alpha in this stage (1/s).", range=">= 0"),
    },
    "One stage of a lab protocol.",
)

OUTPUT = Section(
    "output",
    {"residual_fraction": F("float", "Last fraction of the axial strain averaged for residual values.",
                            default=0.2, range="(0, 1]")},
    "Output and post-processing options.",
)

#: Every table of the schema, by dotted name.
SCHEMA: dict[str, Section] = {
    s.name: s for s in (TOP, MATERIAL, CONTACT, PARTICLES, SAMPLE, CELL, WALL, RUN, NEIGHBORS, SERVO, STAGE, OUTPUT)
}

del F


# --------------------------------------------------------------------------- value checks


def _to_float(key: str, value: Any, rng: Range | None) -> float:
    what = "a number" + (f" {rng.describe()}" if rng else "")
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ConfigError(key, f"must be {what}", value)
    try:
        x = float(value)
    except (OverflowError, ValueError):
        raise ConfigError(key, f"must be {what}", value) from None
    if not math.isfinite(x):
        raise ConfigError(key, "must be a finite number" + (f" {rng.describe()}" if rng else ""), value)
    if rng is not None and x not in rng:
        raise ConfigError(key, f"must be {rng.describe()}", value)
    return x


def _to_int(key: str, value: Any, rng: Range | None, choices: tuple = ()) -> int:
    what = "an integer" + (f" {rng.describe()}" if rng else "")
    if choices:
        what = "one of " + ", ".join(map(str, choices))
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ConfigError(key, f"must be {what}", value)
    if isinstance(value, (float, np.floating)):
        if not math.isfinite(value) or not float(value).is_integer():
            raise ConfigError(key, f"must be {what}", value)
    n = int(value)
    if choices and n not in choices:
        raise ConfigError(key, f"must be {what}", value)
    if rng is not None and n not in rng:
        raise ConfigError(key, f"must be {rng.describe()}", value)
    return n


def _to_list(key: str, value: Any, what: str) -> list:
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if not isinstance(value, (list, tuple)):
        raise ConfigError(key, f"must be {what}", value)
    return list(value)


def _to_vector(key: str, value: Any, n: int) -> list[float]:
    items = _to_list(key, value, f"a list of {n} numbers")
    if len(items) != n:
        raise ConfigError(key, f"must be a list of {n} numbers (got {len(items)})", value)
    return [_to_float(f"{key}[{i}]", v, None) for i, v in enumerate(items)]


def _to_str(key: str, value: Any, choices: tuple = ()) -> str:
    if choices:
        what = "one of " + ", ".join(f"'{c}'" for c in choices)
    else:
        what = "a string"
    if not isinstance(value, str) or (choices and value not in choices):
        raise ConfigError(key, f"must be {what}", value)
    return value


def _check_value(key: str, value: Any, f: Field, dim: int) -> Any:
    """Checks one value against its field and returns it in resolved form."""
    rng = f.range_for(dim)
    kind = f.kind
    if kind == "int":
        return _to_int(key, value, rng, f.choices)
    if kind == "float":
        return _to_float(key, value, rng)
    if kind == "bool":
        if not isinstance(value, (bool, np.bool_)):
            raise ConfigError(key, "must be true or false", value)
        return bool(value)
    if kind == "str":
        return _to_str(key, value, f.choices)
    if kind == "path":
        if not isinstance(value, str) or not value.strip():
            raise ConfigError(key, "must be a file path (a non-empty string)", value)
        return value
    if kind == "floats":
        items = _to_list(key, value, "a non-empty list of numbers")
        if not items:
            raise ConfigError(key, "must be a non-empty list of numbers", value)
        return [_to_float(f"{key}[{i}]", v, rng) for i, v in enumerate(items)]
    if kind == "vector":
        return _to_vector(key, value, dim)
    if kind == "vectors":
        items = _to_list(key, value, f"a non-empty list of {dim}-vectors")
        if not items:
            raise ConfigError(key, f"must be a non-empty list of {dim}-vectors", value)
        return [_to_vector(f"{key}[{i}]", v, dim) for i, v in enumerate(items)]
    if kind == "matrix":
        rows = _to_list(key, value, f"a {dim} x {dim} list of lists")
        if len(rows) != dim:
            raise ConfigError(key, f"must be a {dim} x {dim} list of lists (got {len(rows)} rows)", value)
        return [_to_vector(f"{key}[{i}]", r, dim) for i, r in enumerate(rows)]
    if kind == "names":
        if isinstance(value, str):
            return value
        items = _to_list(key, value, "a material name or a list of names")
        if not items:
            raise ConfigError(key, "must be a material name or a non-empty list of names", value)
        return [_to_str(f"{key}[{i}]", v) for i, v in enumerate(items)]
    if kind == "spins":
        if dim == 3:
            return _check_value(key, value, Field("vectors"), 3)
        items = _to_list(key, value, "a non-empty list of numbers (one per particle in 2D)")
        if not items:
            raise ConfigError(key, "must be a non-empty list of numbers (one per particle in 2D)", value)
        out = []
        for i, v in enumerate(items):
            if isinstance(v, (list, tuple, np.ndarray)):
                raise ConfigError(f"{key}[{i}]", "must be a number: in 2D the angular velocity is a scalar", v)
            out.append(_to_float(f"{key}[{i}]", v, None))
        return out
    raise AssertionError(kind)  # pragma: no cover


def _unknown_key(prefix: str, key: Any, allowed: Sequence[str]) -> ConfigError:
    name = _join(prefix, key)
    guess = difflib.get_close_matches(str(key), list(allowed), n=1, cutoff=0.6) if isinstance(key, str) else []
    if guess:
        hint = f"did you mean '{_join(prefix, guess[0])}'?"
    else:
        hint = "allowed: " + ", ".join(allowed)
    return ConfigError(name, f"unknown key ({hint})")


def _as_table(key: str, value: Any) -> Mapping:
    if not isinstance(value, Mapping):
        raise ConfigError(key or "config", "must be a table", value)
    return value


def _check_table(raw: Any, section: Section, prefix: str, dim: int, skip: Sequence[str] = ()) -> dict:
    """Checks a table against a section: unknown keys, required keys, values, defaults.

    Args:
        raw: The table as given.
        section: Its schema.
        prefix: Its dotted name, used in error messages.
        dim: Spatial dimension.
        skip: Fields that the caller checks itself.

    Returns:
        The resolved table, keys in schema order; absent optional keys without default omitted.
    """
    raw = _as_table(prefix, raw)
    allowed = section.allowed()
    for k in raw:
        if not isinstance(k, str) or k not in allowed:
            raise _unknown_key(prefix, k, allowed)
    out: dict[str, Any] = {}
    for name, f in section.fields.items():
        if name in skip:
            continue
        key = _join(prefix, name)
        if name in raw:
            out[name] = _check_value(key, raw[name], f, dim)
        elif f.required:
            raise ConfigError(key, "required key is missing")
        else:
            default = f.default_for(dim)
            if default is not _MISSING:
                out[name] = default
    return out


# --------------------------------------------------------------------------- sections


def _materials(raw: Any, dim: int) -> dict[str, dict]:
    if raw is None:
        raise ConfigError("materials", "required: define at least one [materials.<name>] table")
    raw = _as_table("materials", raw)
    if not raw:
        raise ConfigError("materials", "required: define at least one [materials.<name>] table")
    out = {}
    for name, table in raw.items():
        prefix = _join("materials", name)
        if not isinstance(name, str) or not _IDENTIFIER.match(name):
            raise ConfigError(prefix, "material names must be identifiers ([A-Za-z_][A-Za-z0-9_]*)")
        if name == "rigid":
            raise ConfigError(prefix, "the name 'rigid' is reserved (rigid walls); choose another name")
        m = _check_table(table, MATERIAL, prefix, dim)
        nu = m["poisson_ratio"]
        e, g = m.get("young_modulus"), m.get("shear_modulus")
        if e is None and g is None:
            raise ConfigError(f"{prefix}.young_modulus",
                              "required key is missing (give young_modulus or shear_modulus)")
        if e is not None and g is not None:
            if not math.isclose(e, 2.0 * g * (1.0 + nu), rel_tol=1e-6):
                raise ConfigError(f"{prefix}.shear_modulus",
                                  f"give only one of young_modulus and shear_modulus (both given and "
                                  f"E = {e!r} != 2 G (1 + nu) = {2.0 * g * (1.0 + nu)!r})", g)
        elif e is None:
            e = 2.0 * g * (1.0 + nu)
        else:
            g = e / (2.0 * (1.0 + nu))
        out[name] = {"young_modulus": e, "shear_modulus": g, **{k: m[k] for k in
                     ("poisson_ratio", "density", "friction", "restitution")}}
    return out


def _contact(raw: Any, dim: int) -> dict:
    out = _check_table({} if raw is None else raw, CONTACT, "contact", dim)
    if "normal_stiffness" in out and out["model"] != "linear":
        raise ConfigError("contact.normal_stiffness", f"only allowed with contact.model = \"linear\" "
                          f"(model is \"{out['model']}\")", out["normal_stiffness"])
    return out


def _check_material_name(key: str, name: str, materials: Mapping, allow_rigid: bool = False) -> None:
    if name in materials or (allow_rigid and name == "rigid"):
        return
    known = list(materials) + (["rigid"] if allow_rigid else [])
    guess = difflib.get_close_matches(name, known, n=1, cutoff=0.6)
    hint = f"did you mean '{guess[0]}'?" if guess else "defined: " + ", ".join(f"'{k}'" for k in known)
    raise ConfigError(key, f"unknown material ({hint})", name)


_PARTICLE_ARRAYS = ("radius", "position", "velocity", "angular_velocity")


def _load_particle_file(path: Path, dim: int) -> dict[str, np.ndarray]:
    """Reads position, radius (, velocity, angular_velocity) from a .npz or .h5 file."""
    key = "particles.file"
    suffix = path.suffix.lower()
    arrays: dict[str, np.ndarray] = {}
    try:
        if suffix == ".npz":
            with np.load(path, allow_pickle=False) as data:
                for name in _PARTICLE_ARRAYS:
                    if name in data.files:
                        arrays[name] = np.asarray(data[name])
        elif suffix in (".h5", ".hdf5"):
            import h5py  # lazy: keep config import-light

            with h5py.File(path, "r") as f:
                src = f["final"] if isinstance(f.get("final"), h5py.Group) else f
                for name in _PARTICLE_ARRAYS:
                    if name in src:
                        if not isinstance(src[name], h5py.Dataset):
                            raise ConfigError(key, f"'{name}' in the file is not a dataset", str(path))
                        arrays[name] = np.asarray(src[name][()])
        else:
            raise ConfigError(key, "must be a .npz or .h5 file", str(path))
    except ConfigError:
        raise
    except Exception as exc:  # unreadable or corrupt file
        raise ConfigError(key, f"cannot read the file ({type(exc).__name__}: {exc})", str(path)) from None
    for name in ("position", "radius"):
        if name not in arrays:
            raise ConfigError(key, f"the file has no array '{name}'", str(path))
    out = {}
    for name, arr in arrays.items():
        if arr.dtype.kind not in "iuf":
            raise ConfigError(key, f"array '{name}' must be numeric (dtype is {arr.dtype})", str(path))
        arr = arr.astype(np.float64)
        if not np.all(np.isfinite(arr)):
            raise ConfigError(key, f"array '{name}' has non-finite values", str(path))
        out[name] = arr
    n = out["radius"].shape[0] if out["radius"].ndim == 1 else -1
    expected = {"radius": (n,), "position": (n, dim), "velocity": (n, dim),
                "angular_velocity": (n, 3) if dim == 3 else (n,)}
    if n < 1:
        raise ConfigError(key, f"array 'radius' must have shape (N,) with N >= 1, got {out['radius'].shape}",
                          str(path))
    for name, arr in out.items():
        if arr.shape != expected[name]:
            raise ConfigError(key, f"array '{name}' has shape {arr.shape}, expected {expected[name]} "
                                   f"(N = {n} particles from 'radius', dim = {dim})", str(path))
    bad = np.flatnonzero(out["radius"] <= 0)
    if bad.size:
        raise ConfigError(key, f"radius[{bad[0]}] = {out['radius'][bad[0]]!r} in the file: must be > 0", str(path))
    return out


def _particles(raw: Any, dim: int, materials: Mapping, base_dir: Path | None) -> dict:
    raw = dict(_as_table("particles", raw))
    if "file" in raw:
        for name in _PARTICLE_ARRAYS:
            if name in raw:
                if isinstance(raw[name], np.ndarray):  # already resolved: reloaded from the file
                    del raw[name]
                else:
                    raise ConfigError(f"particles.{name}", "cannot be combined with particles.file")
    out = _check_table(raw, PARTICLES, "particles", dim)
    if "file" in out:
        path = Path(out["file"]).expanduser()
        if not path.is_absolute():
            path = (base_dir if base_dir is not None else Path.cwd()) / path
        path = path.resolve()
        if not path.is_file():
            raise ConfigError("particles.file", f"file not found: {path}", out["file"])
        out["file"] = str(path)
        out.update(_load_particle_file(path, dim))
        n = out["radius"].shape[0]
        out.setdefault("velocity", np.zeros((n, dim)))
        out.setdefault("angular_velocity", np.zeros((n, 3) if dim == 3 else (n,)))
    else:
        for name in ("radius", "position"):
            if name not in out:
                raise ConfigError(f"particles.{name}", "required key is missing (or give particles.file)")
        n = len(out["radius"])
        for name in ("position", "velocity", "angular_velocity"):
            if name in out and len(out[name]) != n:
                raise ConfigError(f"particles.{name}", f"has {_count(len(out[name]), 'entry', 'entries')} "
                                  f"but particles.radius has {n}", out[name])
        out.setdefault("velocity", [[0.0] * dim for _ in range(n)])
        out.setdefault("angular_velocity", [[0.0] * 3 for _ in range(n)] if dim == 3 else [0.0] * n)
    mat = out["material"]
    if isinstance(mat, str):
        _check_material_name("particles.material", mat, materials)
    else:
        if len(mat) != n:
            raise ConfigError("particles.material", f"has {_count(len(mat), 'name', 'names')} but there "
                              f"{'is 1 particle' if n == 1 else f'are {n} particles'}", mat)
        for i, name in enumerate(mat):
            _check_material_name(f"particles.material[{i}]", name, materials)
    # keys in schema order
    return {k: out[k] for k in PARTICLES.fields if k in out}


def _sample(raw: Any, dim: int, materials: Mapping) -> dict:
    raw = _as_table("sample", raw)
    out = _check_table(raw, SAMPLE, "sample", dim)
    d = out["diameters"]
    if "number_fractions" not in raw:
        if len(d) == 1:
            out["number_fractions"] = [1.0]
        elif len(d) != 3:
            raise ConfigError("sample.number_fractions",
                              f"required key is missing (the default [0.5, 0.3, 0.2] fits 3 diameters, "
                              f"sample.diameters has {len(d)})")
    fr = out["number_fractions"]
    if len(fr) != len(d):
        raise ConfigError("sample.number_fractions", f"has {len(fr)} entries but sample.diameters has {len(d)}", fr)
    if abs(math.fsum(fr) - 1.0) > 1e-9:
        raise ConfigError("sample.number_fractions", f"must sum to 1 (sum is {math.fsum(fr)!r})", fr)
    if "material" in out:
        _check_material_name("sample.material", out["material"], materials)
    elif len(materials) == 1:
        out["material"] = next(iter(materials))
    else:
        raise ConfigError("sample.material", "required key is missing (there is more than one material)")
    if "thickness" in out and dim != 2:
        raise ConfigError("sample.thickness", "only allowed when dim = 2", out["thickness"])
    if dim == 2 and "thickness" not in out:
        out["thickness"] = math.fsum(f * x for f, x in zip(fr, d))
    return {k: out[k] for k in SAMPLE.fields if k in out}


def _cell(raw: Any, dim: int) -> dict:
    out = _check_table(raw, CELL, "cell", dim)
    box = out["box"]
    for i in range(dim):
        for j in range(i + 1, dim):
            if box[i][j] != 0.0:
                raise ConfigError(f"cell.box[{i}][{j}]", "must be 0: the box must be lower triangular in row form "
                                  "(rows are the cell vectors, box[i][j] == 0 for j > i)", box[i][j])
    det = math.prod(box[i][i] for i in range(dim))
    if not det > 0:
        raise ConfigError("cell.box", f"determinant must be > 0 (it is {det!r}); rows are the cell vectors", box)
    return out


def _table_array(raw: Any, name: str) -> list:
    if raw is None:
        return []
    if isinstance(raw, Mapping) or not isinstance(raw, (list, tuple)):
        raise ConfigError(name, f"must be an array of tables ([[{name}]])", raw)
    return list(raw)


def _walls(raw: Any, dim: int, materials: Mapping) -> list[dict]:
    out = []
    for i, table in enumerate(_table_array(raw, "walls")):
        prefix = f"walls[{i}]"
        w = _check_table(table, WALL, prefix, dim)
        norm = math.sqrt(math.fsum(x * x for x in w["normal"]))
        if not (norm > 0 and math.isfinite(norm)):
            raise ConfigError(f"{prefix}.normal", "must have a finite, non-zero length", w["normal"])
        w["normal"] = [x / norm for x in w["normal"]]
        _check_material_name(f"{prefix}.material", w["material"], materials, allow_rigid=True)
        out.append(w)
    return out


def _run(raw: Any, dim: int, experiment: str) -> dict:
    out = _check_table({} if raw is None else raw, RUN, "run", dim)
    if "dt" in out and "dt_factor" in out:
        raise ConfigError("run.dt_factor", "give only one of run.dt and run.dt_factor", out["dt_factor"])
    if "dt" not in out and "dt_factor" not in out:
        out["dt_factor"] = 0.2
    if "duration" in out and "steps" in out:
        raise ConfigError("run.steps", "give only one of run.duration and run.steps", out["steps"])
    if experiment == "explicit" and "duration" not in out and "steps" not in out:
        raise ConfigError("run.steps", "required key is missing (give run.duration or run.steps)")
    out.setdefault("trajectory_every", out["record_every"])
    return {k: out[k] for k in RUN.fields if k in out}


def _stages(raw: Any, dim: int) -> list[dict]:
    return [_check_table(t, STAGE, f"stages[{i}]", dim) for i, t in enumerate(_table_array(raw, "stages"))]


# --------------------------------------------------------------------------- public API


def validate_config(raw: Mapping[str, Any], base_dir: Path | str | None = None) -> dict:
    """Validates a configuration given as a dict and fills in its defaults.

    Args:
        raw: The configuration as parsed from TOML (or built in Python). Not modified.
        base_dir: Folder against which relative file paths (``particles.file``) are
            resolved; the current directory when ``None``.

    Returns:
        The fully resolved configuration as a plain nested dict: numbers as ``float`` /
        ``int``, vectors as lists of floats, wall normals normalised, both elastic moduli
        filled in. Particles read from a file are stored as float64 numpy arrays under
        ``particles.{radius,position,velocity,angular_velocity}`` beside the absolute
        ``particles.file`` path.

    Raises:
        ConfigError: On the first unknown key, missing key, wrong type, out-of-range value
            or failed cross-field check; ``err.key`` names the dotted key.

    Example:
        >>> cfg = validate_config({"dim": 2, "materials": {"m": {"young_modulus": 1e9,
        ...     "poisson_ratio": 0.3, "density": 2600}}, "particles": {"material": "m",
        ...     "radius": [0.01], "position": [[0, 0]]}, "run": {"steps": 10}})
        >>> cfg["run"]["dt_factor"], cfg["particles"]["angular_velocity"]
        (0.2, [0.0])
    """
    raw = _as_table("config", raw)
    base = Path(base_dir) if base_dir is not None else None
    top = _check_table(raw, TOP, "", 0, skip=("precision", "seed", "title", "experiment"))  # dim first
    dim = top["dim"]
    out: dict[str, Any] = _check_table(raw, TOP, "", dim)
    has_p, has_s = "particles" in raw, "sample" in raw
    if has_p == has_s:
        raise ConfigError("particles", "give exactly one of [particles] (explicit particles) and [sample] "
                          "(generated sample)" + (", not both" if has_p else ""))
    if "experiment" not in out:
        if has_s:
            raise ConfigError("experiment", "required key is missing with [sample] "
                              "(one of 'explicit', 'biaxial', 'triaxial')")
        out["experiment"] = "explicit"
    out["materials"] = _materials(raw.get("materials"), dim)
    out["contact"] = _contact(raw.get("contact"), dim)
    if has_p:
        out["particles"] = _particles(raw["particles"], dim, out["materials"], base)
    else:
        out["sample"] = _sample(raw["sample"], dim, out["materials"])
    if "cell" in raw:
        out["cell"] = _cell(raw["cell"], dim)
    out["walls"] = _walls(raw.get("walls"), dim, out["materials"])
    out["run"] = _run(raw.get("run"), dim, out["experiment"])
    out["neighbors"] = _check_table(raw.get("neighbors", {}), NEIGHBORS, "neighbors", dim)
    out["servo"] = _check_table(raw.get("servo", {}), SERVO, "servo", dim)
    out["stages"] = _stages(raw.get("stages"), dim)
    _check_void_ratio_targets(out)
    out["output"] = _check_table(raw.get("output", {}), OUTPUT, "output", dim)
    return out


#: Densest packings of equal discs (hexagonal, π/√12) and spheres (fcc, π/√18): no
#: compaction of a (near-)monodisperse sample gets below these void ratios, and random
#: packings stop well above them. Polydispersity allows somewhat denser packings, so a
#: target is rejected only below half the monodisperse limit.
_DENSEST_SOLID_FRACTION = {2: math.pi / math.sqrt(12.0), 3: math.pi / math.sqrt(18.0)}


def _check_void_ratio_targets(out: dict) -> None:
    """Compaction targets must be reachable: below the gas's void ratio, above a packing bound."""
    dim = out["dim"]
    e_min = 0.5 * (1.0 / _DENSEST_SOLID_FRACTION[dim] - 1.0)
    e_start = 1.0 / out["sample"]["solid_fraction"] - 1.0 if "sample" in out else None
    for k, st in enumerate(out["stages"]):
        if "target_void_ratio" not in st:
            continue
        e = st["target_void_ratio"]
        key = f"stages[{k}].target_void_ratio"
        if e < e_min:
            raise ConfigError(key, f"must be at least {e_min:.3f}: no {dim}D sphere packing is that dense "
                                   f"(the densest monodisperse one has e = {2 * e_min:.3f})", e)
        if e_start is not None and k == 0 and e >= e_start:
            raise ConfigError(key, f"must be below the void ratio of the initial gas, {e_start:.3f} "
                                   f"(sample.solid_fraction = {out['sample']['solid_fraction']}), for a "
                                   f"compaction", e)


_SEGMENT = re.compile(r"^([^\[\]]+)((?:\[\d+\])*)$")


def _parse_override_value(text: str) -> Any:
    try:
        parsed = tomllib.loads("v = " + text)
    except tomllib.TOMLDecodeError:
        return text
    return parsed["v"] if set(parsed) == {"v"} else text


def apply_overrides(raw: Mapping[str, Any], overrides: Sequence[str]) -> dict:
    """Applies ``--set`` overrides to a raw (not yet validated) configuration.

    Each override is ``"dotted.key=value"``. The value is parsed as a TOML value
    (``10`` -> int, ``1e-8`` -> float, ``true`` -> bool, ``[0, 0, -9.81]`` -> list,
    ``"x"`` -> str) and falls back to the plain string (``model=linear``). Missing
    intermediate tables are created; an entry of an array of tables is addressed with an
    index, e.g. ``walls[0].normal=[0, 0, 1]``. Unknown keys are caught later by
    :func:`validate_config`.

    Args:
        raw: The configuration; not modified.
        overrides: The override strings, applied in order.

    Returns:
        A new dict with the overrides applied.

    Raises:
        ConfigError: For a malformed override (no ``=``, empty key segment) or one that
            goes through a value that is not a table.
    """
    if isinstance(overrides, str):
        overrides = [overrides]
    out = copy.deepcopy(dict(_as_table("config", raw)))
    for item in overrides:
        text = str(item)
        where = f"--set {text.strip()}" if text.strip() else "--set"
        if "=" not in text:
            raise ConfigError(where, "malformed override: expected dotted.key=value")
        dotted, value_text = text.split("=", 1)
        dotted = dotted.strip()
        segments = dotted.split(".")
        steps: list[tuple[str, list[int]]] = []
        for seg in segments:
            m = _SEGMENT.match(seg.strip())
            if m is None:
                raise ConfigError(where, "malformed override: expected dotted.key=value "
                                  "(key segments must be non-empty, e.g. run.steps or walls[0].normal)")
            steps.append((m.group(1).strip(), [int(i) for i in re.findall(r"\[(\d+)\]", m.group(2))]))
        value = _parse_override_value(value_text.strip())
        node: dict = out
        path = ""
        for depth, (name, indices) in enumerate(steps):
            last = depth == len(steps) - 1
            path = _join(path, name)
            if not indices:
                if last:
                    node[name] = value
                    break
                child = node.setdefault(name, {})
            else:
                if name not in node:
                    raise ConfigError(path, f"cannot index [{indices[0]}]: no such array of tables")
                container, slot, child = node, name, node[name]
                for idx in indices:
                    if not isinstance(child, list):
                        raise ConfigError(path, "is not an array; cannot index it", child)
                    if idx >= len(child):
                        raise ConfigError(f"{path}[{idx}]",
                                          f"index out of range (the array has {len(child)} entries)")
                    container, slot, child = child, idx, child[idx]
                    path = f"{path}[{idx}]"
                if last:
                    container[slot] = value
                    break
            if not isinstance(child, dict):
                raise ConfigError(path, f"is not a table; cannot set {dotted}", child)
            node = child
    return out


def load_config(path: str | Path, overrides: Sequence[str] = ()) -> dict:
    """Reads, overrides and validates a TOML configuration file.

    Args:
        path: The TOML file. Relative file paths inside it are resolved against its folder.
        overrides: ``"dotted.key=value"`` strings (the CLI's ``--set``), see
            :func:`apply_overrides`.

    Returns:
        The resolved configuration (see :func:`validate_config`).

    Raises:
        ConfigError: If the file cannot be read or parsed (``err.key`` is the path), an
            override is malformed, or the configuration is invalid.
    """
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            raw = tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(str(path), "config file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(str(path), f"cannot read the config file ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), f"invalid TOML: {exc}") from None
    raw = apply_overrides(raw, overrides)
    return validate_config(raw, base_dir=path.resolve().parent)


def _plain(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _compact_numbers(data: Any, rendered: dict[str, str], token: str) -> Any:
    """Replaces lists of numbers by placeholder strings, rendered compactly (tomli_w writes one
    number per line)."""
    if isinstance(data, dict):
        return {k: _compact_numbers(v, rendered, token) for k, v in data.items()}
    if isinstance(data, list):
        if data and all(_is_number(x) for x in data):
            items = [repr(float(x)) if isinstance(x, float) else str(x) for x in data]
            if len(items) <= 12:
                text = "[" + ", ".join(items) + "]"
            else:
                rows = [", ".join(items[i:i + 8]) for i in range(0, len(items), 8)]
                text = "[\n" + "".join(f"    {r},\n" for r in rows) + "]"
            name = f"{token}{len(rendered)}@@"
            rendered[name] = text
            return name
        return [_compact_numbers(v, rendered, token) for v in data]
    return data


def dump_toml(cfg: Mapping[str, Any]) -> str:
    """Writes a resolved configuration as TOML text.

    Particles read from a file are written as their ``file`` path only (the arrays are
    reloaded from it). The text round-trips: ``validate_config(tomllib.loads(text))``
    gives back ``cfg``.

    Args:
        cfg: A configuration, normally the output of :func:`validate_config`.

    Returns:
        The TOML text (written with tomli_w; lists of numbers on one line each).
    """
    import tomli_w  # lazy: keep config import-light

    data = _plain(cfg)
    particles = data.get("particles")
    if isinstance(particles, dict) and "file" in particles:
        for name in _PARTICLE_ARRAYS:
            particles.pop(name, None)
    rendered: dict[str, str] = {}
    token = "@@jaxdem-numbers-%x-" % id(rendered)
    text = tomli_w.dumps(_compact_numbers(data, rendered, token))
    for name, value in rendered.items():
        text = text.replace(f'"{name}"', value)
    return text
