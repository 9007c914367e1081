"""The time loop's memory: a chunk updates the state in place (its buffers are donated), a
run works on its own copy unless told to take the caller's, and a failed guard ends the chunk
inside the compiled program (the state before the failing record comes back, no rerun).

* the compiled chunk aliases its whole state argument with its state result;
* a run leaves the caller's scene readable and is bitwise the same run as one given the
  scene's state (``donate=True``), whose buffers it then consumes;
* the 5 x critical time-step blow-up is found with one call of the chunk, which returns the
  state of the record before it: bitwise the state of a run that stops there.
"""
from __future__ import annotations

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdem.app.budget import KE_LIMIT_FACTOR, critical_time_step_of, energy_budget
from jaxdem.app.scenes import build_scene
from jaxdem.engine import runner as R
from jaxdem.io.config import load_config, validate_config
from test_robust_common import pair_scene


def _lattice():
    cfg = load_config("configs/bench/periodic_3d.toml", ["sample.n_particles=216", "run.steps=60"])
    return build_scene(cfg)


def _state_bytes(state) -> int:
    return sum(x.nbytes for x in jax.tree.leaves(state) if isinstance(x, jax.Array))


def test_the_chunk_updates_its_state_in_place():
    scene = _lattice()
    with jax.enable_x64(True):
        fn = R._chunk_fn(scene, 2, 20, False, None)
        args = (scene.params, scene.state, (), jnp.asarray(2, jnp.int32), jnp.asarray(np.inf, scene.dtype))
        ma = fn.lower(*args).compile().memory_analysis()
    assert ma.alias_size_in_bytes == _state_bytes(scene.state) > 0


def test_a_run_keeps_the_callers_state_unless_given_it():
    scene = _lattice()
    before = np.asarray(scene.state.position).copy()
    a = R.run(scene, 60, 20, chunk_steps=40, progress=False)
    assert not scene.state.position.is_deleted()
    np.testing.assert_array_equal(np.asarray(scene.state.position), before)
    b = R.run(scene, 60, 20, chunk_steps=40, progress=False, donate=True)
    assert scene.state.position.is_deleted()
    assert a.steps == b.steps == 60
    for k in a.history:
        np.testing.assert_array_equal(a.history[k], b.history[k], err_msg=k)
    for x, y in zip(jax.tree.leaves(a.scene.state), jax.tree.leaves(b.scene.state)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert float(np.max(np.abs(np.asarray(b.scene.state.position) - before))) > 0  # it moved


def test_a_failed_guard_ends_the_chunk_without_a_rerun(monkeypatch):
    cfg = validate_config(pair_scene())
    scene = build_scene(cfg)
    crit = critical_time_step_of(cfg, scene)
    scene = replace(scene, info={**scene.info, "critical_dt": crit})
    limit = KE_LIMIT_FACTOR * energy_budget(cfg, scene, 400)["total"]
    big = replace(scene, params=replace(scene.params, dt=jnp.asarray(5 * crit, scene.dtype)))
    calls = []
    real = R._compiled_chunk

    def counted(*args, **kw):
        fn, t = real(*args, **kw)

        def call(*a):
            calls.append(int(a[3]))
            return fn(*a)
        return call, t
    monkeypatch.setattr(R, "_compiled_chunk", counted)
    snaps = []
    with pytest.raises(R.SimulationError) as info:
        R.run(big, 400, 10, chunk_steps=400, progress=False, ke_limit=limit, on_checkpoint=snaps.append)
    err = info.value
    assert calls == [40]                       # one chunk of 40 records, not rerun
    snap = err.snapshot
    assert snap.step < err.step and err.step - snap.step == 10 and snap.step == 10 * snap.records_done
    assert err.quantity in ("kinetic_energy", "position", "velocity")
    # the last good state is the state of a run to its step
    again = R.run(big, snap.step, 10, chunk_steps=400, progress=False, ke_limit=limit)
    for x, y in zip(jax.tree.leaves(snap.scene.state), jax.tree.leaves(again.scene.state)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    for k in again.history:
        np.testing.assert_array_equal(snap.history[k], again.history[k], err_msg=k)
