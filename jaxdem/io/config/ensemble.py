"""An ensemble config (``[ensemble]``) expanded into its members' configs.

Each member's config is the base config without ``[ensemble]``, with the member's values
applied as ``--set`` overrides would be, validated like any config:

``friction``          every stage after the last compaction that sets friction
                      (:func:`.schema.shearing_friction_stages`);
``rolling_friction``, ``restitution``, ``tangential_stiffness_ratio``
                      that key of the first stage after the last compaction (the traced contact
                      parameters, :data:`jaxdem.physics.parameters.CONTACT_PARAMETERS`);
``rotation``          ``rotation_blocked`` (``"blocked"`` = true) of the first stage after the
                      last compaction (:func:`.schema.shearing_stages`): the preparation is
                      the same for blocked and free members;
``seed``              ``seed``;
``set``               each dotted key as given.

Members are enumerated as the product of the lists, the first key varying slowest
(:data:`.schema.ENSEMBLE_AXES`: ``friction``, ``rolling_friction``, ``restitution``,
``tangential_stiffness_ratio``, ``rotation``, ``seed``, then the ``set`` keys in their order),
or entry by entry with ``zip = true``.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass

from jaxdem.physics.parameters import CONTACT_PARAMETERS

from .core import apply_overrides, validate_config
from .errors import ConfigError
from .schema import ENSEMBLE_AXES, shearing_friction_stages, shearing_stages


@dataclass
class Member:
    """One member: its values (``friction``, ``rolling_friction``, ``rotation_blocked``, ``seed`` as
    the member runs them, and every ``set`` key) and its validated config."""

    index: int
    values: dict
    cfg: dict


def _overrides(base: dict, name: str, value) -> list[str]:
    lit = _literal(value)
    if name == "friction":
        return [f"stages[{i}].friction={lit}" for i in shearing_friction_stages(base["stages"])]
    if name in CONTACT_PARAMETERS:     # the others: the first stage after the last compaction
        return [f"stages[{shearing_stages(base['stages'])[0]}].{name}={lit}"]
    if name == "rotation":
        first = shearing_stages(base["stages"])[0]
        return [f"stages[{first}].rotation_blocked={'true' if value == 'blocked' else 'false'}"]
    if name == "seed":
        return [f"seed={lit}"]
    return [f"{name}={lit}"]


def _literal(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_literal(v) for v in value) + "]"
    return str(value)


def in_effect_at_shear(cfg: dict) -> dict:
    """``friction``, ``rolling_friction`` and ``rotation_blocked`` in effect when the first shear stage
    starts (the last stage before it that set one, else the materials' and the contact table's;
    ``None`` for a material value that differs between materials)."""
    mats = list(cfg["materials"].values())
    one = lambda key: mats[0].get(key, 0.0) if len({m.get(key, 0.0) for m in mats}) == 1 else None
    out = {"friction": one("friction"), "rolling_friction": one("rolling_friction"),
           "rotation_blocked": bool(cfg["contact"].get("rotation_blocked", False))}
    for st in cfg["stages"]:
        if st["kind"] == "shear":
            break
        for key in out:
            if st.get(key) is not None:
                out[key] = st[key]
    return out


def members(cfg: dict) -> list[Member]:
    """The members of a resolved config with ``[ensemble]`` (each config without it).

    Raises:
        ConfigError: a member's config is invalid (the key names the ensemble entry).
    """
    ens = cfg["ensemble"]
    base = {k: v for k, v in cfg.items() if k != "ensemble"}
    axes = [(k, ens[k]) for k in ENSEMBLE_AXES if ens.get(k) is not None]
    axes += [(k, v) for k, v in (ens.get("set") or {}).items()]
    names = [k for k, _ in axes]
    combos = zip(*[v for _, v in axes]) if ens.get("zip") else itertools.product(*[v for _, v in axes])
    out = []
    for index, combo in enumerate(combos):
        sets = []
        for name, value in zip(names, combo):
            sets += _overrides(base, name, value)
        try:
            member_cfg = validate_config(apply_overrides(base, sets))
        except ConfigError as err:
            where = ", ".join(f"{n} = {_literal(v)}" for n, v in zip(names, combo))
            raise ConfigError(f"ensemble member {index} ({where}): {err.key}", err.message,
                              *((err.value,) if err.has_value else ())) from None
        values = {"friction": None, "rolling_friction": None, "rotation_blocked": None, "seed": member_cfg["seed"]}
        for name, value in zip(names, combo):
            values["rotation_blocked" if name == "rotation" else name] = \
                (value == "blocked") if name == "rotation" else value
        for name, value in in_effect_at_shear(member_cfg).items():
            if values[name] is None:
                values[name] = value
        out.append(Member(index, values, member_cfg))
    return out
