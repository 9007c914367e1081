r"""Measurements over a set of contacts: stress, coordination, fabric, anisotropy.

Every function except :func:`rose_histogram` is a pure ``jax.numpy`` function:
jittable, ``vmap``-able, and safe for reverse-mode gradients (masked slots never
reach a ``sqrt(0)`` or a ``0/0``: norms and divisions use the double-``where``
pattern). Padded or inactive slots are handled by masking with
``ContactSet.active``; padded slots carry the index ``n`` (the number of
particles), which ``jax.ops.segment_sum`` drops.

Sign convention: :func:`love_stress` returns the **mechanics sign** (tension
positive). Reported quantities are compression positive; convert with
:func:`jaxdem.measure.conventions.to_compression_positive` (the only place
where the sign changes).

The anisotropy coefficients follow the tensorial stress-force-fabric
decomposition (Rothenburg & Bathurst 1989, Geotechnique 39(4):601-614, for 2D;
Ouadfel & Rothenburg 2001, Mech. Mater. 33:201-221, and Guo & Zhao 2013,
Comput. Geotech. 47:1-15, for 3D), written once for any dimension ``d``
(``< . >`` is the mean over active contacts, ``'`` the deviatoric part):

=========================  ==============================================  =========================
quantity                   tensor                                          2D / 3D factor
=========================  ==============================================  =========================
fabric                     ``a^c = d(d+2)/2 * phi'``, ``phi = <n n>``        4 / 15/2
normal force               ``a^n = d(d+2)/2 * (<f_n n n>/<f_n>)' - a^c``     4 / 15/2
tangential force           ``a^t = (d+2) * sym(<f_t n>/<f_n>)'``             4 / 5
scalar magnitude           ``a = sqrt(a':a' / 2)`` (2D),                    --
                           ``a = sqrt(3/2 a':a')`` (3D)
=========================  ==============================================  =========================

With these definitions the stress-force-fabric relation is exact for a
uniform branch length ``l0`` (compression-positive stress ``s``, ``p = s_kk/d``):

.. math::

   \frac{s'_{ij}}{p} = \frac{2}{d+2}\,(a^c_{ij} + a^n_{ij}) + \frac{d}{d+2}\,a^t_{ij},

i.e. ``s'/p = (a^c + a^n + a^t)/2`` in 2D (Rothenburg & Bathurst) and
``s'/p = 2/5 (a^c + a^n + 3/2 a^t)`` in 3D (Ouadfel & Rothenburg). In 2D the
scalar ``a`` is the Fourier coefficient of ``E(theta) = (1/2pi)(1 + a cos
2(theta - theta_a))``; in 3D it is Guo & Zhao's ``sqrt(3/2 a_ij a_ij)``.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxdem.geometry.contact_set import ContactSet
from jaxdem.measure.conventions import deviatoric_part
from jaxdem.physics.vector import outer_sum, safe_norm, safe_sqrt

__all__ = [
    "ContactSet",
    "love_stress",
    "contact_virial",
    "symmetric_part",
    "contact_counts",
    "coordination_number",
    "coordination_number_without_rattlers",
    "sliding_ratio",
    "fabric_tensor",
    "fabric_anisotropy",
    "normal_force_anisotropy",
    "tangential_force_anisotropy",
    "anisotropy_magnitude",
    "rose_histogram",
    "unbalanced_force_index",
    "void_ratio",
    "cell_volume",
    "stress_volume",
]


# --------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------


def _safe_divide(num, den):
    """``num / den`` where ``den != 0``, else 0 (gradient-safe)."""
    ok = den != 0
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


def _mask(c: ContactSet):
    return c.active.astype(c.normal.dtype)


@jax.jit
def symmetric_part(tensor):
    """Symmetric part ``(t + t^T) / 2``.

    Args:
      tensor: ``(..., d, d)``.

    Returns:
      ``(..., d, d)``.
    """
    return 0.5 * (tensor + jnp.swapaxes(tensor, -1, -2))


# --------------------------------------------------------------------------
# stress
# --------------------------------------------------------------------------


@jax.jit
def love_stress(c: ContactSet, volume):
    r"""Love (virial) stress of a contact set, mechanics sign (tension positive).

    Paper eq. 6, :math:`\sigma_{ij} = \frac{1}{V}\sum_c f^c_i\, l^c_j`, with
    ``l^c`` the branch vector from ``i`` to ``j`` and ``f^c`` the force exerted
    ON particle ``i`` BY particle ``j``:

    .. math::

       f^c = -F_n\,\mathbf n + \mathbf F_t^{(i)}, \qquad
       \sigma = \frac{1}{V}\sum_c f^c \otimes l^c
              = -\frac{1}{V}\sum_c f^c_{i \to j} \otimes l^c,

    where ``f_{i->j} = -f^c`` is the force on ``j`` by ``i``. This is the
    mechanics sign: a repulsive contact (``f^c`` along ``-l``) gives a
    negative, compressive stress; a tensile bond a positive one. The result is
    not symmetrised (the contact sum is symmetric for a balanced packing); use
    :func:`symmetric_part` where needed.

    Args:
      c: contact set, ``m`` slots in ``d`` dimensions.
      volume: scalar, the stress volume ``V`` [m^3] (2D: cell area times the
        out-of-plane thickness, see :func:`stress_volume`).

    Returns:
      ``(d, d)`` stress [Pa], tension positive, ``sigma[a, b] = sum f_a l_b / V``.
    """
    return contact_virial(c) / volume


def contact_virial(c: ContactSet, carries=None):
    r"""The contact sum of Love's formula, :math:`\sum_c f^c \otimes l^c` (N m), ``(d, d)``:
    :func:`love_stress` times the volume (the same signs), over the active contacts, or over the
    slots ``carries`` (bool, ``(S,)``) says carry a force: the step's virial passes the contacts and
    the liquid bridges stretched across a gap, whose pull is part of the stress the grains carry."""
    force_on_i = -c.normal_force[:, None] * c.normal + c.tangential_force
    mask = _mask(c) if carries is None else carries.astype(c.normal.dtype)
    return outer_sum(force_on_i * mask[:, None], c.branch)


# --------------------------------------------------------------------------
# coordination
# --------------------------------------------------------------------------


def _counts(live, i, j, n: int):
    live = live.astype(jnp.int32)
    return jax.ops.segment_sum(live, i, num_segments=n) + jax.ops.segment_sum(
        live, j, num_segments=n
    )


@functools.partial(jax.jit, static_argnames=("n",))
def contact_counts(c: ContactSet, n: int):
    """Number of active contacts of each particle.

    Args:
      c: contact set.
      n: number of particles (static).

    Returns:
      ``(n,)`` int32 counts (each contact counts once for ``i`` and once for ``j``).
    """
    return _counts(c.active, c.i, c.j, n)


@functools.partial(jax.jit, static_argnames=("n",))
def coordination_number(c: ContactSet, n: int):
    """Coordination number ``Z = 2 N_c / N_p`` (rattlers included).

    Args:
      c: contact set.
      n: number of particles ``N_p`` (static).

    Returns:
      scalar ``Z``.
    """
    n_contacts = jnp.sum(c.active)
    return 2.0 * n_contacts.astype(c.normal.dtype) / n


@functools.partial(jax.jit, static_argnames=("n", "dim", "min_contacts"))
def coordination_number_without_rattlers(c: ContactSet, n: int, dim: int, min_contacts: int | None = None):
    """Coordination number excluding rattlers, and the rattler fraction.

    A rattler is a particle with fewer than ``min_contacts`` contacts: ``dim + 1``
    by default (frictionless packings); frictional packings use 2, since a
    frictional sphere can be held by two contacts whose forces lie in their cones. Removing one
    removes its contacts, which may make neighbours rattlers in turn, so the
    removal is repeated (``lax.while_loop``, at most ``n`` passes) until no
    particle changes. Then ``Z_nr = 2 N_c' / N_p'`` over the remaining
    contacts ``N_c'`` and particles ``N_p'`` (0 if none remain).

    Args:
      c: contact set.
      n: number of particles (static).
      dim: spatial dimension (static).
      min_contacts: static threshold; default ``dim + 1``.

    Returns:
      Tuple ``(Z_nr, rattler_fraction)`` of scalars, ``rattler_fraction =
      1 - N_p' / n``.
    """
    threshold = dim + 1 if min_contacts is None else min_contacts
    ext_false = jnp.zeros((1,), dtype=bool)

    def live_contacts(keep):
        keep_ext = jnp.concatenate([keep, ext_false])
        return c.active & keep_ext[c.i] & keep_ext[c.j]

    def cond(state):
        _, changed, it = state
        return changed & (it <= n)

    def body(state):
        keep, _, it = state
        counts = _counts(live_contacts(keep), c.i, c.j, n)
        new_keep = keep & (counts >= threshold)
        return new_keep, jnp.any(new_keep != keep), it + 1

    init = (jnp.ones((n,), dtype=bool), jnp.array(True), jnp.array(0))
    keep, _, _ = jax.lax.while_loop(cond, body, init)
    dtype = c.normal.dtype
    remaining = jnp.sum(keep).astype(dtype)
    n_live = jnp.sum(live_contacts(keep)).astype(dtype)
    z_nr = _safe_divide(2.0 * n_live, remaining)
    return z_nr, 1.0 - remaining / n


# --------------------------------------------------------------------------
# sliding, fabric, anisotropy
# --------------------------------------------------------------------------


@jax.jit
def sliding_ratio(c: ContactSet):
    """Fraction of contacts at the Coulomb limit (SPEC section 4).

    A contact slides when it is active, ``F_n > 0`` and
    ``|F_t| >= (1 - 1e-6) mu F_n``. The ratio is sliding contacts over active
    contacts, 0 when there is no contact.

    Args:
      c: contact set.

    Returns:
      scalar in ``[0, 1]``.
    """
    ft = safe_norm(c.tangential_force)
    fn = c.normal_force
    sliding = c.active & (fn > 0) & (ft >= (1.0 - 1e-6) * c.friction * fn)
    dtype = c.normal.dtype
    return _safe_divide(
        jnp.sum(sliding).astype(dtype), jnp.sum(c.active).astype(dtype)
    )


@jax.jit
def fabric_tensor(c: ContactSet):
    """Fabric tensor ``phi_ij = <n_i n_j>`` over active contacts (trace 1).

    Args:
      c: contact set.

    Returns:
      ``(d, d)`` symmetric tensor; zeros when there is no active contact.
    """
    w = _mask(c)
    total = jnp.einsum("m,ma,mb->ab", w, c.normal, c.normal)
    return _safe_divide(total, jnp.sum(w))


@jax.jit
def anisotropy_magnitude(a):
    """Scalar magnitude of a deviatoric anisotropy tensor.

    2D: ``a = sqrt(a':a' / 2)`` (the Rothenburg-Bathurst Fourier amplitude:
    ``a' = a [[cos 2t, sin 2t], [sin 2t, -cos 2t]]``). 3D: ``a = sqrt(3/2 a':a')``
    (Guo & Zhao 2013). Unsigned; the direction is that of the tensor's
    principal axes.

    Args:
      a: ``(..., d, d)`` tensor, ``d`` in ``{2, 3}``.

    Returns:
      ``(...)`` magnitude.
    """
    d = a.shape[-1]
    if d == 2:
        factor = 0.5
    elif d == 3:
        factor = 1.5
    else:
        raise ValueError(f"anisotropy_magnitude: dimension must be 2 or 3, got {d}")
    dev = deviatoric_part(a)
    # the d x d terms added one by one, in a fixed order: a batched program (an ensemble) then gives
    # the single run's value bit for bit, whichever reduction the XLA backend would emit for a sum
    square = dev * dev
    total = square[..., 0, 0]
    for i in range(d):
        for j in range(d):
            if i or j:
                total = total + square[..., i, j]
    return safe_sqrt(factor * total)


def _fabric_factor(d: int) -> float:
    # <n_i n_j n_k n_l> over the unit sphere = (d_ij d_kl + d_ik d_jl + d_il d_jk) / (d (d+2))
    return d * (d + 2) / 2.0


@jax.jit
def fabric_anisotropy(c: ContactSet):
    r"""Contact-normal (fabric) anisotropy ``a^c``.

    Defined by :math:`E(\mathbf n) = \frac{1}{S_d}(1 + a^c_{ij} n_i n_j)`
    (``S_d = 2 pi`` in 2D, ``4 pi`` in 3D), which gives
    :math:`a^c_{ij} = \frac{d(d+2)}{2}\,\phi'_{ij}`: ``4 phi'`` in 2D
    (Rothenburg & Bathurst 1989) and ``15/2 phi'`` in 3D (Ouadfel & Rothenburg
    2001; Guo & Zhao 2013), ``phi`` from :func:`fabric_tensor`. In 2D the
    scalar equals ``a`` of ``E(theta) = (1 + a cos 2(theta - theta_a))/(2 pi)``.

    Args:
      c: contact set.

    Returns:
      Tuple ``(a_c, magnitude)``: ``(d, d)`` deviatoric tensor and scalar
      (:func:`anisotropy_magnitude`).
    """
    d = c.normal.shape[-1]
    a_c = _fabric_factor(d) * deviatoric_part(fabric_tensor(c))
    return a_c, anisotropy_magnitude(a_c)


@jax.jit
def normal_force_anisotropy(c: ContactSet):
    r"""Normal-force anisotropy ``a^n``.

    .. math::

       F^n_{ij} = \frac{\langle f_n n_i n_j\rangle}{\langle f_n\rangle},
       \qquad a^n_{ij} = \frac{d(d+2)}{2}\,F^{n\prime}_{ij} - a^c_{ij}.

    This is the additive (first-order) form of Rothenburg & Bathurst (1989) /
    Ouadfel & Rothenburg (2001) for the directional mean normal force
    ``f_n(n) = <f_n>(1 + a^n_ij n_i n_j)``; it is exact when the normals are
    isotropic and makes the stress-force-fabric relation of the module
    docstring exact.

    Args:
      c: contact set.

    Returns:
      Tuple ``(a_n, magnitude)``; zeros when no force is carried.
    """
    d = c.normal.shape[-1]
    w = _mask(c)
    fn = c.normal_force * w
    fnnn = jnp.einsum("m,ma,mb->ab", fn, c.normal, c.normal)
    f_n = _safe_divide(fnnn, jnp.sum(fn))
    a_c, _ = fabric_anisotropy(c)
    a_n = jnp.where(jnp.sum(fn) > 0, _fabric_factor(d) * deviatoric_part(f_n) - a_c, 0.0)
    return a_n, anisotropy_magnitude(a_n)


@jax.jit
def tangential_force_anisotropy(c: ContactSet):
    r"""Tangential-force anisotropy ``a^t``.

    With ``f_t`` the tangential force exerted on ``j`` by ``i`` (i.e.
    ``-c.tangential_force``, so that the total force on ``j`` is
    ``f_n n + f_t``):

    .. math::

       F^t_{ij} = \frac{\langle f_{t,i}\, n_j\rangle}{\langle f_n\rangle},
       \qquad a^t_{ij} = (d + 2)\, \mathrm{sym}(F^t)'_{ij},

    i.e. ``4`` in 2D and ``5 = 15/3`` in 3D (Guo & Zhao 2013). For the
    directional mean ``f_t(n) = <f_n>(a^t_ik n_k - (a^t_kl n_k n_l) n_i)``
    (Ouadfel & Rothenburg 2001; in 2D ``-<f_n> a_t sin 2(theta - theta_t)``,
    Rothenburg & Bathurst 1989) with isotropic normals this recovers ``a^t``
    exactly.

    Args:
      c: contact set.

    Returns:
      Tuple ``(a_t, magnitude)``; zeros when no force is carried.
    """
    d = c.normal.shape[-1]
    w = _mask(c)
    ft_on_j = -c.tangential_force * w[:, None]
    ftn = symmetric_part(jnp.einsum("ma,mb->ab", ft_on_j, c.normal))
    f_t = _safe_divide(ftn, jnp.sum(c.normal_force * w))
    a_t = (d + 2.0) * deviatoric_part(f_t)
    return a_t, anisotropy_magnitude(a_t)


def rose_histogram(normals, active, bins: int, dim: int):
    """Orientation histogram of contact normals (host-side numpy).

    ``n`` and ``-n`` are identified.

    * 2D: orientation ``theta = atan2(n_y, n_x) mod pi`` in ``[0, pi)``;
      ``density`` is a probability density per radian (isotropic: ``1/pi``).
    * 3D: angle ``theta = arccos(|n_x|)`` between the normal and axis 1, in
      ``[0, pi/2]``; counts are divided by the solid angle of each band on the
      half sphere, ``2 pi (cos theta_k - cos theta_{k+1})``, so ``density`` is
      per steradian and an isotropic set is flat at ``1/(2 pi)``.

    Args:
      normals: ``(m, dim)`` unit normals (numpy or jax).
      active: ``(m,)`` bool mask.
      bins: number of bins.
      dim: 2 or 3, must match ``normals.shape[1]``.

    Returns:
      Tuple ``(bin_edges (bins + 1,), density (bins,))`` numpy float64 (radians;
      density all zero when there is no active contact).
    """
    normals = np.asarray(normals, dtype=np.float64)
    active = np.asarray(active, dtype=bool)
    if normals.ndim != 2 or normals.shape[1] != dim:
        raise ValueError(f"rose_histogram: normals must be (m, {dim}), got {normals.shape}")
    if dim not in (2, 3):
        raise ValueError(f"rose_histogram: dim must be 2 or 3, got {dim}")
    nrm = normals[active]
    total = nrm.shape[0]
    if dim == 2:
        edges = np.linspace(0.0, np.pi, bins + 1)
        theta = np.mod(np.arctan2(nrm[:, 1], nrm[:, 0]), np.pi)
        counts, _ = np.histogram(theta, bins=edges)
        measure = np.diff(edges)
    else:
        edges = np.linspace(0.0, np.pi / 2.0, bins + 1)
        theta = np.arccos(np.clip(np.abs(nrm[:, 0]), 0.0, 1.0))
        counts, _ = np.histogram(theta, bins=edges)
        measure = 2.0 * np.pi * (np.cos(edges[:-1]) - np.cos(edges[1:]))
    if total == 0:
        return edges, np.zeros(bins)
    return edges, counts / (total * measure)


# --------------------------------------------------------------------------
# quasi-static index, void ratio, volumes
# --------------------------------------------------------------------------


@jax.jit
def unbalanced_force_index(net_force, c: ContactSet):
    """Unbalanced-force index (paper section 2: must stay below 1 %).

    ``mean_p |F_p| / mean_c F_n``: mean magnitude of the resultant force over
    all ``n`` particles (rattlers included) divided by the mean normal force
    over active contacts. Returns 0 when both are 0, ``inf`` when forces are
    unbalanced but no contact carries load.

    Args:
      net_force: ``(n, d)`` resultant force on each particle [N].
      c: contact set.

    Returns:
      scalar.
    """
    num = jnp.mean(safe_norm(net_force))
    w = _mask(c)
    den = _safe_divide(jnp.sum(c.normal_force * w), jnp.sum(w))
    ratio = _safe_divide(num, den)
    return jnp.where((den == 0) & (num > 0), jnp.inf, ratio)


@functools.partial(jax.jit, static_argnames=("dim",))
def void_ratio(radius, cell_volume, dim: int, thickness=None):
    """Void ratio ``e = (V - V_s) / V_s`` (SPEC section 4).

    * 3D: ``V_s = sum 4/3 pi r^3``, ``cell_volume`` the cell volume.
    * 2D: the solids are the discs through the sphere centres,
      ``A_s = sum pi r^2``. If ``thickness`` is None, ``cell_volume`` is the
      cell **area**; otherwise it is the stress volume ``area * thickness``
      and ``V_s = A_s * thickness`` (the thickness cancels).

    Args:
      radius: ``(n,)`` radii [m].
      cell_volume: scalar cell volume [m^3] (2D: area [m^2], or area times
        ``thickness``).
      dim: 2 or 3 (static).
      thickness: optional 2D out-of-plane thickness [m]; ignored in 3D.

    Returns:
      scalar void ratio.
    """
    radius = jnp.asarray(radius)
    if dim == 3:
        solids = jnp.sum(4.0 / 3.0 * math.pi * radius**3)
    elif dim == 2:
        solids = jnp.sum(math.pi * radius**2)
        if thickness is not None:
            solids = solids * thickness
    else:
        raise ValueError(f"void_ratio: dim must be 2 or 3, got {dim}")
    return (cell_volume - solids) / solids


@jax.jit
def cell_volume(box):
    """Volume (3D) or area (2D) of a periodic cell, ``|det box|``.

    Args:
      box: ``(d, d)`` cell matrix (rows are the cell vectors) [m].

    Returns:
      scalar [m^d].
    """
    return jnp.abs(jnp.linalg.det(jnp.asarray(box)))


@functools.partial(jax.jit, static_argnames=("dim",))
def stress_volume(box, dim: int, thickness=None):
    """Volume ``V`` entering Love's formula (SPEC section 2).

    3D: ``|det box|``. 2D: ``|det box| * thickness`` (the out-of-plane
    thickness, by default chosen by the caller as the mean particle diameter).

    Args:
      box: ``(dim, dim)`` cell matrix [m].
      dim: 2 or 3 (static).
      thickness: 2D out-of-plane thickness [m]; required in 2D, ignored in 3D.

    Returns:
      scalar [m^3].

    Raises:
      ValueError: on a bad ``dim``, a box of the wrong shape, or a missing
        thickness in 2D.
    """
    box = jnp.asarray(box)
    if box.shape != (dim, dim):
        raise ValueError(f"stress_volume: box must be ({dim}, {dim}), got {box.shape}")
    if dim == 3:
        return cell_volume(box)
    if dim == 2:
        if thickness is None:
            raise ValueError("stress_volume: a 2D stress volume needs thickness (m)")
        return cell_volume(box) * thickness
    raise ValueError(f"stress_volume: dim must be 2 or 3, got {dim}")
