r"""One time step, built once from a scene: ``step(params, state) -> state``.

Order within a step (Cundall's cycle, reference paper Fig. 2 and eqs. 2–5):

1. contact forces at x(t) from the current overlaps, velocities at t − ½;
2. body forces, optional local damping, new half-step velocities (eqs. 2–3); with
   rotations blocked (the traced ``Params.rotation_blocked`` = 1, the reference paper's
   §3.2) the angular update has neither moment nor damping, so ω keeps its value;
3. cell: servo strain rate from the Love stress (eq. 6), B ← (I + LΔt) B;
4. positions x(t+1) = x(t) + v(t+½) Δt (relative to the cell when periodic);
5. neighbor list rebuilt when our criterion says so, history (tangential forces and
   rolling moments) remapped.
"""
from __future__ import annotations

import jax.numpy as jnp
from jax import lax

from jaxdem.engine.forces import evaluate
from jaxdem.engine.servo import servo_strain_rate
from jaxdem.engine.state import Features, Params, State
from jaxdem.measure.conventions import to_compression_positive
from jaxdem.physics.integrate import centred_difference_velocity, local_damping_force
from jaxdem.space.cell import small_det
from jaxdem.space.neighbors import needs_rebuild, remap_pair_history


def stress_volume(features: Features, params: Params, box):
    """Volume of Love's formula: det B in 3D, area × thickness in 2D."""
    v = jnp.abs(small_det(box))
    return v * params.thickness if features.dim == 2 else v


def cell_stress(features: Features, params: Params, state: State, contacts):
    """Compression-positive Love stress of the sphere–sphere contacts (Pa), from the virial
    of an evaluation made with ``virial=True``."""
    if contacts.virial is None:
        raise ValueError("cell_stress needs the contact virial: evaluate(..., virial=True)")
    return to_compression_positive(contacts.virial / stress_volume(features, params, state.box))


def make_step(features: Features, space, neighbor_fns, r_contact: float, skin: float):
    """Build the pure step function of a scene.

    Args:
        features: static switches (compile-time).
        space: :class:`jaxdem.space.Space`.
        neighbor_fns: :class:`jaxdem.space.neighbors.PairListFns` made by :class:`NeighborSetup`.
        r_contact, skin: neighbor-list geometry for the rebuild criterion (m).
    """

    def step(params: Params, state: State) -> State:
        # the sums only (no per-slot contact set), and the virial where the servo needs the stress
        c = evaluate(features, space, params, state, contact_set=False, virial=features.deforming)
        force, torque = c.force, c.torque
        if features.gravity:
            force = force + params.mass[:, None] * params.gravity
        if features.local_damping:
            force = local_damping_force(force, state.velocity, params.local_damping)
            if features.rotation:
                torque = local_damping_force(torque, state.angular_velocity, params.local_damping)
        alpha = params.damping if features.global_damping else 0.0
        velocity = centred_difference_velocity(state.velocity, force, params.inv_mass, params.dt, alpha)
        omega = state.angular_velocity
        if features.rotation:
            # blocked rotations: a traced factor 0 on the moment and the damping leaves ω exactly as it
            # was (torques are still computed); factor 1 is exactly the free update (x * 1 = x)
            free = 1.0 - params.rotation_blocked
            omega = centred_difference_velocity(omega, free * torque, params.inv_inertia, params.dt, free * alpha)

        box, strain_rate = state.box, state.strain_rate
        if features.deforming:
            strain_rate = servo_strain_rate(params.control, cell_stress(features, params, state, c))
            box = (jnp.eye(features.dim, dtype=box.dtype) + params.dt * strain_rate) @ box
        position = space.shift(state.position, velocity * params.dt, box)

        rebuild = needs_rebuild(space, position, state.reference_position, box, state.reference_box,
                                r_contact, skin)

        def do_rebuild(args):
            nbrs, history, rolling = args
            new = neighbor_fns.update(position, nbrs, box=box) if space.periodic else \
                neighbor_fns.update(position, nbrs)
            remap = lambda h: remap_pair_history(nbrs.idx, h, new.idx, position.shape[0])
            return new, remap(history), (remap(rolling) if features.rolling else rolling), position, box

        def keep(args):
            nbrs, history, rolling = args
            return nbrs, history, rolling, state.reference_position, state.reference_box

        nbrs, history, rolling, ref_pos, ref_box = lax.cond(rebuild, do_rebuild, keep,
                                                            (state.neighbors, c.pair_history, c.pair_rolling))
        return State(position=position, velocity=velocity, angular_velocity=omega, box=box,
                     strain_rate=strain_rate, neighbors=nbrs, pair_history=history,
                     wall_history=c.wall_history, reference_position=ref_pos, reference_box=ref_box,
                     step=state.step + 1, time=state.time + params.dt,
                     rebuilds=state.rebuilds + rebuild.astype(state.rebuilds.dtype),
                     pair_rolling=rolling, wall_rolling=c.wall_rolling)

    return step
