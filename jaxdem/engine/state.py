"""The three things a run is made of: static features, traced parameters, evolving state.

MJX's rule: what changes shapes or control flow is static (a frozen, hashable
``Features``); every physical number is a traced ``jax.Array`` in ``Params``; the
evolving simulation lives in ``State``. Neither ``Params`` nor ``State`` holds
configuration that does not change during a run, and nothing is mutated.
"""
from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
from jaxdem.jaxmd import dataclasses

from jaxdem.physics.contact import NormalLaw
from jaxdem.physics.materials import PairTable


@dataclass(frozen=True)
class Features:
    """Static switches; each False compiles its code out of the step.

    Attributes:
        dim: 2 or 3.
        law: elastic normal law.
        rotation: particles rotate (torques, angular velocities).
        tangential: tangential springs and Coulomb sliders.
        normal_damping: normal dashpots (False when every restitution is 1).
        n_walls: number of plane walls (0 compiles wall contacts out).
        gravity: body force m g.
        periodic: periodic cell in fractional coordinates (else free space).
        deforming: the cell is driven by the servo (velocity gradient L).
        global_damping: Cundall mass-proportional damping α (eqs. 2–3).
        local_damping: Cundall local non-viscous damping.
        fused_pairs: the sphere–sphere pass runs as the compiled CPU loops of
            :mod:`jaxdem.engine.fused` (same forces to round-off, same derivatives).
        rolling: rolling resistance (elastic–plastic rolling spring,
            :func:`jaxdem.physics.contact.rolling_moment`); needs ``rotation``. Each contact's
            rolling moment is history of its own (``State.pair_rolling``, ``wall_rolling``).
        n_segments: number of finite walls (segments in 2D, triangles in 3D,
            :mod:`jaxdem.engine.segments`; 0 compiles them out); ``segment_capacity`` the slots of
            their candidate list.
        capillary: ``""`` (dry: compiled out), or the liquid-bridge law, ``"willett"`` or
            ``"rabinovich"`` (:mod:`jaxdem.physics.capillary`); needs the ``jax.numpy`` pair pass.
        discharge: spheres whose centre falls below ``Params.exit_level`` (along the last axis)
            leave: they are parked at ``Params.park_position`` at rest, out of every contact.
    """

    dim: int
    law: NormalLaw
    rotation: bool = True
    tangential: bool = True
    normal_damping: bool = True
    n_walls: int = 0
    gravity: bool = False
    periodic: bool = False
    deforming: bool = False
    global_damping: bool = False
    local_damping: bool = False
    fused_pairs: bool = False
    rolling: bool = False
    n_segments: int = 0
    segment_capacity: int = 0
    capillary: str = ""
    discharge: bool = False

    def __post_init__(self):
        if self.rolling and not (self.rotation and self.tangential):
            raise ValueError("rolling resistance needs rotation (and the tangential spring that rotation needs)")
        if self.capillary not in ("", "willett", "rabinovich"):
            raise ValueError(f"capillary law must be 'willett' or 'rabinovich', got {self.capillary!r}")

@dataclasses.dataclass
class Control:
    """Cell servo, one entry per principal direction (traced, so stages need no recompiling).

    Attributes:
        stress_controlled: ``(dim,)`` 1.0 where the axis follows a target stress,
            0.0 where its strain rate is prescribed.
        target_stress: ``(dim,)`` compression-positive target stress (Pa).
        strain_rate: ``(dim,)`` prescribed L_kk (1/s, mechanics sign: < 0 shortens).
        gain: dimensionless; the rate saturates at a relative stress error 1/gain.
        max_strain_rate: bound on |L_kk| of stress-controlled axes (1/s).
        coupling: ``(dim, dim)``: the target of axis k is ``target_stress[k] + Σ_j coupling[k, j] σ_jj``
            (zero for a fixed target; a stress path couples the targets to the measured stress of
            its strain-controlled axis, :mod:`jaxdem.lab.stages`).
    """

    stress_controlled: jnp.ndarray
    target_stress: jnp.ndarray
    strain_rate: jnp.ndarray
    gain: jnp.ndarray
    max_strain_rate: jnp.ndarray
    coupling: jnp.ndarray


@dataclasses.dataclass
class Params:
    """Traced physical numbers of a scene (differentiable, no recompiling to change them)."""

    dt: jnp.ndarray
    damping: jnp.ndarray
    local_damping: jnp.ndarray
    radius: jnp.ndarray          # (n,) m
    mass: jnp.ndarray            # (n,) kg
    inv_mass: jnp.ndarray        # (n,) 1/kg
    inv_inertia: jnp.ndarray     # (n,) 1/(kg m^2), solid sphere I = 2/5 m R^2
    species: jnp.ndarray         # (n,) int32
    pairs: PairTable             # (S, S)
    walls: PairTable             # (S, W)
    wall_point: jnp.ndarray      # (W, dim)
    wall_normal: jnp.ndarray     # (W, dim) unit, pointing into the domain
    linear_stiffness: jnp.ndarray  # N/m, linear law (<= 0: 2E*R*)
    gravity: jnp.ndarray         # (dim,)
    thickness: jnp.ndarray       # out-of-plane thickness for 2D stresses (m)
    control: Control
    rotation_blocked: jnp.ndarray  # 1.0: angular velocities held at their value (torques still computed); 0.0: free
    # finite walls (Features.n_segments; None without them): segments in 2D, triangles in 3D
    segment_start: jnp.ndarray | None = None    # (W, dim) m (segments)
    segment_end: jnp.ndarray | None = None      # (W, dim) m (segments)
    segment_on: jnp.ndarray | None = None       # (W,) 1.0 switched on, 0.0 off (a gate)
    segment_start_partner: jnp.ndarray | None = None  # (W,) int, segment sharing the start (W: none)
    segment_end_partner: jnp.ndarray | None = None    # (W,) int
    segment_pairs: PairTable | None = None      # (S, W) sphere–segment parameters
    segment_reach: jnp.ndarray | None = None    # m: candidate radius R + this (skin, + rupture distance)
    triangle_vertices: jnp.ndarray | None = None   # (W, 3, 3) m, corners as rows (triangles)
    triangle_vertex_id: jnp.ndarray | None = None  # (W, 3) int, the mesh's id of each corner
    triangle_neighbors: jnp.ndarray | None = None  # (W, 7, M) int, per feature the triangles sharing it (W: none)
    # discharge (Features.discharge)
    exit_level: jnp.ndarray | None = None       # m, along the last axis
    park_position: jnp.ndarray | None = None    # (n, dim) where a sphere that left is kept
    # liquid bridges (Features.capillary)
    gamma_cos: jnp.ndarray | None = None        # surface tension × cos(contact angle) (N/m)
    contact_angle: jnp.ndarray | None = None    # rad
    bridge_share: jnp.ndarray | None = None     # (n,) m³, each sphere's liquid per bridge


@dataclasses.dataclass
class State:
    """Evolving state of a run. Velocities are at half steps (t − ½).

    ``position`` is fractional in a periodic cell and real in free space;
    ``velocity`` is the fluctuating velocity (real units). A contact's history is its
    tangential force on i and, with ``Features.rolling``, its rolling moment on i
    (``pair_rolling``, ``wall_rolling``: a components, 1 in 2D, 3 in 3D; ``None``, no
    leaves at all, without rolling). The rolling moments are arrays of their own, not
    columns of ``pair_history``: the tangential law then reads the very same array with
    and without rolling, which keeps μ_r = 0 bitwise the step without rolling (XLA:CPU
    fuses, and so rounds, a strided slice differently).
    """

    position: jnp.ndarray          # (n, dim)
    velocity: jnp.ndarray          # (n, dim)
    angular_velocity: jnp.ndarray  # (n,) in 2D, (n, 3) in 3D
    box: jnp.ndarray               # (dim, dim) columns are cell vectors
    strain_rate: jnp.ndarray       # (dim, dim) velocity gradient L of the cell
    neighbors: object              # jax_md NeighborList (OrderedSparse)
    pair_history: jnp.ndarray      # (capacity, dim) tangential force on i of each slot
    wall_history: jnp.ndarray      # (n, W, dim) tangential force of each sphere–wall contact
    reference_position: jnp.ndarray  # positions at the last neighbor build
    reference_box: jnp.ndarray     # box at the last neighbor build
    step: jnp.ndarray              # int
    time: jnp.ndarray              # s
    rebuilds: jnp.ndarray          # int, neighbor rebuilds so far
    pair_rolling: jnp.ndarray | None = None  # (capacity, a) rolling moment on i of each slot (Features.rolling)
    wall_rolling: jnp.ndarray | None = None  # (n, W, a) rolling moment of each sphere–wall contact
    segments: object = None                  # engine.segments.SegmentList (Features.n_segments)
    segment_history: jnp.ndarray | None = None  # (C, dim) tangential force of each segment candidate
    pair_bridge: jnp.ndarray | None = None   # (capacity, 1) 1.0 where a slot's liquid bridge exists (capillary)
    segment_bridge: jnp.ndarray | None = None  # (C, 1)
    segment_rolling: jnp.ndarray | None = None  # (C, a) rolling moment of each segment candidate (Features.rolling)
