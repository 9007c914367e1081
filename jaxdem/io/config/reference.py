"""The configuration reference, generated from the schema: ``docs/configuration.md`` and
``jaxdem config KEY``.

:func:`reference_markdown` writes one section per table and per stage kind, one row per
key (type, default, allowed values, meaning); :func:`describe` gives the same text for one
table, one stage kind or one key. Regenerate the page with
``python -m jaxdem.io.config --write docs/configuration.md``.
"""

from __future__ import annotations

import difflib
import inspect
import re
import typing
from dataclasses import dataclass

from pydantic_core import PydanticUndefined

from .errors import ConfigError
from .schema import STAGE_KINDS, STAGE_MODELS, TABLES, Config, Table, _toml, spec_of

__all__ = ["describe", "reference_markdown", "REGENERATE"]

#: The command that rewrites ``docs/configuration.md``.
REGENERATE = "python -m jaxdem.io.config --write docs/configuration.md"

#: Keys of the top level that are tables (each has its own section).
_SUBTABLES = ("materials", "contact", "particles", "sample", "cell", "walls", "facets", "run", "neighbors", "servo",
              "stages", "output", "ensemble", "calibration", "target", "silo", "capillary")


@dataclass(frozen=True)
class Entry:
    """One key of the reference."""

    name: str        # as written in a config: "run.dt", "stages[].axis", "materials.<name>.density"
    type: str
    default: str
    allowed: str
    meaning: str


def _one_line(text: str | None) -> str:
    return " ".join(inspect.cleandoc(text or "").split())


def _heading(table: str) -> str:
    if table == "":
        return "Top level"
    if table.startswith("stages."):
        return f'`[[stages]]` with `kind = "{table.split(".", 1)[1]}"`'
    if table.endswith("[]"):
        return f"`[[{table[:-2]}]]`"
    return f"`[{table}]`"


def _prefix(table: str) -> str:
    """How a key of ``table`` is written in a config file."""
    if table.startswith("stages."):
        return "stages[]"
    return table


def _default_text(info) -> str:
    extra = info.json_schema_extra if isinstance(info.json_schema_extra, dict) else {}
    if info.is_required():
        return "required"
    if "default_text" in extra:
        return str(extra["default_text"])
    value = info.get_default(call_default_factory=True)
    if value is None or value is PydanticUndefined:
        return "absent"
    return _toml(value)


def _entries(model: type[Table], table: str) -> list[Entry]:
    out = []
    prefix = _prefix(table)
    for name, info in model.model_fields.items():
        if model is Config and name in _SUBTABLES:
            continue
        spec = spec_of(info)
        extra = info.json_schema_extra if isinstance(info.json_schema_extra, dict) else {}
        if spec is not None:
            type_text, allowed = spec.type_text, spec.allowed_text()
        elif typing.get_origin(info.annotation) is list and issubclass(typing.get_args(info.annotation)[0], Table):
            sub = typing.get_args(info.annotation)[0].table
            type_text, allowed = f"array of tables (`[[{sub[:-2]}]]`)", ""
        elif typing.get_origin(info.annotation) is typing.Literal:
            type_text, allowed = "string", ", ".join(_toml(a) for a in typing.get_args(info.annotation))
        else:  # pragma: no cover - every key has a leaf type
            type_text, allowed = "value", ""
        if "unit" in extra:
            type_text += f" ({extra['unit']})"
        out.append(Entry(f"{prefix}.{name}" if prefix else name, type_text, _default_text(info), allowed,
                         _one_line(info.description)))
    return out


def _cell(text: str) -> str:
    return text.replace("|", "\\|") if text else ""


def _table_markdown(table: str) -> str:
    model = TABLES[table]
    lines = [f"## {_heading(table)}", "", _one_line(model.__doc__), ""]
    lines += ["| Key | Type | Default | Allowed | Meaning |", "| --- | --- | --- | --- | --- |"]
    for e in _entries(model, table):
        lines.append(f"| `{e.name}` | {_cell(e.type)} | {_cell(e.default)} | {_cell(e.allowed)} | {_cell(e.meaning)} |")
    if model is Config:
        lines += ["", "Tables:", ""]
        for name in _SUBTABLES:
            lines.append(f"- `{name}`: {_one_line(Config.model_fields[name].description)}")
    return "\n".join(lines) + "\n"


def reference_markdown() -> str:
    """The whole reference page (``docs/configuration.md``), generated from the schema."""
    head = [
        "# Configuration reference",
        "",
        f"<!-- Generated from jaxdem/io/config/schema.py; do not edit. Regenerate: {REGENERATE} -->",
        "",
        "Every key of a run configuration (a TOML file given to `jaxdem run`), with its type, its default, "
        "the values it allows and what it means. All quantities are SI. A configuration is validated "
        "completely before anything runs: an unknown key, a missing required key or a value outside its "
        "range is an error naming the dotted key (`config error: run.dt = -1.0: must be > 0`), and "
        "`jaxdem run` exits with code 2 without writing anything. \"absent\" means the key has no default "
        "and is left out of the resolved configuration unless given. `jaxdem config KEY` prints the entry "
        "of one key (`jaxdem config run.dt`), one table (`jaxdem config run`) or one stage kind "
        "(`jaxdem config stages.shear`).",
        "",
        "`[[stages]]` entries are told apart by `kind`; each kind takes exactly the keys of its section. "
        "The resolved configuration carries every key of a stage's kind that has a default, with the "
        "defaults that come from other tables filled in (`strain_rate` from `servo.max_strain_rate`, "
        "`record_every` from `run.record_every`).",
        "",
    ]
    return "\n".join(head) + "\n" + "\n".join(_table_markdown(t) for t in TABLES)


def _entry_text(e: Entry, table: str) -> str:
    where = "the top level" if table == "" else _heading(table).replace("`", "")
    lines = [f"{e.name}  (in {where})", f"  type:     {e.type}", f"  default:  {e.default}"]
    if e.allowed:
        lines.append(f"  allowed:  {e.allowed}")
    lines.append(f"  {e.meaning}")
    return "\n".join(lines) + "\n"


def _tables_text() -> str:
    lines = ["Tables of a run configuration (jaxdem config TABLE for one, jaxdem config TABLE.KEY for a key):", ""]
    for e in _entries(Config, ""):
        lines.append(f"  {e.name:<22} {e.meaning}")
    for name in _SUBTABLES:
        lines.append(f"  [{name}]".ljust(24) + " " + _one_line(Config.model_fields[name].description))
    lines += ["", "Stage kinds (jaxdem config stages.KIND): " + ", ".join(STAGE_KINDS)]
    return "\n".join(lines) + "\n"


def _all_names() -> list[str]:
    names = [n for n in ("", *_SUBTABLES)]
    for table, model in TABLES.items():
        names.append(table)
        for name in model.model_fields:
            if not (model is Config and name in _SUBTABLES):
                names.append(f"{table}.{name}" if table else name)
    return sorted({n for n in names if n})


_INDEX = re.compile(r"\[\d*\]")


def describe(key: str | None = None) -> str:
    """The reference text of one key, table or stage kind; the list of tables without ``key``.

    Accepted forms: ``run`` / ``[run]``, ``run.dt``, ``dim``, ``materials``,
    ``materials.glass.density`` (any material name), ``walls``, ``walls[0].normal``,
    ``stages`` (the list of kinds), ``stages.shear``, ``stages.shear.axis``, ``stages[2].axis``
    (the key in every stage kind that has it).

    Raises:
        ConfigError: For an unknown key, with a did-you-mean.
    """
    if key is None or not key.strip():
        return _tables_text()
    raw = key.strip()
    k = raw.strip("[]") if raw.startswith("[") else raw
    k = _INDEX.sub("", k)
    parts = k.split(".")
    if parts[0] == "materials" and len(parts) >= 2:  # any material name
        if len(parts) == 2 and parts[1] in TABLES["materials.<name>"].model_fields:
            parts = ["materials", "<name>", parts[1]]
        else:
            parts[1] = "<name>"
    if parts[0] in ("walls", "facets"):
        parts[0] += "[]"
    if parts[:2] == ["target", "tests"]:
        parts[:2] = ["target.tests[]"]
    k = ".".join(parts)
    if k == "materials":
        k = "materials.<name>"
    if k == "stages":
        lines = ["[[stages]]: the stages of a lab protocol, run in order; each kind takes its own keys:", ""]
        for kind, model in STAGE_MODELS.items():
            lines.append(f"  {kind:<13} {_one_line(model.__doc__)}")
        lines += ["", "jaxdem config stages.KIND for the keys of one kind."]
        return "\n".join(lines) + "\n"
    if k in TABLES:
        return _table_markdown(k)
    table, _, name = k.rpartition(".")
    if table in TABLES:
        for e, t in ((e, table) for e in _entries(TABLES[table], table)):
            if e.name.rsplit(".", 1)[-1] == name:
                return _entry_text(e, t)
    if table == "stages" and name:
        texts = [_entry_text(e, f"stages.{kind}") for kind, model in STAGE_MODELS.items()
                 for e in _entries(model, f"stages.{kind}") if e.name.rsplit(".", 1)[-1] == name]
        if texts:
            return "\n".join(texts)
    if table == "" and name in Config.model_fields and name not in _SUBTABLES:
        return _entry_text(next(e for e in _entries(Config, "") if e.name == name), "")
    guess = difflib.get_close_matches(k, _all_names(), n=1, cutoff=0.6)
    hint = f"did you mean '{guess[0]}'?" if guess else "jaxdem config lists the tables"
    raise ConfigError(raw, f"unknown key ({hint})")
