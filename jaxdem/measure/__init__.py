"""Measurements: Love stress, coordination, fabric and anisotropy, sign conventions.

``jaxdem.measure.conventions`` is the one place where the internal mechanics
sign (tension positive) becomes the reported compression-positive sign.
"""

from jaxdem.measure.contacts import (
    ContactSet,
    anisotropy_magnitude,
    cell_volume,
    contact_counts,
    coordination_number,
    coordination_number_without_rattlers,
    fabric_anisotropy,
    fabric_tensor,
    love_stress,
    contact_virial,
    normal_force_anisotropy,
    rose_histogram,
    sliding_ratio,
    stress_volume,
    symmetric_part,
    tangential_force_anisotropy,
    unbalanced_force_index,
    void_ratio,
)
from jaxdem.measure.conventions import (
    deviatoric_invariants,
    deviatoric_part,
    mean_stress,
    mobilised_friction_angle_deg,
    principal_stresses,
    to_compression_positive,
)

__all__ = [
    "ContactSet",
    "anisotropy_magnitude",
    "cell_volume",
    "contact_counts",
    "coordination_number",
    "coordination_number_without_rattlers",
    "fabric_anisotropy",
    "fabric_tensor",
    "love_stress",
    "contact_virial",
    "normal_force_anisotropy",
    "rose_histogram",
    "sliding_ratio",
    "stress_volume",
    "symmetric_part",
    "tangential_force_anisotropy",
    "unbalanced_force_index",
    "void_ratio",
    "deviatoric_invariants",
    "deviatoric_part",
    "mean_stress",
    "mobilised_friction_angle_deg",
    "principal_stresses",
    "to_compression_positive",
]
