"""Shared helpers for the physics test files (no tests here).

The helpers drive a scene's own pure step function (``scene.step_fn()``) in a
jitted ``lax.scan`` and record raw state every ``every`` steps, so that every
physical quantity checked by the tests is computed independently in numpy from
positions and velocities. Batches of parameter/velocity variants of one scene
are run with ``vmap`` so that each scene structure compiles once.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxdem.engine import Material

GLASS = dict(young_modulus=4.8e10, poisson_ratio=0.2, density=2800.0)


def glass(friction=0.0, restitution=1.0, **kw):
    return {"glass": Material(**{**GLASS, **kw}, friction=friction, restitution=restitution)}


def sphere_mass(radius, density=GLASS["density"]):
    return 4.0 / 3.0 * np.pi * radius**3 * density


def e_star_pair(young=GLASS["young_modulus"], nu=GLASS["poisson_ratio"]):
    """E* of two spheres of the same material."""
    return young / (2.0 * (1.0 - nu**2))


def e_star_wall(young=GLASS["young_modulus"], nu=GLASS["poisson_ratio"]):
    """E* of a sphere against a rigid wall."""
    return young / (1.0 - nu**2)


#: Hertz contact time over δ_max / v: 2 ∫₀¹ (1 − x^{5/2})^{−1/2} dx = (4/5) B(2/5, 1/2) = 2.94328…
#: (Johnson 1985 §11.1 rounds the resulting 2.86827… (m*²/(R* E*² v))^{1/5} to 2.868, which is
#: 9.4e-5 off: more than the simulated impacts' error).
HERTZ_TIME = 0.8 * math.gamma(0.4) * math.gamma(0.5) / math.gamma(0.9)


def hertz_impact(m_star, r_star, e_star, v):
    """Analytic Hertz impact (Johnson 1985 §11.1): contact time, peak overlap, peak force."""
    d_max = (15.0 * m_star * v**2 / (16.0 * e_star * np.sqrt(r_star))) ** 0.4
    t_c = HERTZ_TIME * d_max / v
    f_max = 4.0 / 3.0 * e_star * np.sqrt(r_star) * d_max**1.5
    return t_c, d_max, f_max


def recorder(scene, n_records, every=1):
    """Jitted ``(params, state) -> (final_state, records)``.

    ``records`` holds position, velocity, angular velocity and box after every
    ``every`` steps (``n_records`` rows); row -1 is not the initial state.
    """
    step = scene.step_fn()

    def run_one(params, state):
        def body(st, _):
            st = lax.fori_loop(0, every, lambda _, s: step(params, s), st)
            return st, dict(position=st.position, velocity=st.velocity,
                            angular_velocity=st.angular_velocity, box=st.box, rebuilds=st.rebuilds)

        return lax.scan(body, state, None, length=n_records)

    return run_one


def run_batch(scene, params_list, state_list, n_records, every=1):
    """Run variants of one scene (same static structure) in one compiled, vmapped scan.

    Returns a dict of numpy arrays with a leading batch axis, and the final states. The
    members' velocity records must differ from each other by more than round-off (1e-4 of
    the largest speed): every caller batches variants that behave differently, so equal
    members would mean the batch lost its parameters (and each member's check would pass on
    another member's results).
    """
    stack = lambda *xs: jnp.stack(xs)
    params = jax.tree.map(stack, *params_list)
    state = jax.tree.map(stack, *state_list)
    final, rec = jax.jit(jax.vmap(recorder(scene, n_records, every)))(params, state)
    rec = {k: np.asarray(v) for k, v in rec.items()}
    v = rec["velocity"].astype(np.float64)
    scale = np.max(np.abs(v))
    for a in range(len(v)):
        for b in range(a):
            apart = np.max(np.abs(v[a] - v[b]))
            assert apart > 1e-4 * scale, f"batch members {b} and {a} differ by {apart / scale:.1e} only"
    return final, rec


def run_single(scene, n_records, every=1, params=None, state=None):
    params = scene.params if params is None else params
    state = scene.state if state is None else state
    final, rec = jax.jit(recorder(scene, n_records, every))(params, state)
    return final, {k: np.asarray(v) for k, v in rec.items()}


def crossing_times(t, gap):
    """Start and end of a contact: where the surface ``gap`` (sampled at times ``t``)
    first turns negative and last turns positive again, by linear interpolation."""
    neg = gap < 0
    idx = np.flatnonzero(neg)
    assert idx.size, "no contact happened"
    a, b = idx[0], idx[-1]
    assert a > 0 and b < gap.size - 1, "contact not fully inside the record"
    t_in = t[a - 1] + (t[a] - t[a - 1]) * gap[a - 1] / (gap[a - 1] - gap[a])
    t_out = t[b] + (t[b + 1] - t[b]) * gap[b] / (gap[b] - gap[b + 1])
    return t_in, t_out


def xla_dot_reduce_is_correct() -> bool:
    """Canary for an XLA:CPU bug (jaxlib 0.10.2): YNNPACK fusions of a small dot with
    a reduction, e.g. ``vmap(lambda s: sum((B @ s)**2))`` over more than 16384 float64
    3-vectors (128 KiB), return wrong values past that size. jax-md's neighbor lists
    compute exactly this, and then silently drop pairs in 3D. The fix is
    ``XLA_FLAGS=--xla_cpu_experimental_ynn_fusion_type=`` set before jax (or jax_md)
    starts its backend.
    """
    rng = np.random.default_rng(0)
    box = np.triu(rng.normal(size=(3, 3)) * 0.1) + np.eye(3)
    s = rng.random((20000, 3))
    b = jnp.asarray(box)
    got = np.asarray(jax.jit(jax.vmap(lambda v: jnp.sum((b @ v) ** 2)))(jnp.asarray(s)))
    return bool(np.allclose(got, np.sum((s @ box.T) ** 2, -1), rtol=1e-12, atol=0))


XLA_BUG = ("XLA:CPU computes fused dot+reduce wrongly beyond 16384 rows (YNNPACK fusion): set "
           "XLA_FLAGS=--xla_cpu_experimental_ynn_fusion_type= before jax_md is imported")


def minimum_image(ds):
    """Wrap fractional differences into [-1/2, 1/2)."""
    return ds - np.floor(ds + 0.5)


def relaxed_packing(n, dim, phi, seed, radius=1.0e-3, spread=0.4, iters=400, box_rows=None):
    """A random periodic packing at solid fraction ``phi`` with its overlaps relaxed.

    Radii are uniform in [1, 1 + spread] × ``radius``; the centres are placed at
    random and moved down the gradient of the harmonic overlap energy, so that
    above jamming the packing keeps small overlaps (a few 1e-3 of a diameter).
    ``box_rows`` (cell vectors as rows, scaled to the volume) may shear the cell.
    Returns ``(box_rows, real positions, radii)`` as numpy arrays.
    """
    rng = np.random.default_rng(seed)
    r = radius * (1.0 + spread * rng.random(n))
    vol = np.sum(np.pi * r**2 if dim == 2 else 4.0 / 3.0 * np.pi * r**3) / phi
    shape = np.eye(dim) if box_rows is None else np.asarray(box_rows, float)
    rows = shape * (vol / abs(np.linalg.det(shape))) ** (1.0 / dim)
    box = rows.T  # columns are cell vectors
    s = rng.random((n, dim))
    sigma = r[:, None] + r[None, :]
    step = 0.2 * radius
    for _ in range(iters):
        dx = minimum_image(s[None, :, :] - s[:, None, :]) @ box.T  # x_j - x_i
        d = np.linalg.norm(dx, axis=-1) + np.eye(n)
        ov = np.maximum(sigma - d, 0.0) * (1 - np.eye(n))
        push = -np.sum((ov / d)[..., None] * dx, axis=1)  # move i away from overlapping j
        s = s + np.linalg.solve(box, (step * push / radius).T).T
        s -= np.floor(s)
    return rows, s @ box.T, r


def brute_force_contacts(frac, box, radius):
    """Overlapping pairs {(i, j): overlap} by an O(N^2) check over all 3^d images."""
    n, dim = frac.shape
    shifts = np.array(np.meshgrid(*[[-1, 0, 1]] * dim, indexing="ij")).reshape(dim, -1).T
    ds = frac[None, :, :] - frac[:, None, :]
    ds = ds - np.round(ds)
    dist = np.min(np.linalg.norm((ds[:, :, None, :] + shifts[None, None]) @ box.T, axis=-1), axis=-1)
    overlap = radius[:, None] + radius[None, :] - dist
    i, j = np.nonzero(np.triu(overlap > 0, 1))
    return {(int(a), int(b)): float(overlap[a, b]) for a, b in zip(i, j)}



def elastic_energy(scene, frac, box, model="hertz_mindlin"):
    """Elastic energy of all overlapping pairs (all periodic images) of a one-material scene, numpy:
    Hertz 8/15 E* √R* δ^{5/2}, linear E* R* δ² (k_n = 2E*R*)."""
    r = np.asarray(scene.params.radius, float)
    e_star = float(scene.params.pairs.effective_young[0, 0])
    total = 0.0
    for (i, j), d in brute_force_contacts(frac, box, r).items():
        rs = r[i] * r[j] / (r[i] + r[j])
        total += 8.0 / 15.0 * e_star * np.sqrt(rs) * d**2.5 if model == "hertz_mindlin" else e_star * rs * d**2
    return total


def hertz_potential(frac, box, radius, e_star):
    """Elastic energy 8/15 E* √R* δ^{5/2} summed over overlapping pairs."""
    c = brute_force_contacts(frac, box, radius)
    total = 0.0
    for (i, j), d in c.items():
        rs = radius[i] * radius[j] / (radius[i] + radius[j])
        total += 8.0 / 15.0 * e_star * np.sqrt(rs) * d**2.5
    return total, len(c)
