"""The typed schema of a run configuration: one pydantic model per table and per stage kind.

Every TOML table is a :class:`Table` (a pydantic ``BaseModel`` with ``extra="forbid"``), every
stage kind a model of its own, told apart by ``kind`` (a discriminated union, :data:`Stage`).
A key is declared once, with its type, its default, its allowed range and what it means; the
error messages (:mod:`.core`), the reference page ``docs/configuration.md`` and
``jaxdem config KEY`` (:mod:`.reference`) are all read off these declarations. Ranges that
depend on the dimension (``stages[].axis`` in [0, dim - 1], ``sample.solid_fraction`` up to
0.5 in 3D / 0.6 in 2D, vectors of ``dim`` numbers) get ``dim`` from the validation context.

Why pydantic carries it, and what stayed ours. The hand-written schema this replaces (a
``Field``/``Section`` DSL and a walker over it) handled nested tables, arrays of tables,
unknown/required keys and defaults well, but every stage was one flat table taking every stage
key, so a compaction without a target passed and failed only when the protocol reached it.
Growing the walker per-kind tables, a tag dispatch, rules across keys and a way to thread
``dim`` through would have re-implemented what pydantic v2 already has, tested: models with
exact error locations (``stages[2].axis``), required keys and defaults, a discriminated union
on ``kind`` (each kind takes exactly its keys), model validators for the rules across keys,
tables and stages, and a validation context; the models are also plain classes that the
reference page and the tests iterate over (the mutation tests read their bounds from here).
What stayed ours: the value rules, kept to TOML's types exactly (a boolean is not a number,
``2.0`` is an integer, no NaN, ranges that depend on ``dim``) in the leaf types :class:`Real`,
:class:`Int`, ...; the unknown-key check with its did-you-mean (:class:`Table`, before
pydantic's own ``extra="forbid"``); every message (pydantic's are never shown:
``run.dt = -1.0: must be > 0``); the dotted keys; ``--set`` overrides; particle files; and
:func:`.core.validate_config`, which turns the first pydantic error into a
:class:`.errors.ConfigError` and returns the plain resolved ``dict`` the rest of the package
reads. It is not less code: the package is longer than the module it replaces, mostly the
per-kind models, their documentation and the reference generator. It costs a dependency, about
0.2 s more import time and 0.5 ms instead of 0.3 ms to validate a configuration; loading a
configuration still needs neither JAX nor h5py (unless a particle file is ``.h5``).
"""

import copy
import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal, Union

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from pydantic_core import core_schema

from jaxdem.physics.parameters import CONTACT_PARAMETERS, MIN_RESTITUTION, bounds as parameter_bounds

from .errors import count, did_you_mean, join

__all__ = [
    "CONTACT_EXPONENT",
    "MIN_RESTITUTION",
    "STAGE_KINDS",
    "STAGE_MODELS",
    "TABLES",
    "Config",
    "Invalid",
    "Range",
    "Stage",
    "Table",
    "Unknown",
    "spec_of",
]


# --------------------------------------------------------------------------- rule violations


class Invalid(ValueError):
    """A broken rule, raised inside the schema's validators.

    Args:
        sub: The offending key relative to the table being validated (``"box[0][1]"``,
            ``"target_stress"``, ``""`` for the table itself); at the top level it is the whole
            dotted key.
        message: The reason, e.g. ``"must be > 0"``; ``{table}`` in it stands for the dotted key
            of the table (``stages[2]``).
        value: The offending value, if one belongs in the message.
    """

    def __init__(self, sub: str, message: str, *value: Any) -> None:
        super().__init__(message)
        self.sub, self.message = sub, message
        self.has_value = bool(value)
        self.value = value[0] if value else None


class Unknown(ValueError):
    """An unknown key ``key`` in a table that allows ``allowed``."""

    def __init__(self, key: Any, allowed: tuple[str, ...], note: str = "") -> None:
        super().__init__(f"unknown key {key!r}")
        self.key, self.allowed, self.note = key, allowed, note

    def message(self, prefix: str) -> str:
        hint = did_you_mean(prefix, self.key, self.allowed)
        if self.note and not hint.startswith("did you mean"):
            return f"unknown key ({self.note}; {hint})"
        return f"unknown key ({hint})"


# --------------------------------------------------------------------------- ranges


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


RangeSpec = Union[str, Callable[[int], str], None]


def _range_for(spec: RangeSpec, dim: int | None) -> Range | None:
    if spec is None:
        return None
    if callable(spec):
        return None if dim is None else Range(spec(dim))
    return Range(spec)


# --------------------------------------------------------------------------- leaf types


def _context(info) -> dict:
    return info.context if isinstance(getattr(info, "context", None), dict) else {}


class Leaf:
    """A leaf value type: checks a TOML value exactly (our rules, our messages).

    Used as ``Annotated[<python type>, Leaf(...)]``; pydantic calls :meth:`check` with the
    dimension from the validation context. Subclasses set :attr:`type_text` (shown in the
    reference) and implement :meth:`check`.
    """

    type_text = "value"

    def __init__(self, range: RangeSpec = None, choices: tuple = (), why: str = "") -> None:
        self.range, self.choices, self.why = range, tuple(choices), why

    def range_for(self, dim: int | None) -> Range | None:
        """The allowed :class:`Range` in ``dim`` dimensions, or ``None``."""
        return _range_for(self.range, dim)

    def allowed_text(self) -> str:
        """The allowed values as the reference shows them (both dimensions where they differ)."""
        if self.choices:
            return ", ".join(_toml(c) for c in self.choices)
        if self.range is None:
            return ""
        if callable(self.range):
            texts = {d: Range(self.range(d)).describe() for d in (2, 3)}
            if texts[2] == texts[3]:
                return texts[2]
            return f"{texts[2]} (2D), {texts[3]} (3D)"
        return Range(self.range).describe()

    def check(self, value: Any, dim: int | None) -> Any:  # pragma: no cover - abstract
        raise NotImplementedError

    def __get_pydantic_core_schema__(self, source, handler):
        return core_schema.with_info_plain_validator_function(
            lambda v, info: self.check(v, _context(info).get("dim")))


def _to_float(value: Any, rng: Range | None, sub: str = "", why: str = "") -> float:
    what = "a number" + (f" {rng.describe()}" if rng else "")
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise Invalid(sub, f"must be {what}", value)
    try:
        x = float(value)
    except (OverflowError, ValueError):
        raise Invalid(sub, f"must be {what}", value) from None
    if not math.isfinite(x):
        raise Invalid(sub, "must be a finite number" + (f" {rng.describe()}" if rng else ""), value)
    if rng is not None and x not in rng:
        raise Invalid(sub, f"must be {rng.describe()}" + (f": {why}" if why else ""), value)
    return x


class Real(Leaf):
    """A finite number (an integer is taken as a float; a boolean is not a number)."""

    type_text = "number"

    def check(self, value, dim):
        return _to_float(value, self.range_for(dim), why=self.why.format(dim=dim))


class Int(Leaf):
    """An integer (``2.0`` counts, ``2.5`` and booleans do not)."""

    type_text = "integer"

    def check(self, value, dim):
        rng = self.range_for(dim)
        what = "an integer" + (f" {rng.describe()}" if rng else "")
        if self.choices:
            what = "one of " + ", ".join(map(str, self.choices))
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise Invalid("", f"must be {what}", value)
        if isinstance(value, (float, np.floating)):
            if not math.isfinite(value) or not float(value).is_integer():
                raise Invalid("", f"must be {what}", value)
        n = int(value)
        if self.choices and n not in self.choices:
            raise Invalid("", f"must be {what}", value)
        if rng is not None and n not in rng:
            raise Invalid("", f"must be {rng.describe()}", value)
        return n


class Bool(Leaf):
    type_text = "boolean"

    def check(self, value, dim):
        if not isinstance(value, (bool, np.bool_)):
            raise Invalid("", "must be true or false", value)
        return bool(value)


def _to_str(value: Any, choices: tuple = (), sub: str = "") -> str:
    what = "one of " + ", ".join(f"'{c}'" for c in choices) if choices else "a string"
    if not isinstance(value, str) or (choices and value not in choices):
        raise Invalid(sub, f"must be {what}", value)
    return value


class Text(Leaf):
    type_text = "string"

    def check(self, value, dim):
        return _to_str(value, self.choices)


class FilePath(Leaf):
    type_text = "path"

    def check(self, value, dim):
        if not isinstance(value, str) or not value.strip():
            raise Invalid("", "must be a file path (a non-empty string)", value)
        return value


def _to_list(value: Any, what: str, sub: str = "") -> list:
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if not isinstance(value, (list, tuple)):
        raise Invalid(sub, f"must be {what}", value)
    return list(value)


class Names(Leaf):
    """A material name, or a non-empty list of names (one per particle)."""

    type_text = "name or list of names"

    def check(self, value, dim):
        if isinstance(value, str):
            return value
        items = _to_list(value, "a material name or a list of names")
        if not items:
            raise Invalid("", "must be a material name or a non-empty list of names", value)
        return [_to_str(v, sub=f"[{i}]") for i, v in enumerate(items)]


class Spins(Leaf):
    """Angular velocities: a list of 3-vectors in 3D, a list of numbers in 2D."""

    type_text = "list of 3-vectors (3D) or numbers (2D)"

    def check(self, value, dim):
        if dim == 2:
            what = "a non-empty list of numbers (one per particle in 2D)"
            items = _to_list(value, what)
            if not items:
                raise Invalid("", f"must be {what}", value)
            out = []
            for i, v in enumerate(items):
                if isinstance(v, (list, tuple, np.ndarray)):
                    raise Invalid(f"[{i}]", "must be a number: in 2D the angular velocity is a scalar", v)
                out.append(_to_float(v, None, f"[{i}]"))
            return out
        items = _to_list(value, "a non-empty list of 3-vectors")
        if not items:
            raise Invalid("", "must be a non-empty list of 3-vectors", value)
        out = []
        for i, v in enumerate(items):
            row = _to_list(v, "a list of 3 numbers", f"[{i}]")
            if len(row) != 3:
                raise Invalid(f"[{i}]", f"must be a list of 3 numbers (got {len(row)})", v)
            out.append([_to_float(x, None, f"[{i}][{j}]") for j, x in enumerate(row)])
        return out


class Shape:
    """A list value: its shape is checked here, then pydantic validates each item with ``item``.

    ``kind`` is ``"floats"`` (a non-empty list of numbers), ``"vector"`` (``dim`` numbers),
    ``"vectors"`` (a non-empty list of ``dim``-vectors) or ``"matrix"`` (``dim`` x ``dim``);
    ``item`` is the type of the items (a :class:`Real`, whose range is that of each number, or
    the :class:`Shape` of a vector). Used as ``Annotated[list[...], Shape(kind, item)]``.
    """

    _TYPE_TEXT = {"floats": "list of numbers", "vector": "dim-vector", "vectors": "list of dim-vectors",
                  "matrix": "dim x dim matrix"}

    def __init__(self, kind: str, item: "Leaf | Shape") -> None:
        self.kind, self.item = kind, item
        self.type_text = self._TYPE_TEXT[kind]
        self.range, self.choices = item.range, ()

    def range_for(self, dim):
        return self.item.range_for(dim)

    def allowed_text(self) -> str:
        text = self.item.allowed_text()
        return f"each {text}" if text else ""

    def check(self, value: Any, dim: int | None) -> list:
        n = "dim" if dim is None else dim
        if self.kind == "floats":
            what = "a non-empty list of numbers"
        elif self.kind == "vector":
            what = f"a list of {n} numbers"
        elif self.kind == "vectors":
            what = f"a non-empty list of {n}-vectors"
        else:
            what = f"a {n} x {n} list of lists"
        items = _to_list(value, what)
        if self.kind in ("floats", "vectors") and not items:
            raise Invalid("", f"must be {what}", value)
        if self.kind == "vector" and dim is not None and len(items) != dim:
            raise Invalid("", f"must be {what} (got {len(items)})", value)
        if self.kind == "matrix" and dim is not None and len(items) != dim:
            raise Invalid("", f"must be {what} (got {len(items)} rows)", value)
        return items

    def __get_pydantic_core_schema__(self, source, handler):
        item = Annotated[float if isinstance(self.item, Leaf) else list[float], self.item]
        return core_schema.with_info_before_validator_function(
            lambda v, info: self.check(v, _context(info).get("dim")),
            core_schema.list_schema(handler.generate_schema(item)))


BOOL = Annotated[bool, Bool()]
PATH = Annotated[str, FilePath()]
NAMES = Annotated[Any, Names()]
SPINS = Annotated[Any, Spins()]
VECTOR = Annotated[list[float], Shape("vector", Real())]
VECTORS = Annotated[list[list[float]], Shape("vectors", Shape("vector", Real()))]
MATRIX = Annotated[list[list[float]], Shape("matrix", Shape("vector", Real()))]


def key(doc: str, default: Any = None, *, required: bool = False, default_text: str | None = None,
        unit: str | None = None) -> Any:
    """A key of a table: its meaning, its default (``None``: absent unless given) or ``required``.

    ``default_text`` describes a default that is not a constant (filled in by a rule, e.g.
    ``"servo.max_strain_rate"``); ``unit`` is shown in the reference.
    """
    extra = {k: v for k, v in (("default_text", default_text), ("unit", unit)) if v is not None}
    kw: dict[str, Any] = {"description": doc, "json_schema_extra": extra or None}
    if required:
        return Field(..., **kw)
    if isinstance(default, (list, dict)):
        return Field(default_factory=lambda d=default: copy.deepcopy(d), **kw)
    return Field(default, **kw)


def spec_of(info) -> Leaf | Shape | None:
    """The leaf type (:class:`Leaf` or :class:`Shape`) of a model field, or ``None``."""
    for m in info.metadata:
        if isinstance(m, (Leaf, Shape)):
            return m
    return None


def _toml(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return str(value)


# --------------------------------------------------------------------------- tables


class Table(BaseModel):
    """A configuration table: unknown keys are errors, absent keys take their defaults.

    Subclasses declare their keys as fields (with :func:`key`), may rewrite the raw table in
    :meth:`prepare` and check rules across their keys in :meth:`rules`; both raise
    :class:`Invalid`. :meth:`resolved` gives the plain dict, absent optional keys left out.
    """

    model_config = ConfigDict(extra="forbid", validate_default=False)

    #: The table's name in the reference (``"run"``, ``"materials.<name>"``, ``"stages.shear"``).
    table: ClassVar[str] = ""

    @model_validator(mode="before")
    @classmethod
    def _keys(cls, data: Any, info) -> Any:
        if not isinstance(data, Mapping):
            raise Invalid("", "must be a table", data)
        allowed = tuple(cls.model_fields)
        for k in data:
            if not isinstance(k, str) or k not in allowed:
                raise Unknown(k, allowed, cls.unknown_note(k))
        return cls.prepare(dict(data), _context(info))

    @classmethod
    def prepare(cls, data: dict, ctx: dict) -> dict:
        """The raw table, rewritten before its keys are validated (default: as given)."""
        return data

    @classmethod
    def unknown_note(cls, key: Any) -> str:
        return ""

    @model_validator(mode="after")
    def _rules(self, info) -> "Table":
        self.rules(_context(info))
        return self

    def rules(self, ctx: dict) -> None:
        """Checks across keys (and fills the defaults that depend on other keys)."""

    def resolved(self) -> dict:
        """The table as a plain nested dict, in declaration order; unset optional keys left out."""
        return {name: _plain(getattr(self, name)) for name in type(self).model_fields
                if getattr(self, name) is not None}


def _plain(value: Any) -> Any:
    if isinstance(value, Table):
        return value.resolved()
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_plain(v) for v in value]
    return value


IDENTIFIER = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")

#: Static exponent p of the elastic normal force F = k δ^p of each contact model
#: (:attr:`jaxdem.physics.contact.NormalLaw.exponent`).
CONTACT_EXPONENT = {"linear": 1.0, "hertz_mindlin": 1.5}



#: Why a contact parameter does nothing without its ``contact`` switch.
_NOT_COMPILED = {"rolling": "rolling resistance is not compiled in", "dashpot": "no normal dashpot is compiled in",
                 "tangential": "no tangential spring is compiled in"}


def _open_range(lo: float, hi: float | None) -> str:
    """The open interval a calibration keeps a parameter in, as a message prints it."""
    return f"({_ceil(lo) if lo else 0}, {'inf' if hi is None else f'{hi:g}'})"


def _ceil(x: float, digits: int = 6) -> float:
    """``x`` rounded up to ``digits`` significant digits (a bound that is safe to print)."""
    scale = 10.0 ** (digits - 1 - math.floor(math.log10(abs(x))))
    return math.ceil(x * scale) / scale


class Material(Table):
    """A named material. E and G are related by E = 2 G (1 + nu); give one of them."""

    table: ClassVar[str] = "materials.<name>"

    young_modulus: Annotated[float, Real("> 0")] = key("Young's modulus E; give it or shear_modulus.", unit="Pa",
                                     default_text="2 G (1 + nu)")
    shear_modulus: Annotated[float, Real("> 0")] = key("Shear modulus G; give it or young_modulus.", unit="Pa",
                                     default_text="E / (2 (1 + nu))")
    poisson_ratio: Annotated[float, Real("[0, 0.5)")] = key("Poisson's ratio nu.", required=True)
    density: Annotated[float, Real("> 0")] = key("Solid density.", required=True, unit="kg/m^3")
    friction: Annotated[float, Real(">= 0")] = key("Interparticle (Coulomb) friction coefficient.", 0.0)
    restitution: Annotated[float, Real("(0, 1]")] = key(
        "Requested normal coefficient of restitution. At least the smallest value the normal dashpot "
        f"reaches: {_ceil(MIN_RESTITUTION['linear'])} with contact.model = \"linear\", "
        f"{_ceil(MIN_RESTITUTION['hertz_mindlin'])} with \"hertz_mindlin\"; exactly 1 with "
        "contact.dashpot = false.", 1.0)
    rolling_friction: Annotated[float, Real(">= 0")] = key(
        "Rolling friction coefficient mu_r of the elastic-plastic rolling spring: the rolling moment is "
        "capped at mu_r R* F_n, its stiffness is 2.25 k_n mu_r^2 R*^2 (Ai et al. 2011); a pair takes the smaller "
        "of its two values. Needs contact.rolling = true unless 0.", 0.0)

    def rules(self, ctx):
        nu, e, g = self.poisson_ratio, self.young_modulus, self.shear_modulus
        if e is None and g is None:
            raise Invalid("young_modulus", "required key is missing (give young_modulus or shear_modulus)")
        if e is not None and g is not None:
            if not math.isclose(e, 2.0 * g * (1.0 + nu), rel_tol=1e-6):
                raise Invalid("shear_modulus", f"give only one of young_modulus and shear_modulus (both given "
                              f"and E = {e!r} != 2 G (1 + nu) = {2.0 * g * (1.0 + nu)!r})", g)
        elif e is None:
            self.young_modulus = 2.0 * g * (1.0 + nu)
        else:
            self.shear_modulus = e / (2.0 * (1.0 + nu))


class Contact(Table):
    """Contact law options."""

    table: ClassVar[str] = "contact"

    model: Annotated[str, Text(choices=("hertz_mindlin", "linear"))] = key("Contact law.", "hertz_mindlin")
    normal_stiffness: Annotated[float, Real("> 0")] = key(
        "Normal spring stiffness k_n, linear model only.", unit="N/m",
        default_text="2 E* r* of each pair")
    tangential_stiffness_ratio: Annotated[float, Real("> 0")] = key("Tangential to normal stiffness, k_t / k_n.",
                                                  default_text="Mindlin's 4 G* / E* of each pair")
    rotation: BOOL = key("Integrate particle rotations.", True)
    tangential: BOOL = key("Compile in the tangential spring and Coulomb slider.", True)
    dashpot: BOOL = key("Compile in the normal dashpot (viscous damping of the normal force that gives the "
                        "requested restitution). With false, every material's restitution must be 1.", True)
    rolling: BOOL = key("Compile in rolling resistance: an elastic-plastic rolling spring per contact "
                        "(Iwashita & Oda 1998; Ai et al. 2011, type C, without its dashpot) with the "
                        "materials' rolling_friction. Needs contact.rotation and contact.tangential.", False)
    rotation_blocked: BOOL = key("Block particle rotations: angular velocities keep their initial values "
                                 "(contact moments are still computed). A traced value: blocked and free "
                                 "runs share one compiled step. Needs contact.rotation and contact.tangential.",
                                 False)

    def rules(self, ctx):
        if self.normal_stiffness is not None and self.model != "linear":
            raise Invalid("normal_stiffness", f"only allowed with contact.model = \"linear\" "
                          f"(model is \"{self.model}\")", self.normal_stiffness)
        for name in ("rolling", "rotation_blocked"):
            if getattr(self, name):
                for needed in ("rotation", "tangential"):
                    if not getattr(self, needed):
                        raise Invalid(name, f"needs contact.{needed} = true (contact.{needed} is false)", True)


PARTICLE_ARRAYS = ("radius", "position", "velocity", "angular_velocity")


class Particles(Table):
    """Explicit particles, inline or from a file."""

    table: ClassVar[str] = "particles"

    material: NAMES = key("Material name, or one name per particle.", required=True)
    radius: Annotated[list[float], Shape("floats", Real("> 0"))] = key(
        "Radii.", unit="m", default_text="from particles.file")
    position: VECTORS = key("Centres, one dim-vector per particle.", unit="m", default_text="from particles.file")
    velocity: VECTORS = key("Velocities.", unit="m/s", default_text="zeros")
    angular_velocity: SPINS = key("Angular velocities: 3-vectors in 3D, numbers in 2D.", unit="rad/s",
                                  default_text="zeros")
    file: PATH = key(".npz or .h5 file with arrays position, radius (, velocity, angular_velocity); relative "
                     "to the config file's folder. Replaces the inline arrays.")

    @classmethod
    def prepare(cls, data, ctx):
        if "file" in data:
            for name in PARTICLE_ARRAYS:
                if name in data:
                    if isinstance(data[name], np.ndarray):  # already resolved: reloaded from the file
                        del data[name]
                    else:
                        raise Invalid(name, "cannot be combined with particles.file")
        return data

    def rules(self, ctx):
        dim = ctx.get("dim", 3)
        if self.file is not None:
            from .core import load_particle_file  # numpy (h5py lazily)

            path = Path(self.file).expanduser()
            if not path.is_absolute():
                base = ctx.get("base_dir")
                path = (Path(base) if base is not None else Path.cwd()) / path
            path = path.resolve()
            if not path.is_file():
                raise Invalid("file", f"file not found: {path}", self.file)
            self.file = str(path)
            arrays = load_particle_file(path, dim)
            n = arrays["radius"].shape[0]
            arrays.setdefault("velocity", np.zeros((n, dim)))
            arrays.setdefault("angular_velocity", np.zeros((n, 3) if dim == 3 else (n,)))
            for name, arr in arrays.items():
                setattr(self, name, arr)
        else:
            for name in ("radius", "position"):
                if getattr(self, name) is None:
                    raise Invalid(name, "required key is missing (or give particles.file)")
            n = len(self.radius)
            for name in ("position", "velocity", "angular_velocity"):
                value = getattr(self, name)
                if value is not None and len(value) != n:
                    raise Invalid(name, f"has {count(len(value), 'entry', 'entries')} but particles.radius "
                                  f"has {n}", value)
            if self.velocity is None:
                self.velocity = [[0.0] * dim for _ in range(n)]
            if self.angular_velocity is None:
                self.angular_velocity = [[0.0] * 3 for _ in range(n)] if dim == 3 else [0.0] * n
        if not isinstance(self.material, str) and len(self.material) != n:
            raise Invalid("material", f"has {count(len(self.material), 'name', 'names')} but there "
                          f"{'is 1 particle' if n == 1 else f'are {n} particles'}", self.material)


class Sample(Table):
    """Generated sample (lab experiments and benchmark scenes)."""

    table: ClassVar[str] = "sample"

    n_particles: Annotated[int, Int(">= 2")] = key("Number of particles.", 1000)
    diameters: Annotated[list[float], Shape("floats", Real("> 0"))] = key(
        "Diameters of the size classes.", [4e-4, 5e-4, 6e-4], unit="m")
    number_fractions: Annotated[list[float], Shape("floats", Real("(0, 1]"))] = key(
        "Number fraction of each size class (they sum to 1).",
        default_text="[0.5, 0.3, 0.2] with 3 diameters, [1.0] with one (required otherwise)")
    solid_fraction: Annotated[float, Real(lambda dim: "(0, 0.5]" if dim == 3 else "(0, 0.6]")] = key(
        "Solid fraction of the initial gas of particles.", default_text="0.4 (2D), 0.3 (3D)")
    material: Annotated[str, Text()] = key("Material of all particles.", default_text="the only material")
    thickness: Annotated[float, Real("> 0")] = key("2D only: out-of-plane thickness for stresses.", unit="m",
                                 default_text="the number-weighted mean diameter (2D)")
    arrangement: Annotated[str, Text(choices=("random", "cubic"))] = key(
        "'random' (RSA gas at solid_fraction) or 'cubic' (simple cubic/square lattice of diameters[0], n "
        "rounded to k^dim, neighbours overlapping by lattice_overlap * d).", "random")
    lattice_overlap: Annotated[float, Real("[0, 0.05)")] = key(
        "Overlap of lattice neighbours as a fraction of the diameter.", 1e-3)

    def rules(self, ctx):
        dim = ctx.get("dim", 3)
        d = self.diameters
        if "number_fractions" not in self.model_fields_set:
            if len(d) == 1:
                self.number_fractions = [1.0]
            elif len(d) == 3:
                self.number_fractions = [0.5, 0.3, 0.2]
            else:
                raise Invalid("number_fractions", f"required key is missing (the default [0.5, 0.3, 0.2] fits 3 "
                              f"diameters, sample.diameters has {len(d)})")
        fr = self.number_fractions
        if len(fr) != len(d):
            raise Invalid("number_fractions", f"has {len(fr)} entries but sample.diameters has {len(d)}", fr)
        if abs(math.fsum(fr) - 1.0) > 1e-9:
            raise Invalid("number_fractions", f"must sum to 1 (sum is {math.fsum(fr)!r})", fr)
        if self.solid_fraction is None:
            self.solid_fraction = 0.3 if dim == 3 else 0.4
        if self.thickness is not None and dim != 2:
            raise Invalid("thickness", "only allowed when dim = 2", self.thickness)
        if dim == 2 and self.thickness is None:
            self.thickness = math.fsum(f * x for f, x in zip(fr, d))


class Cell(Table):
    """Periodic cell; absent means free space."""

    table: ClassVar[str] = "cell"

    box: MATRIX = key("Rows are the periodic cell vectors; box[i][j] == 0 for j > i (lower triangular), "
                      "positive determinant.", required=True, unit="m")

    def rules(self, ctx):
        box, dim = self.box, len(self.box)
        for i in range(dim):
            for j in range(i + 1, dim):
                if box[i][j] != 0.0:
                    raise Invalid(f"box[{i}][{j}]", "must be 0: the box must be lower triangular in row form "
                                  "(rows are the cell vectors, box[i][j] == 0 for j > i)", box[i][j])
        det = math.prod(box[i][i] for i in range(dim))
        if not det > 0:
            raise Invalid("box", f"determinant must be > 0 (it is {det!r}); rows are the cell vectors", box)


class Wall(Table):
    """An infinite plane (a line in 2D), any number of them: ``[[walls]]``."""

    table: ClassVar[str] = "walls[]"

    point: VECTOR = key("A point of the plane.", required=True, unit="m")
    normal: VECTOR = key("Normal pointing into the particle side (normalised on load).", required=True)
    material: Annotated[str, Text()] = key("'rigid' or a material name.", "rigid")

    def rules(self, ctx):
        norm = math.sqrt(math.fsum(x * x for x in self.normal))
        if not (norm > 0 and math.isfinite(norm)):
            raise Invalid("normal", "must have a finite, non-zero length", self.normal)
        self.normal = [x / norm for x in self.normal]


class Facet(Table):
    """A finite wall, any number of them: ``[[facets]]`` (a segment in 2D, a planar convex polygon in
    3D, cut into triangles; ``docs/silo.md``). Facets whose corners coincide form one wall (a
    polyline, a mesh): a sphere where they meet has one contact."""

    table: ClassVar[str] = "facets[]"

    vertices: VECTORS = key("Corners in order: 2 in 2D (a segment), 3 or more coplanar ones around a convex "
                            "polygon in 3D.", required=True, unit="m")
    material: Annotated[str, Text()] = key("'rigid' or a material name.", "rigid")
    on: BOOL = key("false: the facet starts switched off (it exerts nothing).", True)

    def rules(self, ctx):
        dim = ctx.get("dim", 3)
        k = len(self.vertices)
        if dim == 2 and k != 2:
            raise Invalid("vertices", f"a facet in 2D is a segment: give exactly 2 corners (got {k})", self.vertices)
        if dim == 2:
            if self.vertices[0] == self.vertices[1]:
                raise Invalid("vertices", "the segment's two corners coincide", self.vertices)
            return
        if k < 3:
            raise Invalid("vertices", f"a facet in 3D is a polygon: give 3 or more corners (got {k})", self.vertices)
        from jaxdem.geometry.triangles import polygon_triangles  # numpy only
        try:
            polygon_triangles(self.vertices)
        except ValueError as err:
            raise Invalid("vertices", str(err), self.vertices) from None


class Run(Table):
    """Time integration and recording."""

    table: ClassVar[str] = "run"

    dt: Annotated[float, Real("> 0")] = key("Time step; or give dt_factor.", unit="s")
    dt_factor: Annotated[float, Real("(0, 1]")] = key(
        "Time step as a fraction of the critical time step; or give dt.",
        default_text="0.2 (without dt)")
    duration: Annotated[float, Real("> 0")] = key(
        "Simulated time; or give steps. An explicit run needs one of them.", unit="s")
    steps: Annotated[int, Int(">= 1")] = key("Number of time steps; or give duration.")
    record_every: Annotated[int, Int(">= 1")] = key("Steps between history records.", 100)
    trajectory: BOOL = key("Write /trajectory frames.", False)
    trajectory_every: Annotated[int, Int(">= 1")] = key(
        "Steps between trajectory frames.", default_text="run.record_every")
    damping: Annotated[float, Real(">= 0")] = key(
        "Cundall global mass-proportional damping alpha.", 0.0, unit="1/s")
    local_damping: Annotated[float, Real("[0, 1)")] = key("Cundall local non-viscous damping coefficient.", 0.0)
    gravity: VECTOR = key("Gravitational acceleration; absent: none.", unit="m/s^2")
    chunk_steps: Annotated[int, Int(">= 1")] = key("Steps per compiled chunk between host interactions.", 2000)
    pair_kernel: Annotated[str, Text(choices=("auto", "fused", "xla"))] = key(
        "Sphere-sphere pass: 'fused' (one compiled CPU loop, numba), 'xla' (jax.numpy, any device), or 'auto' "
        "(fused on the CPU, xla elsewhere). Same forces to round-off and the same gradients, liquid bridges "
        "included.",
        "auto")
    progress: BOOL = key("Show a progress bar.", True)
    checkpoint_every: Annotated[int, Int(">= 0")] = key("Steps between checkpoints (0 = off).", 0)
    ke_limit: Annotated[float, Real(">= 0")] = key(
        "Kinetic energy above which a run (explicit or lab) stops as unstable; 0 = no limit.", unit="J",
        default_text="1000 x the energy the scene can hold (initial kinetic + elastic + gravity work + an "
                     "elastic scale)")

    def rules(self, ctx):
        if self.dt is not None and self.dt_factor is not None:
            raise Invalid("dt_factor", "give only one of run.dt and run.dt_factor", self.dt_factor)
        if self.dt is None and self.dt_factor is None:
            self.dt_factor = 0.2
        if self.duration is not None and self.steps is not None:
            raise Invalid("steps", "give only one of run.duration and run.steps", self.steps)
        if self.trajectory_every is None:
            self.trajectory_every = self.record_every


class Neighbors(Table):
    """Neighbor list options."""

    table: ClassVar[str] = "neighbors"

    skin: Annotated[float, Real("> 0")] = key("Verlet skin as a fraction of the largest particle diameter.", 0.1)
    capacity_multiplier: Annotated[float, Real(">= 1")] = key("Neighbor buffer over-allocation factor.", 1.5)
    format: Annotated[str, Text(choices=("ordered_sparse",))] = key("Neighbor list format.", "ordered_sparse")
    build: Annotated[str, Text(choices=("auto", "jax_md", "binned"))] = key(
        "How the list is built: 'jax_md' (jax-md's cell list, pruned per pair), 'binned' (particles "
        "sorted into cells, candidates in bounded chunks: memory O(N)), or 'auto' ('binned' from "
        "20,000 particles on).", "auto")
    order: Annotated[str, Text(choices=("auto", "space", "input"))] = key(
        "Particle numbering inside the engine: 'space' renumbers the particles along a Z-order curve of "
        "cells (neighbours close in memory: the contact pass gathers less from afar), 'input' keeps the "
        "given numbering, 'auto' is 'space' for a [particles] table of 1,000 particles or more and 'input' "
        "otherwise (a generated sample is numbered along space already). Outputs are always in the given "
        "numbering. Explicit experiments only.", "auto")


class Servo(Table):
    """Stress servo controlling the periodic cell (lab experiments)."""

    table: ClassVar[str] = "servo"

    gain: Annotated[float, Real("> 0")] = key(
        "Dimensionless gain: full max rate at 1/gain relative stress error.", 20.0)
    max_strain_rate: Annotated[float, Real("> 0")] = key(
        "Largest servo strain rate; also the default stages[].strain_rate.",
        1.0, unit="1/s")


class Output(Table):
    """Output and post-processing options."""

    table: ClassVar[str] = "output"

    residual_fraction: Annotated[float, Real("(0, 1]")] = key(
        "Last fraction of the axial strain averaged for residual values.", 0.2)


class Values(Leaf):
    """A non-empty list of values of one item type (an :class:`Int`, :class:`Real` or :class:`Text`)."""

    def __init__(self, item: Leaf) -> None:
        super().__init__(item.range, item.choices)
        self.item = item
        self.type_text = f"list of {item.type_text}s"

    def allowed_text(self) -> str:
        text = self.item.allowed_text()
        return f"each {text}" if text else ""

    def check(self, value, dim):
        items = _to_list(value, f"a non-empty list of {self.item.type_text}s")
        if not items:
            raise Invalid("", f"must be a non-empty list of {self.item.type_text}s", value)
        out = []
        for i, v in enumerate(items):
            try:
                out.append(self.item.check(v, dim))
            except Invalid as err:
                raise Invalid(f"[{i}]" + err.sub, err.message, *((err.value,) if err.has_value else ())) from None
        return out


class Sweeps(Leaf):
    """A table of dotted config keys (as ``--set`` takes them), each with a non-empty list of values."""

    type_text = "table of key = [values]"

    def check(self, value, dim):
        if not isinstance(value, Mapping):
            raise Invalid("", "must be a table of dotted keys, each a non-empty list of values", value)
        out = {}
        for k, v in value.items():
            if not isinstance(v, (list, tuple)) or not v:
                raise Invalid(f"\"{k}\"", "must be a non-empty list of values (one per member)", v)
            out[str(k)] = list(v)
        return out


#: Ensemble keys that name a member's value, in the order members are enumerated.
ENSEMBLE_AXES = ("friction", "rolling_friction", "restitution", "tangential_stiffness_ratio", "rotation", "seed")


class Ensemble(Table):
    """Members of an ensemble: one run per combination of the listed values, batched in one program."""

    table: ClassVar[str] = "ensemble"

    friction: Annotated[list, Values(Real(">= 0"))] = key(
        "Shearing friction coefficients: each member sets it in every stage after the last compaction "
        "that sets friction (the stage that switches to the shearing friction), the preparation left as it is.")
    rolling_friction: Annotated[list, Values(Real(">= 0"))] = key(
        "Rolling friction coefficients mu_r: rolling_friction of the first stage after the last compaction "
        "(the preparation keeps the materials' own; needs contact.rolling = true).")
    restitution: Annotated[list, Values(Real("(0, 1]"))] = key(
        "Normal coefficients of restitution: restitution of the first stage after the last compaction "
        "(needs contact.dashpot = true).")
    tangential_stiffness_ratio: Annotated[list, Values(Real("> 0"))] = key(
        "Tangential to normal contact stiffness ratios: tangential_stiffness_ratio of the first stage after "
        "the last compaction (needs contact.tangential = true).")
    rotation: Annotated[list, Values(Text(choices=("free", "blocked")))] = key(
        "Particle rotations per member, 'free' or 'blocked': rotation_blocked of the first stage after the "
        "last compaction (the preparation is shared).")
    seed: Annotated[list, Values(Int(">= 0"))] = key("Seeds of the members' samples.")
    set: Annotated[dict, Sweeps()] = key(
        "Any other traced keys, dotted as --set takes them, each with its list of values: "
        "[ensemble.set] \"run.damping\" = [1e4, 2e4].")
    zip: BOOL = key("Pair the lists entry by entry (all of one length) instead of taking every combination.",
                    False)

    def rules(self, ctx):
        lists = {k: getattr(self, k) for k in ENSEMBLE_AXES if getattr(self, k) is not None}
        lists.update({f"set.{k}": v for k, v in (self.set or {}).items()})
        if not lists:
            raise Invalid("", "lists no values: give at least one of " + ", ".join(ENSEMBLE_AXES) + " or set")
        if self.zip:
            lengths = {k: len(v) for k, v in lists.items()}
            if len(set(lengths.values())) > 1:
                raise Invalid("zip", "with zip = true every list must have one length (got "
                              + ", ".join(f"{k}: {n}" for k, n in lengths.items()) + ")", True)
        count = 1
        for v in lists.values():
            count = len(v) if self.zip else count * len(v)
        if count > MAX_MEMBERS:
            raise Invalid("", f"makes {count} members, more than {MAX_MEMBERS}")


#: Largest ensemble accepted (members are stacked in memory together).
MAX_MEMBERS = 4096


#: Parameters a calibration may name: the traced contact parameters
#: (:data:`jaxdem.physics.parameters.CONTACT_PARAMETERS`), set on the stages after the last
#: compaction as the ensemble's keys of the same names are.
CALIBRATION_PARAMETERS = tuple(CONTACT_PARAMETERS)


class Calibration(Table):
    """Gradient-based calibration (``jaxdem calibrate``): the parameters, the ensemble of packings, the
    gradient estimator and the optimiser."""

    table: ClassVar[str] = "calibration"

    parameters: Annotated[list, Values(Text(choices=CALIBRATION_PARAMETERS))] = key(
        "Calibrated parameters, set like the ensemble's keys of the same name on the stages after the last "
        "compaction (the preparation keeps its own).", required=True)
    initial: Annotated[list, Values(Real("> 0"))] = key(
        "Starting values, one per parameter, inside the parameter's range (restitution below 1).", required=True)
    seeds: Annotated[list, Values(Int(">= 0"))] = key(
        "Seeds of the independently prepared packings the response is averaged over (each prepared once).",
        [1, 2, 3, 4, 5, 6, 7, 8])
    estimator: Annotated[str, Text(choices=("crn_differences", "antithetic_smoothing", "pathwise"))] = key(
        "Gradient estimator: central differences on the same packings (crn_differences, 2 runs per parameter), "
        "antithetic Gaussian smoothing (antithetic_smoothing, 2 runs per direction pair) or the truncated "
        "forward-mode derivative of the shear (pathwise, about 3 runs per parameter).", "crn_differences")
    alpha: Annotated[float, Real("[0, 1]")] = key(
        "pathwise: the state's tangent is scaled by alpha at every record of the shear (1 = the exact, "
        "chaotic derivative; 0.8 diverged in every lab test measured, 0.5 at mu = 0.6: docs/calibration.md).", 0.5)
    step: Annotated[float, Real("> 0")] = key("Finite-difference step h of crn_differences (parameter units).", 0.03)
    sigma: Annotated[float, Real("> 0")] = key("Smoothing width of antithetic_smoothing (parameter units).", 0.03)
    pairs: Annotated[int, Int(">= 1")] = key("Antithetic direction pairs per iteration (antithetic_smoothing).", 2)
    optimizer: Annotated[str, Text(choices=("gauss_newton", "polyak_sgd", "adam", "secant", "nelder_mead"))] = key(
        "optax optimiser over u = softplus^-1(parameter): gauss_newton (Levenberg-Marquardt step on the "
        "residuals, from the estimated Jacobian), polyak_sgd (Polyak step size along the gradient) or adam; or "
        "a derivative-free baseline, one forward run per point and no gradient estimator: secant (one "
        "parameter, one target) or nelder_mead (scipy's simplex on the loss; max_iterations counts points).",
        "gauss_newton")
    secant_step: Annotated[float, Real("> 0")] = key(
        "optimizer = secant: the second point is the first plus this; nelder_mead: the first simplex's edge "
        "along each parameter (parameter units).", 0.1)
    learning_rate: Annotated[float, Real("> 0")] = key(
        "Scaling of the Gauss-Newton step (1 = the full step), of the Polyak step (2 = Newton's step on one "
        "residual) or Adam's learning rate.", 1.0)
    max_step: Annotated[float, Real("> 0")] = key("Largest change of u = softplus^-1(parameter) per iteration.",
                                                  1.0)
    max_iterations: Annotated[int, Int("[1, 1000]")] = key("Iterations at most.", 20)
    temperature_deg: Annotated[float, Real("> 0")] = key(
        "Softmax temperature of the peak angle (degrees): the peak is the softmax-weighted mean of the curve.",
        0.5, unit="deg")
    tolerance_deg: Annotated[float, Real("> 0")] = key(
        "A target is met within max(tolerance, se_factor standard errors of the ensemble mean).", 0.3, unit="deg")
    se_factor: Annotated[float, Real(">= 0")] = key(
        "Standard errors of the ensemble mean within which a target counts as met: 2 for a measured target, 0 "
        "for one measured on the same packings (jaxdem calibrate --evaluate), which share their spread.", 2.0)


class Overrides(Leaf):
    """A table of dotted config keys (as ``--set`` takes them), each with one value."""

    type_text = "table of key = value"

    def check(self, value, dim):
        if not isinstance(value, Mapping):
            raise Invalid("", "must be a table of dotted keys, each with its value", value)
        for k in value:
            if str(k).split(".")[0].split("[")[0] in ("calibration", "target", "ensemble", "dim", "experiment"):
                raise Invalid(f"\"{k}\"", "a test may not change the calibration, the targets, the ensemble, dim or "
                              "experiment: its members are batched with the config's own test", value[k])
        return {str(k): v for k, v in value.items()}


#: The measures a target may name.
TARGET_MEASURES = ("peak_friction_angle_deg", "residual_friction_angle_deg")


class TargetTest(Table):
    """A further lab test of a calibration, ``[[target.tests]]``: the config with a few keys changed
    (a loose preparation, another confining stress), prepared and sheared on packings of its own
    (the same seeds), batched with the config's own test, and its targets."""

    table: ClassVar[str] = "target.tests[]"

    name: Annotated[str, Text()] = key(
        "The test's name: its measures are reported as NAME.peak_friction_angle_deg and "
        "NAME.residual_friction_angle_deg.", required=True)
    set: Annotated[dict, Overrides()] = key(
        "Keys of the config that differ in this test, dotted as --set takes them: "
        "set = { \"stages[0].friction\" = 0.5 }. The stages' kinds and the sample's size stay the config's.",
        {})
    peak_friction_angle_deg: Annotated[float, Real("(0, 90)")] = key(
        "This test's target peak friction angle.", unit="deg")
    residual_friction_angle_deg: Annotated[float, Real("(0, 90)")] = key(
        "This test's target residual friction angle.", unit="deg")

    def rules(self, ctx):
        if not self.name or not all(ch.isalnum() or ch in "_-" for ch in self.name):
            raise Invalid("name", "must be a non-empty word of letters, digits, _ and -", self.name)


class Target(Table):
    """What a calibration matches: the ensemble-mean angles of the config's lab test, and of any
    further tests (``[[target.tests]]``)."""

    table: ClassVar[str] = "target"

    peak_friction_angle_deg: Annotated[float, Real("(0, 90)")] = key(
        "Target peak friction angle (softmax peak of the shear curve).", unit="deg")
    residual_friction_angle_deg: Annotated[float, Real("(0, 90)")] = key(
        "Target residual friction angle (mean over the last output.residual_fraction of the axial strain).",
        unit="deg")
    tests: list[TargetTest] = key(
        "Further tests matched at once, [[target.tests]]: dense and loose samples, or several confining "
        "stresses. The config's own test always runs; its targets may then be left out.", [])

    def rules(self, ctx):
        names = [t.name for t in self.tests]
        if len(set(names)) != len(names):
            raise Invalid("tests", "two tests have the same name", names)


# --------------------------------------------------------------------------- stages

#: Densest packings of equal discs (hexagonal, π/√12) and spheres (fcc, π/√18): no
#: compaction of a (near-)monodisperse sample gets below these void ratios, and random
#: packings stop well above them. Polydispersity allows somewhat denser packings, so a
#: target is rejected only below half the monodisperse limit.
DENSEST_SOLID_FRACTION = {2: math.pi / math.sqrt(12.0), 3: math.pi / math.sqrt(18.0)}


def min_void_ratio(dim: int) -> float:
    """Smallest compaction target accepted: half the void ratio of the densest monodisperse packing."""
    return 0.5 * (1.0 / DENSEST_SOLID_FRACTION[dim] - 1.0)


class StageBase(Table):
    """Keys every stage kind takes."""

    kind: str
    friction: Annotated[float, Real(">= 0")] = key(
        "Friction coefficient of every material (and wall) from this stage on; "
        "absent: unchanged.")
    damping: Annotated[float, Real(">= 0")] = key(
        "Global damping alpha from this stage on; absent: unchanged.", unit="1/s")
    rolling_friction: Annotated[float, Real(">= 0")] = key(
        "Rolling friction coefficient mu_r of every material (and wall) from this stage on (needs "
        "contact.rolling = true); absent: unchanged.")
    restitution: Annotated[float, Real("(0, 1]")] = key(
        "Normal coefficient of restitution of every material (and wall) from this stage on, through the "
        "normal dashpot (needs contact.dashpot = true; at least the model's smallest, as "
        "materials.NAME.restitution); absent: unchanged.")
    tangential_stiffness_ratio: Annotated[float, Real("> 0")] = key(
        "Tangential to normal contact stiffness k_t / k_n of every material (and wall) from this stage on "
        "(needs contact.tangential = true); absent: unchanged.")
    rotation_blocked: BOOL = key(
        "Block (true) or free (false) particle rotations from this stage on (a traced value, as "
        "contact.rotation_blocked, which holds at the start); absent: unchanged. Needs contact.rotation "
        "and contact.tangential.")

    @classmethod
    def unknown_note(cls, key):
        kind = cls.model_fields["kind"].annotation.__args__[0]
        users = [k for k, m in STAGE_MODELS.items() if k != kind and key in m.model_fields]
        if users:
            return f"a {kind} stage does not take it; {', '.join(users)} stages do"
        return ""


class RunningStage(StageBase):
    """Keys of the stages that run time steps (every kind but set_friction)."""

    strain_rate: Annotated[float, Real("> 0")] = key(
        "Strain rate of the cell (the servo's largest rate under stress control).",
        unit="1/s", default_text="servo.max_strain_rate")
    max_steps: Annotated[int, Int(">= 1")] = key(
        "Largest number of steps; the stage ends there even before its goal "
        "(with a warning in the summary).", 2_000_000)
    record_every: Annotated[int, Int(">= 1")] = key("Steps between history records in this stage.",
                                        default_text="run.record_every")
    servo_gain: Annotated[float, Real("> 0")] = key(
        "The servo's gain in this stage (full rate at 1/gain relative stress error); a traced value, so "
        "that a stage can soften or stiffen the servo without touching the others.", default_text="servo.gain")


class Compaction(RunningStage):
    """Isotropic compaction: to target_stress (every axis under the stress servo, until the stress is within 1 %
    of the target and the unbalanced-force index is below unbalanced_force_tol) or to target_void_ratio (every
    axis shortens at strain_rate until the void ratio is reached). Give exactly one of the two targets."""

    table: ClassVar[str] = "stages.compaction"
    #: Groups of keys of which exactly one must be given.
    one_of: ClassVar[tuple[tuple[str, ...], ...]] = (("target_stress", "target_void_ratio"),)

    kind: Literal["compaction"] = key("What the stage does.", required=True)
    target_stress: Annotated[float, Real("> 0")] = key(
        "Isotropic stress to reach; or give target_void_ratio.", unit="Pa")
    target_void_ratio: Annotated[float, Real(lambda dim: f">= {_ceil(min_void_ratio(dim), 4)}",
                                             why="no {dim}D sphere packing is that dense (half the void ratio of "
                                                 "the densest monodisperse one)")] = key(
        "Void ratio to reach; or give target_stress. At least half the void ratio of the densest monodisperse "
        "packing (no denser packing is reachable); in the first stage, below the void ratio of the initial gas.")
    unbalanced_force_tol: Annotated[float, Real("> 0")] = key(
        "Unbalanced-force index under which the stage ends; only with "
        "target_stress.", default_text="0.01 (with target_stress)")

    def rules(self, ctx):
        given = [k for k in self.one_of[0] if getattr(self, k) is not None]
        if not given:
            raise Invalid("target_stress", "required key is missing: a compaction needs {table}.target_stress or "
                          "{table}.target_void_ratio (exactly one)")
        if len(given) == 2:
            raise Invalid("target_void_ratio", "give only one of {table}.target_stress and "
                          "{table}.target_void_ratio (a compaction ends at one target)", self.target_void_ratio)
        if self.target_stress is not None:
            if self.unbalanced_force_tol is None:
                self.unbalanced_force_tol = 0.01
        elif self.unbalanced_force_tol is not None:
            raise Invalid("unbalanced_force_tol", "only allowed with target_stress (a compaction to "
                          "target_void_ratio ends at the void ratio)", self.unbalanced_force_tol)


_HELD = ("Confining stress to hold; absent: the target_stress of the last earlier compaction (there must be one).")


class Equilibrate(RunningStage):
    """Hold the stress (every axis under the servo) until the unbalanced-force index is below
    unbalanced_force_tol."""

    table: ClassVar[str] = "stages.equilibrate"

    kind: Literal["equilibrate"] = key("What the stage does.", required=True)
    target_stress: Annotated[float, Real("> 0")] = key(_HELD, unit="Pa")
    unbalanced_force_tol: Annotated[float, Real("> 0")] = key(
        "Unbalanced-force index under which the stage ends.", 0.01)


class Shear(RunningStage):
    """Biaxial (2D) / axisymmetric triaxial (3D) compression: axis shortens at strain_rate, the other axes hold
    the confining stress, until axial_strain."""

    table: ClassVar[str] = "stages.shear"

    kind: Literal["shear"] = key("What the stage does.", required=True)
    target_stress: Annotated[float, Real("> 0")] = key(_HELD, unit="Pa")
    axis: Annotated[int, Int(lambda dim: f"[0, {dim - 1}]")] = key("Loading axis.", 0)
    axial_strain: Annotated[float, Real("(0, 1)")] = key("Axial (engineering) strain at which the stage ends.", 0.2)
    servo_max_strain_rate: Annotated[float, Real("> 0")] = key(
        "Bound of the stress-held axes' strain rate in this stage, at least 4 x strain_rate (the held axes "
        "must outrun the driven one).", unit="1/s", default_text="servo.max_strain_rate")


class Unload(RunningStage):
    """The loading axis lengthens at strain_rate, the other axes hold the confining stress, until the axial
    stress is back at the lateral one."""

    table: ClassVar[str] = "stages.unload"

    kind: Literal["unload"] = key("What the stage does.", required=True)
    target_stress: Annotated[float, Real("> 0")] = key(_HELD, unit="Pa")
    axis: Annotated[int, Int(lambda dim: f"[0, {dim - 1}]")] = key("Loading axis.", 0)
    servo_max_strain_rate: Annotated[float, Real("> 0")] = key(
        "Bound of the stress-held axes' strain rate in this stage, at least 4 x strain_rate (the held axes "
        "must outrun the driven one).", unit="1/s", default_text="servo.max_strain_rate")


class StressPath(RunningStage):
    """3D true-triaxial path: a radial path in the deviatoric plane at constant mean stress, given by the paper's
    b = (s_1 - s_2)/(s_0 - s_2) (axes 0, 1, 2 carry the major, intermediate and minor stress) or by
    direction_deg; the axis
    with the largest share of the deviator is strained at strain_rate (shortened, or lengthened where it carries
    the minor stress: b > 0.5) and the servo holds the other two on the path, until the deviatoric strain e_II
    reaches deviatoric_strain."""

    table: ClassVar[str] = "stages.stress_path"
    #: Dimensions the kind exists in (the others take both).
    dims: ClassVar[tuple[int, ...]] = (3,)
    #: Groups of keys of which exactly one must be given.
    one_of: ClassVar[tuple[tuple[str, ...], ...]] = (("b", "direction_deg"),)

    kind: Literal["stress_path"] = key("What the stage does.", required=True)
    target_stress: Annotated[float, Real("> 0")] = key(
        "Mean stress held along the path; absent: the target_stress of the last earlier compaction (there must "
        "be one).", unit="Pa")
    b: Annotated[float, Real("[0, 1]")] = key(
        "The paper's b = (s_1 - s_2)/(s_0 - s_2) of a path with s_0 >= s_1 >= s_2 (0: compression along axis "
        "0; 1: extension along axis 2); or give direction_deg.")
    direction_deg: Annotated[float, Real("[0, 360)")] = key(
        "Direction of the path in the deviatoric plane, from the projection of axis 0 towards axis 1 (0: "
        "compression along axis 0, 120 and 240: along axes 1 and 2; 60, 180, 300: extension along axes 2, 0, "
        "1; b in [0, 1] is 0 to 60); or give b.", unit="degree")
    deviatoric_strain: Annotated[float, Real("(0, 1)")] = key(
        "Deviatoric strain e_II = (e^d_ij e^d_ij)^(1/2) (engineering strains from the stage start) at which "
        "the stage ends.", 0.1)
    servo_max_strain_rate: Annotated[float, Real("> 0")] = key(
        "Bound of the stress-held axes' strain rate in this stage, at least 4 x strain_rate (the held axes "
        "must outrun the driven one).", unit="1/s", default_text="servo.max_strain_rate")

    def rules(self, ctx):
        if ctx.get("dim", 3) not in self.dims:
            raise Invalid("kind", "a stress_path stage needs dim = 3 (b and the deviatoric plane are defined by "
                          "three principal stresses)", self.kind)
        if (self.b is None) == (self.direction_deg is None):
            raise Invalid("b", "give exactly one of {table}.b and {table}.direction_deg (the path's direction)"
                          if self.b is None else "give only one of {table}.b and {table}.direction_deg", self.b)


class SetFriction(StageBase):
    """Change the friction coefficient of every material (and optionally the damping); runs no steps."""

    table: ClassVar[str] = "stages.set_friction"

    kind: Literal["set_friction"] = key("What the stage does.", required=True)
    friction: Annotated[float, Real(">= 0")] = key(
        "Friction coefficient of every material (and wall) from this stage on.",
        required=True)


#: Each stage kind's model, by its ``kind``.
STAGE_MODELS: dict[str, type[StageBase]] = {
    "compaction": Compaction, "equilibrate": Equilibrate, "shear": Shear, "unload": Unload,
    "stress_path": StressPath, "set_friction": SetFriction,
}
STAGE_KINDS = tuple(STAGE_MODELS)

#: One ``[[stages]]`` entry: the model is picked by ``kind``.
Stage = Annotated[Union[Compaction, Equilibrate, Shear, Unload, StressPath, SetFriction], Field(discriminator="kind")]

#: Stage kinds that hold a confining stress (their own target_stress or an earlier compaction's).
_HOLDING = ("equilibrate", "shear", "unload", "stress_path")



# --------------------------------------------------------------------------- the whole configuration


def shearing_stages(stages) -> list[int]:
    """Indices of the stages after the last compaction (all of them without a compaction)."""
    kinds = [st["kind"] if isinstance(st, Mapping) else st.kind for st in stages]
    last = max([i for i, k in enumerate(kinds) if k == "compaction"], default=-1)
    return list(range(last + 1, len(stages)))


def shearing_friction_stages(stages) -> list[int]:
    """Indices of the stages whose friction an ensemble's ``friction`` replaces: those after the
    last compaction that set friction."""
    kinds = [st["kind"] if isinstance(st, Mapping) else st.kind for st in stages]
    last = max([i for i, k in enumerate(kinds) if k == "compaction"], default=-1)
    has = [("friction" in st and st["friction"] is not None) if isinstance(st, Mapping)
           else getattr(st, "friction", None) is not None for st in stages]
    return [i for i in range(last + 1, len(stages)) if has[i]]


class Silo(Table):
    """The 2D silo of ``experiment = "silo"`` (reference paper §5, Fig. 19): walls, grains, filling
    by gravity and the discharge through the central orifice (``docs/silo.md``)."""

    table: ClassVar[str] = "silo"

    opening_ratio: Annotated[float, Real("> 0")] = key("Orifice width b over the mean diameter D0.", required=True)
    width_ratio: Annotated[float, Real("> 0")] = key("Silo width L over D0 (between the side walls).", 40.0)
    height_ratio: Annotated[float, Real("> 0")] = key(
        "Height of the side walls above the orifice over D0 (room for the filling).", 120.0)
    bottom_angle_deg: Annotated[float, Real("[0, 60]")] = key(
        "Inclination of the bottom to the horizontal on each side of the orifice.", 15.0, unit="deg")
    n_particles: Annotated[int, Int(">= 1")] = key("Number of grains.", 2500)
    diameters: Annotated[list[float], Shape("floats", Real("> 0"))] = key(
        "Smallest and largest diameter: grains are drawn uniformly between them.", [0.0016, 0.0024], unit="m")
    material: Annotated[str, Text()] = key("Material of the grains.", default_text="the only material")
    wall_material: Annotated[str, Text()] = key("'rigid' or a material name: the walls' material.", "rigid")
    exit_depth_ratio: Annotated[float, Real("> 0")] = key(
        "Depth below the orifice, over D0, at which a falling grain has left the silo.", 3.0)
    fill_time: Annotated[float, Real("> 0")] = key("Longest filling (the gate closed) before the gate opens.", 3.0,
                                                    unit="s")
    discharge_time: Annotated[float, Real("> 0")] = key("Longest discharge after the gate opens.", 20.0, unit="s")
    jam_time: Annotated[float, Real("> 0")] = key(
        "The flow has stopped when no grain left for this long (and the grains are at rest).", 0.5, unit="s")
    rest_velocity_ratio: Annotated[float, Real("> 0")] = key(
        "Grains are at rest when their rms velocity is below this times sqrt(g D0).", 0.01)
    check_interval: Annotated[float, Real("> 0")] = key(
        "Simulated time between the host's checks of the stage's end (one compiled run each).", 0.02, unit="s")
    frame_interval: Annotated[float, Real("> 0")] = key("Time between frames of the animation.", 0.05, unit="s")

    def rules(self, ctx):
        if len(self.diameters) != 2 or self.diameters[0] > self.diameters[1]:
            raise Invalid("diameters", "must be [smallest, largest]", self.diameters)
        if self.opening_ratio >= self.width_ratio:
            raise Invalid("opening_ratio", f"must be below silo.width_ratio ({self.width_ratio})",
                          self.opening_ratio)


class CapillaryTable(Table):
    """Pendular liquid bridges between grains and with the walls (``docs/silo.md``); absent or
    ``water_content = 0``: dry, compiled out."""

    table: ClassVar[str] = "capillary"

    water_content: Annotated[float, Real("[0, 0.1]")] = key(
        "Mass of water over mass of solids (0.003 for 0.30 %); 0 = dry.", 0.0)
    surface_tension: Annotated[float, Real("> 0")] = key("Surface tension of the liquid.", 0.0727, unit="N/m")
    contact_angle_deg: Annotated[float, Real("[0, 90)")] = key("Contact angle of the liquid on the grains.", 0.0,
                                                               unit="deg")
    liquid_density: Annotated[float, Real("> 0")] = key("Density of the liquid.", 1000.0, unit="kg/m^3")
    bridges_per_grain: Annotated[float, Real("> 0")] = key(
        "Nominal bridges per grain among which a grain's liquid is shared.", 4.0)
    law: Annotated[str, Text(choices=("willett", "rabinovich"))] = key(
        "Closed form of the bridge force: Willett et al. 2000 or Rabinovich et al. 2005.", "willett")


_TABLE_DEFAULTS = {"contact": {}, "run": {}, "neighbors": {}, "servo": {}, "output": {}, "walls": [], "facets": [],
                   "stages": []}


class Config(Table):
    """Top level of a run configuration."""

    table: ClassVar[str] = ""

    dim: Annotated[int, Int(choices=(2, 3))] = key("Spatial dimension.", required=True)
    precision: Annotated[str, Text(choices=("float32", "float64"))] = key("Floating point precision.", "float64")
    seed: Annotated[int, Int(">= 0")] = key("Random seed (sample generation).", 0)
    title: Annotated[str, Text()] = key("Free text describing the run.")
    experiment: Annotated[str, Text(choices=("explicit", "biaxial", "triaxial", "silo"))] = key(
        "Which protocol runs: explicit dynamics, a lab test, or the silo; required with [sample] and [silo].",
        default_text='"explicit" (with [particles])')
    materials: dict[str, Material] = key("Named materials, at least one: [materials.<name>].", required=True)
    contact: Contact = key("Contact law options.")
    particles: Particles = key("Explicit particles; give it or [sample].")
    sample: Sample = key("Generated sample; give it or [particles].")
    cell: Cell = key("Periodic cell; absent: free space.")
    walls: list[Wall] = key("Planes: [[walls]], any number.", [])
    facets: list[Facet] = key("Finite walls: [[facets]], any number (explicit experiments in free space).", [])
    run: Run = key("Time integration and recording.")
    neighbors: Neighbors = key("Neighbor list options.")
    servo: Servo = key("Stress servo of the periodic cell.")
    stages: list[Stage] = key("Stages of a lab protocol, run in order: [[stages]].", [])
    output: Output = key("Output and post-processing options.")
    ensemble: Ensemble = key("Ensemble: members that differ in traced values, run as one batched program "
                             "(lab experiments).")
    calibration: Calibration = key("Calibration of contact parameters (jaxdem calibrate; lab experiments).")
    target: Target = key("Targets of a calibration.")
    silo: Silo = key("The silo of experiment = 'silo'.")
    capillary: CapillaryTable = key("Liquid bridges (capillary cohesion); absent: dry.")

    @classmethod
    def prepare(cls, data, ctx):
        has_p, has_s = "particles" in data, "sample" in data
        if data.get("experiment") == "silo" or "silo" in data:
            if data.get("experiment") != "silo":
                raise Invalid("silo", "a [silo] table needs experiment = 'silo'")
            if "silo" not in data:
                raise Invalid("silo", "required with experiment = 'silo'")
            if has_p or has_s:
                raise Invalid("particles" if has_p else "sample", "experiment = 'silo' generates its grains "
                              "from [silo]: remove this table")
        elif has_p == has_s:
            raise Invalid("particles", "give exactly one of [particles] (explicit particles) and [sample] "
                          "(generated sample)" + (", not both" if has_p else ""))
        if "experiment" not in data:
            if has_s:
                raise Invalid("experiment", "required key is missing with [sample] "
                              "(one of 'explicit', 'biaxial', 'triaxial')")
            data["experiment"] = "explicit"
        mats = data.get("materials")
        if mats is None or (isinstance(mats, Mapping) and not mats):
            raise Invalid("materials", "required: define at least one [materials.<name>] table")
        if not isinstance(mats, Mapping):
            raise Invalid("materials", "must be a table", mats)
        for name in mats:
            if not isinstance(name, str) or not IDENTIFIER.fullmatch(name):
                raise Invalid(join("materials", name), "material names must be identifiers "
                              "([A-Za-z_][A-Za-z0-9_]*)")
            if name == "rigid":
                raise Invalid(join("materials", name), "the name 'rigid' is reserved (rigid walls); choose "
                              "another name")
        for name, empty in _TABLE_DEFAULTS.items():
            if data.get(name) is None:
                data[name] = copy.copy(empty)
        return data

    @field_validator("walls", "facets", "stages", mode="before")
    @classmethod
    def _array_of_tables(cls, value, info):
        if isinstance(value, Mapping) or not isinstance(value, (list, tuple)):
            raise Invalid("", f"must be an array of tables ([[{info.field_name}]])", value)
        return list(value)

    def rules(self, ctx):
        self._material_rules()
        self._material_names()
        if self.experiment == "explicit" and self.run.duration is None and self.run.steps is None:
            raise Invalid("run.steps", "required key is missing (give run.duration or run.steps)")
        if self.experiment != "explicit" and self.neighbors.order == "space":
            raise Invalid("neighbors.order", f"'space' renumbers the scene of an explicit experiment only; "
                          f"experiment '{self.experiment}' generates its sample numbered along space already "
                          f"(use 'auto' or 'input')", self.neighbors.order)
        if self.facets and (self.experiment != "explicit" or self.cell is not None):
            raise Invalid("facets", "finite walls need an explicit experiment in free space (no [cell]; the silo "
                          "makes its own)")
        if self.facets and self.capillary is not None and self.dim == 3:
            raise Invalid("capillary", "liquid bridges with 3D facets (triangle walls) are not supported")
        self._stage_rules()
        self._ensemble_rules()
        self._calibration_rules()
        self._silo_rules()

    def _silo_rules(self):
        if self.experiment != "silo":
            if self.capillary is not None:
                raise Invalid("capillary", "liquid bridges are built for experiment = 'silo' only")
            return
        if self.dim != 2:
            raise Invalid("dim", "experiment = 'silo' is 2D: dim must be 2", self.dim)
        if self.run.gravity is None:
            raise Invalid("run.gravity", "required with experiment = 'silo' (e.g. [0.0, -9.81])")
        if self.run.gravity[-1] >= 0 or abs(self.run.gravity[0]) > 1e-12 * abs(self.run.gravity[-1]):
            raise Invalid("run.gravity", "must point down the y axis, [0, -g]", self.run.gravity)
        if self.walls:
            raise Invalid("walls", "the silo makes its own walls: remove [[walls]]")
        if self.stages:
            raise Invalid("stages", "the silo's stages are its filling and discharge: remove [[stages]]")
        mats = self.materials
        if self.silo.material is not None:
            _check_material_name("silo.material", self.silo.material, mats)
        elif len(mats) == 1:
            self.silo.material = next(iter(mats))
        else:
            raise Invalid("silo.material", "required key is missing (there is more than one material)")
        _check_material_name("silo.wall_material", self.silo.wall_material, mats, allow_rigid=True)

    def _calibration_rules(self):
        c = self.calibration
        if c is None:
            return
        if self.experiment not in ("biaxial", "triaxial"):
            raise Invalid("calibration", f"only lab experiments (biaxial, triaxial) are calibrated; experiment "
                          f"is '{self.experiment}'")
        if self.ensemble is not None:
            raise Invalid("ensemble", "a calibration makes its own ensemble (calibration.seeds and the trial "
                          "parameters): remove [ensemble]")
        if len(set(c.parameters)) != len(c.parameters):
            raise Invalid("calibration.parameters", "names a parameter twice", c.parameters)
        if len(c.initial) != len(c.parameters):
            raise Invalid("calibration.initial", f"must give one value per parameter ({len(c.parameters)})",
                          c.initial)
        if "shear" not in [st.kind for st in self.stages]:
            raise Invalid("stages", "a calibration matches a shear's angles: the protocol needs a shear stage")
        if "friction" in c.parameters and not shearing_friction_stages(self.stages):
            raise Invalid("calibration.parameters", "friction: no stage after the last compaction sets friction "
                          "(add friction to the stage that switches to the shearing friction)")
        for i, name in enumerate(c.parameters):
            needs = CONTACT_PARAMETERS[name].needs
            if not getattr(self.contact, needs):
                raise Invalid("calibration.parameters", f"{name} needs contact.{needs} = true "
                              f"({_NOT_COMPILED[needs]})")
            if i < len(c.initial):
                lo, hi = parameter_bounds(name, self.contact.model)
                if not (c.initial[i] > lo and (hi is None or c.initial[i] < hi)):
                    raise Invalid(f"calibration.initial[{i}]", f"{name}: must be in {_open_range(lo, hi)}",
                                  c.initial[i])
        n_targets = 0 if self.target is None else sum(
            getattr(t, m) is not None for t in [self.target, *self.target.tests] for m in TARGET_MEASURES)
        if n_targets == 0:
            raise Invalid("target", "required: give target.peak_friction_angle_deg and/or "
                          "target.residual_friction_angle_deg (or a [[target.tests]] with one)")
        if c.optimizer == "secant" and (len(c.parameters) != 1 or n_targets != 1):
            raise Invalid("calibration.optimizer", "secant calibrates one parameter against one target", c.optimizer)
        if self.target.tests and c.estimator == "pathwise" and c.optimizer not in ("secant", "nelder_mead"):
            raise Invalid("calibration.estimator", "pathwise differentiates the config's own test only: with "
                          "[[target.tests]] use crn_differences or antithetic_smoothing", c.estimator)
        if n_targets < len(c.parameters):
            raise Invalid("target", f"{len(c.parameters)} parameters need at least as many targets "
                          f"(got {n_targets})")

    def _ensemble_rules(self):
        if self.ensemble is None:
            return
        if self.experiment not in ("biaxial", "triaxial"):
            raise Invalid("ensemble", f"only lab experiments (biaxial, triaxial) run as ensembles; experiment "
                          f"is '{self.experiment}'")
        if self.ensemble.friction is not None and not shearing_friction_stages(self.stages):
            raise Invalid("ensemble.friction", "no stage after the last compaction sets friction: add "
                          "friction to the stage that switches to the shearing friction (e.g. an equilibrate "
                          "or set_friction stage before the shear)")
        for name in ("rolling_friction", "restitution", "tangential_stiffness_ratio"):
            values = getattr(self.ensemble, name)
            if values is not None:
                self._parameter_rule(f"ensemble.{name}", name, None)
                for i, value in enumerate(values):
                    self._parameter_rule(f"ensemble.{name}[{i}]", name, value)
        for name in ("rotation", "rolling_friction", "restitution", "tangential_stiffness_ratio"):
            if getattr(self.ensemble, name) is not None and not shearing_stages(self.stages):
                raise Invalid(f"ensemble.{name}", "no stage follows the last compaction: the members' value is "
                              "set on the first stage after it")

    def _parameter_rule(self, where: str, name: str, value):
        """A contact parameter set on a stage (or by an ensemble): what it needs compiled in, and the
        restitution's lower bound (``value`` None: only the first)."""
        needs = CONTACT_PARAMETERS[name].needs
        if not getattr(self.contact, needs):
            raise Invalid(where, f"needs contact.{needs} = true ({_NOT_COMPILED[needs]})",
                          *(() if value is None else (value,)))
        if name == "restitution" and value is not None and value < MIN_RESTITUTION[self.contact.model]:
            bound = MIN_RESTITUTION[self.contact.model]
            raise Invalid(where, f"must be in [{_ceil(bound)}, 1] with contact.model = \"{self.contact.model}\" "
                          f"(the smallest restitution its normal dashpot reaches is {bound:.6g})", value)

    def _material_rules(self):
        model = self.contact.model
        bound = MIN_RESTITUTION[model]
        for name, m in self.materials.items():
            key_ = join(join("materials", name), "restitution")
            if m.restitution < bound:
                raise Invalid(key_, f"must be in [{_ceil(bound)}, 1] with contact.model = \"{model}\" (the "
                              f"smallest restitution its normal dashpot reaches is {bound:.6g})", m.restitution)
            if not self.contact.dashpot and m.restitution < 1.0:
                raise Invalid(key_, "must be 1 with contact.dashpot = false (no normal dashpot is compiled in "
                              "to dissipate the impact energy)", m.restitution)
            if not self.contact.rolling and m.rolling_friction > 0.0:
                raise Invalid(join(join("materials", name), "rolling_friction"),
                              "must be 0 with contact.rolling = false (rolling resistance is not compiled in)",
                              m.rolling_friction)

    def _material_names(self):
        mats = self.materials
        if self.particles is not None:
            mat = self.particles.material
            if isinstance(mat, str):
                _check_material_name("particles.material", mat, mats)
            else:
                for i, name in enumerate(mat):
                    _check_material_name(f"particles.material[{i}]", name, mats)
        if self.sample is not None:
            if self.sample.material is not None:
                _check_material_name("sample.material", self.sample.material, mats)
            elif len(mats) == 1:
                self.sample.material = next(iter(mats))
            else:
                raise Invalid("sample.material", "required key is missing (there is more than one material)")
        for i, w in enumerate(self.walls):
            _check_material_name(f"walls[{i}].material", w.material, mats, allow_rigid=True)
        for i, w in enumerate(self.facets):
            _check_material_name(f"facets[{i}].material", w.material, mats, allow_rigid=True)

    def _stage_rules(self):
        """Fills the defaults that come from other tables and checks the stages as a sequence."""
        held = None  # target_stress of the last compaction to a stress so far
        for k, st in enumerate(self.stages):
            for name in ("rolling_friction", "restitution", "tangential_stiffness_ratio"):
                value = getattr(st, name)
                if value is not None:
                    self._parameter_rule(f"stages[{k}].{name}", name, value)
            if st.rotation_blocked is not None and not (self.contact.rotation and self.contact.tangential):
                raise Invalid(f"stages[{k}].rotation_blocked", "needs contact.rotation and contact.tangential = "
                              "true (without them there are no moments to block)", st.rotation_blocked)
            if isinstance(st, RunningStage):
                if st.strain_rate is None:
                    st.strain_rate = self.servo.max_strain_rate
                if st.record_every is None:
                    st.record_every = self.run.record_every
            if st.kind in _HOLDING and st.target_stress is None and held is None:
                raise Invalid(f"stages[{k}].target_stress",
                              f"required key is missing: a {st.kind} stage holds a confining stress, and no "
                              f"earlier compaction has a target_stress (give stages[{k}].target_stress, or "
                              f"compact to a target_stress first)")
            if st.kind == "compaction" and st.target_stress is not None:
                held = st.target_stress
        self._void_ratio_targets()

    def _void_ratio_targets(self):
        """A first compaction to a void ratio must start above it (the packing bound is the key's range)."""
        e_start = 1.0 / self.sample.solid_fraction - 1.0 if self.sample is not None else None
        for k, st in enumerate(self.stages):
            e = getattr(st, "target_void_ratio", None)
            if e is None:
                continue
            key_ = f"stages[{k}].target_void_ratio"
            if e_start is not None and k == 0 and e >= e_start:
                raise Invalid(key_, f"must be below the void ratio of the initial gas, {e_start:.3f} "
                                    f"(sample.solid_fraction = {self.sample.solid_fraction}), for a compaction", e)


def _check_material_name(key_: str, name: str, materials: Mapping, allow_rigid: bool = False) -> None:
    import difflib

    if name in materials or (allow_rigid and name == "rigid"):
        return
    known = list(materials) + (["rigid"] if allow_rigid else [])
    guess = difflib.get_close_matches(name, known, n=1, cutoff=0.6)
    hint = f"did you mean '{guess[0]}'?" if guess else "defined: " + ", ".join(f"'{k}'" for k in known)
    raise Invalid(key_, f"unknown material ({hint})", name)


#: Every table of the schema, by its name in the reference, in the order of the page.
TABLES: dict[str, type[Table]] = {
    "": Config, "materials.<name>": Material, "contact": Contact, "particles": Particles, "sample": Sample,
    "cell": Cell, "walls[]": Wall, "facets[]": Facet, "run": Run, "neighbors": Neighbors, "servo": Servo,
    **{f"stages.{k}": m for k, m in STAGE_MODELS.items()}, "output": Output, "ensemble": Ensemble,
    "calibration": Calibration, "target": Target, "target.tests[]": TargetTest, "silo": Silo, "capillary": CapillaryTable,
}
