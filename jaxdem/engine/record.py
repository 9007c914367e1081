"""Measurements taken at each recorded step (the ``post_process`` of the time loop).

All are jittable; they are evaluated inside the scan every ``record_every`` steps.
Stresses are reported compression-positive (converted in
:mod:`jaxdem.measure.conventions`).
"""
from __future__ import annotations

import jax.numpy as jnp

from jaxdem.engine.forces import evaluate
from jaxdem.engine.state import Features, Params, State
from jaxdem.engine.step import cell_stress
from jaxdem.measure import contacts as mc
from jaxdem.physics.vector import safe_norm


def kinetic_energy(params: Params, state: State):
    """Fluctuating translational + rotational kinetic energy (J)."""
    ke = 0.5 * jnp.sum(params.mass * jnp.sum(state.velocity**2, axis=-1))
    w2 = state.angular_velocity**2 if state.angular_velocity.ndim == 1 else jnp.sum(state.angular_velocity**2, -1)
    return ke + 0.5 * jnp.sum(w2 / params.inv_inertia)


def measure(features: Features, space, params: Params, state: State) -> dict:
    """One row of ``/history``."""
    c = evaluate(features, space, params, state, virial=features.periodic)
    pairs = c.pairs
    n = params.radius.shape[0]
    force = c.force + (params.mass[:, None] * params.gravity if features.gravity else 0.0)
    # rattlers: < dim+1 contacts without friction, < 2 with friction
    z_nr, rattlers = mc.coordination_number_without_rattlers(
        pairs, n, features.dim, 2 if features.tangential else features.dim + 1)
    _, a_c = mc.fabric_anisotropy(pairs)
    _, a_n = mc.normal_force_anisotropy(pairs)
    _, a_t = mc.tangential_force_anisotropy(pairs)
    n_active = jnp.sum(pairs.active)
    row = dict(
        step=state.step, time=state.time,
        box=state.box.T,  # rows are cell vectors, as in configs
        coordination_number=mc.coordination_number(pairs, n),
        coordination_number_no_rattlers=z_nr, rattler_fraction=rattlers,
        sliding_ratio=mc.sliding_ratio(pairs),
        unbalanced_force_index=mc.unbalanced_force_index(force, pairs),
        kinetic_energy=kinetic_energy(params, state),
        fabric=mc.fabric_tensor(pairs), fabric_anisotropy=a_c,
        normal_force_anisotropy=a_n, tangential_force_anisotropy=a_t,
        contacts=n_active,
        mean_normal_force=jnp.sum(pairs.normal_force) / jnp.maximum(n_active, 1),
        max_overlap_ratio=jnp.max(jnp.where(
            pairs.active, (params.radius[jnp.minimum(pairs.i, n - 1)] + params.radius[jnp.minimum(pairs.j, n - 1)]
                           - safe_norm(pairs.branch)) / (2 * jnp.min(params.radius)), 0.0), initial=0.0),
        strain_rate=jnp.diagonal(state.strain_rate),
        neighbor_rebuilds=state.rebuilds,
        wall_contacts=jnp.sum(c.wall_normal_force > 0),
    )
    if features.periodic:
        row["stress"] = cell_stress(features, params, state, c)
    if features.n_segments:
        row["segment_contacts"] = jnp.sum(c.segment_normal_force != 0)
    if features.capillary:
        row["liquid_bridges"] = jnp.sum(state.pair_bridge) + (
            jnp.sum(state.segment_bridge) if features.n_segments else 0.0)
    if features.discharge:
        gone = state.position[:, -1] < params.exit_level
        row["discharged"] = jnp.sum(gone)
        row["discharged_mass"] = jnp.sum(jnp.where(gone, params.mass, 0.0))
        # a 2D grain's mass per metre of thickness, ρ π R² = m · 3 / (4 R)
        row["discharged_mass_per_m"] = jnp.sum(jnp.where(gone, params.mass * 0.75 / params.radius, 0.0))
    return row
