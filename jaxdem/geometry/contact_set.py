"""The contact set of a state: one record per neighbor slot, built by the engine, read by measures.

It lives below both of its users (``jaxdem.engine`` builds it in the force pass,
``jaxdem.measure`` computes stress, coordination and fabric from it), so that neither
imports the other for it.
"""
from __future__ import annotations

import dataclasses

import jax


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ContactSet:
    """A padded set of ``m`` contact slots (a pytree; every field is traced).

    Attributes:
      i: ``(m,)`` int32, first particle; padded slots hold ``n``.
      j: ``(m,)`` int32, second particle; padded slots hold ``n``.
      active: ``(m,)`` bool, slot valid and overlap > 0.
      branch: ``(m, d)`` vector from the centre of ``i`` to the centre of ``j``
        (minimum image) [m].
      normal: ``(m, d)`` unit vector from ``i`` to ``j``.
      normal_force: ``(m,)`` magnitude ``F_n >= 0`` of the repulsive normal
        force [N] (0 where inactive).
      tangential_force: ``(m, d)`` tangential force acting ON particle ``i``
        [N] (zero where inactive). Particle ``j`` receives its opposite.
      friction: ``(m,)`` Coulomb coefficient ``mu`` of the pair.
    """

    i: jax.Array
    j: jax.Array
    active: jax.Array
    branch: jax.Array
    normal: jax.Array
    normal_force: jax.Array
    tangential_force: jax.Array
    friction: jax.Array
