"""A feature a scene does not use is absent from its compiled step (``Features`` switches).

Each check traces the pure step ``scene.step_fn()`` with ``jax.make_jaxpr`` (no XLA
compile: the whole file runs in seconds) on a tiny periodic scene that has every
feature's parameters set (friction, restitution < 1, global and local damping,
gravity, seven walls, a stress servo), and compares the feature compiled in with the
same scene where only that feature is switched off (``scene.with_features``).

The criterion is dependence, computed by a dead-code analysis of the jaxpr
(:func:`live_inputs`): an input leaf is *live* if some output of the step depends on
it. A switch that really compiles its code out leaves the leaves only that code reads
dead (e.g. ``params.gravity`` with gravity off); a state field that code alone updates
comes out as the very input variable (e.g. the angular velocity with rotation off).
In every test the same criterion is applied to the scene with the feature on and must
find the dependence there, so each test can fail; the equation count (sub-jaxprs
included) must also drop strictly. Where the feature has a characteristic operation it
is counted too (the moment columns of the slot sums, the dashpot's √(m* k), arrays shaped by the walls).

These scenes use the ``jax.numpy`` pair pass (``pair_kernel="xla"``), whose operations the
jaxpr shows. The fused CPU pass is one opaque call that branches on the same switches;
``tests/test_engine_fused.py`` checks that it never reads what a switched-off feature needs.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax
from jax.extend import core as jcore

from jaxdem.engine import Material, Wall, make_scene
from jaxdem.physics.contact import NormalLaw

N_WALLS = 7  # an unusual count, so that arrays shaped (n, W, ...) cannot be mistaken for others


# ----------------------------------------------------------------------------- jaxpr analysis

def _is_var(v) -> bool:
    return isinstance(v, jcore.Var) and not isinstance(v, jcore.DropVar)


def live_inputs(jaxpr, live_out) -> list[bool]:
    """Which inputs of ``jaxpr`` the outputs flagged in ``live_out`` depend on.

    Backward liveness over the equations. Calls (``jit``/``pjit``) and ``cond`` are
    analysed inside (a ``cond`` operand is live if any branch needs it); any other
    equation with sub-jaxprs (``scan``, ``while``, custom derivatives) conservatively
    needs all its inputs. Equations with effects are kept.
    """
    live = {v for v, keep in zip(jaxpr.outvars, live_out) if keep and _is_var(v)}
    for eqn in reversed(jaxpr.eqns):
        outs = [_is_var(v) and v in live for v in eqn.outvars]
        if not any(outs) and not eqn.effects:
            continue
        name = eqn.primitive.name
        if name in ("jit", "pjit") and "jaxpr" in eqn.params:
            used = live_inputs(eqn.params["jaxpr"].jaxpr, outs)
        elif name == "cond":
            per_branch = [live_inputs(b.jaxpr, outs) for b in eqn.params["branches"]]
            used = [True] + [any(u) for u in zip(*per_branch)]
        else:
            used = [True] * len(eqn.invars)
        for v, u in zip(eqn.invars, used):
            if u and _is_var(v):
                live.add(v)
    return [_is_var(v) and v in live for v in jaxpr.invars]


def _count(jaxpr, counts: dict) -> dict:
    for eqn in jaxpr.eqns:
        counts[eqn.primitive.name] = counts.get(eqn.primitive.name, 0) + 1
        for sub in jcore.jaxprs_in_params(eqn.params):
            _count(sub, counts)
    return counts


def _shapes(jaxpr, out: set) -> set:
    for eqn in jaxpr.eqns:
        for v in eqn.outvars:
            out.add(tuple(getattr(v.aval, "shape", ())))
        for sub in jcore.jaxprs_in_params(eqn.params):
            _shapes(sub, out)
    return out


class Traced:
    """The step of a scene as a jaxpr, with its inputs/outputs as (params, state) pytrees."""

    def __init__(self, scene):
        closed = jax.make_jaxpr(scene.step_fn())(scene.params, scene.state)
        jaxpr = closed.jaxpr
        tree = jax.tree_util.tree_structure((scene.params, scene.state))
        self.live_params, self.live_state = jax.tree_util.tree_unflatten(
            tree, live_inputs(jaxpr, [True] * len(jaxpr.outvars)))
        self.in_params, self.in_state = jax.tree_util.tree_unflatten(tree, jaxpr.invars)
        self.out_state = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(scene.state), jaxpr.outvars)
        self.counts = _count(jaxpr, {})
        self.n_eqns = sum(self.counts.values())
        self.shapes = _shapes(jaxpr, set())

    def live(self, path: str) -> bool:
        """Whether any output depends on the leaf (or on any leaf under) ``params.x.y`` / ``state.x``."""
        root, *names = path.split(".")
        node = self.live_params if root == "params" else self.live_state
        for name in names:
            node = getattr(node, name)
        return any(jax.tree_util.tree_leaves(node))

    def passthrough(self, field: str) -> bool:
        """The step returns the input ``state.<field>`` unchanged (the very same variable)."""
        return getattr(self.out_state, field) is getattr(self.in_state, field)

    def count(self, *prefixes: str) -> int:
        return sum(c for k, c in self.counts.items() if k.startswith(prefixes))


# ----------------------------------------------------------------------------- scenes


def full_scene(dim: int, rolling: bool = False):
    """2^dim spheres on a periodic lattice with every feature on and its parameters set (rolling
    resistance with ``rolling``: it changes the state's history arrays, so it is a scene of its own)."""
    k, d = 2, 1.0e-3
    a = d * (1.0 - 1.0e-3)
    grid = np.stack(np.meshgrid(*([np.arange(k)] * dim), indexing="ij"), axis=-1).reshape(-1, dim)
    position = (grid + 0.5) * a
    n = len(position)
    side = k * a
    walls = []
    for w in range(N_WALLS):  # planes outside the cell: their code runs, they touch nothing
        axis = w % dim
        sign = 1.0 if w % 2 == 0 else -1.0
        point = np.zeros(dim)
        point[axis] = -side if sign > 0 else 2.0 * side
        normal = np.zeros(dim)
        normal[axis] = sign
        walls.append(Wall(tuple(point), tuple(normal)))
    gravity = [0.0] * (dim - 1) + [-9.81]
    mats = {"glass": Material(4.8e10, 0.2, 2800.0, friction=0.5, restitution=0.8, rolling_friction=0.1)}
    scene = make_scene(dim=dim, position=position, radius=np.full(n, 0.5 * d), species=np.zeros(n, np.int32),
                       materials=mats, species_names=["glass"], box_rows=np.eye(dim) * side, walls=walls,
                       damping=10.0, local_damping=0.1, gravity=gravity, deforming=True, linear_stiffness=1.0e6,
                       pair_kernel="xla", rolling=rolling)
    f = scene.features
    assert (f.rotation and f.tangential and f.normal_damping and f.gravity and f.deforming and f.global_damping
            and f.local_damping and f.n_walls == N_WALLS and f.law is NormalLaw.HERTZ), f
    return scene


@pytest.fixture(scope="module", params=[2, 3], ids=["2d", "3d"])
def traced(request):
    """(scene, traced step with every feature on, cache of traced variants)."""
    scene = full_scene(request.param)
    cache = {}

    def variant(**changes):
        key = tuple(sorted((k, str(v)) for k, v in changes.items()))
        if key not in cache:
            cache[key] = Traced(scene.with_features(**changes) if changes else scene)
        return cache[key]

    return scene, variant


def _fewer_eqns(off: Traced, on: Traced):
    assert off.n_eqns < on.n_eqns, f"switching the feature off did not remove code ({off.n_eqns} vs {on.n_eqns})"


# ----------------------------------------------------------------------------- the analysis itself


def test_liveness_analysis_on_known_functions():
    """The criterion sees a dependence through jit and cond, and no phantom one."""
    inner = jax.jit(lambda u, w: u * 2.0)  # w unused inside the call

    def f(a, b, c, d, e):
        y = lax.cond(a.sum() > 0, lambda t: t[0] + 1.0, lambda t: t[0] * t[1], (b, c))  # c: one branch only
        unused = jnp.sin(d) * 3.0  # computed, not returned
        del unused
        return y + inner(a, e), d

    x = jnp.ones(3)
    closed = jax.make_jaxpr(f)(x, x, x, x, x)
    live = live_inputs(closed.jaxpr, [True, False])  # d is only returned as the second output
    assert live == [True, True, True, False, False]
    assert live_inputs(closed.jaxpr, [True, True]) == [True, True, True, True, False]


# ----------------------------------------------------------------------------- one test per switch


def test_rotation_off(traced):
    scene, v = traced
    on, off = v(), v(rotation=False)
    assert on.live("params.inv_inertia") and not on.passthrough("angular_velocity")
    assert not off.live("params.inv_inertia"), "rotation off still reads the moments of inertia"
    assert off.passthrough("angular_velocity"), "rotation off still updates angular velocities"
    # the slot sums gather force columns, plus two moment columns each with rotation on
    dim, slots = scene.features.dim, scene.state.neighbors.slots
    with_moments = (scene.n, slots.shape[1], dim + 2 * (1 if dim == 2 else 3))
    assert with_moments in on.shapes and with_moments not in off.shapes, "torque sums still present"
    _fewer_eqns(off, on)


def test_tangential_off(traced):
    _, v = traced
    on, off = v(), v(tangential=False)
    for leaf in ("state.pair_history", "state.wall_history", "params.pairs.friction", "params.pairs.stiffness_ratio",
                 "params.walls.friction", "params.walls.stiffness_ratio"):
        assert on.live(leaf), leaf
        assert not off.live(leaf), f"tangential off: the step still depends on {leaf}"
    _fewer_eqns(off, on)


def test_normal_damping_off(traced):
    _, v = traced
    on, off = v(), v(normal_damping=False)
    for leaf in ("params.pairs.damping", "params.walls.damping"):
        assert on.live(leaf), leaf
        assert not off.live(leaf), f"dashpot off: the step still depends on {leaf}"
    # the dashpot's sqrt(m* k), pairs and walls
    assert off.count("sqrt") <= on.count("sqrt") - 2, (off.count("sqrt"), on.count("sqrt"))
    _fewer_eqns(off, on)


def test_walls_off(traced):
    scene, v = traced
    on, off = v(), v(n_walls=0)
    n = scene.n
    wall_shaped = {s for s in on.shapes if len(s) >= 2 and s[:2] == (n, N_WALLS)}
    assert wall_shaped, "the scene with walls has no (n, W) arrays: the check is void"
    for leaf in ("params.wall_point", "params.wall_normal", "params.walls"):
        assert on.live(leaf), leaf
        assert not off.live(leaf), f"walls off: the step still depends on {leaf}"
    assert off.passthrough("wall_history") and not on.passthrough("wall_history")
    assert not {s for s in off.shapes if len(s) >= 2 and s[:2] == (n, N_WALLS)}, "walls off: (n, W) arrays remain"
    _fewer_eqns(off, on)


def test_rolling_off(traced):
    """Rolling resistance is compiled in only by its switch: without it the step never reads μ_r and
    has no rolling-moment history (``State.pair_rolling``/``wall_rolling`` are None, no leaves)."""
    scene, v = traced
    off = v()
    on = Traced(full_scene(scene.features.dim, rolling=True))
    for leaf in ("params.pairs.rolling_friction", "params.walls.rolling_friction", "state.pair_rolling",
                 "state.wall_rolling"):
        assert on.live(leaf), leaf
        assert not off.live(leaf), f"rolling off: the step still depends on {leaf}"
    assert scene.state.pair_rolling is None and scene.state.wall_rolling is None
    # the rolling moments' own slot sum (a gather and sum inside a cond of its own)
    assert on.count("cond") == off.count("cond") + 1, (on.count("cond"), off.count("cond"))
    _fewer_eqns(off, on)


def test_gravity_off(traced):
    _, v = traced
    on, off = v(), v(gravity=False)
    assert on.live("params.gravity")
    assert not off.live("params.gravity"), "gravity off: the step still reads params.gravity"
    _fewer_eqns(off, on)


def test_deforming_off(traced):
    _, v = traced
    on, off = v(), v(deforming=False)
    assert on.live("params.control") and not on.passthrough("box") and not on.passthrough("strain_rate")
    assert not off.live("params.control"), "deforming off: the servo still runs"
    assert off.passthrough("box") and off.passthrough("strain_rate"), "deforming off: the cell still moves"
    _fewer_eqns(off, on)


def test_global_damping_off(traced):
    _, v = traced
    on, off = v(), v(global_damping=False)
    assert on.live("params.damping")
    assert not off.live("params.damping"), "global damping off: alpha still in the update"
    _fewer_eqns(off, on)


def test_local_damping_off(traced):
    _, v = traced
    on, off = v(), v(local_damping=False)
    assert on.live("params.local_damping")
    assert not off.live("params.local_damping"), "local damping off: the step still reads its coefficient"
    assert off.count("sign") < on.count("sign")
    _fewer_eqns(off, on)


def test_hertz_versus_linear(traced):
    """The elastic law is static: Hertz never reads the linear stiffness, and its
    δ^{3/2}, δ^{1/4}, √δ powers disappear under the linear law."""
    _, v = traced
    hertz, linear = v(), v(law=NormalLaw.LINEAR)
    assert linear.live("params.linear_stiffness")
    assert not hertz.live("params.linear_stiffness"), "Hertz step reads the linear stiffness"
    assert linear.count("sqrt") < hertz.count("sqrt")
    _fewer_eqns(linear, hertz)


def test_everything_off_is_the_smallest_step(traced):
    """All switches off together: a bare frictionless linear step, no parameter of any
    optional feature read, far fewer equations than with everything on."""
    _, v = traced
    on = v()
    bare = v(rotation=False, tangential=False, normal_damping=False, n_walls=0, gravity=False, deforming=False,
             global_damping=False, local_damping=False, law=NormalLaw.LINEAR)
    for leaf in ("params.inv_inertia", "params.pairs.friction", "params.pairs.damping", "params.wall_point",
                 "params.gravity", "params.control", "params.damping", "params.local_damping", "state.pair_history"):
        assert not bare.live(leaf), leaf
    for field in ("angular_velocity", "wall_history", "box", "strain_rate"):
        assert bare.passthrough(field), field
    assert bare.n_eqns < 0.7 * on.n_eqns, (bare.n_eqns, on.n_eqns)


# ----------------------------------------------------------------------------- static only by switch


def _two_spheres(dim: int, friction: float, **kw):
    """Two glass spheres pressed together and sheared (free space, jax.numpy pass)."""
    r = 5.0e-3
    position = np.zeros((2, dim))
    position[1, 0] = 2 * r * (1 - 2.0e-3)
    velocity = np.zeros((2, dim))
    velocity[0, 1], velocity[1, 1] = 0.05, -0.05
    mats = {"glass": Material(4.8e10, 0.2, 2800.0, friction=friction, restitution=1.0)}
    return make_scene(dim=dim, position=position, radius=[r, r], species=[0, 0], materials=mats,
                      species_names=["glass"], velocity=velocity, pair_kernel="xla", **kw)


@pytest.mark.parametrize("dim", [2, 3])
def test_zero_values_do_not_compile_features_out(dim):
    """Friction 0, restitution 1, no damping and zero gravity leave every switched-on feature in."""
    scene = _two_spheres(dim, 0.0, damping=0.0, local_damping=0.0, gravity=[0.0] * dim, dashpot=True)
    f = scene.features
    assert f.tangential and f.rotation and f.normal_damping and f.gravity and f.global_damping and f.local_damping
    traced = Traced(scene)
    for leaf in ("params.pairs.friction", "params.pairs.damping", "params.gravity", "params.damping",
                 "params.local_damping", "state.pair_history"):
        assert traced.live(leaf), f"{leaf} compiled out although its switch is on"
    off = _two_spheres(dim, 0.0, tangential=False, dashpot=False).features
    assert not (off.tangential or off.rotation or off.normal_damping or off.gravity)


@pytest.mark.parametrize("dim", [2, 3])
def test_damping_compiled_in_at_zero_is_bitwise_the_undamped_step(dim):
    """Global and local damping are always compiled in: at α = 0 and c_l = 0 their arithmetic is
    the identity, so 200 steps give bitwise the state of the step without them."""
    scene = _two_spheres(dim, 0.3)
    bare = scene.with_features(global_damping=False, local_damping=False)
    step_on, step_off = jax.jit(scene.step_fn()), jax.jit(bare.step_fn())
    a = b = scene.state
    loaded = 0
    for _ in range(200):
        a, b = step_on(scene.params, a), step_off(bare.params, b)
        for name in ("position", "velocity", "angular_velocity", "pair_history"):
            np.testing.assert_array_equal(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)),
                                          err_msg=f"{name} at step {int(a.step)}")
        loaded += bool(np.any(np.asarray(a.pair_history) != 0))
    assert loaded >= 10, f"the tangential spring was loaded in {loaded} steps only: the comparison is void"


@pytest.mark.parametrize("dim", [2, 3])
def test_friction_is_batched_and_differentiated_through_zero(dim):
    """One compiled step serves μ = 0 and μ = 0.3 side by side (vmap over the friction table), μ = 0
    gives the frictionless forces, and the derivative of the tangential force in μ at μ = 0 is the
    sliding limit F_n (|F_t| = μ F_n once the spring exceeds the Coulomb cap), against a finite difference."""
    from jaxdem.engine.forces import evaluate
    scene = _two_spheres(dim, 0.0)
    frictionless = scene.with_features(tangential=False, rotation=False)
    # a loaded spring well past the cap (μ F_n), so the contact slides for every μ used here
    state = scene.state.set(pair_history=scene.state.pair_history.at[:, 1].set(1.0e3))
    feats, space = scene.features, scene.space

    def force_on_0(mu):
        pairs = scene.params.pairs.set(friction=jnp.full_like(scene.params.pairs.friction, mu))
        return evaluate(feats, space, scene.params.set(pairs=pairs), state, contact_set=False).force[0]

    batched = jax.vmap(force_on_0)(jnp.asarray([0.0, 0.3]))
    plain = evaluate(frictionless.features, space, scene.params, state, contact_set=False).force[0]
    np.testing.assert_array_equal(np.asarray(batched[0]), np.asarray(plain))
    assert abs(float(batched[1][1])) > 1.0, "the μ = 0.3 member has no tangential force: members do not differ"
    fn = float(np.linalg.norm(np.asarray(plain)))
    d_mu = jax.jacfwd(force_on_0)(jnp.asarray(0.0))
    fd = (force_on_0(1.0e-6) - force_on_0(0.0)) / 1.0e-6
    assert np.all(np.isfinite(np.asarray(d_mu)))
    np.testing.assert_allclose(np.asarray(d_mu), np.asarray(fd), rtol=1e-6, atol=1e-9 * fn)
    np.testing.assert_allclose(abs(float(d_mu[1])), fn, rtol=1e-9)
