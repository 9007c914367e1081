r"""One time step, built once from a scene: ``step(params, state) -> state``.

Order within a step (Cundall's cycle, reference paper Fig. 2 and eqs. 2–5):

1. contact forces at x(t) from the current overlaps, velocities at t − ½;
2. body forces, optional local damping, new half-step velocities (eqs. 2–3); with
   rotations blocked (the traced ``Params.rotation_blocked`` = 1, the reference paper's
   §3.2) the angular update has neither moment nor damping, so ω keeps its value;
3. cell: servo strain rate from the Love stress (eq. 6), B ← (I + LΔt) B;
4. positions x(t+1) = x(t) + v(t+½) Δt (relative to the cell when periodic);
5. spheres below the exit level (``Features.discharge``) parked at rest, out of every contact;
6. neighbor list (and the segment walls' candidate list) rebuilt when our criterion says so,
   history (tangential forces, rolling moments, liquid bridges) remapped.
"""
from __future__ import annotations

from dataclasses import replace

import jax
import jax.numpy as jnp
from jax import lax

from jaxdem.engine import segments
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


def make_step_parts(features: Features, space, neighbor_fns, r_contact: float, skin: float):
    """The step in two parts, ``advance(params, state) -> (state, rebuild)`` (items 1–4 and the
    rebuild criterion; the state keeps its old neighbor list) and ``refresh(params, state) -> state``
    (item 5: the list rebuilt at the new positions, the history remapped). A single scene's step
    (:func:`make_step`) is ``refresh`` under a ``lax.cond`` on ``rebuild``; an ensemble's
    (:func:`make_batched_step`) refreshes the members that need it when any does.

    Args:
        features: static switches (compile-time).
        space: :class:`jaxdem.space.Space`.
        neighbor_fns: :class:`jaxdem.space.neighbors.PairListFns` made by :class:`NeighborSetup`.
        r_contact, skin: neighbor-list geometry for the rebuild criterion (m).
    """

    def advance(params: Params, state: State):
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
        moved = position
        if features.discharge:
            # a sphere below the exit level leaves: parked at rest on its own lattice site (no
            # contacts there), and not counted by the rebuild criterion
            gone = position[:, -1] < params.exit_level
            position = jnp.where(gone[:, None], params.park_position, position)
            velocity = jnp.where(gone[:, None], 0.0, velocity)
            if features.rotation:
                omega = jnp.where(gone.reshape(gone.shape + (1,) * (omega.ndim - 1)), 0.0, omega)
            moved = jnp.where(gone[:, None], state.reference_position, position)

        rebuild = needs_rebuild(space, moved, state.reference_position, box, state.reference_box,
                                r_contact, skin)
        new = State(position=position, velocity=velocity, angular_velocity=omega, box=box,
                    strain_rate=strain_rate, neighbors=state.neighbors, pair_history=c.pair_history,
                    wall_history=c.wall_history, reference_position=state.reference_position,
                    reference_box=state.reference_box, step=state.step + 1, time=state.time + params.dt,
                    rebuilds=state.rebuilds + rebuild.astype(state.rebuilds.dtype),
                    pair_rolling=c.pair_rolling, wall_rolling=c.wall_rolling, segments=state.segments,
                    segment_history=c.segment_history, pair_bridge=c.pair_bridge,
                    segment_bridge=c.segment_bridge, segment_rolling=c.segment_rolling)
        return new, rebuild

    def refresh(params: Params, state: State) -> State:
        position, box, nbrs = state.position, state.box, state.neighbors
        new = neighbor_fns.update(position, nbrs, box=box, radius=params.radius) if space.periodic else \
            neighbor_fns.update(position, nbrs, radius=params.radius)
        remap = lambda h: remap_pair_history(nbrs.idx, h, new.idx, position.shape[0])
        state = replace(state, neighbors=new, pair_history=remap(state.pair_history),
                        pair_rolling=remap(state.pair_rolling) if features.rolling else state.pair_rolling,
                        pair_bridge=remap(state.pair_bridge) if features.capillary else state.pair_bridge,
                        reference_position=position, reference_box=box)
        if features.n_segments:
            state = segments.refresh(features, space, params, state)
        return state

    return advance, refresh


def make_step(features: Features, space, neighbor_fns, r_contact: float, skin: float):
    """The pure step function of a scene, ``step(params, state) -> state`` (arguments as
    :func:`make_step_parts`)."""
    advance, refresh = make_step_parts(features, space, neighbor_fns, r_contact, skin)

    def step(params: Params, state: State) -> State:
        state, rebuild = advance(params, state)
        return lax.cond(rebuild, lambda s: refresh(params, s), lambda s: s, state)

    return step


def tree_select(mask, new, old):
    """Per member: ``new`` where ``mask`` (shape (M,)), else ``old`` (pytrees with a leading member axis)."""
    return jax.tree.map(lambda a, b: jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b), new, old)


def make_batched_step(features: Features, space, neighbor_fns, r_contact: float, skin: float):
    """The step of an ensemble: ``step(params, state, active) -> (state, refreshed)`` on a leading
    member axis (params and state batched, ``active`` (M,) bool; an inactive member keeps its state
    exactly; ``refreshed``: whether the refresh ran this step).

    Under ``vmap`` the single step's ``lax.cond`` would become a select, every member rebuilding
    its list every step. Here the advance is vmapped, and one ``lax.cond`` on *any* member needing
    a rebuild runs the vmapped refresh, whose result only the members that need it take: a member's
    trajectory is the one its own step gives, and a step costs a rebuild only when some member
    rebuilds (``State.rebuilds`` counts each member's own)."""
    advance, refresh = make_step_parts(features, space, neighbor_fns, r_contact, skin)
    advance_b, refresh_b = jax.vmap(advance), jax.vmap(refresh)

    def step(params: Params, state: State, active):
        new, rebuild = advance_b(params, state)
        rebuild = rebuild & active
        any_rebuild = jnp.any(rebuild)
        new = lax.cond(any_rebuild, lambda s: tree_select(rebuild, refresh_b(params, s), s), lambda s: s, new)
        return tree_select(active, new, state), any_rebuild

    return step
