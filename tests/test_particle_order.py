"""Renumbering along space inside the engine (``neighbors.order``): the same physics, the
caller's ids in every output, and checkpoints that know the numbering."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from jaxdem.app.explicit import run_explicit
from jaxdem.app.scenes import build_scene, particle_order
from jaxdem.engine import runner as R
from jaxdem.io.checkpoint import CheckpointError, load_checkpoint
from jaxdem.io.config import ConfigError, validate_config
from jaxdem.lab.sample import cubic_lattice
from jaxdem.space.order import ORDER_FROM, resolve_order

N, STEPS = 324, 1500


def shuffled_lattice(order: str, n: int = N, **run) -> dict:
    """A 2D periodic square lattice of two materials, each disc pressed 1 % of d onto its four
    neighbours, numbered at random, every disc moving."""
    box, position, radius = cubic_lattice(n, 1e-3, 2, 0.01)
    rng = np.random.default_rng(11)
    shuffle = rng.permutation(n)
    position, radius = position[shuffle], radius[shuffle]
    glass = {"young_modulus": 7e8, "poisson_ratio": 0.25, "density": 2500.0, "friction": 0.4, "restitution": 0.7}
    raw = {
        "dim": 2, "precision": "float64",
        "materials": {"glass": glass, "steel": dict(glass, density=7800.0, friction=0.2)},
        "particles": {"material": ["glass" if k % 3 else "steel" for k in range(n)], "radius": radius.tolist(),
                      "position": position.tolist(), "velocity": rng.normal(0.0, 0.3, (n, 2)).tolist(),
                      "angular_velocity": rng.normal(0.0, 50.0, n).tolist()},
        "cell": {"box": np.asarray(box).tolist()},
        "neighbors": {"order": order},
        "run": {"steps": STEPS, "record_every": 100, "trajectory": True, "trajectory_every": 500,
                "chunk_steps": 500, "progress": False},
    }
    raw["run"].update(run)
    return raw


@pytest.fixture(scope="module")
def both():
    """The shuffled lattice run as numbered (``input``) and renumbered along space (``space``)."""
    return {order: run_explicit(validate_config(shuffled_lattice(order))) for order in ("input", "space")}


def test_auto_renumbers_a_users_scene_from_the_threshold_on():
    assert resolve_order("auto", ORDER_FROM - 1) == "input" and resolve_order("auto", ORDER_FROM) == "space"
    assert resolve_order("input", 10 ** 6) == "input" and resolve_order("space", 2) == "space"
    cfg = validate_config(shuffled_lattice("auto"))
    assert particle_order(cfg, ORDER_FROM, users=True) == "space"
    assert particle_order(cfg, 10 ** 6, users=False) == "input"     # a generated sample keeps its numbering
    with pytest.raises(ValueError, match="neighbors.order"):
        resolve_order("hilbert", 10)


def test_the_renumbered_scene_holds_the_same_particles_along_space():
    cfg = validate_config(shuffled_lattice("space"))
    scene, plain = build_scene(cfg), build_scene(validate_config(shuffled_lattice("input")))
    order = scene.order
    assert plain.order is None and sorted(order.tolist()) == list(range(N))
    assert not np.array_equal(order, np.arange(N))
    for a, b in ((scene.params.radius, plain.params.radius), (scene.params.species, plain.params.species),
                 (scene.state.velocity, plain.state.velocity), (scene.state.position, plain.state.position)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[order])
        np.testing.assert_array_equal(scene.to_user(a), np.asarray(b))
    # along space: ids that follow each other sit close (mean id gap of the pairs in the list)
    gap = lambda s: np.mean(np.abs(np.diff(np.asarray(s.state.neighbors.idx)[:, :int(np.sum(
        np.asarray(s.state.neighbors.idx)[0] < N))], axis=0)))
    assert gap(scene) < 0.25 * gap(plain)


def test_renumbered_run_is_the_same_run_in_the_callers_numbering(both):
    (h0, f0, t0, s0), (h1, f1, t1, s1) = both["input"], both["space"]
    assert s0["steps"] == s1["steps"] == STEPS
    np.testing.assert_array_equal(f1["radius"], f0["radius"])         # the same id is the same disc
    np.testing.assert_array_equal(f1["species"], f0["species"])
    assert h0["contacts"].min() > N                                  # a dense packing
    np.testing.assert_array_equal(h1["contacts"], h0["contacts"])
    # only the order of the sums differs: round-off, grown over 1,500 steps (measured: 4e-14 d in
    # position, 4e-12 and 5e-11 of the initial spreads in velocity and spin, 8e-13 in energy)
    scale = {"position": (1e-3, 2e-13), "velocity": (0.3, 2e-11), "angular_velocity": (50.0, 3e-10)}
    for name, (s, tol) in scale.items():
        np.testing.assert_allclose(f1[name], f0[name], rtol=0, atol=tol * s, err_msg=name)
        np.testing.assert_allclose(t1[name], t0[name], rtol=0, atol=tol * s, err_msg=name)
    np.testing.assert_array_equal(t1["radius"], t0["radius"])
    np.testing.assert_allclose(h1["kinetic_energy"], h0["kinetic_energy"], rtol=5e-12)


def test_a_guard_names_the_callers_particle():
    raw = shuffled_lattice("space", steps=20, record_every=1, trajectory=False)
    culprit = 17
    raw["particles"]["velocity"][culprit] = [600.0, 0.0]            # 1.2 R per step: too fast
    cfg = validate_config(raw)
    assert build_scene(cfg).order[culprit] != culprit              # renumbered: it is not the scene's 17
    with pytest.raises(R.SimulationError) as info:
        run_explicit(cfg)
    assert info.value.particle == culprit and f"particle {culprit} " in str(info.value)


def test_resume_of_a_renumbered_run_is_bitwise_and_refused_by_the_other_numbering(both, tmp_path, monkeypatch):
    cfg = validate_config(shuffled_lattice("space", checkpoint_every=500))
    path = tmp_path / "lattice.ckpt.h5"

    def hook(state):
        if int(state.step) >= 700:
            raise KeyboardInterrupt

    monkeypatch.setattr(R, "_chunk_hook", hook)
    with pytest.raises(R.RunInterrupted):
        run_explicit(cfg, checkpoint_path=path)
    monkeypatch.setattr(R, "_chunk_hook", None)
    h, f, t, s = run_explicit(cfg, resume=path)
    h1, f1, t1, _ = both["space"]
    assert 700 <= s["resumed_from_step"] < STEPS and s["complete"]
    for k in h1:
        np.testing.assert_array_equal(h[k], h1[k], err_msg=k)
    for k in f1:
        np.testing.assert_array_equal(f[k], f1[k], err_msg=k)
    for k in t1:
        np.testing.assert_array_equal(t[k], t1[k], err_msg=k)
    plain = build_scene(validate_config(shuffled_lattice("input")))
    with pytest.raises(CheckpointError, match="numbered"):
        load_checkpoint(path, plain)


def test_space_order_is_refused_where_the_sample_is_generated():
    import jaxdem
    root = Path(__file__).resolve().parents[1] / "configs"
    assert jaxdem.load_config(root / "biaxial_2d_dense.toml", ['neighbors.order="input"'])["neighbors"]["order"] == "input"
    with pytest.raises(ConfigError) as info:
        jaxdem.load_config(root / "biaxial_2d_dense.toml", ['neighbors.order="space"'])
    assert info.value.key == "neighbors.order"
