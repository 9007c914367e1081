r"""The sphere–sphere pass as two compiled CPU loops (one XLA FFI call, written with Numba).

:func:`jaxdem.engine.forces._pair_sums` is the reference: array-wise ``jax.numpy``,
differentiable, and what runs on a GPU. On the CPU, XLA evaluates that pass as a chain
of separate loops and recomputes parts of the contact law in each consumer (it has no
multi-output loop fusion there); about 2.7 ms of a 3.1 ms step on the 8,000-sphere
benchmark lattice. This module does the same arithmetic in two plain loops over the
neighbor slots and the particles, the way LIGGGHTS or YADE write a pair style:

1. per slot: minimum-image branch, overlap, and for contacts the normal force, the
   rotated and incremented tangential spring and its Coulomb limit (the law of
   :mod:`jaxdem.physics.contact`, written out for one contact);
2. per particle: the force and moment sums over its slots (the slot map of
   :func:`jaxdem.space.neighbors.slot_map`), so no two threads write one particle.

It is called from the jitted step through ``jax.ffi.ffi_call`` (a typed XLA FFI
handler, compiled by Numba to a C function), so it stays inside the ``lax.scan`` with
no host round trip. Gradients are not lost: :func:`jaxdem.engine.forces._fused_sums`
wraps it in a ``custom_jvp`` whose tangent rule is the forward-mode derivative of the ``jax.numpy`` pass, so
``grad``/``jvp`` give exactly the reference path's derivatives. The two paths agree to
round-off, which ``tests/test_engine_fused.py`` checks feature by feature.

Used on the CPU when ``run.pair_kernel`` is ``"auto"`` (the default) or ``"fused"``;
``"xla"`` keeps the reference path everywhere.
"""
from __future__ import annotations

import ctypes
import math

import numpy as np

import jax
import jax.numpy as jnp

from jaxdem.measure.contacts import ContactSet
from jaxdem.physics.contact import NormalLaw

try:  # numba is a dependency; the reference path still works without it
    import numba
    from numba import carray, cfunc, njit, prange, types
    from numba.extending import intrinsic

    HAVE_NUMBA = True
    # Numba's TBB layer hangs when XLA's threads call a parallel loop (a new caller thread
    # waits forever in TBB's scheduler observer); OpenMP, or Numba's own work queue where
    # libgomp is absent (always available), do not
    numba.config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]   # tbb last: never reached
except ImportError:  # pragma: no cover - exercised only on installs without numba
    HAVE_NUMBA = False

#: Bits of the ``flags`` operand: static features the loop branches on (the branches
#: are uniform over a call, so they cost a predictable jump per slot).
FLAG_HERTZ, FLAG_DAMPED, FLAG_TANGENTIAL, FLAG_ROTATION, FLAG_DEFORMING, FLAG_PERIODIC = (1, 2, 4, 8, 16, 32)

_TARGET = "jaxdem_fused_pairs_{}"


def available() -> bool:
    """Whether the fused pass can run here (Numba importable)."""
    return HAVE_NUMBA


if HAVE_NUMBA:

    @njit(boundscheck=False, error_model="numpy", cache=True, nogil=True)
    def slot_pass(lo, hi, idx, pos, vel, omega, box, lgrad, radius, mass, species, e_star, damping, friction,
                  kratio, lin_k, dt, flags, history, branch, normal, fn_out, ft_out, over_out):
        """Loop 1 over the slots ``lo ≤ s < hi``; outputs are indexed by s − lo. Arrays are
        C-ordered; angular arrays are ``(n, a)`` with a = 1 in 2D. Padded slots (i ≥ n)
        get zeros (an overlap of 0 where the reference pass has 2 R_0: both inactive)."""
        hertz = (flags & FLAG_HERTZ) != 0
        damped = (flags & FLAG_DAMPED) != 0
        tangential = (flags & FLAG_TANGENTIAL) != 0
        rotation = (flags & FLAG_ROTATION) != 0
        deforming = (flags & FLAG_DEFORMING) != 0
        periodic = (flags & FLAG_PERIODIC) != 0
        n, d = pos.shape
        a = omega.shape[1]
        n_species = int(math.sqrt(e_star.shape[0]) + 0.5)
        for slot in range(lo, hi):
            s = slot - lo
            i = idx[0, slot]
            j = idx[1, slot]
            if i >= n:
                fn_out[s] = 0.0
                over_out[s] = 0.0
                for c in range(d):
                    branch[s, c] = 0.0
                    normal[s, c] = 0.0
                    ft_out[s, c] = 0.0
                continue
            ic, jc = i, j
            dx = pos[jc, 0] - pos[ic, 0]
            dy = pos[jc, 1] - pos[ic, 1]
            dz = pos[jc, 2] - pos[ic, 2] if d == 3 else 0.0
            if periodic:   # minimum image in fractional coordinates, then B s
                dx -= np.rint(dx)
                dy -= np.rint(dy)
                if d == 3:
                    dz -= np.rint(dz)
                    bx = box[0, 0] * dx + box[0, 1] * dy + box[0, 2] * dz
                    by = box[1, 0] * dx + box[1, 1] * dy + box[1, 2] * dz
                    bz = box[2, 0] * dx + box[2, 1] * dy + box[2, 2] * dz
                else:
                    bx = box[0, 0] * dx + box[0, 1] * dy
                    by = box[1, 0] * dx + box[1, 1] * dy
                    bz = 0.0
            else:
                bx, by, bz = dx, dy, dz
            dist2 = bx * bx + by * by + bz * bz
            dist = math.sqrt(dist2) if dist2 > 0 else 0.0
            inv = 1.0 / dist if dist > 0 else 1.0
            nx, ny, nz = bx * inv, by * inv, bz * inv
            branch[s, 0], branch[s, 1] = bx, by
            normal[s, 0], normal[s, 1] = nx, ny
            if d == 3:
                branch[s, 2], normal[s, 2] = bz, nz
            ri, rj = radius[ic], radius[jc]
            overlap = ri + rj - dist
            over_out[s] = overlap
            fn = 0.0
            tx, ty, tz = 0.0, 0.0, 0.0
            if overlap > 0:
                q = species[ic] * n_species + species[jc]
                r_star = ri * rj / (ri + rj)
                vx = vel[ic, 0] - vel[jc, 0]
                vy = vel[ic, 1] - vel[jc, 1]
                vz = vel[ic, 2] - vel[jc, 2] if d == 3 else 0.0
                if deforming:   # homogeneous part of the velocity: L (x_i − x_j)
                    vx -= lgrad[0, 0] * bx + lgrad[0, 1] * by + (lgrad[0, 2] * bz if d == 3 else 0.0)
                    vy -= lgrad[1, 0] * bx + lgrad[1, 1] * by + (lgrad[1, 2] * bz if d == 3 else 0.0)
                    if d == 3:
                        vz -= lgrad[2, 0] * bx + lgrad[2, 1] * by + lgrad[2, 2] * bz
                rate = vx * nx + vy * ny + vz * nz
                root = math.sqrt(overlap)
                if hertz:
                    k = 4.0 / 3.0 * e_star[q] * math.sqrt(r_star)
                    fn = k * (overlap * root)
                    kt_el = 1.5 * k * root
                else:
                    k = lin_k if lin_k > 0 else 2.0 * e_star[q] * r_star
                    fn = k * overlap
                    kt_el = k
                if damped:
                    mi, mj = mass[ic], mass[jc]
                    shape = math.sqrt(root) if hertz else 1.0
                    fn = max(fn + damping[q] * math.sqrt(mi * mj / (mi + mj) * k) * shape * rate, 0.0)
                if tangential:
                    cx, cy, cz = vx, vy, vz
                    if rotation:   # ω × (lever n) at both ends, levers R − δ/2
                        li, lj = ri - 0.5 * overlap, rj - 0.5 * overlap
                        if a == 3:
                            sx = li * omega[ic, 0] + lj * omega[jc, 0]
                            sy = li * omega[ic, 1] + lj * omega[jc, 1]
                            sz = li * omega[ic, 2] + lj * omega[jc, 2]
                            cx += sy * nz - sz * ny
                            cy += sz * nx - sx * nz
                            cz += sx * ny - sy * nx
                        else:
                            w = li * omega[ic, 0] + lj * omega[jc, 0]
                            cx -= w * ny
                            cy += w * nx
                    vn = cx * nx + cy * ny + cz * nz
                    hx, hy = history[slot, 0], history[slot, 1]
                    hz = history[slot, 2] if d == 3 else 0.0
                    hn = hx * nx + hy * ny + hz * nz
                    px, py, pz = hx - hn * nx, hy - hn * ny, hz - hn * nz
                    old2 = hx * hx + hy * hy + hz * hz
                    new2 = px * px + py * py + pz * pz
                    keep = math.sqrt(old2 / new2) if new2 > 0 else 0.0   # rotate onto the plane, keep |F_t|
                    ktdt = kratio[q] * kt_el * dt
                    tx = px * keep - ktdt * (cx - vn * nx)
                    ty = py * keep - ktdt * (cy - vn * ny)
                    tz = pz * keep - ktdt * (cz - vn * nz)
                    size2 = tx * tx + ty * ty + tz * tz
                    limit = friction[q] * fn
                    if size2 >= limit * limit:   # Coulomb slider (the square root only when sliding)
                        f = limit / math.sqrt(size2) if size2 > 0 else 1.0
                        tx, ty, tz = tx * f, ty * f, tz * f
            fn_out[s] = fn
            ft_out[s, 0], ft_out[s, 1] = tx, ty
            if d == 3:
                ft_out[s, 2] = tz
    @njit(boundscheck=False, error_model="numpy", cache=True, nogil=True)
    def particle_pass(lo, hi, n_slots, flags, slots, radius, fn_out, normal, ft_out, over_out, force, torque):
        """Loop 2 over the particles ``lo ≤ p < hi`` (outputs indexed by p − lo): the sums over
        each particle's slots, in slot-map order (the same order whatever the split)."""
        tangential = (flags & FLAG_TANGENTIAL) != 0
        rotation = (flags & FLAG_ROTATION) != 0
        d = normal.shape[1]
        a = torque.shape[1]
        width = slots.shape[1]
        last = n_slots - 1            # always padding (see jaxdem.space.neighbors.slot_map)
        for p in range(lo, hi):
            q = p - lo
            fx, fy, fz = 0.0, 0.0, 0.0
            mx, my, mz = 0.0, 0.0, 0.0
            rp = radius[p]
            for c in range(width):
                code = slots[p, c]
                if code == last:      # a row's entries fill its head; the rest name the last slot
                    break
                on_j = code < 0
                s = ~code if on_j else code
                fn = fn_out[s]
                nx, ny = normal[s, 0], normal[s, 1]
                nz = normal[s, 2] if d == 3 else 0.0
                tx, ty = ft_out[s, 0], ft_out[s, 1]
                tz = ft_out[s, 2] if d == 3 else 0.0
                sign = -1.0 if on_j else 1.0          # the force on j is the opposite
                fx += sign * (tx - fn * nx)
                fy += sign * (ty - fn * ny)
                fz += sign * (tz - fn * nz)
                if rotation and tangential:          # (R_p − δ/2) n × F_t at both ends
                    lever = rp - 0.5 * max(over_out[s], 0.0)
                    mz += lever * (nx * ty - ny * tx)
                    if a == 3:
                        mx += lever * (ny * tz - nz * ty)
                        my += lever * (nz * tx - nx * tz)
            force[q, 0], force[q, 1] = fx, fy
            if d == 3:
                force[q, 2] = fz
            if a == 3:
                torque[q, 0], torque[q, 1], torque[q, 2] = mx, my, mz
            else:
                torque[q, 0] = mz

    @njit(parallel=True, boundscheck=False, error_model="numpy", cache=True, nogil=True)
    def both_passes(chunks, idx, pos, vel, omega, box, lgrad, radius, mass, species, e_star, damping, friction,
                    kratio, lin_k, dt, flags, history, slots, branch, normal, fn_out, ft_out, over_out,
                    force, torque):
        """Both loops over ``chunks`` pieces each, run on Numba's threads. The pieces of loop 1
        share out the real pairs (the head of the list), the padding after them is zeroed apart."""
        n = pos.shape[0]
        size = fn_out.shape[0]
        n_pairs = np.searchsorted(idx[0], n)   # pairs fill the first slots, then padding (i = n)
        for k in prange(chunks + 1):
            lo = n_pairs if k == chunks else (k * n_pairs) // chunks
            hi = size if k == chunks else ((k + 1) * n_pairs) // chunks
            slot_pass(lo, hi, idx, pos, vel, omega, box, lgrad, radius, mass, species, e_star, damping,
                      friction, kratio, lin_k, dt, flags, history, branch[lo:hi], normal[lo:hi], fn_out[lo:hi],
                      ft_out[lo:hi], over_out[lo:hi])
        for k in prange(chunks):
            lo = (k * n) // chunks
            hi = ((k + 1) * n) // chunks
            particle_pass(lo, hi, idx.shape[1], flags, slots, radius, fn_out, normal, ft_out, over_out, force[lo:hi],
                          torque[lo:hi])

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

    @njit(inline="always")
    def _words(address, count):
        return carray(_pointer(address), (count,), dtype=np.int64)

    @njit(inline="always")
    def _data(table, k):
        """Data pointer of buffer ``k`` of an args/rets pointer table."""
        return _pointer(_words(table[k], 4)[3])

    def _make_handler(real):
        f = real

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

        @cfunc(types.voidptr(types.CPointer(types.int64)))
        def handler(frame):
            if _metadata(frame):
                return _pointer(0)
            a = _words(frame[_ARGS], 17)
            r = _words(frame[_RETS], 7)
            dims = carray(_data(a, 0), (8,), dtype=np.int32)
            n, d, na, ns, w, n_sp2, flags, chunks = dims[0], dims[1], dims[2], dims[3], dims[4], dims[5], dims[6], dims[7]
            scalars = carray(_data(a, 14), (2,), dtype=f)
            both_passes(chunks, carray(_data(a, 1), (2, ns), dtype=np.int32), carray(_data(a, 2), (n, d), dtype=f),
                        carray(_data(a, 3), (n, d), dtype=f), carray(_data(a, 4), (n, na), dtype=f),
                        carray(_data(a, 5), (d, d), dtype=f), carray(_data(a, 6), (d, d), dtype=f),
                        carray(_data(a, 7), (n,), dtype=f), carray(_data(a, 8), (n,), dtype=f),
                        carray(_data(a, 9), (n,), dtype=np.int32), carray(_data(a, 10), (n_sp2,), dtype=f),
                        carray(_data(a, 11), (n_sp2,), dtype=f), carray(_data(a, 12), (n_sp2,), dtype=f),
                        carray(_data(a, 13), (n_sp2,), dtype=f), scalars[0], scalars[1], flags,
                        carray(_data(a, 15), (ns, d), dtype=f), carray(_data(a, 16), (n, w), dtype=np.int32),
                        carray(_data(r, 0), (ns, d), dtype=f), carray(_data(r, 1), (ns, d), dtype=f),
                        carray(_data(r, 2), (ns,), dtype=f), carray(_data(r, 3), (ns, d), dtype=f),
                        carray(_data(r, 4), (ns,), dtype=f), carray(_data(r, 5), (n, d), dtype=f),
                        carray(_data(r, 6), (n, na), dtype=f))
            return _pointer(0)

        return handler


_registered: dict = {}


def _target(dtype) -> str:
    """Register (once per process) and name the FFI target for ``dtype``."""
    name = _TARGET.format(np.dtype(dtype).name)
    if name not in _registered:
        if not HAVE_NUMBA:
            raise RuntimeError("the fused pair pass needs numba (pip install numba); "
                               "set run.pair_kernel = \"xla\" to use the jax.numpy pass")
        new_capsule = ctypes.pythonapi.PyCapsule_New
        new_capsule.restype = ctypes.py_object
        new_capsule.argtypes = (ctypes.c_void_p, ctypes.c_char_p, ctypes.c_void_p)
        handler = _make_handler(np.dtype(dtype).type)
        jax.ffi.register_ffi_target(name, new_capsule(handler.address, b"xla._CUSTOM_CALL_TARGET", None),
                                    platform="cpu")
        _registered[name] = handler          # keeps the compiled function alive
    return name


def flags_of(features) -> int:
    """The static features as the ``flags`` bits the loops branch on."""
    bits = ((features.law is NormalLaw.HERTZ, FLAG_HERTZ), (features.normal_damping, FLAG_DAMPED),
            (features.tangential, FLAG_TANGENTIAL), (features.rotation, FLAG_ROTATION),
            (features.deforming, FLAG_DEFORMING), (features.periodic, FLAG_PERIODIC))
    return sum(bit for on, bit in bits if on)


#: Pieces each loop is cut into for Numba's threads (a few per thread, for balance); the
#: results do not depend on it: every slot and every particle sum is computed alone.
CHUNKS_PER_THREAD = 4


def fused_pair_sums(features, params, state):
    """Contacts of every slot of the list and their sums onto particles, in one FFI call.

    Returns what :func:`jaxdem.engine.forces._pair_sums` returns for the whole list:
    ``(ContactSet, force (n, dim), torque, new history (capacity, dim))``.
    """
    n, dim = state.position.shape
    dtype = state.position.dtype
    idx = state.neighbors.idx
    slots = state.neighbors.slots
    capacity, width = idx.shape[1], slots.shape[1]
    a = 1 if dim == 2 else 3
    pt = params.pairs
    chunks = max(1, min(numba.get_num_threads() * CHUNKS_PER_THREAD, capacity // 512))
    dims = np.array([n, dim, a, capacity, width, pt.effective_young.size, flags_of(features), chunks], np.int32)
    flat = lambda t: jnp.asarray(t, dtype).reshape(-1)
    scalars = jnp.stack([jnp.asarray(params.linear_stiffness, dtype), jnp.asarray(params.dt, dtype)])
    sd = jax.ShapeDtypeStruct
    out_types = (sd((capacity, dim), dtype), sd((capacity, dim), dtype), sd((capacity,), dtype),
                 sd((capacity, dim), dtype), sd((capacity,), dtype), sd((n, dim), dtype), sd((n, a), dtype))
    # the new tangential forces overwrite the history operand (15 → output 3): each slot reads its
    # own history before writing it, and the step consumes only the new one, so XLA neither
    # allocates a fresh buffer nor copies it back into the loop carry (≈ 85 µs a step at 8,000)
    call = jax.ffi.ffi_call(_target(dtype), out_types, vmap_method="sequential", input_output_aliases={15: 3})
    branch, normal, fn, ft, overlap, force, torque = call(
        jnp.asarray(dims), idx.astype(jnp.int32), state.position, state.velocity,
        state.angular_velocity.reshape(n, a).astype(dtype), state.box.astype(dtype),
        state.strain_rate.astype(dtype), params.radius.astype(dtype), params.mass.astype(dtype),
        params.species.astype(jnp.int32), flat(pt.effective_young), flat(pt.damping), flat(pt.friction),
        flat(pt.stiffness_ratio), scalars, state.pair_history.astype(dtype), slots.astype(jnp.int32))
    valid = idx[0] < n
    i, j = jnp.where(valid, idx[0], n), jnp.where(valid, idx[1], n)
    mu = pt.friction[params.species[jnp.minimum(i, n - 1)], params.species[jnp.minimum(j, n - 1)]]
    pairs = ContactSet(i=i, j=j, active=valid & (overlap > 0), branch=branch, normal=normal,
                       normal_force=fn, tangential_force=ft, friction=mu)
    return pairs, force, torque.reshape(state.angular_velocity.shape), ft
