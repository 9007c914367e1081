"""Physics checks for jaxdem.measure: Love stress, coordination, fabric, anisotropy."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)

from jaxdem.measure import (  # noqa: E402
    ContactSet,
    cell_volume,
    contact_counts,
    coordination_number,
    coordination_number_without_rattlers,
    deviatoric_invariants,
    fabric_anisotropy,
    fabric_tensor,
    love_stress,
    mean_stress,
    mobilised_friction_angle_deg,
    normal_force_anisotropy,
    principal_stresses,
    rose_histogram,
    sliding_ratio,
    stress_volume,
    symmetric_part,
    tangential_force_anisotropy,
    to_compression_positive,
    unbalanced_force_index,
    void_ratio,
)


def _capacity(m):
    """Slot capacity: a few fixed sizes so that jit compiles once per size."""
    for cap in (16, 8192, 131072):
        if m <= cap:
            return cap
    raise ValueError(m)


def make_contacts(i, j, branch, normal_force, tangential_force=None, friction=0.5, active=None, n=None):
    """Padded ContactSet from numpy pieces; normals from the branch vectors.

    Padded slots hold index ``n`` (default: one past the largest index) and
    deliberately non-zero garbage, which every measurement must mask out.
    """
    branch = np.asarray(branch, dtype=np.float64)
    m, d = branch.shape
    cap = _capacity(m)
    i, j = np.asarray(i), np.asarray(j)
    if n is None:
        n = int(max(i.max(), j.max())) + 1
    length = np.linalg.norm(branch, axis=1, keepdims=True)
    normal = branch / np.where(length > 0, length, 1.0)
    if tangential_force is None:
        tangential_force = np.zeros((m, d))
    if active is None:
        active = np.ones(m, dtype=bool)
    friction = np.broadcast_to(np.asarray(friction, dtype=np.float64), (m,))
    garbage_vec = np.zeros((cap - m, d))
    garbage_vec[:, 0] = 1.0

    def pad(x, fill):
        x = np.asarray(x)
        return np.concatenate([x, np.broadcast_to(np.asarray(fill, dtype=x.dtype), (cap - m,) + x.shape[1:])])

    return ContactSet(
        i=jnp.asarray(pad(i, n), dtype=jnp.int32),
        j=jnp.asarray(pad(j, n), dtype=jnp.int32),
        active=jnp.asarray(pad(np.asarray(active, dtype=bool), False)),
        branch=jnp.asarray(pad(branch, garbage_vec)),
        normal=jnp.asarray(pad(normal, garbage_vec)),
        normal_force=jnp.asarray(pad(np.asarray(normal_force, dtype=np.float64), 1.0)),
        tangential_force=jnp.asarray(pad(np.asarray(tangential_force, dtype=np.float64), 0.5 * garbage_vec[:, ::-1])),
        friction=jnp.asarray(pad(friction, 0.1)),
    )


def isotropic_normals(dim, m):
    """Deterministic, nearly uniform unit vectors (regular angles / Fibonacci sphere)."""
    k = np.arange(m) + 0.5
    if dim == 2:
        theta = 2 * np.pi * k / m
        return np.stack([np.cos(theta), np.sin(theta)], axis=1)
    z = 1 - 2 * k / m
    phi = np.pi * (3 - np.sqrt(5)) * np.arange(m)
    s = np.sqrt(1 - z**2)
    return np.stack([z, s * np.cos(phi), s * np.sin(phi)], axis=1)  # axis 1 = polar axis


def contacts_from_normals(normals, normal_force=None, tangential_on_j=None):
    m, d = normals.shape
    fn = np.ones(m) if normal_force is None else normal_force
    ft = np.zeros((m, d)) if tangential_on_j is None else -tangential_on_j
    idx = np.arange(m)
    return make_contacts(idx, idx, 1e-3 * normals, fn, ft)


@jax.jit
def fabric_and_forces(c):
    """All fabric/force measures in one jitted call (one compile per shape)."""
    return {
        "fabric": fabric_tensor(c),
        "a_c": fabric_anisotropy(c),
        "a_n": normal_force_anisotropy(c),
        "a_t": tangential_force_anisotropy(c),
        "stress": love_stress(c, 1e-6),
    }


def random_deviator(dim, scale, rng):
    a = rng.normal(size=(dim, dim))
    a = 0.5 * (a + a.T)
    a -= np.trace(a) / dim * np.eye(dim)
    return scale * a / np.sqrt(np.sum(a * a))


# ----------------------------------------------------------------- Love stress


@pytest.mark.parametrize("dim", [2, 3])
def test_love_stress_hand_computed(dim):
    # Contact A along x: l = (1, 0), F_n = 2. Contact B along y: l = (0, 0.5),
    # F_n = 4, tangential force on i = (3, 0). V = 2.
    # sigma = (1/V) sum (-F_n n + F_t) (x) l
    #       = ([[-2, 0], [0, 0]] + [[0, 1.5], [0, -2]]) / 2 = [[-1, 0.75], [0, -1]]
    pad = [0.0] * (dim - 2)
    branch = [[1.0, 0.0] + pad, [0.0, 0.5] + pad]
    ft = [[0.0, 0.0] + pad, [3.0, 0.0] + pad]
    c = make_contacts([0, 1], [1, 2], branch, [2.0, 4.0], ft)
    sigma = love_stress(c, 2.0)
    expected = np.zeros((dim, dim))
    expected[:2, :2] = [[-1.0, 0.75], [0.0, -1.0]]
    np.testing.assert_allclose(sigma, expected, atol=1e-14)
    np.testing.assert_allclose(symmetric_part(sigma)[0, 1], 0.375)
    # purely repulsive contacts compress: negative (mechanics sign), positive reported
    c_rep = make_contacts([0, 1], [1, 2], branch, [2.0, 4.0])
    assert np.all(np.linalg.eigvalsh(love_stress(c_rep, 2.0))[:2] < 0)
    assert np.all(principal_stresses(to_compression_positive(love_stress(c_rep, 2.0)))[:2] > 0)


@pytest.mark.parametrize("dim", [2, 3])
def test_love_stress_equals_particle_virial(dim):
    rng = np.random.default_rng(dim)
    n, m = 12, 30
    x = rng.uniform(0, 1, size=(n, dim))
    i = rng.integers(0, n, size=m)
    j = (i + rng.integers(1, n, size=m)) % n
    branch = x[j] - x[i]
    length = np.linalg.norm(branch, axis=1)
    normal = branch / length[:, None]
    r_i = length * rng.uniform(0.3, 0.7, size=m)  # contact point x_i + r_i n
    fn = rng.uniform(0.5, 2.0, size=m)
    t = rng.normal(size=(m, dim))
    t -= np.sum(t * normal, axis=1, keepdims=True) * normal
    ft_on_i = 0.3 * t
    # padded and inactive slots with garbage that must be ignored
    pad = 5
    i_all = np.concatenate([i, np.full(pad, n)])
    j_all = np.concatenate([j, np.full(pad, n)])
    branch_all = np.concatenate([branch, rng.normal(size=(pad, dim))])
    fn_all = np.concatenate([fn, np.full(pad, 7.0)])
    ft_all = np.concatenate([ft_on_i, rng.normal(size=(pad, dim))])
    active = np.concatenate([np.ones(m, bool), np.zeros(pad, bool)])
    c = make_contacts(i_all, j_all, branch_all, fn_all, ft_all, active=active)
    volume = 0.7

    # independent: sum over particles of f_on_p (x) (x_contact - x_p)
    sigma_np = np.zeros((dim, dim))
    for k in range(m):
        xc = x[i[k]] + r_i[k] * normal[k]
        f_on_i = -fn[k] * normal[k] + ft_on_i[k]
        sigma_np += np.outer(f_on_i, xc - x[i[k]])
        sigma_np += np.outer(-f_on_i, xc - x[j[k]])
    sigma_np /= volume

    sigma = jax.jit(love_stress)(c, volume)
    np.testing.assert_allclose(sigma, sigma_np, rtol=1e-12, atol=1e-12)

    # gradients flow and are finite through masked slots
    def trace_stress(fn_vec):
        return jnp.trace(love_stress(dataclasses.replace(c, normal_force=fn_vec), volume))

    g = jax.grad(trace_stress)(c.normal_force)
    assert np.all(np.isfinite(g))
    np.testing.assert_allclose(g[m:], 0.0)


@pytest.mark.parametrize("dim", [2, 3])
def test_stress_force_fabric_relation(dim):
    # uniform branch length: s'/p = 2/(d+2) (a_c + a_n) + d/(d+2) a_t, exactly
    rng = np.random.default_rng(10 + dim)
    m = 400
    normal = rng.normal(size=(m, dim))
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    fn = rng.uniform(0.1, 3.0, size=m)
    t = rng.normal(size=(m, dim))
    t -= np.sum(t * normal, axis=1, keepdims=True) * normal
    c = make_contacts(np.arange(m), np.arange(m), 2e-3 * normal, fn, 0.2 * t)

    r = fabric_and_forces(c)
    s = np.asarray(to_compression_positive(r["stress"]))
    s = 0.5 * (s + s.T)
    p = np.trace(s) / dim
    lhs = (s - p * np.eye(dim)) / p
    rhs = 2 / (dim + 2) * (r["a_c"][0] + r["a_n"][0]) + dim / (dim + 2) * r["a_t"][0]
    np.testing.assert_allclose(lhs, rhs, atol=1e-12)


# ---------------------------------------------------------------- coordination


def test_coordination_hand_graph_with_rattlers():
    # K4 on 0..3 (6 contacts), 4 touches 0 only (rattler), 5..9 touch nobody;
    # one inactive slot 4-5 and one padded slot.
    n = 10
    pairs = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3), (0, 4), (4, 5), (n, n)]
    active = [True] * 7 + [False, False]
    i, j = np.array(pairs).T
    c = make_contacts(i, j, np.tile([1.0, 0.0], (len(pairs), 1)), np.ones(len(pairs)), active=active, n=n)
    np.testing.assert_array_equal(contact_counts(c, n), [4, 3, 3, 3, 1, 0, 0, 0, 0, 0])
    np.testing.assert_allclose(coordination_number(c, n), 2 * 7 / 10)
    z_nr, rattlers = jax.jit(coordination_number_without_rattlers, static_argnums=(1, 2))(c, n, 2)
    np.testing.assert_allclose(z_nr, 3.0)
    np.testing.assert_allclose(rattlers, 6 / 10)


@pytest.mark.parametrize("dim", [2, 3])
def test_rattler_loop_removes_chain(dim):
    # core K_{dim+2}: every core particle has dim+1 contacts and stays.
    # A chain c0-c1-c2-c3 hangs on it; c3 has one contact, and each removal
    # leaves the next chain particle with dim contacts, so the whole chain goes
    # (a single pass would only remove c3).
    core = list(range(dim + 2))
    pairs = [(a, b) for a in core for b in core if a < b]
    c0, c1, c2, c3 = (dim + 2 + k for k in range(4))
    pairs += [(c0, c1), (c1, c2), (c2, c3)]
    pairs += [(c0, core[k]) for k in range(dim)]
    pairs += [(c1, core[k]) for k in range(dim - 1)]
    pairs += [(c2, core[k + 1]) for k in range(dim - 1)]
    n = 10  # dim + 6 particles in the graph, the rest isolated
    i, j = np.array(pairs).T
    c = make_contacts(i, j, np.tile([1.0] + [0.0] * (dim - 1), (len(pairs), 1)), np.ones(len(pairs)), n=n)
    counts = np.asarray(contact_counts(c, n))
    np.testing.assert_array_equal(counts[[c0, c1, c2, c3]], [dim + 1, dim + 1, dim + 1, 1])
    z_nr, rattlers = coordination_number_without_rattlers(c, n, dim)
    np.testing.assert_allclose(z_nr, dim + 1)  # K_{dim+2}: every particle has dim+1 contacts
    np.testing.assert_allclose(rattlers, 1 - (dim + 2) / n)


def test_sliding_ratio():
    mu = 0.5
    fn = np.array([2.0, 2.0, 2.0, 1.0, 5.0])
    ft_mag = np.array([mu * 2.0, 0.5 * mu * 2.0, mu * 2.0 * (1 - 1e-7), 0.0, 10.0])
    ft = np.stack([np.zeros(5), ft_mag], axis=1)
    active = np.array([True, True, True, True, False])  # the last would slide but is inactive
    c = make_contacts(np.arange(5), np.arange(5), np.tile([1.0, 0.0], (5, 1)), fn, ft, mu, active)
    np.testing.assert_allclose(jax.jit(sliding_ratio)(c), 2 / 4)
    empty = make_contacts([3], [3], [[1.0, 0.0]], [0.0], active=[False])
    assert float(sliding_ratio(empty)) == 0.0


def test_unbalanced_force_index():
    c = make_contacts([0, 0, 2], [1, 1, 2], np.tile([1.0, 0.0], (3, 1)), [1.0, 4.0, 100.0], active=[True, True, False])
    net = jnp.array([[3.0, 4.0], [0.0, 0.0]])
    np.testing.assert_allclose(unbalanced_force_index(net, c), 2.5 / 2.5)
    none = make_contacts([2], [2], [[1.0, 0.0]], [0.0], active=[False])
    assert float(unbalanced_force_index(jnp.zeros((2, 2)), none)) == 0.0
    g = jax.grad(lambda f: unbalanced_force_index(f, c))(jnp.zeros((2, 2)))
    assert np.all(np.isfinite(g))


# -------------------------------------------------------- fabric and anisotropy


@pytest.mark.parametrize("dim", [2, 3])
def test_isotropic_fabric(dim):
    normals = isotropic_normals(dim, 4000)
    c = contacts_from_normals(normals)
    r = fabric_and_forces(c)
    np.testing.assert_allclose(r["fabric"], np.eye(dim) / dim, atol=2e-4)
    np.testing.assert_allclose(np.trace(r["fabric"]), 1.0)
    a_c, a_n, a_t = r["a_c"][1], r["a_n"][1], r["a_t"][1]
    assert float(a_c) < 5e-3 and float(a_n) < 1e-10 and float(a_t) == 0.0
    edges, density = rose_histogram(normals, np.ones(len(normals), bool), 9, dim)
    flat = 1 / np.pi if dim == 2 else 1 / (2 * np.pi)
    np.testing.assert_allclose(density, flat, rtol=0.03)
    assert edges[-1] == pytest.approx(np.pi if dim == 2 else np.pi / 2)


def test_fourier_anisotropy_2d_recovered():
    # E(theta) = (1/2pi)(1 + a cos 2(theta - theta_a)); n ~ -n so sample theta in
    # [0, pi) by inverting the CDF at regular quantiles (deterministic).
    a, theta_a, m = 0.3, 0.4, 8000

    def cdf(t):
        return (t + 0.5 * a * (np.sin(2 * (t - theta_a)) + np.sin(2 * theta_a))) / np.pi

    q = (np.arange(m) + 0.5) / m
    theta = np.pi * q
    for _ in range(30):  # Newton on the monotone CDF, pdf >= (1 - a) / pi > 0
        theta -= (cdf(theta) - q) / ((1 + a * np.cos(2 * (theta - theta_a))) / np.pi)
    np.testing.assert_allclose(cdf(theta), q, atol=1e-14)
    normals = np.stack([np.cos(theta), np.sin(theta)], axis=1)
    c = contacts_from_normals(normals)
    a_tensor, a_scalar = fabric_and_forces(c)["a_c"]
    np.testing.assert_allclose(a_scalar, a, atol=1e-4)
    np.testing.assert_allclose(
        a_tensor, a * np.array([[np.cos(2 * theta_a), np.sin(2 * theta_a)], [np.sin(2 * theta_a), -np.cos(2 * theta_a)]]), atol=1e-4
    )
    edges, density = rose_histogram(normals, np.ones(m, bool), 18, 2)
    mid = 0.5 * (edges[1:] + edges[:-1])
    w = edges[1] - edges[0]
    # bin average of (1/pi)(1 + a cos 2(theta - theta_a))
    expected = (1 + a * np.cos(2 * (mid - theta_a)) * np.sin(w) / w) / np.pi
    np.testing.assert_allclose(density, expected, atol=1e-3)


def test_fabric_anisotropy_3d_recovered_by_sampling():
    rng = np.random.default_rng(3)
    a_true = random_deviator(3, 0.4, rng)  # E(n) = (1 + a_ij n_i n_j) / 4pi
    v = rng.normal(size=(150_000, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    weight = 1 + np.einsum("mi,ij,mj->m", v, a_true, v)
    keep = rng.uniform(0, weight.max(), size=len(v)) < weight
    c = contacts_from_normals(v[keep])
    a_c, mag = fabric_and_forces(c)["a_c"]
    np.testing.assert_allclose(a_c, a_true, atol=0.02)
    np.testing.assert_allclose(mag, np.sqrt(1.5 * np.sum(a_true**2)), atol=0.02)


@pytest.mark.parametrize("dim", [2, 3])
def test_force_anisotropies_recovered(dim):
    # isotropic normals, f_n(n) = f0 (1 + a^n : n n), f_t(n) = f0 (a^t n - (n a^t n) n)
    rng = np.random.default_rng(20 + dim)
    normals = isotropic_normals(dim, 6000)
    a_n_true = random_deviator(dim, 0.5, rng)
    a_t_true = random_deviator(dim, 0.3, rng)
    f0 = 3.0
    fn = f0 * (1 + np.einsum("mi,ij,mj->m", normals, a_n_true, normals))
    at_n = normals @ a_t_true
    ft_on_j = f0 * (at_n - np.sum(at_n * normals, axis=1, keepdims=True) * normals)
    c = contacts_from_normals(normals, fn, ft_on_j)
    r = fabric_and_forces(c)
    a_n, _ = r["a_n"]
    a_t, mag_t = r["a_t"]
    np.testing.assert_allclose(a_n, a_n_true, atol=2e-3)
    np.testing.assert_allclose(a_t, a_t_true, atol=2e-3)
    factor = 0.5 if dim == 2 else 1.5
    np.testing.assert_allclose(mag_t, np.sqrt(factor * np.sum(a_t_true**2)), atol=2e-3)


def test_force_anisotropy_2d_fourier_convention():
    # Rothenburg-Bathurst: f_t(theta) = -f0 a_t sin 2(theta - theta_t) along
    # t = (-sin, cos); f_n(theta) = f0 (1 + a_n cos 2(theta - theta_n))
    m, f0, a_n, th_n, a_t, th_t = 3600, 2.0, 0.4, 0.3, 0.2, -0.5
    theta = 2 * np.pi * (np.arange(m) + 0.5) / m
    normals = np.stack([np.cos(theta), np.sin(theta)], axis=1)
    tangent = np.stack([-np.sin(theta), np.cos(theta)], axis=1)
    fn = f0 * (1 + a_n * np.cos(2 * (theta - th_n)))
    ft = (-f0 * a_t * np.sin(2 * (theta - th_t)))[:, None] * tangent
    c = contacts_from_normals(normals, fn, ft)
    r = fabric_and_forces(c)
    np.testing.assert_allclose(r["a_n"][1], a_n, atol=1e-10)
    np.testing.assert_allclose(r["a_t"][1], a_t, atol=1e-10)
    a_t_tensor = r["a_t"][0]
    np.testing.assert_allclose(0.5 * np.arctan2(a_t_tensor[0, 1], a_t_tensor[0, 0]), th_t, atol=1e-8)


# ---------------------------------------------------------- volumes and signs


def test_void_ratio_one_sphere_and_disc():
    r, L = 0.3, 1.0
    e3 = void_ratio(jnp.array([r]), cell_volume(jnp.eye(3) * L), 3)
    vs = 4 / 3 * math.pi * r**3
    np.testing.assert_allclose(e3, (L**3 - vs) / vs)
    box2 = jnp.array([[L, 0.0], [0.2, L]])  # sheared cell, same area
    as_ = math.pi * r**2
    np.testing.assert_allclose(void_ratio(jnp.array([r]), cell_volume(box2), 2), (L**2 - as_) / as_)
    t = 0.05
    np.testing.assert_allclose(
        void_ratio(jnp.array([r]), stress_volume(box2, 2, t), 2, thickness=t), (L**2 - as_) / as_
    )
    np.testing.assert_allclose(stress_volume(jnp.eye(3) * 2.0, 3), 8.0)
    with pytest.raises(ValueError):
        stress_volume(box2, 2)


def test_friction_angle_and_invariants():
    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    s3 = q @ np.diag([3.0, 2.0, 1.0]) @ q.T
    iso = np.eye(3) * 5.0
    batch = jnp.asarray(np.stack([s3, iso]))

    @jax.jit
    def measures(batch):
        i1, s_ii = deviatoric_invariants(batch)
        grads = (
            jax.grad(lambda s: deviatoric_invariants(s)[1])(batch[1]),
            jax.grad(mobilised_friction_angle_deg)(batch[1]),
        )
        return principal_stresses(batch), mobilised_friction_angle_deg(batch), i1, s_ii, mean_stress(batch), grads

    principal, phi, i1, s_ii, p, grads = measures(batch)
    np.testing.assert_allclose(principal, [[3.0, 2.0, 1.0], [5.0, 5.0, 5.0]], atol=1e-12)
    np.testing.assert_allclose(phi, [30.0, 0.0], atol=1e-10)  # asin(2/4); isotropic: 0
    np.testing.assert_allclose(i1, [6.0, 15.0])
    np.testing.assert_allclose(s_ii, [np.sqrt(2.0), 0.0], atol=1e-12)
    np.testing.assert_allclose(p, [2.0, 5.0])
    assert all(np.all(np.isfinite(g)) for g in grads)  # safe at the isotropic state
    np.testing.assert_allclose(mobilised_friction_angle_deg(jnp.diag(jnp.array([3.0, 1.0]))), 30.0)
    np.testing.assert_allclose(to_compression_positive(-s3), s3)
