r"""Free space and the deformable periodic cell.

The periodic cell is a box matrix **B** whose *columns* are the cell vectors
(jax-md's convention; configs give the vectors as rows, and the conversion is done
once when the scene is built). Particle positions are stored as fractional
coordinates s ∈ [0, 1)^d, real positions are x = B s. A homogeneous deformation
with velocity gradient L moves the cell, B(t+Δt) = (I + L Δt) B(t), and leaves s
unchanged; the fluctuating velocity u moves particles relative to the cell:
s ← s + B(t+Δt)⁻¹ u Δt (``shift`` of ``jax_md.space.periodic_general``).
The real velocity of a particle is u + L x.

In free space positions are real coordinates and B is unused (identity).
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax.numpy as jnp
from jax_md import space


class Space(NamedTuple):
    """Displacement and shift functions of a scene's space.

    ``displacement(a, b, box)`` returns the real vector a − b (minimum image);
    ``shift(s, dx, box)`` moves positions ``s`` by the *real* displacement ``dx``.
    """

    periodic: bool
    displacement: Callable
    shift: Callable
    jax_md_displacement: Callable  # the raw jax-md function (keyword box=), for neighbor lists

    def real_position(self, position, box):
        """Real coordinates x = B s (periodic) or the positions themselves (free)."""
        return position @ box.T if self.periodic else position


def make_space(periodic: bool, box=None) -> Space:
    """Build the scene's space.

    Args:
        periodic: True for a periodic cell (fractional coordinates), False for free space.
        box: ``(dim, dim)`` initial box matrix (columns are cell vectors), periodic only.
    """
    if periodic:
        disp, shift = space.periodic_general(jnp.asarray(box), fractional_coordinates=True)
        return Space(True, lambda a, b, box: disp(a, b, box=box), lambda s, dx, box: shift(s, dx, box=box), disp)
    disp, shift = space.free()
    return Space(False, lambda a, b, box: disp(a, b), lambda s, dx, box: shift(s, dx), disp)
