r"""The sphere–sphere pass as two compiled CPU loops (one XLA FFI call, written with Numba).

:func:`jaxdem.engine.forces._pair_sums` is the reference: array-wise ``jax.numpy``,
differentiable, and what runs on a GPU. On the CPU, XLA evaluates that pass as a chain
of separate loops and recomputes parts of the contact law in each consumer (it has no
multi-output loop fusion there); about 2.7 ms of a 3.1 ms step on the 8,000-sphere
benchmark lattice. This module does the same arithmetic in two plain loops over the
neighbor slots and the particles, the way LIGGGHTS or YADE write a pair style:

1. per slot: minimum-image branch, overlap, and for contacts the normal force, the
   rotated and incremented tangential spring and its Coulomb limit (the law of
   :mod:`jaxdem.physics.contact`, written out for one contact). It runs as vector loops
   over blocks of :data:`BLOCK` slots: the law is written without branches (inactive
   slots select zeros) and stores into a block on the stack, which the compiler knows
   no input overlaps, so it gathers the particle data into SIMD lanes (AVX2/AVX-512 on
   x86, at the CPU's full width: :func:`_wide_vectors`); a second loop copies the block
   out: the new tangential force, and a packed row per slot of what loop 2 sums (the
   force on i, n × F_t and δ/2: one cache line in 3D float64, :func:`packed_width`; a call
   that writes the contact set has no packed rows: its loop 2 forms the same terms from the
   contact set, :func:`particle_pass_contacts`, so that a record's call does not hold both), and
   with rolling resistance (:data:`FLAG_ROLLING`) the new rolling moment of the slot, with
   liquid bridges (:data:`FLAG_CAPILLARY`) whether its bridge holds (its pull is in the
   slot's normal force, across a gap too).
   The per-slot contact set (branch, normal, normal force, overlap), which records and
   fabric measures read, is copied out only when asked for (:data:`FLAG_CONTACTS`); a time
   step asks for the sums, and for the contact virial Σ f ⊗ l when a servo needs the
   stress (:data:`FLAG_VIRIAL`, summed per block of slots so that the result does not
   depend on the number of threads). The feature switches are a compile-time constant
   (``flags``; one species is a flag too), so every feature set is its own compiled loop
   (:func:`slot_piece`, with :func:`slot_pass` folded for the feature set: :func:`folded_source`;
   about 4–6 s of Numba compiling the first time a feature set runs on a machine, cached
   afterwards; the threads, loop 2 and the virial's sum, :func:`both_passes`, are compiled once
   per floating type and call a feature set's loop through its address).
   What is asked for is not a feature: it is read at run time
   (:data:`ASKED`, the ``control`` operand), and only decides which blocks are copied out, so
   the step and the records of one scene run one compiled loop;
2. per particle: the force and moment sums over its slots (the slot map of
   :func:`jaxdem.space.neighbors.slot_map`), so no two threads write one particle,
   reading one packed row per slot (and its rolling moment). (Vectorising this loop as
   well, over 64 particles at a time, was slower: 0.47 against 0.31 ms on the bench
   lattice, since it gathers every entry of the slot map's rows.)

The new tangential forces are written over the history operand (an input-output alias),
and the new rolling moments over theirs, so the step carries one buffer of each and never
copies it. Padded slots are not
written: their history is zero (every rebuild leaves it so, and every pass keeps it).

It is called from the jitted step through ``jax.ffi.ffi_call`` (a typed XLA FFI
handler, compiled by Numba to a C function), so it stays inside the ``lax.scan`` with
no host round trip. The call's operands (order, dtypes, shapes) are listed once, in
:data:`INPUTS`, :data:`OUTPUTS` and :data:`CONTACT_OUTPUTS`, which the call site, the
handler and the loops' unpacking all follow. Gradients are not lost: :func:`jaxdem.engine.forces._fused_sums`
wraps it in a ``custom_jvp`` whose tangent rule is the forward-mode derivative of the ``jax.numpy`` pass, so
``grad``/``jvp`` give exactly the reference path's derivatives. The two paths agree to
round-off, which ``tests/test_engine_fused.py`` checks feature by feature.

Used on the CPU when ``run.pair_kernel`` is ``"auto"`` (the default) or ``"fused"``;
``"xla"`` keeps the reference path everywhere.
"""
from __future__ import annotations

import ast
import contextlib
import ctypes
import hashlib
import importlib.util
import inspect
import math
import os
import sys
import textwrap
from pathlib import Path
from typing import NamedTuple

import numpy as np

import jax
import jax.numpy as jnp

from jaxdem.geometry.contact_set import ContactSet
from jaxdem.physics.capillary import TAPER
from jaxdem.physics.contact import NormalLaw

try:  # numba is a dependency; the reference path still works without it
    import numba
    from numba import carray, cfunc, literally, njit, prange, types
    from numba.core import cgutils
    from numba.extending import intrinsic, overload
    from llvmlite import ir as llvm_ir

    HAVE_NUMBA = True
    # Numba's TBB layer hangs when XLA's threads call a parallel loop (a new caller thread
    # waits forever in TBB's scheduler observer); OpenMP, or Numba's own work queue where
    # libgomp is absent (always available), do not
    numba.config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]   # tbb last: never reached
except ImportError:  # pragma: no cover - exercised only on installs without numba
    HAVE_NUMBA = False

#: Bits of ``flags``: the static features the loops branch on. Loop 1 is compiled for
#: each value (the branches fold away); loop 2 reads them at run time.
FLAG_HERTZ, FLAG_DAMPED, FLAG_TANGENTIAL, FLAG_ROTATION, FLAG_DEFORMING, FLAG_PERIODIC, FLAG_3D = (
    1, 2, 4, 8, 16, 32, 64)
#: One species: the pair parameters are scalars (no per-slot species lookups).
FLAG_ONE_SPECIES = 128
#: Write the per-slot contact set (branch, normal, normal force, overlap): what records and
#: fabric measures read. A time step needs only the sums, and the virial when the cell deforms.
FLAG_CONTACTS = 256
#: Sum the contact virial Σ f ⊗ l (for the servo's Love stress).
FLAG_VIRIAL = 512
#: The bits of a call's ``flags`` that say what is asked for, not which features run: they
#: travel at run time (the ``control`` operand), and the compiled loops are keyed on the rest.
ASKED = FLAG_CONTACTS | FLAG_VIRIAL
#: Rolling resistance: the elastic–plastic rolling spring of :func:`jaxdem.physics.contact.rolling_moment`,
#: with its own history (``roll_hist``, overwritten by ``mr_out``) and its own moment sum.
FLAG_ROLLING = 1024
#: Pendular liquid bridges (:mod:`jaxdem.physics.capillary`): the bridge of each slot (its own
#: history, ``bridge_hist``, overwritten by ``bridge_out``) and its attraction in the normal force;
#: with :data:`FLAG_RABINOVICH` Rabinovich et al.'s closed form, else Willett et al.'s.
FLAG_CAPILLARY = 2048
FLAG_RABINOVICH = 4096

#: Slots per vector block of loop 1, and the rows of its stack block (one per output column).
BLOCK = 64
(_BX, _BY, _BZ, _NX, _NY, _NZ, _OVERLAP, _FN, _TX, _TY, _TZ,
 _FX, _FY, _FZ, _MX, _MY, _MZ, _HALF, _RX, _RY, _RZ, _BRIDGE) = range(22)
_SCRATCH = 22 * BLOCK


#: Columns of a slot's row of the packed sums buffer by dimension (index 2 or 3), which loop 1
#: writes and loop 2 reads: f (dim), n × F_t (1 or 3), δ/2, padded to 4 doubles in 2D and 8
#: (a cache line in float64) in 3D, so each particle's gather of a slot touches one line.
_PACKED_WIDTH = (0, 0, 4, 8)


def packed_width(dim: int) -> int:
    """Columns of a slot's row of the packed sums buffer (see :data:`_PACKED_WIDTH`)."""
    return _PACKED_WIDTH[dim]

_TARGET = "jaxdem_fused_pairs_{}_{}"


class Operand(NamedTuple):
    """One array of the FFI call: ``name`` is the name :func:`slot_piece` unpacks it into,
    ``dtype`` is ``"int32"`` or ``"real"`` (the scene's floating type), ``shape`` is written in
    the sizes of :func:`_sizes` (names) and plain numbers."""

    name: str
    dtype: str
    shape: tuple


#: The kernel's operands, written once. Their order is the order XLA passes the buffers in:
#: :func:`fused_pair_sums` builds the call's operands and result types from these tables (and
#: checks every operand's shape against them while tracing), the compiled handler is written
#: from them (:func:`handler_source`: buffer k of the call frame as the array of entry k, its
#: dtype from here, its shape from XLA's buffer) and hands the arrays on in this order to
#: :func:`both_passes`, whose unpacking of them is checked against the names when this
#: module loads (:func:`check_operand_tables`).
INPUTS = (
    Operand("control", "int32", (4,)),                # pieces each loop is cut into (threads), contact set, virial, flags
    Operand("idx", "int32", (2, "capacity")),         # the pair list: i, j per slot (n in padding)
    Operand("pos", "real", ("n", "dim")),             # fractional in a periodic cell
    Operand("vel", "real", ("n", "dim")),
    Operand("omega", "real", ("n", "angular")),
    Operand("box", "real", ("dim", "dim")),
    Operand("lgrad", "real", ("dim", "dim")),         # the cell's velocity gradient L
    Operand("radius", "real", ("n",)),
    Operand("mass", "real", ("n",)),
    Operand("species", "int32", ("n",)),
    Operand("e_star", "real", ("species2",)),         # the pair table, row-major (S × S)
    Operand("damping", "real", ("species2",)),
    Operand("friction", "real", ("species2",)),
    Operand("kratio", "real", ("species2",)),
    Operand("rolling_mu", "real", ("species2",)),     # μ_r (read with FLAG_ROLLING only)
    Operand("share", "real", ("wet",)),               # each grain's liquid per bridge (FLAG_CAPILLARY)
    Operand("scalars", "real", (4,)),                 # linear stiffness, dt, γ cos θ, θ
    Operand("history", "real", ("capacity", "dim")),  # overwritten by ft_out (an alias)
    Operand("roll_hist", "real", ("rolling", "angular")),  # rolling moments, overwritten by mr_out
    Operand("bridge_hist", "real", ("bridges", 1)),   # 1 where a liquid bridge holds, overwritten by bridge_out
    Operand("slots", "int32", ("n", "width")),        # the slot map
)
#: Results of every call.
OUTPUTS = (
    Operand("ft_out", "real", ("capacity", "dim")),   # the new tangential forces (history)
    Operand("force", "real", ("n", "dim")),
    Operand("torque", "real", ("n", "angular")),
    Operand("packed", "real", ("packed_rows", "packed")),   # loop 1 → loop 2 (scratch; one row with the contact set)
    Operand("virial", "real", ("dim2",)),
    Operand("mr_out", "real", ("rolling", "angular")),   # the new rolling moments (one row without rolling)
    Operand("bridge_out", "real", ("bridges", 1)),       # the new liquid bridges (one row when dry)
)
#: Results of a call with :data:`FLAG_CONTACTS` (the per-slot contact set), after
#: :data:`OUTPUTS`; without it the kernel gets empty arrays in their place (the handler reads
#: which from ``control``).
CONTACT_OUTPUTS = (
    Operand("branch", "real", ("capacity", "dim")),
    Operand("normal", "real", ("capacity", "dim")),
    Operand("fn_out", "real", ("capacity",)),
    Operand("over_out", "real", ("capacity",)),
)
#: Inputs and outputs that share one buffer: the new tangential forces overwrite the history,
#: the new rolling moments theirs.
ALIASES = {[op.name for op in INPUTS].index(a): [op.name for op in OUTPUTS].index(b)
           for a, b in (("history", "ft_out"), ("roll_hist", "mr_out"), ("bridge_hist", "bridge_out"))}


def _sizes(n: int, dim: int, capacity: int, width: int, n_species: int, rolling: bool = False,
           capillary: bool = False, contact_set: bool = False) -> dict:
    """The sizes operand shapes are written in (``rolling``: rows of the rolling history, the
    capacity with rolling resistance, else 1, a placeholder the loops never read; ``bridges`` and
    ``wet`` alike: the capacity and n with liquid bridges, else 1; ``packed_rows``: the capacity,
    or 1 for a call that writes the contact set, whose loop 2 reads that instead)."""
    return dict(n=n, dim=dim, angular=1 if dim == 2 else 3, capacity=capacity, width=width,
                species2=n_species * n_species, packed=packed_width(dim), dim2=dim * dim,
                packed_rows=1 if contact_set else capacity,
                rolling=capacity if rolling else 1, bridges=capacity if capillary else 1, wet=n if capillary else 1)


def _shape(op: Operand, sizes: dict) -> tuple:
    return tuple(sizes[s] if isinstance(s, str) else s for s in op.shape)


def _dtype_of(op: Operand, real):
    return jnp.int32 if op.dtype == "int32" else real


def available() -> bool:
    """Whether the fused pass can run here (Numba importable)."""
    return HAVE_NUMBA


if HAVE_NUMBA:

    @intrinsic
    def _stack(typingctx, count, like):
        """A scratch block of ``count`` (a constant) floats on the stack, of the floating type of
        the array ``like``. The compiler knows that no argument array can overlap it, which is
        what lets it vectorise a loop that gathers from the particle arrays and stores into the
        block."""
        if not isinstance(count, types.IntegerLiteral):
            return None
        real = like.dtype

        def codegen(context, builder, signature, args):
            return cgutils.alloca_once(builder, context.get_value_type(real), size=count.literal_value)
        return types.CPointer(real)(count, like), codegen

    def _real(value, like):
        """``value`` in the floating type of the array ``like`` (compiled: see the overload)."""
        raise NotImplementedError("compiled only")

    @overload(_real, inline="always")
    def _real_overload(value, like):
        """Every constant of the loops is cast to the scene's floating type, so that float32
        scenes compute in float32 (a float64 literal would promote each operation it meets);
        for float64 the cast is the identity."""
        kind = like.dtype
        return lambda value, like: kind(value)

    @intrinsic
    def _wide_vectors(typingctx):
        """Let the compiler vectorise the calling function at the CPU's full width: LLVM's
        tuning for recent x86 CPUs with AVX-512 otherwise keeps to 256-bit vectors. Called in
        loop 1 and in the parallel body it is inlined into (with the attribute on loop 1 alone
        the parallel pass showed no gain). Harmless where the CPU has no 512-bit vectors.
        (llvmlite does not list string attributes, hence the set.add.)"""
        def codegen(context, builder, signature, args):
            set.add(builder.function.attributes, '"prefer-vector-width"="512"')
            return context.get_dummy_value()
        return types.none(), codegen

    @njit(boundscheck=False, error_model="numpy", cache=True, nogil=True)
    def slot_pass(flags, contacts, want_virial, lo, hi, idx, pos, vel, omega, box, lgrad, radius, mass, species, e_star, damping, friction,
                  kratio, rolling_mu, share, lin_k, dt, gamma_cos, contact_angle, history, roll_hist, bridge_hist,
                  ft_out, mr_out, bridge_out, packed, virial, branch, normal, fn_out, over_out):
        """Loop 1 over the slots ``lo ≤ s < hi`` (``lo`` a multiple of :data:`BLOCK`); the
        outputs ``ft_out``, ``packed`` and the contact set are indexed by s − lo, ``virial``
        by the global block number (a block's Σ f ⊗ l, row-major). Arrays are C-ordered;
        angular arrays are ``(n, a)`` with a = 1 in 2D. ``flags`` is a compile-time constant
        (one specialisation per feature set, compiled from this source folded for its switches:
        :func:`folded_source`), so the branches below fold away and each
        block of :data:`BLOCK` slots runs as one vector loop: gathers, the contact law
        written branch-free (inactive and padded slots select zeros), stores into a stack
        block; a second loop copies the block out. ``contacts`` and ``want_virial`` (what is
        asked for) are read at run time, once per block: the vector loop always stores the
        contact set into the stack block, and the block's contact set and virial are copied
        out and summed only when asked for."""
        hertz = (flags & FLAG_HERTZ) != 0
        damped = (flags & FLAG_DAMPED) != 0
        tangential = (flags & FLAG_TANGENTIAL) != 0
        rotation = (flags & FLAG_ROTATION) != 0
        deforming = (flags & FLAG_DEFORMING) != 0
        periodic = (flags & FLAG_PERIODIC) != 0
        three = (flags & FLAG_3D) != 0
        one_species = (flags & FLAG_ONE_SPECIES) != 0
        rolling = (flags & FLAG_ROLLING) != 0     # implies tangential and rotation (Features checks it)
        capillary = (flags & FLAG_CAPILLARY) != 0
        rabinovich = (flags & FLAG_RABINOVICH) != 0
        moments = tangential and rotation
        _wide_vectors()
        # the constants in the scene's floating type (math.sqrt would return float64: np.sqrt)
        zero, one, half, two = _real(0.0, pos), _real(1.0, pos), _real(0.5, pos), _real(2.0, pos)
        four_thirds, three_halves, nine_quarters = _real(4.0 / 3.0, pos), _real(1.5, pos), _real(2.25, pos)
        two_pi, three_r, pi = _real(2.0 * math.pi, pos), _real(3.0, pos), _real(math.pi, pos)
        willett_1, willett_2, taper = _real(2.1, pos), _real(10.0, pos), _real(TAPER, pos)
        n = pos.shape[0]
        d = 3 if three else 2
        mcol = d                      # columns of packed: f, then n × F_t, then δ/2
        hcol = d + (3 if three else 1)
        n_species = int(math.sqrt(e_star.shape[0]) + 0.5)
        out = carray(_stack(_SCRATCH, pos), (_SCRATCH,))
        b00, b01, b10, b11 = box[0, 0], box[0, 1], box[1, 0], box[1, 1]
        l00, l01, l10, l11 = lgrad[0, 0], lgrad[0, 1], lgrad[1, 0], lgrad[1, 1]
        b02 = b12 = b20 = b21 = b22 = l02 = l12 = l20 = l21 = l22 = zero
        if three:
            b02, b12, b20, b21, b22 = box[0, 2], box[1, 2], box[2, 0], box[2, 1], box[2, 2]
            l02, l12, l20, l21, l22 = lgrad[0, 2], lgrad[1, 2], lgrad[2, 0], lgrad[2, 1], lgrad[2, 2]
        for first in range(lo, hi, BLOCK):
            m = min(BLOCK, hi - first)
            for b in range(m):
                slot = first + b
                valid = idx[0, slot] < n
                i = idx[0, slot] if valid else 0
                j = idx[1, slot] if valid else 0
                dx = pos[j, 0] - pos[i, 0]
                dy = pos[j, 1] - pos[i, 1]
                dz = pos[j, 2] - pos[i, 2] if three else zero
                if periodic:   # minimum image in fractional coordinates, then B s
                    dx -= np.rint(dx)
                    dy -= np.rint(dy)
                    dz -= np.rint(dz)
                    bx = b00 * dx + b01 * dy + b02 * dz
                    by = b10 * dx + b11 * dy + b12 * dz
                    bz = b20 * dx + b21 * dy + b22 * dz
                else:
                    bx, by, bz = dx, dy, dz
                dist2 = bx * bx + by * by + bz * bz
                dist = np.sqrt(dist2 if dist2 > 0 else one) if dist2 > 0 else zero
                inv = one / dist if dist > 0 else one
                nx, ny, nz = bx * inv, by * inv, bz * inv
                ri, rj = radius[i], radius[j]
                overlap = ri + rj - dist
                on = valid and overlap > 0
                depth = overlap if on else zero
                q = 0 if one_species else species[i] * n_species + species[j]
                r_star = ri * rj / (ri + rj)
                vx = vel[i, 0] - vel[j, 0]
                vy = vel[i, 1] - vel[j, 1]
                vz = vel[i, 2] - vel[j, 2] if three else zero
                if deforming:   # homogeneous part of the velocity: L (x_i − x_j)
                    vx -= l00 * bx + l01 * by + l02 * bz
                    vy -= l10 * bx + l11 * by + l12 * bz
                    vz -= l20 * bx + l21 * by + l22 * bz
                rate = vx * nx + vy * ny + vz * nz
                root = np.sqrt(depth)
                if hertz:
                    k = four_thirds * e_star[q] * np.sqrt(r_star)
                    fn = k * (depth * root)
                    kt_el = three_halves * k * root
                else:
                    k = lin_k if lin_k > 0 else two * e_star[q] * r_star
                    fn = k * depth
                    kt_el = k
                if damped:
                    mi, mj = mass[i], mass[j]
                    shape = np.sqrt(root) if hertz else one
                    fn = max(fn + damping[q] * np.sqrt(mi * mj / (mi + mj) * k) * shape * rate, zero)
                fn = fn if on else zero
                tx, ty, tz = zero, zero, zero
                if tangential:
                    cx, cy, cz = vx, vy, vz
                    if rotation:   # ω × (lever n) at both ends, levers R − δ/2
                        li, lj = ri - half * depth, rj - half * depth
                        if three:
                            sx = li * omega[i, 0] + lj * omega[j, 0]
                            sy = li * omega[i, 1] + lj * omega[j, 1]
                            sz = li * omega[i, 2] + lj * omega[j, 2]
                            cx += sy * nz - sz * ny
                            cy += sz * nx - sx * nz
                            cz += sx * ny - sy * nx
                        else:
                            w = li * omega[i, 0] + lj * omega[j, 0]
                            cx -= w * ny
                            cy += w * nx
                    vn = cx * nx + cy * ny + cz * nz
                    hx, hy = history[slot, 0], history[slot, 1]
                    hz = history[slot, 2] if three else zero
                    hn = hx * nx + hy * ny + hz * nz
                    px, py, pz = hx - hn * nx, hy - hn * ny, hz - hn * nz
                    old2 = hx * hx + hy * hy + hz * hz
                    new2 = px * px + py * py + pz * pz
                    # rotate onto the contact plane keeping |F_t| (the quotient guarded for new2 = 0)
                    keep = np.sqrt(old2 / (new2 if new2 > 0 else one)) if new2 > 0 else zero
                    ktdt = kratio[q] * kt_el * dt
                    tx = px * keep - ktdt * (cx - vn * nx)
                    ty = py * keep - ktdt * (cy - vn * ny)
                    tz = pz * keep - ktdt * (cz - vn * nz)
                    size2 = tx * tx + ty * ty + tz * tz
                    limit = friction[q] * fn
                    scale = limit / np.sqrt(size2 if size2 > 0 else one) if size2 > 0 else one
                    scale = scale if size2 >= limit * limit else one   # the Coulomb slider
                    tx = tx * scale if on else zero
                    ty = ty * scale if on else zero
                    tz = tz * scale if on else zero
                if rolling:   # M_r ← rotate(M_r) − k_r Δθ_r, capped at μ_r R* F_n; k_r = 2.25 k_n μ_r² R*²
                    mur = rolling_mu[q]
                    krdt = nine_quarters * kt_el * mur * mur * r_star * r_star * dt
                    if three:   # Δθ_r without its twisting part, the old moment turned onto the contact plane
                        wx = omega[i, 0] - omega[j, 0]
                        wy = omega[i, 1] - omega[j, 1]
                        wz = omega[i, 2] - omega[j, 2]
                        wn = wx * nx + wy * ny + wz * nz
                        wx, wy, wz = wx - wn * nx, wy - wn * ny, wz - wn * nz
                        gx, gy, gz = roll_hist[slot, 0], roll_hist[slot, 1], roll_hist[slot, 2]
                        gn = gx * nx + gy * ny + gz * nz
                        qx, qy, qz = gx - gn * nx, gy - gn * ny, gz - gn * nz
                        old2 = gx * gx + gy * gy + gz * gz
                        new2 = qx * qx + qy * qy + qz * qz
                        turn = np.sqrt(old2 / (new2 if new2 > 0 else one)) if new2 > 0 else zero
                        ux, uy, uz = qx * turn - krdt * wx, qy * turn - krdt * wy, qz * turn - krdt * wz
                    else:       # scalars about z
                        ux, uy = zero, zero
                        uz = roll_hist[slot, 0] - krdt * (omega[i, 0] - omega[j, 0])
                    size2 = ux * ux + uy * uy + uz * uz
                    cap = mur * r_star * fn
                    cut = cap / np.sqrt(size2 if size2 > 0 else one) if size2 > 0 else one
                    cut = cut if size2 > cap * cap else one
                    out[_RX * BLOCK + b] = ux * cut if on else zero
                    out[_RY * BLOCK + b] = uy * cut if on else zero
                    out[_RZ * BLOCK + b] = uz * cut if on else zero
                net = fn
                if capillary:   # a liquid bridge (jaxdem.physics.capillary.bridge), written out for one slot
                    gap = -overlap
                    vol = share[i] + share[j]
                    s_c = (one + half * contact_angle) * np.cbrt(vol)
                    exists = valid and (gap <= zero or (bridge_hist[slot, 0] > zero and gap < s_c))
                    sep = gap if gap > zero else zero
                    rad = two * r_star                      # the Derjaguin radius 2 R1 R2 / (R1 + R2)
                    attraction = two_pi * rad * gamma_cos   # at contact
                    if rabinovich:
                        sep_safe = sep if sep > zero else one
                        d_sp = half * sep_safe * (-one + np.sqrt(one + two * vol / (pi * rad * sep_safe * sep_safe)))
                        attraction = attraction / (one + sep_safe / (two * d_sp)) if sep > zero else attraction
                    else:
                        s_plus = half * sep * np.sqrt(rad / vol)
                        attraction = attraction / (one + willett_1 * s_plus + willett_2 * s_plus * s_plus)
                    t = (s_c - gap) / (taper * s_c)
                    t = zero if t < zero else (one if t > one else t)
                    net = fn - attraction * (t * t * (three_r - two * t)) if exists else fn
                    out[_BRIDGE * BLOCK + b] = one if exists else zero
                out[_BX * BLOCK + b] = bx if valid else zero   # the contact set: copied out if asked for
                out[_BY * BLOCK + b] = by if valid else zero
                out[_BZ * BLOCK + b] = bz if valid else zero
                out[_NX * BLOCK + b] = nx if valid else zero
                out[_NY * BLOCK + b] = ny if valid else zero
                out[_NZ * BLOCK + b] = nz if valid else zero
                out[_OVERLAP * BLOCK + b] = overlap if valid else zero
                out[_FN * BLOCK + b] = net
                out[_TX * BLOCK + b] = tx
                out[_TY * BLOCK + b] = ty
                out[_TZ * BLOCK + b] = tz
                # what loop 2 sums: the force on i, and for the moments n × F_t and δ/2
                # (the moment on either end is (R_p − δ/2) n × F_t)
                out[_FX * BLOCK + b] = tx - net * nx
                out[_FY * BLOCK + b] = ty - net * ny
                out[_FZ * BLOCK + b] = tz - net * nz
                if moments:
                    out[_MX * BLOCK + b] = ny * tz - nz * ty
                    out[_MY * BLOCK + b] = nz * tx - nx * tz
                    out[_MZ * BLOCK + b] = nx * ty - ny * tx
                    out[_HALF * BLOCK + b] = half * depth
            for b in range(m):
                s = first - lo + b
                ft_out[s, 0], ft_out[s, 1] = out[_TX * BLOCK + b], out[_TY * BLOCK + b]
                if three:
                    ft_out[s, 2] = out[_TZ * BLOCK + b]
                if rolling:
                    if three:
                        mr_out[s, 0], mr_out[s, 1] = out[_RX * BLOCK + b], out[_RY * BLOCK + b]
                        mr_out[s, 2] = out[_RZ * BLOCK + b]
                    else:
                        mr_out[s, 0] = out[_RZ * BLOCK + b]
                if capillary:
                    bridge_out[s, 0] = out[_BRIDGE * BLOCK + b]
            if not contacts:    # what loop 2 sums; with the contact set it reads that instead
                for b in range(m):
                    s = first - lo + b
                    packed[s, 0], packed[s, 1] = out[_FX * BLOCK + b], out[_FY * BLOCK + b]
                    if three:
                        packed[s, 2] = out[_FZ * BLOCK + b]
                    if moments:
                        if three:
                            packed[s, mcol], packed[s, mcol + 1] = out[_MX * BLOCK + b], out[_MY * BLOCK + b]
                            packed[s, mcol + 2] = out[_MZ * BLOCK + b]
                        else:
                            packed[s, mcol] = out[_MZ * BLOCK + b]
                        packed[s, hcol] = out[_HALF * BLOCK + b]
            if contacts:
                for b in range(m):
                    s = first - lo + b
                    branch[s, 0], branch[s, 1] = out[_BX * BLOCK + b], out[_BY * BLOCK + b]
                    normal[s, 0], normal[s, 1] = out[_NX * BLOCK + b], out[_NY * BLOCK + b]
                    if three:
                        branch[s, 2], normal[s, 2] = out[_BZ * BLOCK + b], out[_NZ * BLOCK + b]
                    over_out[s] = out[_OVERLAP * BLOCK + b]
                    fn_out[s] = out[_FN * BLOCK + b]
            if want_virial:
                w00 = w01 = w02 = w10 = w11 = w12 = w20 = w21 = w22 = zero
                for b in range(m):
                    fx, fy, fz = out[_FX * BLOCK + b], out[_FY * BLOCK + b], out[_FZ * BLOCK + b]
                    bx, by, bz = out[_BX * BLOCK + b], out[_BY * BLOCK + b], out[_BZ * BLOCK + b]
                    w00 += fx * bx
                    w01 += fx * by
                    w10 += fy * bx
                    w11 += fy * by
                    if three:
                        w02 += fx * bz
                        w12 += fy * bz
                        w20 += fz * bx
                        w21 += fz * by
                        w22 += fz * bz
                v = virial[first // BLOCK]
                if three:
                    v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7], v[8] = w00, w01, w02, w10, w11, w12, w20, w21, w22
                else:
                    v[0], v[1], v[2], v[3] = w00, w01, w10, w11

    @njit(boundscheck=False, error_model="numpy", cache=True, nogil=True)
    def zero_slots(branch, normal, fn_out, over_out):
        """Padded slots of the contact set: zero contacts (an overlap of 0 where the reference
        pass has 2 R_0: both inactive). Their tangential forces need no writing: they are
        the history's, zero in padding (every rebuild and every pass keeps them zero), and
        no particle's row of the slot map names a padded slot before its end."""
        branch[:] = 0.0
        normal[:] = 0.0
        fn_out[:] = 0.0
        over_out[:] = 0.0

    @njit(boundscheck=False, error_model="numpy", cache=True, nogil=True)
    def particle_pass(lo, hi, n_slots, moments, rolling, slots, radius, packed, mr, force, torque):
        """Loop 2 over the particles ``lo ≤ p < hi`` (outputs indexed by p − lo): the sums over
        each particle's slots, in slot-map order (the same order whatever the split), of the
        packed rows of loop 1: one gathered row (a cache line in 3D float64) per slot; with
        ``rolling``, the rolling moments ``mr`` (+M_r on i, −M_r on j) in a sum of their own,
        added last (as the jax.numpy pass does: μ_r = 0 then leaves the moments unchanged)."""
        d = force.shape[1]
        a = torque.shape[1]
        mcol, hcol = d, d + a
        width = slots.shape[1]
        last = n_slots - 1            # always padding (see jaxdem.space.neighbors.slot_map)
        zero, one = _real(0.0, packed), _real(1.0, packed)     # sums in the scene's floating type
        for p in range(lo, hi):
            q = p - lo
            fx, fy, fz = zero, zero, zero
            mx, my, mz = zero, zero, zero
            gx, gy, gz = zero, zero, zero
            rp = radius[p]
            for c in range(width):
                code = slots[p, c]
                if code == last:      # a row's entries fill its head; the rest name the last slot
                    break
                on_j = code < 0
                s = ~code if on_j else code
                sign = -one if on_j else one          # the force on j is the opposite
                fx += sign * packed[s, 0]
                fy += sign * packed[s, 1]
                if d == 3:
                    fz += sign * packed[s, 2]
                if moments:                           # (R_p − δ/2) n × F_t at both ends
                    lever = rp - packed[s, hcol]
                    if a == 3:
                        mx += lever * packed[s, mcol]
                        my += lever * packed[s, mcol + 1]
                        mz += lever * packed[s, mcol + 2]
                    else:
                        mz += lever * packed[s, mcol]
                if rolling:
                    if a == 3:
                        gx += sign * mr[s, 0]
                        gy += sign * mr[s, 1]
                        gz += sign * mr[s, 2]
                    else:
                        gz += sign * mr[s, 0]
            if rolling:
                mx, my, mz = mx + gx, my + gy, mz + gz
            force[q, 0], force[q, 1] = fx, fy
            if d == 3:
                force[q, 2] = fz
            if a == 3:
                torque[q, 0], torque[q, 1], torque[q, 2] = mx, my, mz
            else:
                torque[q, 0] = mz

    @njit(boundscheck=False, error_model="numpy", cache=True, nogil=True)
    def particle_pass_contacts(lo, hi, n_slots, moments, rolling, slots, radius, ft, normal, fn, over, mr, force,
                               torque):
        """Loop 2 of a call that writes the contact set (:data:`FLAG_CONTACTS`): the sums of
        :func:`particle_pass`, each slot's terms formed from its contact set and new tangential
        force (``ft``) instead of a packed row. They are the numbers loop 1 packs (the force on i
        F_t − F_n n, n × F_t and δ/2, δ the overlap where positive), by the same operations, so the
        sums are bitwise those of :func:`particle_pass`; the call needs no packed buffer beside the
        contact set (`tests/test_engine_fused.py`)."""
        d = force.shape[1]
        a = torque.shape[1]
        width = slots.shape[1]
        last = n_slots - 1
        zero, one, half = _real(0.0, ft), _real(1.0, ft), _real(0.5, ft)
        for p in range(lo, hi):
            q = p - lo
            fx, fy, fz = zero, zero, zero
            mx, my, mz = zero, zero, zero
            gx, gy, gz = zero, zero, zero
            rp = radius[p]
            for c in range(width):
                code = slots[p, c]
                if code == last:
                    break
                on_j = code < 0
                s = ~code if on_j else code
                sign = -one if on_j else one
                net = fn[s]
                fx += sign * (ft[s, 0] - net * normal[s, 0])
                fy += sign * (ft[s, 1] - net * normal[s, 1])
                if d == 3:
                    fz += sign * (ft[s, 2] - net * normal[s, 2])
                if moments:
                    depth = over[s] if over[s] > zero else zero
                    lever = rp - half * depth
                    if a == 3:
                        mx += lever * (normal[s, 1] * ft[s, 2] - normal[s, 2] * ft[s, 1])
                        my += lever * (normal[s, 2] * ft[s, 0] - normal[s, 0] * ft[s, 2])
                        mz += lever * (normal[s, 0] * ft[s, 1] - normal[s, 1] * ft[s, 0])
                    else:
                        mz += lever * (normal[s, 0] * ft[s, 1] - normal[s, 1] * ft[s, 0])
                if rolling:
                    if a == 3:
                        gx += sign * mr[s, 0]
                        gy += sign * mr[s, 1]
                        gz += sign * mr[s, 2]
                    else:
                        gz += sign * mr[s, 0]
            if rolling:
                mx, my, mz = mx + gx, my + gy, mz + gz
            force[q, 0], force[q, 1] = fx, fy
            if d == 3:
                force[q, 2] = fz
            if a == 3:
                torque[q, 0], torque[q, 1], torque[q, 2] = mx, my, mz
            else:
                torque[q, 0] = mz

    @njit(boundscheck=False, error_model="numpy", cache=True, nogil=True)
    def slot_piece(flags, k, blocks_address, block_rows, operands):
        """Piece k of loop 1's ``control[0]`` pieces: the pieces share out the real pairs (the
        head of the list) in whole blocks, so the virial's block sums (into the ``block_rows``
        × dim² array at ``blocks_address``, which :func:`both_passes` owns), added up in block
        order at the end, do not depend on the pieces; with the contact set (``control[1]``),
        piece k also zeroes a k-th of its padding. ``flags`` must be a compile-time constant:
        each feature set is its own compiled piece (what is asked for is not in it:
        :data:`ASKED`). ``operands`` are the arrays of :data:`INPUTS`, :data:`OUTPUTS` and
        :data:`CONTACT_OUTPUTS`, in order (a tuple: Numba's ``literally`` does not reach a call
        with ``*args``); the names they are unpacked into are checked against the tables when
        this module loads."""
        literally(flags)
        (control, idx, pos, vel, omega, box, lgrad, radius, mass, species, e_star, damping, friction, kratio,
         rolling_mu, share, scalars, history, roll_hist, bridge_hist, slots, ft_out, force, torque, packed, virial,
         mr_out, bridge_out, branch, normal, fn_out, over_out) = operands
        _wide_vectors()
        lin_k, dt, gamma_cos, contact_angle = scalars[0], scalars[1], scalars[2], scalars[3]
        pieces, contacts, want_virial = control[0], control[1] != 0, control[2] != 0
        n = pos.shape[0]
        d = pos.shape[1]
        blocks = carray(_pointer(blocks_address), (block_rows, d * d), dtype=pos.dtype)
        n_pairs = np.searchsorted(idx[0], n)   # pairs fill the first slots, then padding (i = n)
        n_pad = idx.shape[1] - n_pairs
        n_blocks = (n_pairs + BLOCK - 1) // BLOCK
        lo = ((k * n_blocks) // pieces) * BLOCK
        hi = min(((k + 1) * n_blocks) // pieces * BLOCK, n_pairs)
        slot_pass(flags, contacts, want_virial, lo, hi, idx, pos, vel, omega, box, lgrad, radius, mass, species, e_star, damping,
                  friction, kratio, rolling_mu, share, lin_k, dt, gamma_cos, contact_angle, history, roll_hist,
                  bridge_hist, ft_out[lo:hi], mr_out[lo:hi], bridge_out[lo:hi], packed[lo:hi], blocks,
                  branch[lo:hi], normal[lo:hi], fn_out[lo:hi], over_out[lo:hi])
        if contacts:
            lo, hi = n_pairs + (k * n_pad) // pieces, n_pairs + ((k + 1) * n_pad) // pieces
            zero_slots(branch[lo:hi], normal[lo:hi], fn_out[lo:hi], over_out[lo:hi])

    @njit(parallel=True, boundscheck=False, error_model="numpy", cache=True, nogil=True)
    def both_passes(piece, frame, operands):
        """Both loops over ``control[0]`` pieces each, run on Numba's threads: loop 1's pieces are
        calls of ``piece`` (the address of the feature set's compiled piece: a C function of the
        call ``frame``'s address, k, the virial blocks' address and rows, which calls
        :func:`slot_piece`), loop 2 and the virial's sum are here. Nothing here depends on the
        feature set (loop 2 reads whether there are moments and rolling moments from
        ``control[3]``, the flags), so this loop is compiled once per floating type, and a feature
        set compiles only its piece."""
        (control, idx, pos, vel, omega, box, lgrad, radius, mass, species, e_star, damping, friction, kratio,
         rolling_mu, share, scalars, history, roll_hist, bridge_hist, slots, ft_out, force, torque, packed, virial,
         mr_out, bridge_out, branch, normal, fn_out, over_out) = operands
        pieces, contacts, want_virial, flags = control[0], control[1] != 0, control[2] != 0, control[3]
        n = pos.shape[0]
        d = pos.shape[1]
        n_blocks = (np.searchsorted(idx[0], n) + BLOCK - 1) // BLOCK
        blocks = np.zeros((n_blocks if want_virial else 1, d * d), pos.dtype)
        rows, address = blocks.shape[0], blocks.ctypes.data
        for k in prange(pieces):   # loop 1: chunk k is a k-th of the pairs (whole blocks) and of the padding
            _call_piece(piece, frame, k, address, rows)
        moments = (flags & FLAG_TANGENTIAL) != 0 and (flags & FLAG_ROTATION) != 0
        rolling = (flags & FLAG_ROLLING) != 0
        for k in prange(pieces):   # loop 2
            lo = (k * n) // pieces
            hi = ((k + 1) * n) // pieces
            if contacts:
                particle_pass_contacts(lo, hi, idx.shape[1], moments, rolling, slots, radius, ft_out, normal, fn_out,
                                       over_out, mr_out, force[lo:hi], torque[lo:hi])
            else:
                particle_pass(lo, hi, idx.shape[1], moments, rolling, slots, radius, packed, mr_out, force[lo:hi],
                              torque[lo:hi])
        for c in range(d * d):
            virial[c] = 0.0
        if want_virial:
            for b in range(n_blocks):
                for c in range(d * d):
                    virial[c] += blocks[b, c]

    # --- the typed XLA FFI calling convention, read with pointer arithmetic -------------
    # (xla/ffi/api/c_api.h; every field used here is 8 bytes wide on 64-bit platforms)
    #   XLA_FFI_CallFrame: struct_size, extension_start, api, ctx, stage,
    #                      args {struct_size, extension_start, size, types, args},
    #                      rets {struct_size, extension_start, size, types, rets}, ...
    #   XLA_FFI_Buffer:    struct_size, extension_start, dtype, data, rank, dims
    _ARGS, _RETS = 9, 14          # word offsets of args.args and rets.rets in the call frame
    _EXTENSION_METADATA = 1

    @intrinsic
    def _pointer(typingctx, address):
        """The integer ``address`` as a ``void*``."""
        def codegen(context, builder, signature, args):
            return builder.inttoptr(args[0], context.get_value_type(types.voidptr))
        return types.voidptr(address), codegen

    @intrinsic
    def _address(typingctx, pointer):
        """The pointer ``pointer`` as an integer address."""
        def codegen(context, builder, signature, args):
            return builder.ptrtoint(args[0], context.get_value_type(types.int64))
        return types.int64(pointer), codegen

    def _c_call(typingctx, address, *args):
        """Typing and code of a call of the C function at ``address`` (an integer) with
        integer or pointer arguments ``args``, returning ``void*``: how loop 1's pieces and the
        handler are called (see :func:`_target`)."""
        def codegen(context, builder, signature, values):
            fnty = llvm_ir.FunctionType(context.get_value_type(types.voidptr),
                                        [context.get_value_type(t) for t in signature.args[1:]])
            return builder.call(builder.inttoptr(values[0], fnty.as_pointer()), values[1:])
        return types.voidptr(address, *args), codegen

    @intrinsic
    def _call_piece(typingctx, address, frame, k, blocks, rows):
        """Call the piece at ``address``: ``piece(frame, k, blocks, rows)`` (all int64)."""
        return _c_call(typingctx, address, frame, k, blocks, rows)

    @intrinsic
    def _call_driver(typingctx, address, frame, piece):
        """Call the driver at ``address``: ``driver(frame, piece)`` (a pointer and an int64)."""
        return _c_call(typingctx, address, frame, piece)

    @njit(inline="always")
    def _words(address, count):
        return carray(_pointer(address), (count,), dtype=np.int64)

    @njit(cache=True)
    def _vector(buffer, dtype):
        """The ``XLA_FFI_Buffer`` at address ``buffer`` as a 1-d array, sized as it says."""
        words = _words(buffer, 6)      # struct_size, extension_start, dtype, data, rank, dims
        dims = carray(_pointer(words[5]), (1,), dtype=np.int64)
        return carray(_pointer(words[3]), (dims[0],), dtype=dtype)

    @njit(cache=True)
    def _matrix(buffer, dtype):
        """The ``XLA_FFI_Buffer`` at address ``buffer`` as a 2-d array, shaped as it says."""
        words = _words(buffer, 6)
        dims = carray(_pointer(words[5]), (2,), dtype=np.int64)
        return carray(_pointer(words[3]), (dims[0], dims[1]), dtype=dtype)

    @njit(cache=True)
    def _empty_vector(buffer, dtype):
        """An empty 1-d array (in the place of a result the call does not have; never touched)."""
        return carray(_pointer(_words(buffer, 6)[3]), (0,), dtype=dtype)

    @njit(cache=True)
    def _empty_matrix(buffer, dtype):
        return carray(_pointer(_words(buffer, 6)[3]), (0, 0), dtype=dtype)

    @njit(inline="always")
    def _metadata(frame):
        """Answer XLA's metadata query (at registration): the FFI version we were written
        for. Returns whether the call was that query."""
        ext = frame[1]
        if ext != 0 and (_words(ext, 3)[1] & 0xFFFFFFFF) == _EXTENSION_METADATA:
            meta = carray(_pointer(_words(ext, 4)[3]), (10,), dtype=np.int32)
            meta[6] = 0      # api_version.major_version (XLA_FFI_API_MAJOR)
            meta[7] = 3      # api_version.minor_version (XLA_FFI_API_MINOR)
            meta[8] = 0      # traits
            return True
        return False

    def _unpacking_source() -> list:
        """Lines that read the call frame ``frame`` into the arrays of the operand tables and
        bind ``operands`` to them (buffer k of the arguments ``a`` or results ``r`` as the array of
        operand k, its dtype from the tables, its shape from XLA's buffer). Whether the call has
        the contact set's results is read from ``control``, which the caller sets as it sets the
        results. (Generated, so that the tables stay the one place the operands are listed: a
        chain of small compiled functions, one per operand, did the same but took some 20 s to
        compile.)"""
        arrays, contact_arrays = [], []
        for table, ops, offset in (("a", INPUTS, 0), ("r", OUTPUTS, 0), ("r", CONTACT_OUTPUTS, len(OUTPUTS))):
            for k, op in enumerate(ops):
                kind = ("_vector", "_matrix")[len(op.shape) - 1]
                call = f"{kind}({table}[{offset + k}], {op.dtype})"
                if ops is CONTACT_OUTPUTS:   # a name each (Numba takes no conditional inside a tuple)
                    contact_arrays.append(f"    {op.name} = {call} if contacts else _empty{kind}(r[0], {op.dtype})")
                    call = op.name
                arrays.append(f"        {call},   # {op.name}")
        n_out, n_all = len(OUTPUTS), len(OUTPUTS) + len(CONTACT_OUTPUTS)
        return ([f"    a = _words(frame[_ARGS], {len(INPUTS)})   # the buffers' addresses",
                 "    contacts = _vector(a[0], int32)[1] != 0   # control: the contact set asked for",
                 f"    r = _words(frame[_RETS], {n_all} if contacts else {n_out})"]
                + contact_arrays + ["    operands = ("] + arrays + ["    )"])

    def driver_source() -> str:
        """The driver's Python source: the C function ``driver(frame, piece)`` that answers XLA's
        metadata query or runs :func:`both_passes` on the call frame ``frame`` with the feature
        set's compiled ``piece`` (an address)."""
        return "\n".join(["def driver(frame, piece):",
                          "    if _metadata(frame):",
                          "        return _pointer(0)"]
                         + _unpacking_source()
                         + ["    both_passes(piece, _address(frame), operands)", "    return _pointer(0)", ""])

    #: The feature switches :func:`slot_pass` binds from ``flags`` (its local names), and their bits;
    #: ``moments`` is derived (tangential and rotation).
    SWITCHES = dict(hertz=FLAG_HERTZ, damped=FLAG_DAMPED, tangential=FLAG_TANGENTIAL, rotation=FLAG_ROTATION,
                    deforming=FLAG_DEFORMING, periodic=FLAG_PERIODIC, three=FLAG_3D, one_species=FLAG_ONE_SPECIES,
                    rolling=FLAG_ROLLING, capillary=FLAG_CAPILLARY, rabinovich=FLAG_RABINOVICH)

    def switch_values(flags: int) -> dict:
        """Each switch of :data:`SWITCHES` (and ``moments``) as ``flags`` sets it."""
        values = {name: bool(flags & bit) for name, bit in SWITCHES.items()}
        values["moments"] = values["tangential"] and values["rotation"]
        return values

    class _FoldSwitches(ast.NodeTransformer):
        """Write the switches in as constants and remove what they decide: their assignments,
        the statements, conditional expressions, ``and``/``or``/``not`` whose value they fix."""

        def __init__(self, values: dict):
            self.values = values

        def visit_Name(self, node):
            if isinstance(node.ctx, ast.Load) and node.id in self.values:
                return ast.copy_location(ast.Constant(self.values[node.id]), node)
            return node

        def visit_Assign(self, node):
            if len(node.targets) == 1 and getattr(node.targets[0], "id", None) in self.values:
                return None
            return self.generic_visit(node)

        def visit_UnaryOp(self, node):
            self.generic_visit(node)
            if isinstance(node.op, ast.Not) and isinstance(node.operand, ast.Constant):
                return ast.copy_location(ast.Constant(not node.operand.value), node)
            return node

        def visit_BoolOp(self, node):
            self.generic_visit(node)
            decisive = isinstance(node.op, ast.Or)     # the constant that decides an or (True), an and (False)
            rest = []
            for value in node.values:
                if isinstance(value, ast.Constant) and isinstance(value.value, bool):
                    if value.value is decisive:
                        return ast.copy_location(ast.Constant(decisive), node)
                    continue
                rest.append(value)
            if not rest:
                return ast.copy_location(ast.Constant(not decisive), node)
            node.values = rest
            return rest[0] if len(rest) == 1 else node

        def visit_IfExp(self, node):
            self.generic_visit(node)
            if isinstance(node.test, ast.Constant):
                return node.body if node.test.value else node.orelse
            return node

        def visit_If(self, node):
            self.generic_visit(node)
            if isinstance(node.test, ast.Constant):
                return (node.body if node.test.value else node.orelse) or [ast.Pass()]
            return node

    def folded_source(kernel, flags: int) -> str:
        """The source of the compiled function ``kernel`` (:func:`slot_pass`), decorator included,
        with its feature switches written in as the constants ``flags`` gives them and the
        branches they decide removed. The compiled loop is the same either way (the compiler
        folds the branches too), but Numba types and lowers every branch of what it is given:
        folded, a feature set compiles in about three quarters of the time."""
        return fold_switches(inspect.getsource(kernel.py_func), flags)

    def fold_switches(source: str, flags: int) -> str:
        """The Python ``source`` with the switches of :data:`SWITCHES` (and ``moments``) folded
        as ``flags`` sets them (see :func:`folded_source`)."""
        tree = ast.parse(textwrap.dedent(source))
        return ast.unparse(ast.fix_missing_locations(_FoldSwitches(switch_values(flags)).visit(tree)))

    def _global_names(*kernels) -> list:
        """The names of this module that the compiled functions ``kernels`` read (from their code)."""
        names, codes = set(), [k.py_func.__code__ for k in kernels]
        while codes:
            code = codes.pop()
            names.update(code.co_names)
            codes.extend(c for c in code.co_consts if inspect.iscode(c))
        return sorted(n for n in names if n in globals())

    def piece_source(flags: int) -> str:
        """The piece's Python source: the C function ``piece(frame, k, blocks, rows)`` that runs
        piece k of loop 1 (:func:`slot_piece`) for the feature ``flags`` (the :data:`ASKED` bits
        are dropped) on the call frame at address ``frame``; :func:`slot_pass` is written into
        the piece's module folded for ``flags`` (:func:`folded_source`), with a copy of
        :func:`slot_piece` that calls it."""
        flags = flags & ~ASKED
        return "\n".join([folded_source(slot_pass, flags), "", "",
                          textwrap.dedent(inspect.getsource(slot_piece.py_func)), "",
                          "def piece(frame_address, k, blocks, rows):",
                          "    frame = _words(frame_address, _RETS + 1)"]
                         + _unpacking_source()
                         + [f"    slot_piece({flags}, k, blocks, rows, operands)", "    return _pointer(0)", ""])

    _MODULE_NAMES = ("np", "_metadata", "_pointer", "_address", "_words", "_vector", "_matrix", "_empty_vector",
                     "_empty_matrix", "both_passes", "_ARGS", "_RETS")

    def _module_source(real, what: str, body: str, name: str, signature: str, names=()) -> str:
        imported = sorted(set(_MODULE_NAMES) | set(names))
        return "\n".join([
            f"# The fused pass's {what} for {np.dtype(real).name}: written by",
            "# jaxdem.engine.fused, compiled and cached by Numba. Do not edit.",
            "from numba import cfunc, types",
            f"from jaxdem.engine.fused import {', '.join(imported)}",
            "int32 = np.int32",
            f"real = np.{np.dtype(real).name}",
            "", "", body,
            f"{name} = cfunc({signature}, cache=True)({name})", ""])

    def piece_module_source(real, flags: int) -> str:
        """A module defining the compiled piece of loop 1 for ``real`` and ``flags`` (without
        :data:`ASKED`), its compilation cached on disk by Numba (``cache=True``) like the kernels'."""
        flags = flags & ~ASKED
        return _module_source(real, f"loop-1 piece, flags {flags},", piece_source(flags), "piece",
                              "types.voidptr(types.int64, types.int64, types.int64, types.int64)",
                              ["njit", "np"] + _global_names(slot_pass, slot_piece))

    def driver_module_source(real) -> str:
        """A module defining the compiled driver for ``real`` (one for every feature set)."""
        return _module_source(real, "driver", driver_source(), "driver",
                              "types.voidptr(types.CPointer(types.int64), types.int64)")

    def _handler_folder() -> Path:
        """Where the driver's and the pieces' modules are written: under ``NUMBA_CACHE_DIR`` when set, else beside
        this file's bytecode when writable (where Numba caches the kernels), else the user's
        cache folder."""
        candidates = [Path(__file__).parent / "__pycache__" / "fused_handlers",
                      Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "jaxdem" / "fused_handlers"]
        if numba.config.CACHE_DIR:                   # NUMBA_CACHE_DIR: where Numba caches the kernels too
            candidates.insert(0, Path(numba.config.CACHE_DIR) / "jaxdem_fused_handlers")
        for folder in candidates:
            try:
                folder.mkdir(parents=True, exist_ok=True)
                if os.access(folder, os.W_OK):
                    return folder
            except OSError:
                continue
        raise RuntimeError("the fused pair pass found no writable folder for its compiled handlers")

    def _module_name(stem: str, src: str, kernels: str | None) -> str:
        kernels = Path(__file__).read_text() if kernels is None else kernels
        digest = hashlib.sha256("\0".join([src, kernels, numba.__version__, str(numba.config.OPT)]).encode())
        return f"{stem}_{digest.hexdigest()[:16]}.py"

    def piece_module_name(real, flags: int, src: str, kernels: str | None = None) -> str:
        """File name of a piece's module: its dtype, flags and a digest of its source ``src``,
        of the kernels' source (``kernels``, default this file's) and of Numba's version and
        optimisation level."""
        return _module_name(f"fused_piece_{np.dtype(real).name}_{flags & ~ASKED}", src, kernels)

    def driver_module_name(real, src: str, kernels: str | None = None) -> str:
        """File name of the driver's module (its dtype and the digest, as for a piece)."""
        return _module_name(f"fused_driver_{np.dtype(real).name}", src, kernels)

    def _compiled(file_name: str, src: str, attr: str):
        """The C function ``attr`` of the module ``src``, written to ``file_name`` in the handler
        folder and compiled, or loaded from Numba's on-disk cache.

        A module's file name holds a digest of its source, of this file and of Numba's version,
        so that Numba's cache (keyed by the module's own file only) can never serve a function
        compiled against other kernels or at another optimisation level (``NUMBA_OPT``): each is
        compiled once per machine, not once per process."""
        path = _handler_folder() / file_name
        name = path.stem
        if not path.exists():
            tmp = path.with_suffix(f".{os.getpid()}.tmp")
            tmp.write_text(src)
            os.replace(tmp, path)            # atomic: concurrent processes write the same text
        spec = importlib.util.spec_from_file_location(f"jaxdem_{name}", path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = module      # Numba's cache finds the functions' globals by module name
        with _one_process_at_a_time(path.with_suffix(".lock")):
            spec.loader.exec_module(module)  # compiles, or loads from Numba's cache
        return getattr(module, attr)

    _drivers: dict = {}
    _driver_names: dict = {}
    _aside: dict = {}

    def _driver_file(real) -> tuple[str, str]:
        """The driver's module file name and source for ``real`` (computed once a process)."""
        real = np.dtype(real).type
        if real not in _driver_names:
            src = driver_module_source(real)
            _driver_names[real] = (driver_module_name(real, src), src)
        return _driver_names[real]

    def _ready_marker(file_name: str) -> Path:
        """The file that says a handler module was compiled (or loaded) on this machine once."""
        return (_handler_folder() / file_name).with_suffix(".ready")

    def compile_driver_aside(real) -> bool:
        """Start compiling the driver for ``real`` in a helper process, unless it is known to be
        in Numba's cache (its :func:`_ready_marker`) or a helper was started already. Returns
        whether one was started.

        On a machine that has never compiled it, the driver costs about 6 s of Numba compiling
        and the feature set's piece about 4 s, one after the other, on one core. The scene's
        set-up calls this as soon as it knows that the fused pass will run: the driver then
        compiles on another core while this process builds the scene, compiles the piece
        itself (:func:`_make_handler` takes the piece first), and loads the driver from the
        cache. The helper holds the driver's lock (:func:`_one_process_at_a_time`), so this
        process waits for it rather than compiling the driver a second time; if the helper fails,
        the lock is released and this process compiles the driver as before.
        ``JAXDEM_COMPILE_ASIDE=0`` turns it off."""
        real = np.dtype(real).type
        if os.environ.get("JAXDEM_COMPILE_ASIDE", "1") == "0" or real in _aside or real in _drivers:
            return False
        file_name, _ = _driver_file(real)
        if _ready_marker(file_name).exists():
            return False
        import subprocess
        root = str(Path(__file__).resolve().parents[2])
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([root, *filter(None, [os.environ.get("PYTHONPATH")])]))
        code = f"from jaxdem.engine import fused; fused._load_driver(fused.np.{np.dtype(real).name})"
        _aside[real] = subprocess.Popen([sys.executable, "-c", code], env=env, stdin=subprocess.DEVNULL,
                                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        return True

    def _load_driver(real):
        """The compiled driver for ``real``: from this process's table, else compiled or loaded
        from Numba's cache (and its :func:`_ready_marker` written)."""
        real = np.dtype(real).type
        if real not in _drivers:
            numba.get_num_threads()
            file_name, src = _driver_file(real)
            _drivers[real] = _compiled(file_name, src, "driver")
            _ready_marker(file_name).touch()
        return _drivers[real]

    def _make_handler(real, flags):
        """The typed FFI handler for the floating type ``real`` and the feature ``flags``, in three
        compiled parts: the driver (:func:`both_passes` on the call frame: the threads, loop 2,
        the virial; one per floating type), the feature set's piece of loop 1
        (:func:`slot_piece`, its flags a constant: the specialised loop, about 5 s of compiling),
        both cached on disk, and the handler XLA calls, which calls the driver with the piece's
        address. That address changes from process to process, so the handler (two calls) is
        compiled anew in each, and never cached. Returns the handler and the parts it calls
        (which must stay alive as long as it)."""
        real = np.dtype(real).type
        numba.get_num_threads()   # starts Numba's threading layer, whose symbols a cached parallel loop links to
        # the piece first: a driver compiling aside (compile_driver_aside) goes on meanwhile
        src = piece_module_source(real, flags)
        piece = _compiled(piece_module_name(real, flags, src), src, "piece")
        driver = _load_driver(real)
        helper = _aside.get(real)
        if helper is not None:
            helper.poll()                    # reaped if done; a helper still running is left to finish
        driver_address, piece_address = driver.address, piece.address

        @cfunc(types.voidptr(types.CPointer(types.int64)))
        def handler(frame):
            return _call_driver(driver_address, frame, piece_address)
        return handler, driver, piece

    @contextlib.contextmanager
    def _one_process_at_a_time(lock: Path):
        """An exclusive lock on ``lock`` (POSIX ``flock``; none elsewhere) while a handler is
        compiled or loaded: processes that need the same handler at once (parallel test workers,
        an ensemble's members in processes of their own) wait for the first one's compilation
        and load it from Numba's cache, instead of each compiling it (about 10 s each). The lock
        goes with its holder if that process dies."""
        try:
            import fcntl
        except ImportError:                  # pragma: no cover - not POSIX
            yield
            return
        with open(lock, "a") as f:
            fcntl.flock(f, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(f, fcntl.LOCK_UN)


def kernel_operand_names(kernel=None) -> tuple:
    """The names ``kernel`` (:func:`slot_piece` by default, or :func:`both_passes`) unpacks its
    ``operands`` into, in order (read from its source)."""
    kernel = slot_piece if kernel is None else kernel
    tree = ast.parse(textwrap.dedent(inspect.getsource(kernel.py_func)))
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and isinstance(node.value, ast.Name) and node.value.id == "operands":
            return tuple(t.id for t in node.targets[0].elts)
    raise RuntimeError(f"{kernel.py_func.__name__} does not unpack its operands")


def check_operand_tables() -> None:
    """Raise unless :func:`slot_piece` and :func:`both_passes` unpack exactly the operands of the
    tables, in their order."""
    listed = tuple(op.name for op in INPUTS + OUTPUTS + CONTACT_OUTPUTS)
    for kernel in (slot_piece, both_passes):
        if kernel_operand_names(kernel) != listed:
            raise RuntimeError(f"fused.{kernel.py_func.__name__} unpacks {kernel_operand_names(kernel)}, but the "
                               f"operand tables list {listed}")


if HAVE_NUMBA:
    check_operand_tables()


_registered: dict = {}


def _target(dtype, flags: int) -> str:
    """Register (once per process) and name the FFI target for ``dtype`` and the feature
    ``flags`` (:func:`flags_of`; the :data:`ASKED` bits are dropped: one target serves every
    call of a feature set); the first use of a feature set compiles its handler."""
    flags = flags & ~ASKED
    name = _TARGET.format(np.dtype(dtype).name, flags)
    if name not in _registered:
        if not HAVE_NUMBA:
            raise RuntimeError("the fused pair pass needs numba (pip install numba); "
                               "set run.pair_kernel = \"xla\" to use the jax.numpy pass")
        new_capsule = ctypes.pythonapi.PyCapsule_New
        new_capsule.restype = ctypes.py_object
        new_capsule.argtypes = (ctypes.c_void_p, ctypes.c_char_p, ctypes.c_void_p)
        compiled = _make_handler(np.dtype(dtype).type, flags)
        jax.ffi.register_ffi_target(name, new_capsule(compiled[0].address, b"xla._CUSTOM_CALL_TARGET", None),
                                    platform="cpu")
        _registered[name] = compiled         # keeps the compiled functions alive
    return name


def flags_of(features) -> int:
    """The static features as the ``flags`` bits the loops branch on."""
    bits = ((features.law is NormalLaw.HERTZ, FLAG_HERTZ), (features.normal_damping, FLAG_DAMPED),
            (features.tangential, FLAG_TANGENTIAL), (features.rotation, FLAG_ROTATION),
            (features.deforming, FLAG_DEFORMING), (features.periodic, FLAG_PERIODIC), (features.dim == 3, FLAG_3D),
            (features.rolling, FLAG_ROLLING), (bool(features.capillary), FLAG_CAPILLARY),
            (features.capillary == "rabinovich", FLAG_RABINOVICH))
    return sum(bit for on, bit in bits if on)


#: Pieces each loop is cut into for Numba's threads (a few per thread, for balance); the
#: results do not depend on it: every slot and every particle sum is computed alone.
CHUNKS_PER_THREAD = 4


def fused_pair_sums(features, params, state, contact_set: bool = True, virial: bool = False):
    """Contacts of every slot of the list and their sums onto particles, in one FFI call.

    Returns what :func:`jaxdem.engine.forces._reference_sums` returns for the whole list:
    ``(ContactSet or None, virial (dim, dim) or None, force (n, dim), torque, new history
    (capacity, dim))``, the history being the triple ``(tangential forces, rolling moments,
    None)`` with ``features.rolling``. Without ``contact_set`` the per-slot contact set is not written
    (what a time step runs); ``virial`` adds Σ f ⊗ l over the contacts.
    """
    n, dim = state.position.shape
    dtype = state.position.dtype
    idx = state.neighbors.idx
    slots = state.neighbors.slots
    capacity, width = idx.shape[1], slots.shape[1]
    pt = params.pairs
    chunks = max(1, min(numba.get_num_threads() * CHUNKS_PER_THREAD, capacity // 512))
    flags = flags_of(features) | (FLAG_ONE_SPECIES if pt.effective_young.size == 1 else 0)
    wet = bool(features.capillary)
    sizes = _sizes(n, dim, capacity, width, pt.effective_young.shape[0], features.rolling, wet, contact_set)
    flat = lambda t: jnp.asarray(t).reshape(-1)
    values = dict(
        control=np.array([chunks, contact_set, virial, flags & ~ASKED], np.int32), idx=idx, pos=state.position, vel=state.velocity,
        omega=state.angular_velocity.reshape(n, sizes["angular"]), box=state.box, lgrad=state.strain_rate,
        radius=params.radius, mass=params.mass, species=params.species, e_star=flat(pt.effective_young),
        damping=flat(pt.damping), friction=flat(pt.friction), kratio=flat(pt.stiffness_ratio),
        rolling_mu=flat(pt.rolling_friction), share=params.bridge_share if wet else jnp.zeros((1,), dtype),
        scalars=jnp.stack([jnp.asarray(x, dtype) for x in (params.linear_stiffness, params.dt,
                                                            params.gamma_cos if wet else 0.0,
                                                            params.contact_angle if wet else 0.0)]),
        history=state.pair_history, slots=slots,
        roll_hist=state.pair_rolling if features.rolling else jnp.zeros((1, sizes["angular"]), dtype),
        bridge_hist=state.pair_bridge if wet else jnp.zeros((1, 1), dtype))
    if set(values) != {op.name for op in INPUTS}:
        raise RuntimeError(f"operands {sorted(values)} are not those of fused.INPUTS")
    operands = []
    for op in INPUTS:   # in the table's order, with its dtype and shape
        x = jnp.asarray(values[op.name]).astype(_dtype_of(op, dtype))
        if x.shape != _shape(op, sizes):
            raise ValueError(f"fused pair pass: operand {op.name} has shape {x.shape}, "
                             f"the table says {_shape(op, sizes)}")
        operands.append(x)
    results = OUTPUTS + (CONTACT_OUTPUTS if contact_set else ())
    out_types = tuple(jax.ShapeDtypeStruct(_shape(op, sizes), _dtype_of(op, dtype)) for op in results)
    # the new tangential forces overwrite the history operand (ALIASES): each slot reads its
    # own history before writing it, and the step consumes only the new one, so XLA neither
    # allocates a fresh buffer nor copies it back into the loop carry (≈ 85 µs a step at 8,000)
    call = jax.ffi.ffi_call(_target(dtype, flags), out_types, vmap_method="sequential",
                            input_output_aliases=ALIASES)
    out = dict(zip((op.name for op in results), call(*operands)))
    ft, force, torque, w = out["ft_out"], out["force"], out["torque"], out["virial"]
    pairs = None
    if contact_set:
        branch, normal, fn, overlap = (out[op.name] for op in CONTACT_OUTPUTS)
        valid = idx[0] < n
        i, j = jnp.where(valid, idx[0], n), jnp.where(valid, idx[1], n)
        mu = pt.friction[params.species[jnp.minimum(i, n - 1)], params.species[jnp.minimum(j, n - 1)]]
        pairs = ContactSet(i=i, j=j, active=valid & (overlap > 0), branch=branch, normal=normal,
                           normal_force=fn, tangential_force=ft, friction=mu)
    if features.rolling or wet:   # as _reference_sums returns it
        new_history = (ft, out["mr_out"] if features.rolling else None, out["bridge_out"] if wet else None)
    else:
        new_history = ft
    return (pairs, (w.reshape(dim, dim) if virial else None), force, torque.reshape(state.angular_velocity.shape),
            new_history)
