"""Triangle walls (3D finite walls, :mod:`jaxdem.geometry.triangles`) against closed forms, brute
force and the infinite plane: the closest point and its feature, one contact per sphere wherever it
touches a mesh (face, shared edge, shared vertex, convex edge and corner), one per face in a concave
corner, the same motion as on a plane while rolling over a mesh's edges and vertices, the switched-off
triangle, the candidate list, and the polygon and mesh checks."""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdem.engine import Material, Triangle, Wall, make_scene, run
from jaxdem.engine.forces import evaluate
from jaxdem.geometry import triangles as tri

E, NU, RHO = 5.0e7, 0.25, 2500.0
R = 0.001
G = 9.81


def mats(friction=0.0, restitution=1.0, rolling_friction=0.0):
    return {"g": Material(E, NU, RHO, friction, restitution, rolling_friction)}


def hertz_wall(delta):
    return 4 / 3 * E / (1.0 - NU**2) * np.sqrt(R) * delta**1.5


def scene(position, triangles=(), walls=(), friction=0.0, restitution=1.0, gravity=None, rolling_friction=None,
          domain=(0.1, 0.1, 0.1), **kw):
    position = np.atleast_2d(np.asarray(position, float))
    n = len(position)
    return make_scene(dim=3, position=position, radius=np.full(n, R), species=np.zeros(n, int),
                      materials=mats(friction, restitution, rolling_friction or 0.0), species_names=["g"],
                      triangles=triangles, walls=walls, gravity=gravity, pair_kernel="xla",
                      rolling=rolling_friction is not None, domain=list(domain), **kw)


def grid(origin, u, v, nu, nv, diagonal="alternate"):
    """Triangles of a planar nu × nv grid of cells spanned by ``u``, ``v`` from ``origin``, each cell
    cut along one diagonal (alternating, so that vertices have fans of 4 and 8)."""
    o, u, v = (np.asarray(a, float) for a in (origin, u, v))
    out = []
    for i in range(nu):
        for j in range(nv):
            p00, p10, p01, p11 = o + i * u + j * v, o + (i + 1) * u + j * v, o + i * u + (j + 1) * v, \
                o + (i + 1) * u + (j + 1) * v
            if diagonal == "alternate" and (i + j) % 2:
                out += [Triangle(tuple(p00), tuple(p10), tuple(p01)), Triangle(tuple(p10), tuple(p11), tuple(p01))]
            else:
                out += [Triangle(tuple(p00), tuple(p10), tuple(p11)), Triangle(tuple(p00), tuple(p11), tuple(p01))]
    return out


def forces(sc):
    f = jax.jit(lambda p, s: evaluate(sc.features, sc.space, p, s, contact_set=False).force)
    return np.asarray(f(sc.params, sc.state))


# --------------------------------------------------------------------------- geometry


def test_closest_point_and_feature_against_brute_force():
    """Random triangles and points: the distance equals the minimum over a dense sampling of the
    face and the edges (the foot on the plane added when it lies inside), and the feature code
    says where the closest point is (face: strictly inside; vertex: that corner)."""
    rng = np.random.default_rng(3)
    t = np.linspace(0.0, 1.0, 20001)[:, None]
    seen = set()
    for _ in range(60):
        c = rng.normal(size=(3, 3))
        x = 2.0 * rng.normal(size=3)
        d, f = tri.closest(jnp.asarray(x), jnp.asarray(c), jnp.asarray([0, 1, 2]))
        d, f = np.asarray(d), int(f)
        pts = np.concatenate([c[k] + t * (c[(k + 1) % 3] - c[k]) for k in range(3)])
        n = np.cross(c[1] - c[0], c[2] - c[0])
        foot = x - (x - c[0]) @ n / (n @ n) * n
        uv = np.linalg.lstsq(np.stack([c[1] - c[0], c[2] - c[0]], 1), foot - c[0], rcond=None)[0]
        if uv.min() >= 0 and uv.sum() <= 1:
            pts = np.concatenate([pts, foot[None]])
        brute = np.linalg.norm(pts - x, axis=1).min()
        assert np.linalg.norm(d) <= brute + 1e-15
        assert np.linalg.norm(d) >= brute - 2e-8 * np.abs(c).max()   # the sampling's resolution
        q = x + d
        if f == tri.FACE:
            np.testing.assert_allclose(q, foot, atol=1e-14)
        elif f < 3:
            np.testing.assert_allclose(q, c[f], rtol=0, atol=1e-15 * np.abs(x).max())
        else:
            k = f - 3
            e = c[(k + 1) % 3] - c[k]
            s = (q - c[k]) @ e / (e @ e)
            assert 0 < s < 1 and np.linalg.norm(np.cross(q - c[k], e)) < 1e-12
        seen.add(min(f, 3) if f < tri.FACE else tri.FACE)
    assert seen == {0, 1, 2, 3, tri.FACE}   # every kind of closest point was met


def test_a_shared_edge_is_computed_bitwise_alike_from_both_triangles():
    c1 = jnp.asarray([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [0.1, 0.7, 0.0]])
    c2 = jnp.asarray([[0.3, 0.0, 0.0], [0.0, 0.0, 0.0], [0.2, -0.6, 0.1]])   # the edge reversed
    x = jnp.asarray([0.1234567, -0.0123, -0.3])   # outside the dihedral: the edge is the closest point of both
    d1, f1 = tri.closest(x, c1, jnp.asarray([0, 1, 2]))
    d2, f2 = tri.closest(x, c2, jnp.asarray([1, 0, 3]))
    assert int(f1) == 3 and int(f2) == 3
    np.testing.assert_array_equal(np.asarray(d1), np.asarray(d2))


# --------------------------------------------------------------------------- one contact per sphere

FLOOR = grid((0.0, 0.0, 0.0), (0.01, 0.0, 0.0), (0.0, 0.01, 0.0), 3, 3)


@pytest.mark.parametrize("xy", [(0.0137, 0.0171), (0.015, 0.0143), (0.0151, 0.0151), (0.01, 0.02), (0.02, 0.02),
                                (0.01, 0.0163), (0.0, 0.013), (0.0, 0.0), (0.03, 0.017)],
                         ids=["face", "diagonal edge", "near the diagonal", "vertex, fan of 4", "vertex, fan of 8",
                              "axis edge", "outer edge", "outer corner", "outer edge, other side"])
def test_one_contact_per_touching_sphere_on_a_flat_mesh(xy):
    """A sphere pressed by δ onto a flat 3 × 3 mesh of 18 triangles, above a face, a diagonal,
    an inner edge, inner vertices with fans of 4 and 8, the mesh's border: the Hertz force of one
    sphere–plane contact, 4/3 E* √R δ^{3/2}, normal to the floor (from above and below)."""
    delta = 1e-6
    for side in (1.0, -1.0):
        f = forces(scene([(xy[0], xy[1], side * (R - delta))], FLOOR))[0]
        expected = hertz_wall(delta) if 0 < xy[0] < 0.03 and 0 < xy[1] < 0.03 else None
        if expected is None:   # on the border the closest point is on the edge, right below the centre
            expected = hertz_wall(delta)
        assert side * f[2] == pytest.approx(expected, rel=1e-9)
        assert np.abs(f[:2]).max() < 1e-9 * expected


def test_a_fan_triangulated_polygon_acts_as_its_plane():
    hexagon = [(0.02 + 0.01 * math.cos(a), 0.02 + 0.01 * math.sin(a), 0.0) for a in np.linspace(0, 2 * math.pi, 7)[:-1]]
    tris = [Triangle(*map(tuple, t)) for t in tri.polygon_triangles(hexagon)]
    assert len(tris) == 4
    delta = 2e-6
    for xy in [(0.02, 0.02), (0.025, 0.021), (0.01 + 1e-12, 0.02), (0.015, 0.02 - 0.01 * math.sin(math.pi / 3))]:
        f = forces(scene([(xy[0], xy[1], R - delta)], tris))[0]
        assert f[2] == pytest.approx(hertz_wall(delta), rel=1e-9)


def _cube(lo, hi):
    """The 12 outward triangles of the cube [lo, hi]³."""
    c = [np.array([hi if (k >> a) & 1 else lo for a in range(3)]) for k in range(8)]
    faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    return [Triangle(*map(tuple, t)) for fc in faces for t in tri.polygon_triangles([c[i] for i in fc])]


@pytest.mark.parametrize("where", ["edge", "corner", "face near an edge"])
def test_one_contact_outside_a_convex_box(where):
    """Outside a cube of 12 triangles, a sphere pressed on an edge or a corner feels one
    contact, along the line from the edge or corner to its centre; near an edge but above a face,
    one contact normal to that face."""
    lo, hi, delta = 0.01, 0.03, 1e-6
    if where == "edge":
        direction = np.array([0.0, 1.0, 1.0]) / math.sqrt(2)
        x = np.array([0.02, hi, hi]) + (R - delta) * direction
    elif where == "corner":
        direction = np.ones(3) / math.sqrt(3)
        x = np.array([hi, hi, hi]) + (R - delta) * direction
    else:
        direction = np.array([0.0, 0.0, 1.0])
        x = np.array([0.0213, hi - 0.2 * R, hi + R - delta])
    f = forces(scene([x], _cube(lo, hi)))[0]
    np.testing.assert_allclose(f, hertz_wall(delta) * direction, rtol=1e-9, atol=1e-9 * hertz_wall(delta))


def test_a_sphere_in_a_concave_corner_touches_every_face():
    """Inside a box (the cube's triangles act on both faces) a sphere pressed into a corner by
    δ against each of three faces feels three contacts."""
    delta = 1e-6
    lo = 0.01
    f = forces(scene([(lo + R - delta, lo + R - delta, lo + R - delta)], _cube(lo, 0.03)))[0]
    np.testing.assert_allclose(f, [hertz_wall(delta)] * 3, rtol=1e-9)


def test_a_switched_off_triangle_exerts_nothing():
    tris = [Triangle((0.0, 0.0, 0.0), (0.02, 0.0, 0.0), (0.0, 0.02, 0.0), on=False)]
    assert np.all(forces(scene([(0.005, 0.005, R - 1e-6)], tris)) == 0.0)


# --------------------------------------------------------------------------- motion over a mesh


@pytest.mark.parametrize("rolling_friction", [None, pytest.param(0.05, marks=pytest.mark.slow)])
def test_a_mesh_and_a_plane_on_the_same_incline_give_the_same_motion(rolling_friction):
    """A sphere rolling and sliding down a 30° incline (μ = 0.3, restitution 0.5, without and with
    rolling resistance) for 0.2 s, across the edges and vertices of a mesh of 6 mm cells, its path
    oblique to them, through many list rebuilds: the mesh and the infinite plane give the same
    trajectory to round-off."""
    a = math.radians(30.0)
    down = np.array([math.cos(a), 0.0, -math.sin(a)])
    side = np.array([0.0, 1.0, 0.0])
    nrm = np.cross(side, down)
    p0 = np.array([0.005, 0.02, 0.08])
    x0 = p0 + (R - 1e-7) * nrm
    mesh = grid(p0 - 0.01 * down - 0.012 * side, 0.006 * down, 0.006 * side, 17, 4)
    kw = dict(friction=0.3, restitution=0.5, gravity=list(-G * np.array([0.0, 0.0, 1.0])),
              rolling_friction=rolling_friction)
    v0 = [0.1 * side]   # a sideways start: the path crosses the cells obliquely
    sc_m = scene([x0], mesh, velocity=v0, **kw)
    sc_p = scene([x0], walls=[Wall(tuple(p0), tuple(nrm))], velocity=v0, **kw)
    steps = int(0.2 / float(sc_m.params.dt))
    m_out, p_out = run(sc_m, steps, 500, progress=False), run(sc_p, steps, 500, progress=False)
    assert int(m_out.scene.state.rebuilds) > 20
    xm, xp = np.asarray(m_out.scene.state.position), np.asarray(p_out.scene.state.position)
    travelled = np.linalg.norm(xp - x0)
    assert travelled > 0.05
    assert np.max(np.abs(xm - xp)) < 1e-9 * travelled
    np.testing.assert_allclose(np.asarray(m_out.scene.state.angular_velocity),
                               np.asarray(p_out.scene.state.angular_velocity), rtol=1e-8, atol=1e-12)


# --------------------------------------------------------------------------- the candidate list


def test_the_candidate_list_holds_every_contact_while_spheres_fill_a_box():
    """48 spheres on a loose lattice in an open box of 10 triangles, thrown about at random and
    falling: at every record, every (sphere, triangle) pair closer than the sphere's radius, by
    brute force over all pairs, is in the list the run carries, and the list never overflows."""
    from jaxdem.engine import segments
    rng = np.random.default_rng(5)
    lo, hi = 0.0, 0.012
    box = [t for t in _cube(lo, hi) if not np.allclose([t.a[2], t.b[2], t.c[2]], hi)]   # no lid
    s = 2.1 * R
    pos = np.array([(0.0015 + s * i, 0.0015 + s * j, 0.0012 + s * k) for i in range(4) for j in range(4)
                    for k in range(3)])
    vel = 0.3 * rng.normal(size=pos.shape)
    sc = scene(pos, box, friction=0.3, restitution=0.3, gravity=[0.0, 0.0, -G], domain=(0.02, 0.02, 0.02),
               velocity=vel)
    checked = 0
    for _ in range(8):
        out = run(sc, 300, 300, progress=False)
        sc = out.scene
        st, p = sc.state, sc.params
        assert int(st.segments.count) <= sc.features.segment_capacity
        d = np.asarray(segments.wall_distances(p, st.position))
        near = np.argwhere(d < np.asarray(p.radius)[:, None])
        listed = set(zip(np.asarray(st.segments.i).tolist(), np.asarray(st.segments.w).tolist()))
        assert all((int(i), int(w)) in listed for i, w in near)
        checked += len(near)
    assert checked > 20                                   # the spheres did touch the walls
    assert np.all(np.asarray(sc.state.position)[:, 2] > lo)  # and none fell through the floor


# --------------------------------------------------------------------------- configs


def _config(tmp_path, walls: str, name: str):
    text = f"""
dim = 3
[materials.glass]
young_modulus = 1.0e8
poisson_ratio = 0.25
density = 2500.0
friction = 0.3
restitution = 0.5
[particles]
material = "glass"
radius = [0.001]
position = [[0.01, 0.02, 0.003]]
velocity = [[0.3, 0.0, 0.0]]
angular_velocity = [[0.0, 40.0, 5.0]]
{walls}
[run]
dt_factor = 0.2
duration = 0.06
record_every = 2000
gravity = [0.0, 0.0, -9.81]
"""
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


def test_a_polygon_facet_in_a_config_acts_as_the_plane_wall():
    """``[[facets]]``: a square (two triangles, their diagonal crossed by the sphere's path) under a
    sphere that falls, bounces and rolls with spin gives the run of the ``[[walls]]`` plane, to
    round-off, through the whole command path."""
    import tempfile
    from pathlib import Path

    from jaxdem.api import run as api_run
    from jaxdem.io.output import read_result
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        facet = '[[facets]]\nvertices = [[0.0, 0.0, 0.0], [0.04, 0.0, 0.0], [0.04, 0.04, 0.0], [0.0, 0.04, 0.0]]'
        plane = '[[walls]]\npoint = [0.0, 0.0, 0.0]\nnormal = [0.0, 0.0, 1.0]'
        finals = []
        for name, walls in (("facet", facet), ("plane", plane)):
            out = tmp / f"{name}.h5"
            api_run(str(_config(tmp, walls, name)), out=out)
            finals.append(read_result(out)["final"])
    xf, xp = np.asarray(finals[0]["position"]), np.asarray(finals[1]["position"])
    assert xp[0, 0] > 0.025                          # it crossed the diagonal x = y
    np.testing.assert_allclose(xf, xp, rtol=0, atol=1e-9 * 0.016)   # round-off against 16 mm of travel
    np.testing.assert_allclose(np.asarray(finals[0]["angular_velocity"]), np.asarray(finals[1]["angular_velocity"]),
                               rtol=1e-8, atol=1e-9)


@pytest.mark.parametrize("facet, message", [
    ("vertices = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]", "3 or more corners"),
    ("vertices = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.1], [0.0, 1.0, 0.0]]", "not planar"),
    ("vertices = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.2, 0.2, 0.0], [0.0, 1.0, 0.0]]", "not convex"),
    ("vertices = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]]", "collinear"),
    ('vertices = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]\nmaterial = "glas"', "facets[0].material"),
])
def test_bad_facets_name_the_key(facet, message, tmp_path):
    from jaxdem.io.config import ConfigError, load_config
    path = _config(tmp_path, "[[facets]]\n" + facet, "bad")
    with pytest.raises(ConfigError, match="facets") as err:
        load_config(path)
    assert message in str(err.value)


def test_the_compacted_evaluation_is_the_full_one():
    """:func:`jaxdem.geometry.triangles.compacted` gathers the rows that need a costly check into a
    short block when they fit and computes every row when they do not: both give the full
    computation's rows where ``need`` holds and zeros elsewhere."""
    x = jnp.asarray(np.random.default_rng(2).normal(size=(200, 3)))
    fn = jax.jit(lambda need: tri.compacted(need, lambda a: jnp.sin(a) * jnp.sum(a, axis=1, keepdims=True), x))
    full = np.sin(np.asarray(x)) * np.asarray(x).sum(1, keepdims=True)
    for share in (0.02, 0.1, 0.5, 1.0):   # 4 and 20 rows fit the block of 25; 100 and 200 do not
        need = np.random.default_rng(3).random(200) < share
        np.testing.assert_array_equal(np.asarray(fn(jnp.asarray(need))), np.where(need[:, None], full, 0.0))
