"""Checkpoint/resume, chunk-size independence and reproducibility of the runner.

One small scene (three spheres, a wall, gravity, friction, damping) whose neighbor
list must grow mid-run (capacity multiplier 1, a sphere flying in), so that the
per-record reallocation is part of everything checked here. All runs share one scene
object, so that compilations are reused.
"""
from __future__ import annotations

import signal
import tomllib

import numpy as np
import pytest
import tomli_w

from jaxdem.app.budget import energy_budget
from jaxdem.app.scenes import build_scene
from jaxdem.engine import runner as R
from jaxdem.io.checkpoint import (CheckpointError, check_resume_config, load_checkpoint, read_checkpoint,
                                  save_checkpoint)
from jaxdem.io.config import dump_toml, validate_config
from test_robust_common import approach_scene, pair_scene

STEPS, EVERY, TRAJ = 3000, 7, 21


@pytest.fixture(scope="module")
def base():
    cfg = validate_config(approach_scene())
    scene = build_scene(cfg)
    limit = 1e3 * energy_budget(cfg, scene, STEPS)["total"]
    out = R.run(scene, STEPS, EVERY, chunk_steps=700, trajectory_every=TRAJ, progress=False, ke_limit=limit)
    return cfg, scene, limit, out


def _same(a, b):
    assert set(a.history) == set(b.history)
    for k in a.history:
        assert np.array_equal(a.history[k], b.history[k]), k
    assert set(a.trajectory) == set(b.trajectory)
    for k in a.trajectory:
        assert np.array_equal(a.trajectory[k], b.trajectory[k]), k
    sa, sb = a.scene.state, b.scene.state
    for name in ("position", "velocity", "angular_velocity", "pair_history", "wall_history", "time", "step"):
        assert np.array_equal(np.asarray(getattr(sa, name)), np.asarray(getattr(sb, name))), name
    assert np.array_equal(np.asarray(sa.neighbors.idx), np.asarray(sb.neighbors.idx))


def test_reference_run_reallocates_and_records(base):
    cfg, scene, limit, out = base
    assert scene.state.neighbors.idx.shape[1] == 2               # the one pair and the padded last slot
    assert out.scene.state.neighbors.idx.shape[1] > 1          # the list grew mid-run
    assert "neighbor_alloc" in out.scene.info
    n_rec = -(-STEPS // EVERY)
    assert len(out.history["step"]) == n_rec and out.steps == n_rec * EVERY
    assert np.array_equal(out.history["step"], EVERY * np.arange(1, n_rec + 1))
    assert out.trajectory["position"].shape == (-(-n_rec // 3), 3, 3)
    assert out.history["contacts"].max() >= 1


def test_same_scene_bitwise_reproducible(base):
    cfg, scene, limit, out = base
    again = R.run(scene, STEPS, EVERY, chunk_steps=700, trajectory_every=TRAJ, progress=False, ke_limit=limit)
    _same(out, again)


def test_chunk_size_independent(base):
    cfg, scene, limit, out = base
    other = R.run(scene, STEPS, EVERY, chunk_steps=140, trajectory_every=TRAJ, progress=False, ke_limit=limit)
    _same(out, other)


@pytest.mark.parametrize("stop_at", [600, 2000])   # before / after the neighbor list grew
def test_resume_after_interrupt_is_bitwise(base, tmp_path, monkeypatch, stop_at):
    cfg, scene, limit, out = base
    path = tmp_path / "run.ckpt.h5"
    written = []

    def on_checkpoint(snap):
        written.append((snap.reason, snap.step))
        save_checkpoint(path, snap, "")

    def hook(state):
        if int(state.step) >= stop_at:
            raise KeyboardInterrupt

    monkeypatch.setattr(R, "_chunk_hook", hook)
    with pytest.raises(R.RunInterrupted) as info:
        R.run(scene, STEPS, EVERY, chunk_steps=700, trajectory_every=TRAJ, progress=False, ke_limit=limit,
              checkpoint_every=500, on_checkpoint=on_checkpoint)
    monkeypatch.setattr(R, "_chunk_hook", None)
    err = info.value
    assert err.exit_code == 130
    snap = err.snapshot
    assert snap.step >= stop_at and snap.step < STEPS and snap.reason == "interrupted"
    assert written[-1] == ("interrupted", snap.step)
    periodic = [s for r, s in written if r == "periodic"]
    assert all(s >= 500 * (k + 1) for k, s in enumerate(periodic))
    assert len(periodic) >= (1 if stop_at > 1400 else 0)
    assert len(snap.history["step"]) == snap.records_done == (snap.step // EVERY)
    data = read_checkpoint(path)
    assert data["meta"]["step"] == snap.step
    assert ("neighbor_alloc" in snap.scene.info) == (data["neighbor_alloc"] is not None)

    restored = load_checkpoint(path, scene)
    assert int(restored.scene.state.step) == snap.step
    resumed = R.run(restored.scene, STEPS, EVERY, chunk_steps=700, trajectory_every=TRAJ, progress=False,
                    ke_limit=limit, resume=restored)
    _same(out, resumed)
    assert resumed.steps == out.steps and resumed.session_steps == out.steps - snap.step


def test_requested_interrupt_stops_at_chunk_boundary(base, monkeypatch):
    """What the SIGTERM handler does: ask, and the run stops after the current chunk (exit 143)."""
    cfg, scene, limit, out = base
    seen = []

    def hook(state):
        seen.append(int(state.step))
        if len(seen) == 2:
            R.request_interrupt(signal.SIGTERM)

    monkeypatch.setattr(R, "_chunk_hook", hook)
    try:
        with pytest.raises(R.RunInterrupted) as info:
            R.run(scene, STEPS, EVERY, chunk_steps=700, trajectory_every=TRAJ, progress=False, ke_limit=limit)
    finally:
        R.clear_interrupt()
    assert info.value.exit_code == 143 and info.value.snapshot.step == seen[-1]
    assert len(seen) == 2


def test_sigterm_through_the_signal_handler(base, monkeypatch):
    """A real SIGTERM to this process inside catch_signals: the chunk finishes, exit code 143."""
    import os
    cfg, scene, limit, out = base
    seen = []

    def hook(state):
        seen.append(int(state.step))
        if len(seen) == 1:
            os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(R, "_chunk_hook", hook)
    before = signal.getsignal(signal.SIGTERM)
    with R.catch_signals():
        with pytest.raises(R.RunInterrupted) as info:
            R.run(scene, STEPS, EVERY, chunk_steps=700, trajectory_every=TRAJ, progress=False, ke_limit=limit)
    assert signal.getsignal(signal.SIGTERM) is before and R.interrupt_requested() is None
    err = info.value
    assert err.exit_code == 143 and "SIGTERM" in str(err)
    assert err.snapshot.step == seen[-1] and len(seen) == 1
    k = err.snapshot.records_done
    assert np.array_equal(err.snapshot.history["kinetic_energy"], out.history["kinetic_energy"][:k])


def test_neighbor_list_that_cannot_grow_raises(base, tmp_path):
    cfg, scene, limit, out = base
    snaps = []
    with pytest.raises(R.SimulationError) as info:
        R.run(scene, STEPS, EVERY, chunk_steps=700, trajectory_every=TRAJ, progress=False, ke_limit=limit,
              max_reallocations=0, on_checkpoint=snaps.append)
    err = info.value
    assert err.quantity == "neighbors" and "could not grow" in str(err) and "capacity overflow" in str(err)
    assert err.snapshot is snaps[-1] and snaps[-1].reason == "failed"
    assert err.snapshot.step < err.step <= err.snapshot.step + EVERY
    # the last good state is the reference run's state at that step
    k = err.snapshot.records_done
    assert np.array_equal(err.snapshot.history["kinetic_energy"], out.history["kinetic_energy"][:k])


def test_checkpoint_of_another_scene_is_refused(base, tmp_path):
    cfg, scene, limit, out = base
    path = tmp_path / "x.ckpt.h5"
    from jaxdem.io.checkpoint import RunSnapshot
    save_checkpoint(path, RunSnapshot(scene=out.scene, history=out.history, trajectory=None, records_done=1,
                                      origin_step=0, steps=STEPS, record_every=EVERY), "")
    other = build_scene(validate_config(pair_scene()))
    with pytest.raises(CheckpointError, match="particles|different scene"):
        load_checkpoint(path, other)
    with pytest.raises(CheckpointError, match="not a jaxdem checkpoint|cannot read"):
        read_checkpoint(tmp_path / "missing.h5")


def test_checkpoint_write_is_atomic(base, tmp_path, monkeypatch):
    """A write that dies half-way (as under SIGKILL) leaves the previous checkpoint intact."""
    cfg, scene, limit, out = base
    from jaxdem.io import checkpoint as C
    from jaxdem.io import output
    path = tmp_path / "a.ckpt.h5"
    snap = C.RunSnapshot(scene=scene, history={}, trajectory=None, records_done=0, origin_step=0, steps=STEPS,
                         record_every=EVERY)
    save_checkpoint(path, snap, "first")

    def boom(*a, **k):
        raise OSError("disk died")

    monkeypatch.setattr(output, "write_group", boom)
    with pytest.raises(OSError):
        save_checkpoint(path, C.RunSnapshot(scene=out.scene, history=out.history, trajectory=None,
                                            records_done=5, origin_step=0, steps=STEPS, record_every=EVERY), "2nd")
    data = read_checkpoint(path)
    assert data["config"] == "first" and data["meta"]["records_done"] == 0
    assert [p.name for p in tmp_path.iterdir()] == ["a.ckpt.h5"]


def test_sample_seed_reproducible():
    raw = {"dim": 2, "experiment": "explicit", "materials": {"m": {"young_modulus": 1e8, "poisson_ratio": 0.3, "density": 2600.0}},
           "sample": {"n_particles": 30, "diameters": [1e-3, 1.2e-3], "number_fractions": [0.5, 0.5]},
           "run": {"steps": 10}}
    from jaxdem.app.scenes import sample_arrays
    a = sample_arrays(validate_config({**raw, "seed": 3}))
    b = sample_arrays(validate_config({**raw, "seed": 3}))
    c = sample_arrays(validate_config({**raw, "seed": 4}))
    for x, y in zip(a, b):
        assert np.array_equal(x, y)
    assert not np.array_equal(a[1], c[1])


def test_a_key_added_to_the_schema_after_a_checkpoint_is_compared_at_its_default():
    """A checkpoint's stored config that lacks a key added to the schema later resumes when the
    run leaves that key at its default, and is refused, naming the key, when it does not."""
    cfg = validate_config(pair_scene())
    stored = tomllib.loads(dump_toml(cfg))
    assert stored["neighbors"].pop("order") == "auto"   # the key as a checkpoint written before it existed
    old = tomli_w.dumps(stored)
    check_resume_config(old, cfg, "old.ckpt.h5")        # default: accepted
    other = validate_config({**pair_scene(), "neighbors": {"order": "input"}})
    with pytest.raises(CheckpointError, match=r"differs in neighbors\.order\)"):
        check_resume_config(old, other, "old.ckpt.h5")
    # a key the stored config has is compared as it is, default or not
    with pytest.raises(CheckpointError, match=r"differs in neighbors\.order\)"):
        check_resume_config(dump_toml(other), cfg, "new.ckpt.h5")
