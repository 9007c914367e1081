"""The traced contact parameters a stage sets, and that an ensemble or a calibration varies.

Each is a stage key (``friction = 0.5`` on a stage: every sphere–sphere and sphere–wall pair
from that stage on) and an entry of the scene's pair tables
(:class:`~jaxdem.physics.materials.PairTable`), a traced value: changing it compiles nothing,
members of an ensemble may differ in it, and the pathwise derivative sees it. The registry
:data:`CONTACT_PARAMETERS` is the one list of them; the stage schema, the ensemble's keys, the
calibration's parameter names and the protocol's stage start
(:func:`jaxdem.lab.protocol.with_contact_parameter`) all read it.

Not here, on purpose: the elastic moduli and densities (they set the critical time step,
which every member of a batch shares, and the packing's overlaps), and the global and local
damping (numerical, not contact, parameters; the global damping is a stage key of its own).

This module imports no JAX at import time (the config schema reads it).
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ContactParameter:
    """One traced contact parameter.

    Attributes:
        name: its key (stage, ensemble, ``calibration.parameters``).
        field: the :class:`~jaxdem.physics.materials.PairTable` field it sets, pairs and walls.
        doc: what it is (the stage key's description).
        lower: lowest value a calibration may reach (exclusive); ``None`` for the contact model's
            smallest restitution (:func:`bounds`).
        upper: highest value (inclusive), ``None`` for none.
        needs: the ``contact`` key that must be true for it to act.
    """

    name: str
    field: str
    doc: str
    lower: float | None
    upper: float | None
    needs: str | None


#: Smallest restitution the normal dashpot reaches, by contact model:
#: :func:`jaxdem.physics.restitution.min_restitution` of the model's exponent, computed once
#: here (tabulating it takes seconds and imports JAX); a test checks that both are equal.
MIN_RESTITUTION = {"linear": 0.023769513442359672, "hertz_mindlin": 0.028952309996749512}


CONTACT_PARAMETERS: dict[str, ContactParameter] = {p.name: p for p in (
    ContactParameter("friction", "friction", "Coulomb friction coefficient mu of the tangential slider.",
                     0.0, None, "tangential"),
    ContactParameter("rolling_friction", "rolling_friction",
                     "Rolling friction coefficient mu_r: the rolling moment is capped at mu_r R* F_n.",
                     0.0, None, "rolling"),
    ContactParameter("restitution", "damping",
                     "Normal coefficient of restitution e, through the normal dashpot's damping beta(e).",
                     None, 1.0, "dashpot"),
    ContactParameter("tangential_stiffness_ratio", "stiffness_ratio",
                     "Tangential to normal contact stiffness k_t / (dF_n/d delta).", 0.0, None, "tangential"),
)}


def bounds(name: str, model: str) -> tuple[float, float | None]:
    """``(lower, upper)`` of parameter ``name`` under contact model ``model``: lower exclusive,
    upper inclusive (``None``: unbounded). The restitution's lower bound is the smallest the
    model's dashpot reaches."""
    p = CONTACT_PARAMETERS[name]
    return (MIN_RESTITUTION[model] if p.lower is None else p.lower), p.upper
