"""Loading a configuration: TOML file, ``--set`` overrides, validation against the schema.

:func:`validate_config` runs the pydantic models of :mod:`.schema` with the dimension in
the validation context and turns the first error into a :class:`.errors.ConfigError`
naming the dotted key (``stages[2].axis``, ``particles.position[1]``); it returns the
resolved plain dict. :func:`apply_overrides`, :func:`load_config` and :func:`dump_toml`
work on plain dicts and TOML text.
"""

from __future__ import annotations

import copy
import re
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from .errors import ConfigError, did_you_mean, join, join_sub, key_repr
from .schema import PARTICLE_ARRAYS, STAGE_KINDS, Config, Int, Invalid, Unknown

_PARTICLE_ARRAYS = PARTICLE_ARRAYS


def _as_table(key: str, value: Any) -> Mapping:
    if not isinstance(value, Mapping):
        raise ConfigError(key or "config", "must be a table", value)
    return value


def _loc_key(loc: Sequence[Any]) -> str:
    """The dotted key of a pydantic error location, without the discriminator tags of stages."""
    out = ""
    for i, part in enumerate(loc):
        if isinstance(part, int):
            out += f"[{part}]"
        elif (i >= 2 and isinstance(loc[i - 1], int) and loc[i - 2] == "stages" and part in STAGE_KINDS):
            continue  # the union member pydantic descended into
        else:
            out = join(out, part)
    return out


def _error(err: dict) -> ConfigError:
    """One pydantic error (from ``ValidationError.errors()``) as a :class:`ConfigError`."""
    where, kind, ctx = _loc_key(err["loc"]), err["type"], err.get("ctx") or {}
    cause = ctx.get("error")
    if isinstance(cause, ConfigError):  # raised with its whole key (particle files)
        return cause
    if isinstance(cause, Unknown):
        return ConfigError(join(where, cause.key), cause.message(where))
    if isinstance(cause, Invalid):
        value = (cause.value,) if cause.has_value else ()
        return ConfigError(join_sub(where, cause.sub), cause.message.replace("{table}", where), *value)
    if kind == "missing":
        return ConfigError(where, "required key is missing")
    if kind == "union_tag_not_found":
        return ConfigError(join(where, "kind"), "required key is missing")
    if kind == "union_tag_invalid":
        value = err["input"].get("kind") if isinstance(err["input"], Mapping) else err["input"]
        return ConfigError(join(where, "kind"), "must be one of " + ", ".join(f"'{k}'" for k in STAGE_KINDS),
                           value)
    if kind in ("model_attributes_type", "model_type", "dict_type"):
        return ConfigError(where, "must be a table", err["input"])
    if kind == "list_type":
        return ConfigError(where, "must be an array", err["input"])
    if kind == "extra_forbidden":  # not reached: Table checks its keys first
        return ConfigError(where, "unknown key")
    return ConfigError(where, str(err.get("msg", "invalid value")).lower(), err.get("input"))


def _first_error(exc: ValidationError) -> ConfigError:
    """The error reported: the first unknown key if there is one (a typo often explains the
    rest, e.g. a required key "missing"), else the first error in schema order."""
    errors = exc.errors(include_url=False)
    unknown = [e for e in errors if isinstance((e.get("ctx") or {}).get("error"), Unknown)]
    return _error((unknown or errors)[0])


def validate_config(raw: Mapping[str, Any], base_dir: Path | str | None = None) -> dict:
    """Validates a configuration given as a dict and fills in its defaults.

    Args:
        raw: The configuration as parsed from TOML (or built in Python). Not modified.
        base_dir: Folder against which relative file paths (``particles.file``) are
            resolved; the current directory when ``None``.

    Returns:
        The fully resolved configuration as a plain nested dict: numbers as ``float`` /
        ``int``, vectors as lists of floats, wall normals normalised, both elastic moduli
        filled in, every stage with every key its kind reads. Particles read from a file
        are stored as float64 numpy arrays under
        ``particles.{radius,position,velocity,angular_velocity}`` beside the absolute
        ``particles.file`` path. The resolved dict always has the keys ``dim``,
        ``precision``, ``seed``, ``experiment``, ``materials``, ``contact``, ``run``,
        ``neighbors``, ``servo``, ``output``, ``walls`` (a list, maybe empty), ``stages``
        (a list, maybe empty) and exactly one of ``particles`` / ``sample``; ``title`` and
        ``cell`` only when given. Optional keys without a default (e.g. ``run.gravity``,
        ``contact.normal_stiffness``, ``stages[].friction``) are absent when not given.

    Raises:
        ConfigError: On the first unknown key, missing key, wrong type, out-of-range value
            or failed rule across keys, tables or stages; ``err.key`` names the dotted key.

    Example:
        >>> cfg = validate_config({"dim": 2, "materials": {"m": {"young_modulus": 1e9,
        ...     "poisson_ratio": 0.3, "density": 2600}}, "particles": {"material": "m",
        ...     "radius": [0.01], "position": [[0, 0]]}, "run": {"steps": 10}})
        >>> cfg["run"]["dt_factor"], cfg["particles"]["angular_velocity"]
        (0.2, [0.0])
    """
    raw = _as_table("config", raw)
    allowed = tuple(Config.model_fields)
    for k in raw:  # unknown top-level keys before the dimension, as in every table
        if not isinstance(k, str) or k not in allowed:
            raise ConfigError(key_repr(k), f"unknown key ({did_you_mean('', k, allowed)})")
    if "dim" not in raw:
        raise ConfigError("dim", "required key is missing")
    dim_type = Config.model_fields["dim"].metadata[0]
    assert isinstance(dim_type, Int)
    try:
        dim = dim_type.check(raw["dim"], None)
    except Invalid as e:
        raise ConfigError("dim", e.message, raw["dim"]) from None
    context = {"dim": dim, "base_dir": Path(base_dir) if base_dir is not None else None}
    try:
        model = Config.model_validate(raw, context=context)
    except ValidationError as exc:
        raise _first_error(exc) from None
    return model.resolved()


def load_particle_file(path: Path, dim: int) -> dict[str, np.ndarray]:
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
            path = join(path, name)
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
    # one pass over the text (a replace per list would be quadratic: 17 s for 8,000 spheres)
    return re.sub('"(' + re.escape(token) + r'\d+@@)"', lambda m: rendered[m.group(1)], text)
