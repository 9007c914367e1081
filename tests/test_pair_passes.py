"""One contact law, two passes: the fused Numba loops against the ``jax.numpy`` pass, over the switches.

The sphere–sphere law exists twice (:mod:`jaxdem.engine.fused` and
:func:`jaxdem.engine.forces.pair_contacts`); every feature switch selects other code in
both. The full product of the switches below is 2^12 feature sets, each a compiled loop,
so the cases are a pairwise covering array: every value of every switch meets every value
of every other switch in at least one case (built here by a randomised greedy search, and
checked), and the case with every feature on. Rotation
without tangential springs is not a case (``make_scene`` never builds it: there is no
moment to turn a sphere), nor rolling resistance without rotation, so the pairs that need
them are not required.

Each case is a small random scene: 40 spheres of random radii and species placed one
by one in contact with an earlier one, overlaps random in 0.1–1 % of the smaller radius
(in a sheared periodic cell, contacts cross its faces), with random velocities, spins,
a random tangential history on every pair (and a rolling moment of 0 to 1.6 times its cap, and
a liquid bridge on about 60 % of the slots) and, in a deforming cell, a random velocity gradient; at these speeds some dashpots pull a
contact's force to zero, some contacts slide (or roll) while others stick, and some bridges
hold across a gap while others break. Compared: net forces and moments, the new tangential
history, rolling moments and bridges, the contact virial and the per-slot contact set when the
case asks for them.
"""
from __future__ import annotations

import functools
import itertools
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdem.engine import Material, fused, make_scene
from jaxdem.engine.forces import evaluate
from jaxdem.engine.scene import Capillary

pytestmark = pytest.mark.skipif(not fused.available(), reason="numba not installed")

SWITCHES = {
    "law": ("hertz_mindlin", "linear"),
    "dashpot": (False, True),
    "tangential": (False, True),
    "rotation": (False, True),
    "rolling": (False, True),
    "deforming": (False, True),
    "periodic": (False, True),
    "species": (1, 3),
    "dim": (2, 3),
    "precision": ("float32", "float64"),
    "contact_set": (False, True),   # what the call asks for: the per-slot contact set (records)
    "virial": (False, True),        # and the contact virial (the servo)
    "capillary": (False, True),     # liquid bridges (Willett's law; Rabinovich's in the all-on case)
}


def allowed(case: dict) -> bool:
    """Whether a (partial) case can be built: rotation needs the tangential springs, rolling
    resistance needs rotation."""
    if case.get("rolling") is True and (case.get("rotation") is False or case.get("tangential") is False):
        return False
    return not (case.get("rotation") is True and case.get("tangential") is False)


def required_pairs(switches=SWITCHES):
    return [((a, va), (b, vb)) for a, b in itertools.combinations(switches, 2)
            for va in switches[a] for vb in switches[b] if allowed({a: va, b: vb})]


def pairs_of(case: dict):
    return {((a, case[a]), (b, case[b])) for a, b in itertools.combinations(case, 2)}


def pairwise_cases(switches=SWITCHES, restarts: int = 10, tries: int = 30):
    """A pairwise covering array, by randomised greedy construction with restarts. Each new case
    is grown from a pair not yet covered by giving the other switches, in a random order, the
    allowed value that covers the most new pairs (ties broken at random); of ``tries`` cases
    grown from random uncovered pairs the one covering the most is kept. Of the arrays built from
    the seeds 0 … ``restarts`` − 1, the smallest (8 cases here, where the deterministic greedy
    array had 11: each case is a compiled loop of each pass)."""
    import random

    names, required = list(switches), required_pairs(switches)

    def build(rng):
        cases, uncovered = [], set(required)
        while uncovered:
            best = None
            for _ in range(tries):
                (a, va), (b, vb) = rng.choice(sorted(uncovered))
                case = {a: va, b: vb}
                order = [n for n in names if n not in case]
                rng.shuffle(order)
                for name in order:
                    def gain(v):
                        if not allowed({**case, name: v}):
                            return -1.0
                        return sum(((name, v), (m, case[m])) in uncovered or ((m, case[m]), (name, v)) in uncovered
                                   for m in case) + 0.5 * rng.random()
                    case[name] = max(switches[name], key=gain)
                case = {n: case[n] for n in names}
                new = len(pairs_of(case) & uncovered)
                if best is None or new > best[0]:
                    best = (new, case)
            cases.append(best[1])
            uncovered -= pairs_of(best[1])
        return cases

    return min((build(random.Random(seed)) for seed in range(restarts)), key=len)


#: The pairwise cases, and every feature on in 3D float64, where interactions of three or more
#: switches (rolling in a deforming periodic cell with several species) are likeliest to show;
#: its liquid bridges follow Rabinovich's law, the other cases' Willett's.
ALL_ON = dict(law="hertz_mindlin", dashpot=True, tangential=True, rotation=True, rolling=True, deforming=True,
              periodic=True, species=3, dim=3, precision="float64", contact_set=True, virial=True, capillary=True,
              capillary_law="rabinovich")
PAIRWISE = pairwise_cases()
CASES = PAIRWISE + [ALL_ON]
#: Worst relative difference |fused − reference|_max / |reference|_max over the cases and the
#: compared quantities, measured: 5.8e-14 in float64 (the case with every feature on), 1.9e-5 in
#: float32 (the jax.numpy pass takes the overlaps, 1e-6 to 1e-5 m, as differences of float32
#: centre distances of ~2.5e-3 m, as do the fused loops, each in its own order of operations).
#: Tolerances a few times above.
TOLERANCE = {"float64": 3e-13, "float32": 1e-4}
#: Surface tension (N/m) that makes the bridges' pull (2πRγ cos θ ≈ 6 N) of the order of the contact
#: forces, so that an error in it shows in the compared forces (water's 0.07 N/m would be 10⁻⁵ of them).
SURFACE_TENSION = 1.0e3
N_SPHERES = 40   # one size for every case: the neighbor list's eager build compiles once per shape
MATERIALS = [Material(young_modulus=4.8e10, poisson_ratio=0.2, density=2800.0, friction=0.4, restitution=0.6,
                      rolling_friction=0.1),
             Material(young_modulus=7.0e10, poisson_ratio=0.3, density=2500.0, friction=0.25, restitution=0.8,
                      rolling_friction=0.05),
             Material(young_modulus=2.0e10, poisson_ratio=0.25, density=1900.0, friction=0.6, restitution=0.5,
                      rolling_friction=0.2)]


def _case_id(case):
    short = dict(law=lambda v: v[:5], species=lambda v: f"{v}sp", dim=lambda v: f"{v}d",
                 precision=lambda v: "f32" if v == "float32" else "f64")
    return "-".join(short[k](v) if k in short else (k if v else f"no_{k}") for k, v in case.items()
                    if k in short or isinstance(v, bool)) + (f"-{case['capillary_law']}" if "capillary_law" in case else "")


def test_the_cases_cover_every_pair_of_switch_values():
    """Every allowed pair of values of two switches occurs in a case, and no case is one that
    cannot be built; far fewer cases than the product."""
    covered = set().union(*(pairs_of(c) for c in PAIRWISE))
    missing = [p for p in required_pairs() if p not in covered]
    assert not missing, missing
    assert all(allowed(c) and set(c) == set(SWITCHES) for c in PAIRWISE)
    assert all(c[a] in SWITCHES[a] for c in PAIRWISE for a in c)
    print(f"{len(CASES)} cases cover the {len(required_pairs())} pairs of {len(SWITCHES)} switches")
    assert len(CASES) <= 10


def _cluster(n, dim, rng, rows=None):
    """Random radii (1–1.5 mm) and centres of ``n`` spheres, each sphere placed against a random earlier one with
    an overlap uniform in (0.1 %, 1 %) of the smaller radius, and kept only if it overlaps no
    other sphere by more than that and clears the rest by 0.1 % (no contact is within round-off
    of touching, where the two passes could disagree on whether it exists); in a periodic cell
    (``rows``) distances are minimum images."""
    r = 1.0e-3 * (1.0 + 0.5 * rng.random(n))
    box = None if rows is None else np.asarray(rows, float).T

    def gaps(x, c, rc, radii):
        d = c[None] - x
        if box is not None:   # minimum image in fractional coordinates, as both passes take it
            s = np.linalg.solve(box, d.T).T
            d = (s - np.round(s)) @ box.T
        return np.linalg.norm(d, axis=-1) - rc - radii

    x = [rng.random(dim) @ box.T if box is not None else np.zeros(dim)]
    while len(x) < n:
        k = len(x)
        p = rng.integers(k)
        u = rng.normal(size=dim)
        u /= np.linalg.norm(u)
        c = x[p] + u * (r[p] + r[k] - rng.uniform(0.001, 0.01) * min(r[p], r[k]))
        g = gaps(np.array(x), c, r[k], r[:k]) / np.minimum(r[k], r[:k])
        if np.all(g > -0.01) and np.all(np.abs(g) > 0.001):
            x.append(c)
    return np.array(x), r


def _random_scene(case, seed):
    """The scene of ``case``, a random state to evaluate, and the scene's jitted jax.numpy pass
    (asked for everything)."""
    rng = np.random.default_rng(seed)
    dim = case["dim"]
    n = N_SPHERES
    rows = None
    if case["periodic"]:   # a sheared cell, solid fraction ~0.3: the cluster wraps across its faces
        rows = np.eye(dim)
        rows[1, 0] = rng.uniform(-0.2, 0.2)
        if dim == 3:
            rows[2, :2] = rng.uniform(-0.15, 0.15, 2)
        vol = n * (np.pi * 1.25e-3**2 if dim == 2 else 4.0 / 3.0 * np.pi * 1.25e-3**3) / 0.3
        rows *= vol ** (1.0 / dim)
    x, r = _cluster(n, dim, rng, rows)
    species = rng.integers(case["species"], size=n)
    species[:case["species"]] = np.arange(case["species"])        # every species present
    mats = {f"m{k}": m if case["dashpot"] else Material(m.young_modulus, m.poisson_ratio, m.density, m.friction,
                                                         rolling_friction=m.rolling_friction)
            for k, m in enumerate(MATERIALS[:case["species"]])}
    sc = make_scene(dim=dim, position=x, radius=r, species=species, materials=mats, species_names=list(mats),
                    box_rows=rows, model=case["law"], rotation=case["rotation"], tangential=case["tangential"],
                    dashpot=case["dashpot"], deforming=case["deforming"], precision=case["precision"],
                    pair_kernel="xla", rolling=case["rolling"],
                    capillary=Capillary(water_content=0.003, surface_tension=SURFACE_TENSION,
                                        contact_angle=0.2, law=case.get("capillary_law", "willett"))
                    if case["capillary"] else None)
    f = sc.features
    assert (f.law.value, f.normal_damping, f.tangential, f.rotation, f.rolling, f.deforming, f.periodic, f.dim) == (
        case["law"], case["dashpot"], case["tangential"], case["rotation"], case["rolling"], case["deforming"],
        case["periodic"], dim)
    assert not f.fused_pairs and (sc.params.pairs.effective_young.size == 1) == (case["species"] == 1)
    assert bool(f.capillary) == case["capillary"]
    st = sc.state
    valid = np.asarray(st.neighbors.idx[0]) < n
    reference = jax.jit(functools.partial(evaluate, f, sc.space, contact_set=True, virial=True))
    fn0 = np.asarray(reference(sc.params, st).pairs.normal_force, np.float64)
    fn_scale = float(fn0.max())
    history = 0.3 * fn_scale * rng.standard_normal(st.pair_history.shape)
    history[~valid] = 0.0   # padded slots hold zeros, as every rebuild leaves them
    # speeds log-uniform over 1 mm/s – 100 m/s, spins alike (ω R): slow contacts stick, fast ones
    # slide, and dashpots of fast-separating contacts pull their forces to zero
    speed = lambda size: 10.0 ** rng.uniform(-3.0, 2.0, size)
    v = rng.normal(size=st.velocity.shape)
    v *= (speed(n) / np.linalg.norm(v, axis=1))[:, None]
    w = rng.normal(size=st.angular_velocity.shape)
    w = w * (speed(n) / r / np.linalg.norm(w.reshape(n, -1), axis=1)).reshape((n,) + (1,) * (w.ndim - 1))
    st = st.set(velocity=jnp.asarray(v, sc.dtype), angular_velocity=jnp.asarray(w, sc.dtype),
                pair_history=jnp.asarray(history, sc.dtype))
    if case["rolling"]:   # rolling moments of 0-1.6 times their caps μ_r R* F_n at rest: some roll, some stick
        i, j = (np.minimum(np.asarray(st.neighbors.idx[k]), n - 1) for k in (0, 1))
        mu_r = np.asarray(sc.params.pairs.rolling_friction, np.float64)[species[i], species[j]]
        cap = mu_r * r[i] * r[j] / (r[i] + r[j]) * fn0
        u = rng.normal(size=st.pair_rolling.shape)
        rolling = (rng.uniform(0.0, 1.6, len(cap)) * cap / np.linalg.norm(u, axis=1))[:, None] * u
        rolling[~valid] = 0.0
        st = st.set(pair_rolling=jnp.asarray(rolling, sc.dtype))
    if case["capillary"]:   # a bridge on about 60 % of the slots: kept, stretched or broken by the pass
        st = st.set(pair_bridge=jnp.asarray(((rng.random(st.pair_bridge.shape) < 0.6) & valid[:, None]), sc.dtype))
    if case["deforming"]:   # |L x| ~ 1 m/s over a contact's branch
        st = st.set(strain_rate=jnp.asarray(rng.normal(0.0, 500.0, (dim, dim)), sc.dtype))
    return sc, st, reference


def _relative(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(a)), 1e-300))


def compare(sc, st, reference, contact_set=True, virial=True):
    """Worst relative differences {quantity: |fused − ref| / |ref|} of one evaluation, and both results."""
    ref = reference(sc.params, st)
    fused_features = sc.with_features(fused_pairs=True).features
    got = jax.jit(functools.partial(evaluate, fused_features, sc.space, contact_set=contact_set,
                                    virial=virial))(sc.params, st)
    rel = {name: _relative(getattr(ref, name), getattr(got, name)) for name in ("force", "pair_history")}
    if sc.features.rolling:
        rel["pair_rolling"] = _relative(ref.pair_rolling, got.pair_rolling)
    if sc.features.capillary:   # whether each bridge holds: the same in both, exactly
        np.testing.assert_array_equal(np.asarray(ref.pair_bridge), np.asarray(got.pair_bridge))
    if sc.features.rotation:
        rel["torque"] = _relative(ref.torque, got.torque)
    else:
        assert np.all(np.asarray(got.torque) == 0.0) and np.all(np.asarray(ref.torque) == 0.0)
    assert (got.virial is None) != virial and (got.pairs is None) != contact_set
    if virial:
        rel["virial"] = _relative(ref.virial, got.virial)
    if contact_set:
        p, q = ref.pairs, got.pairs
        for name in ("i", "j", "active"):   # the same slots, the same contacts
            np.testing.assert_array_equal(np.asarray(getattr(p, name)), np.asarray(getattr(q, name)), name)
        valid = np.asarray(p.i) < sc.n
        for name in ("branch", "normal", "normal_force", "tangential_force", "friction"):
            rel[f"pairs.{name}"] = _relative(np.asarray(getattr(p, name))[valid], np.asarray(getattr(q, name))[valid])
    return rel, ref, got


@pytest.mark.parametrize("k", range(len(CASES)), ids=[_case_id(c) for c in CASES])
def test_fused_pass_matches_the_jax_numpy_pass(k):
    case = CASES[k]
    sc, st, reference = _random_scene(case, seed=100 + k)
    rel, ref, _ = compare(sc, st, reference, case["contact_set"], case["virial"])
    p = ref.pairs
    active = np.asarray(p.active)
    bridges = ""
    if case["capillary"]:
        # stretched bridges (apart, still pulling), broken ones, and contacts that pull less than
        # they push; the contact checks below read the forces without the bridges
        gap = -(np.asarray(sc.params.radius)[np.minimum(np.asarray(p.i), sc.n - 1)]
                + np.asarray(sc.params.radius)[np.minimum(np.asarray(p.j), sc.n - 1)]
                - np.linalg.norm(np.asarray(p.branch, np.float64), axis=1))
        had, now = np.asarray(st.pair_bridge)[:, 0] > 0, np.asarray(ref.pair_bridge)[:, 0] > 0
        stretched, broken = int(np.sum(now & (gap > 0))), int(np.sum(had & ~now))
        assert stretched > 0 and broken > 0 and np.all(np.asarray(p.normal_force)[now & (gap > 0)] < 0)
        bridges = f", {stretched} stretched and {broken} broken bridges"
        dry = sc.with_features(capillary="")
        p = jax.jit(functools.partial(evaluate, dry.features, dry.space))(dry.params, st).pairs
    fn, ft = np.asarray(p.normal_force), np.linalg.norm(np.asarray(p.tangential_force), axis=1)
    # the scene exercises what its switches compile in
    assert active.sum() >= sc.n - 1, "a connected cluster has at least n − 1 contacts"
    depth = (np.asarray(sc.params.radius)[np.minimum(np.asarray(p.i), sc.n - 1)]
             + np.asarray(sc.params.radius)[np.minimum(np.asarray(p.j), sc.n - 1)]
             - np.linalg.norm(np.asarray(p.branch, np.float64), axis=1))[active]
    assert depth.max() < 0.011 * 1.5e-3
    clipped = np.sum(fn[active] == 0.0)
    sliding = np.sum(ft[active] >= 0.999 * (np.asarray(p.friction) * fn)[active])
    if case["dashpot"]:   # some dashpots pull a contact's force to zero, most do not
        assert 0 < clipped < active.sum()
    if case["tangential"]:   # sliding and sticking contacts
        assert 0 < sliding < active.sum()
    rolling_caps = 0
    if case["rolling"]:   # rolling moments at their caps μ_r R* F_n, and below them
        i, j = np.minimum(np.asarray(p.i), sc.n - 1), np.minimum(np.asarray(p.j), sc.n - 1)
        species, radius = np.asarray(sc.params.species), np.asarray(sc.params.radius, np.float64)
        mu_r = np.asarray(sc.params.pairs.rolling_friction)[species[i], species[j]]
        cap = (mu_r * radius[i] * radius[j] / (radius[i] + radius[j]) * fn)[active]
        size = np.linalg.norm(np.asarray(ref.pair_rolling, np.float64).reshape(len(fn), -1), axis=1)[active]
        rolling_caps = int(np.sum(size >= 0.999 * cap))
        assert 0 < rolling_caps < active.sum()
    if case["periodic"]:   # contacts across the cell's faces
        s = np.asarray(st.position)
        i, j = np.asarray(p.i)[active], np.asarray(p.j)[active]
        assert np.any(np.abs(s[j] - s[i]) > 0.5)
    worst = max(rel.values())
    print(f"case {k} {_case_id(case)}: {active.sum()} contacts ({clipped} at F_n = 0, {sliding} sliding, "
          f"{rolling_caps} rolling moments at the cap{bridges}), "
          f"worst {worst:.1e}: "
          + " ".join(f"{name} {v:.1e}" for name, v in rel.items()))
    assert worst <= TOLERANCE[case["precision"]], rel


def test_zero_friction_with_tangential_springs_gives_the_frictionless_forces():
    """The switch, not the value, compiles a feature out: μ = 0 with tangential springs and
    rotation compiled in is a frictional law at μ = 0, whose forces are those of the scene
    without them, in both passes (bit for bit: the tangential force is the trial force times 0)."""
    case = dict(law="hertz_mindlin", dashpot=True, tangential=True, rotation=True, rolling=False, deforming=True,
                periodic=True, species=3, dim=3, precision="float64", capillary=False)
    sc, st, _ = _random_scene(case, seed=7)
    pt = sc.params.pairs
    params = sc.params.set(pairs=pt.set(friction=jnp.zeros_like(pt.friction)))
    frictionless = sc.with_features(tangential=False, rotation=False)
    assert float(jnp.max(jnp.abs(st.pair_history))) > 0
    for fused_pairs in (False, True):
        on = jax.jit(functools.partial(evaluate, sc.with_features(fused_pairs=fused_pairs).features, sc.space))
        off = jax.jit(functools.partial(evaluate, frictionless.with_features(fused_pairs=fused_pairs).features,
                                        sc.space))
        a, b = on(params, st), off(params, st)
        np.testing.assert_array_equal(np.asarray(a.force), np.asarray(b.force))
        np.testing.assert_array_equal(np.asarray(a.pairs.normal_force), np.asarray(b.pairs.normal_force))
        assert np.all(np.asarray(a.torque) == 0.0) and np.all(np.asarray(a.pair_history) == 0.0)
        # and the same call at μ > 0 does differ: the springs are really there
        c = on(sc.params, st)
        assert _relative(b.force, c.force) > 1e-3


def test_the_gpu_benchmark_refuses_a_machine_without_a_gpu():
    """experiments/bench_gpu.sh runs nothing and says why (exit 3) where JAX sees no GPU."""
    root = Path(__file__).resolve().parent.parent
    p = subprocess.run(["bash", str(root / "experiments" / "bench_gpu.sh")], capture_output=True, text=True,
                       timeout=120, env={"PYTHON": sys.executable, "PATH": "/usr/bin:/bin", "JAX_PLATFORMS": "cpu"})
    assert p.returncode == 3, p.stderr
    assert "JAX sees no GPU" in p.stderr and "device: cpu" in p.stdout
