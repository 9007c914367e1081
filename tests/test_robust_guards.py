"""Runtime guards: each with a scene that triggers it and one that must not.

* kinetic-energy blow-up: two overlapping spheres with dt = 5 x the critical step
  (the same scene at the default step runs through);
* NaN/inf: a non-finite velocity is reported with its particle and step;
* a particle through a wall: a sphere too fast for the step passes a wall in one step
  (the same sphere at 1 m/s bounces);
* a time step beyond the critical one is warned about on stderr, the CLI then exits 1
  with the last good state as a checkpoint and a result file marked incomplete;
* the default energy limit does not fire on the SPEC's verification scene.
(The neighbor list that cannot grow is in test_robust_resume.py.)
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
import tomli_w

from jaxdem import cli
from jaxdem.app.budget import KE_LIMIT_FACTOR, critical_time_step_of, energy_budget
from jaxdem.app.scenes import build_scene
from jaxdem.engine import runner as R
from jaxdem.io.checkpoint import read_checkpoint
from jaxdem.io.config import load_config, validate_config
from jaxdem.io.output import read_result, write_result
from test_robust_common import pair_scene, wall_scene


@pytest.fixture(scope="module")
def pair():
    cfg = validate_config(pair_scene())
    scene = build_scene(cfg)
    crit = critical_time_step_of(cfg, scene)
    scene = replace(scene, info={**scene.info, "critical_dt": crit})
    limit = KE_LIMIT_FACTOR * energy_budget(cfg, scene, 400)["total"]
    return cfg, scene, crit, limit


def test_blowup_guard_quiet_at_default_dt(pair):
    cfg, scene, crit, limit = pair
    out = R.run(scene, 400, 10, progress=False, ke_limit=limit)
    ke = out.history["kinetic_energy"]
    assert np.all(np.isfinite(ke)) and ke.max() < limit / 100
    assert ke.max() > 0.5 * energy_budget(cfg, scene, 400)["initial_elastic"]  # the overlap did push them apart


def test_blowup_guard_fires_at_5x_critical_dt(pair):
    cfg, scene, crit, limit = pair
    big = replace(scene, params=replace(scene.params, dt=jnp.asarray(5 * crit, scene.dtype)))
    snaps = []
    with pytest.raises(R.SimulationError) as info:
        R.run(big, 400, 10, progress=False, ke_limit=limit, on_checkpoint=snaps.append)
    err = info.value
    assert err.quantity in ("kinetic_energy", "position", "velocity")
    assert err.step is not None and err.step % 10 == 0 and err.particle in (0, 1)
    msg = str(err)
    assert f"step {err.step}" in msg and f"particle {err.particle}" in msg and "critical time step" in msg
    # the last good state is before the failing record and finite
    assert snaps and snaps[-1] is err.snapshot and err.snapshot.step < err.step
    assert np.all(np.isfinite(np.asarray(err.snapshot.scene.state.velocity)))
    if err.snapshot.history:
        assert err.snapshot.history["kinetic_energy"].max() <= limit


def test_nan_guard_names_particle_and_step(pair):
    cfg, scene, crit, limit = pair
    v = np.asarray(scene.state.velocity).copy()
    v[1, 2] = np.nan
    bad = replace(scene, state=replace(scene.state, velocity=jnp.asarray(v)))
    with pytest.raises(R.SimulationError) as info:
        R.run(bad, 400, 10, progress=False, ke_limit=None)
    err = info.value
    # the NaN reaches the other sphere through their contact within the first record
    assert err.step == 10 and err.particle == 0 and err.quantity in ("velocity", "position")
    assert "non-finite" in str(err) and "particle 0 (and of 1 more)" in str(err) and "step 10" in str(err)
    assert err.snapshot.step == 0 and err.snapshot.history == {}


@pytest.fixture(scope="module")
def wall():
    cfg = validate_config(wall_scene(1.0))
    return cfg, build_scene(cfg)


def test_wall_guard_quiet_on_a_bounce(wall):
    cfg, scene = wall
    out = R.run(scene, 200, 1, progress=False, ke_limit=KE_LIMIT_FACTOR * energy_budget(cfg, scene, 200)["total"])
    assert out.history["wall_contacts"].max() == 1
    assert float(out.scene.state.velocity[0, 2]) > 0  # it bounced back


def test_wall_guard_fires_when_a_sphere_jumps_through(wall):
    cfg, scene = wall
    dt = float(scene.params.dt)
    v = np.zeros((1, 3))
    v[0, 2] = -0.05 / dt  # 5 cm per step: far more than a diameter
    fast = replace(scene, state=replace(scene.state, velocity=jnp.asarray(v)))
    with pytest.raises(R.SimulationError) as info:
        R.run(fast, 200, 1, progress=False, ke_limit=None)
    err = info.value
    assert err.quantity == "wall" and err.particle == 0 and err.step == 1 and err.value > 0
    assert "particle 0 passed through wall 0 at step 1" in str(err)


def _write(tmp_path, name, raw):
    path = tmp_path / name
    path.write_text(tomli_w.dumps(raw))
    return path


def test_dt_beyond_critical_warns_and_cli_exits_1(tmp_path, capsys):
    cfg0 = validate_config(pair_scene())
    crit = critical_time_step_of(cfg0, build_scene(cfg0))
    raw = pair_scene(dt=5 * crit, checkpoint_every=100)
    path = _write(tmp_path, "blow.toml", raw)
    out = tmp_path / "blow.h5"
    # a stale complete result at the same path must not survive the failure
    write_result(out, history={"step": np.arange(3)}, final={"radius": np.ones(2)}, config_toml="",
                 summary={"complete": True})
    rc = cli.main(["run", str(path), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 1
    assert "warning: run.dt" in err and "exceeds the critical time step" in err
    assert "simulation failed" in err and "at step" in err and "particle" in err
    res = read_result(out)
    s = res["summary"]
    assert s["complete"] is False and s["failed"] is True and s["interrupted"] is False
    assert s["failure"]["quantity"] in ("kinetic_energy", "position", "velocity")
    assert s["warnings"] and s["dt_s"] > s["critical_dt_s"]
    ck = tmp_path / "blow.ckpt.h5"
    assert ck.exists() and f"saved to {ck}" in err
    data = read_checkpoint(ck)
    assert data["meta"]["reason"] == "failed" and data["meta"]["step"] < s["failure"]["step"]
    assert len(res["history"].get("step", [])) == data["meta"]["records_done"]


def test_default_limit_quiet_on_the_spec_scene(tmp_path, capsys):
    cfg = load_config(Path(__file__).parents[1] / "configs/verify/two_spheres_spec.toml", ["run.progress=false"])
    from jaxdem.api import run
    s = run(cfg, out=tmp_path / "spec.h5")
    err = capsys.readouterr().err
    assert "warning" not in err
    assert s["complete"] is True and s["interrupted"] is False
    h = read_result(tmp_path / "spec.h5")["history"]
    assert h["kinetic_energy"].max() < s["ke_limit_j"] / 100
    assert not (tmp_path / "spec.ckpt.h5").exists()


def test_a_run_near_the_kernels_limit_of_memory_maps_stops_before_compiling(pair, monkeypatch):
    """The count of this process's memory maps is real (Linux), and a run whose compile would take
    the process past ``vm.max_map_count`` stops with an error naming the limit and its remedy,
    before any compilation (LLVM would otherwise fail with "Cannot allocate memory")."""
    from jaxdem.engine import guards
    maps = guards.memory_maps()
    if maps is None:
        pytest.skip("no /proc: not Linux")
    used, limit = maps
    assert 100 < used < limit
    _, scene, _, _ = pair
    R._CACHE.clear()
    monkeypatch.setattr(guards, "memory_maps", lambda: (limit - guards.MAPS_PER_PROGRAM // 2, limit))
    with pytest.raises(R.SimulationError, match="vm.max_map_count") as err:
        R.run(scene, 200, 100, progress=False)
    assert err.value.quantity == "memory_maps" and not R._CACHE
