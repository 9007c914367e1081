"""The traced end condition of a lab stage: one :class:`Goal` pytree and one predicate for every kind.

A stage's goal is data, not code: a new goal does not recompile the chunk, and
consecutive stages of a protocol share one compiled step.
"""
from __future__ import annotations

import jax.numpy as jnp
from jaxdem.jaxmd import dataclasses

GOAL_VOID_RATIO, GOAL_STRESS, GOAL_AXIAL_STRAIN, GOAL_UNLOADED, GOAL_EQUILIBRIUM, GOAL_DEVIATORIC_STRAIN = range(6)


@dataclasses.dataclass
class Goal:
    """Traced end condition of a stage (one predicate serves every stage kind)."""

    kind: jnp.ndarray           # one of the GOAL_* codes
    void_ratio: jnp.ndarray
    stress: jnp.ndarray         # (dim,) compression-positive targets
    stress_tol: jnp.ndarray
    ufi_tol: jnp.ndarray
    axis_mask: jnp.ndarray      # (dim,) one-hot loading axis
    axial_strain: jnp.ndarray   # the strain target: of the loading axis, or e_II (GOAL_DEVIATORIC_STRAIN)
    box0: jnp.ndarray           # (dim, dim) box at the stage start (columns)
    solids: jnp.ndarray         # solids volume (3D) / area (2D)


def void_ratio_of_box(box, solids):
    """e = (V_cell − V_s)/V_s; in 2D the cell area against the disc cross-sections."""
    return (jnp.abs(jnp.linalg.det(box)) - solids) / solids


def axial_strain_of_box(box, box0, axis_mask):
    """Engineering strain of the loading axis since the stage start, compression positive."""
    lengths = jnp.sqrt(jnp.sum(box**2, axis=0))
    lengths0 = jnp.sqrt(jnp.sum(box0**2, axis=0))
    return jnp.sum(axis_mask * (1.0 - lengths / lengths0))


def deviatoric_strain_of_box(box, box0):
    """e_II = (e^d_ij e^d_ij)^½ of the engineering strains since the stage start (a cell that stays
    orthogonal: the strain is diagonal)."""
    eps = 1.0 - jnp.sqrt(jnp.sum(box**2, axis=0)) / jnp.sqrt(jnp.sum(box0**2, axis=0))
    dev = eps - jnp.mean(eps)
    return jnp.sqrt(jnp.sum(dev * dev))


def stage_done(goal: Goal, params, state, row):
    """The one stop predicate of every stage (traced)."""
    s = jnp.diagonal(row["stress"])
    equilibrated = row["unbalanced_force_index"] < goal.ufi_tol
    at_stress = jnp.all(jnp.abs(s - goal.stress) <= goal.stress_tol * goal.stress)
    e = void_ratio_of_box(state.box, goal.solids)
    strain = axial_strain_of_box(state.box, goal.box0, goal.axis_mask)
    axial = jnp.sum(goal.axis_mask * s)
    lateral = jnp.sum((1.0 - goal.axis_mask) * s) / jnp.maximum(jnp.sum(1.0 - goal.axis_mask), 1.0)
    e_ii = deviatoric_strain_of_box(state.box, goal.box0)
    return jnp.select(
        [goal.kind == GOAL_VOID_RATIO, goal.kind == GOAL_STRESS, goal.kind == GOAL_AXIAL_STRAIN,
         goal.kind == GOAL_UNLOADED, goal.kind == GOAL_DEVIATORIC_STRAIN],
        [e <= goal.void_ratio, at_stress & equilibrated, strain >= goal.axial_strain, axial <= lateral,
         e_ii >= goal.axial_strain],
        equilibrated)
