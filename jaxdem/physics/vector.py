"""The only place where 2D and 3D differ: cross products with angular quantities.

In 2D particles are spheres whose centres stay in the x-y plane; they carry one
rotation about z, stored as a scalar per particle (shape ``(n,)``). In 3D the
angular velocity is a vector (shape ``(n, 3)``). Every other routine in jaxdem
reads the dimension from array shapes and calls these helpers.
"""
from __future__ import annotations

import jax.numpy as jnp


def safe_sqrt(x):
    """sqrt with a zero value and a zero (never NaN) gradient at and below 0 (double ``where``)."""
    positive = x > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


def safe_norm(v, axis: int = -1, keepdims: bool = False):
    """Euclidean norm with a gradient-safe zero: sqrt is never evaluated at 0.

    The double ``where`` keeps reverse-mode gradients finite for zero vectors
    (padded neighbor slots, inactive contacts).
    """
    return safe_sqrt(jnp.sum(v * v, axis=axis, keepdims=keepdims))


def matvec(m, v):
    """m v for every row of ``v`` (``(..., d)``) and a small ``(d, d)`` matrix ``m``.

    Written out as d column terms, v_0 m_{:,0} + v_1 m_{:,1} + …: elementwise work that
    XLA fuses with its neighbours. A ``dot`` with an inner dimension of 2 or 3 is a
    separate, slow library call on the CPU (10× the cost of the fusion), and a broadcast
    multiply summed over d becomes a reduction, which XLA:CPU runs as a scalar loop.
    """
    out = v[..., 0:1] * m[:, 0]
    for k in range(1, v.shape[-1]):
        out = out + v[..., k:k + 1] * m[:, k]
    return out


def outer_sum(a, b):
    """sum over rows of a ⊗ b, ``(m, d)`` × ``(m, d)`` → ``(d, d)``, as a fused reduction."""
    return jnp.sum(a[:, :, None] * b[:, None, :], axis=0)


def angular_size(dim: int) -> int:
    """Number of rotational degrees of freedom: 1 in 2D, 3 in 3D."""
    return 1 if dim == 2 else 3


def zeros_angular(n: int, dim: int, dtype):
    """Angular velocity/torque array of the right shape: ``(n,)`` in 2D, ``(n, 3)`` in 3D."""
    return jnp.zeros((n,) if dim == 2 else (n, 3), dtype)


def omega_cross(omega, r):
    """ω × r for angular velocity ``omega`` and vectors ``r`` of shape ``(..., dim)``.

    2D: ``omega`` has shape ``(...)`` (rotation about z) and ω × r = ω (−r_y, r_x).
    """
    if r.shape[-1] == 2:
        return omega[..., None] * jnp.stack([-r[..., 1], r[..., 0]], axis=-1)
    return jnp.cross(omega, r)


def moment(r, f):
    """Moment r × f: a scalar (z component) in 2D, a vector in 3D."""
    if r.shape[-1] == 2:
        return r[..., 0] * f[..., 1] - r[..., 1] * f[..., 0]
    return jnp.cross(r, f)


def project_and_keep_norm(t, n):
    """Rotate a tangential vector onto the plane normal to unit ``n``, keeping its length.

    Used to carry the tangential spring of a contact along when the contact plane
    turns (as YADE's ScGeom rotation and LIGGGHTS' shear-history projection do).
    """
    t_proj = t - jnp.sum(t * n, axis=-1, keepdims=True) * n
    old = safe_norm(t, keepdims=True)
    new = safe_norm(t_proj, keepdims=True)
    scale = jnp.where(new > 0, old / jnp.where(new > 0, new, 1.0), 0.0)
    return t_proj * scale
