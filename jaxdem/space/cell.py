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
from jaxdem.jaxmd import space

from jaxdem.physics.vector import matvec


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
        return matvec(box, position) if self.periodic else position


def small_det(m):
    """Determinant of a 2×2 or 3×3 matrix in closed form (fuses; no LAPACK call in the step)."""
    if m.shape[-1] == 2:
        return m[..., 0, 0] * m[..., 1, 1] - m[..., 0, 1] * m[..., 1, 0]
    return (m[..., 0, 0] * (m[..., 1, 1] * m[..., 2, 2] - m[..., 1, 2] * m[..., 2, 1])
            - m[..., 0, 1] * (m[..., 1, 0] * m[..., 2, 2] - m[..., 1, 2] * m[..., 2, 0])
            + m[..., 0, 2] * (m[..., 1, 0] * m[..., 2, 1] - m[..., 1, 1] * m[..., 2, 0]))


def small_inverse(m):
    """Inverse of a 2×2 or 3×3 matrix by the adjugate (closed form)."""
    if m.shape[-1] == 2:
        adj = jnp.stack([jnp.stack([m[1, 1], -m[0, 1]]), jnp.stack([-m[1, 0], m[0, 0]])])
        return adj / small_det(m)
    c = lambda i, j: (m[(i + 1) % 3, (j + 1) % 3] * m[(i + 2) % 3, (j + 2) % 3]
                      - m[(i + 1) % 3, (j + 2) % 3] * m[(i + 2) % 3, (j + 1) % 3])
    adj = jnp.stack([jnp.stack([c(j, i) for j in range(3)]) for i in range(3)])
    return adj / small_det(m)


def make_space(periodic: bool, box=None) -> Space:
    """Build the scene's space.

    Args:
        periodic: True for a periodic cell (fractional coordinates), False for free space.
        box: ``(dim, dim)`` initial box matrix (columns are cell vectors), periodic only.
    """
    if periodic:
        disp, _ = space.periodic_general(jnp.asarray(box), fractional_coordinates=True)

        # jax-md's functions do the same arithmetic, but through a small ``dot`` (a slow
        # library call on the CPU) and, for the shift, a LAPACK inverse on every call;
        # ours fuse with their neighbours (see ``matvec``).
        def displacement(a, b, box):
            d = a - b
            d = d - jnp.round(d)   # minimum image in fractional coordinates
            return matvec(box, d)

        def shift(s, dx, box):
            s = s + matvec(small_inverse(box), dx)
            return s - jnp.floor(s)

        return Space(True, displacement, shift, disp)
    disp, shift = space.free()
    return Space(False, lambda a, b, box: disp(a, b), lambda s, dx, box: shift(s, dx), disp)
