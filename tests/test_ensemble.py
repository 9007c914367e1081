"""Ensembles: members batched in one program follow their own protocol exactly as single runs do.

Small 2D periodic scenes (40 discs): three members, (seed 1, μ 0.1), (seed 1, μ 0.5), (seed 2,
μ 0.5, rotations blocked) sheared after a μ-independent preparation, so that the preparation runs as two groups and
the shear as three. Each member is compared with the single :class:`Protocol` of its config:
bitwise the same stage ends, rebuilds, records and final state, when the single run uses the
batch's neighbor-list structure (a list of another capacity changes the rounding of the sums:
round-off at first, then a chaotic trajectory's own divergence). Sharding over two
forced host devices is compared with the unsharded batch in a subprocess (the device count is
fixed when JAX starts).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from jaxdem.app.scenes import build_lab_scene
from jaxdem.engine.ensemble import Batch, run_batch, unify_lists
from jaxdem.io import validate_config
from jaxdem.lab.ensemble import EnsembleProtocol
from jaxdem.lab.protocol import Protocol

STAGES = [
    {"kind": "compaction", "friction": 0.0, "strain_rate": 300.0, "target_void_ratio": 0.3},
    {"kind": "compaction", "friction": 0.0, "strain_rate": 40.0, "target_stress": 50e3,
     "unbalanced_force_tol": 0.2, "max_steps": 20000},
    {"kind": "set_friction", "friction": 0.5},
    {"kind": "shear", "axis": 1, "strain_rate": 20.0, "axial_strain": 0.02},
]


def member_cfg(seed: int, friction: float, blocked: bool = False, n: int = 40) -> dict:
    stages = [dict(s) for s in STAGES]
    stages[2]["friction"] = friction
    stages[2]["rotation_blocked"] = blocked
    raw = {
        "dim": 2, "experiment": "biaxial", "seed": seed,
        "materials": {"q": {"shear_modulus": 29e9, "poisson_ratio": 0.2, "density": 2650.0, "friction": 0.3,
                            "restitution": 0.5}},
        "sample": {"n_particles": n, "solid_fraction": 0.52},
        "run": {"dt_factor": 0.5, "damping": 2e4, "record_every": 100, "chunk_steps": 2000, "progress": False},
        "servo": {"gain": 20.0, "max_strain_rate": 40.0},
        "stages": stages,
    }
    return validate_config(raw)


MEMBERS = [(1, 0.1), (1, 0.5), (2, 0.5, True)]

#: The tests that share the runs go to one xdist worker (``--dist loadgroup``), and the fixture is
#: session-scoped: a module fixture is torn down whenever the worker's next test is another module's,
#: and would be made again.
RUNS = pytest.mark.xdist_group("ensemble_runs")


def member_scenes(cfgs):
    """The members' samples with neighbor lists of one structure (that of the batch), so that a
    single run of a member and the batch sum over lists of one length."""
    return unify_lists([build_lab_scene(c) for c in cfgs])


@pytest.fixture(scope="session")
def runs(tmp_path_factory):
    """The members' single runs and their ensemble; the ensemble checkpoints every 1000 steps (to HDF5
    files, listed in ``ens.written`` with their stage), which the single runs show changes nothing."""
    from jaxdem.io.checkpoint import save_ensemble_checkpoint
    cfgs = [member_cfg(*m) for m in MEMBERS]
    scenes = member_scenes(cfgs)
    single = [Protocol(c, s, progress=False).run_all() for c, s in zip(cfgs, scenes)]
    folder, written = tmp_path_factory.mktemp("ensemble_checkpoints"), []

    def on_checkpoint(snap):
        path = folder / f"ck{len(written):03d}.h5"
        save_ensemble_checkpoint(path, snap)
        written.append((snap.stage, path))

    ens = EnsembleProtocol(cfgs, scenes, progress=False, checkpoint_every=1000, on_checkpoint=on_checkpoint).run_all()
    ens.written = written
    return cfgs, single, ens


@RUNS
def test_groups_follow_the_configs(runs):
    _, _, ens = runs
    assert [s["groups"] for s in ens.stage_stats] == [2, 2, 3, 3]


def _assert_same_protocol(a, b, k):
    """Bitwise: two protocols (of member ``k``) with the same stage ends, rebuilds, records and final state."""
    assert [i["steps"] for i in a.stage_info] == [i["steps"] for i in b.stage_info], k
    assert [i.get("reached") for i in a.stage_info] == [i.get("reached") for i in b.stage_info]
    assert int(a.scene.state.rebuilds) == int(b.scene.state.rebuilds), k
    ha, hb = a.history(), b.history()
    assert set(ha) == set(hb)
    for name in ha:
        np.testing.assert_array_equal(ha[name], hb[name], err_msg=f"member {k}: {name}")
    for name in ("position", "velocity", "angular_velocity", "box", "pair_history"):
        np.testing.assert_array_equal(np.asarray(getattr(a.scene.state, name)),
                                      np.asarray(getattr(b.scene.state, name)), err_msg=f"member {k}: {name}")


@RUNS
def test_members_follow_their_own_protocol(runs):
    """Bitwise: the same stage ends, rebuilds, records and final state as the member's single run."""
    _, single, ens = runs
    for k, (a, b) in enumerate(zip(single, ens.members)):
        _assert_same_protocol(a, b, k)
        ha, hb = a.history(), b.history()
        sa, sb = a.summary(ha), b.summary(hb)
        for s in (sa, sb):
            for st in s.pop("stages"):
                st.pop("wall_time_s", None)
        assert json.dumps(sa, sort_keys=True) == json.dumps(sb, sort_keys=True)
        assert np.isfinite(sa["dilatancy_angle_deg"]) and np.isfinite(sa["critical_void_ratio"])
    # members differ: the frictions and the seeds act
    peaks = [m.summary(m.history())["peak_friction_angle_deg"] for m in ens.members]
    assert len(set(np.round(peaks, 6))) == 3


@pytest.mark.slow
def test_list_capacity_changes_a_run_by_round_off_only():
    """Why the single runs above share the batch's list structure: the same member with its own
    (shorter) list differs in the last bits of the sums (XLA rounds reductions of another length
    differently), by round-off at first."""
    cfgs = [member_cfg(*m) for m in MEMBERS]
    own = [build_lab_scene(c) for c in cfgs]
    shared = unify_lists(own)
    k = next(k for k in range(len(own)) if own[k].state.neighbors.idx.shape != shared[k].state.neighbors.idx.shape)
    runs = []
    for scene in (own[k], shared[k]):   # the first compaction, into contact
        p = Protocol(cfgs[k], scene, progress=False)
        p.run_stage(0, cfgs[k]["stages"][0])
        runs.append(np.asarray(p.history()["stress"]))
    a, b = runs
    assert a.shape == b.shape and np.max(np.abs(a)) > 0
    diff = np.max(np.abs(a - b), axis=(1, 2)) / np.max(np.abs(a))
    assert np.max(diff[:len(diff) // 2]) < 1e-12, diff


@RUNS
def test_rebuilds_run_when_any_member_needs_one(runs):
    _, single, ens = runs
    shear = ens.stage_stats[3]
    # the rebuild ran on some steps, not on every step, and at least as often as the member that
    # rebuilt most often in the stage
    assert 0 < shear["refresh_steps"] < shear["batch_steps"]
    assert shear["refresh_steps"] >= shear["member_rebuilds_mean"]


@RUNS
def test_an_inactive_member_keeps_its_state(runs):
    cfgs, _, ens = runs
    scene = ens.members[0].scene
    batch = Batch.of([scene, ens.members[1].scene])
    out = run_batch(batch, 200, 100, chunk_steps=200, progress=False)
    moved = out.members[0].scene.state
    assert int(moved.step) == int(scene.state.step) + 200
    # a member with no records to take: run_batch with steps of 0 records is not allowed, so
    # mask one member through its goal: a goal that holds at once stops it after one record
    from jaxdem.engine.ensemble import stack
    from jaxdem.lab.goals import GOAL_VOID_RATIO, stage_done
    m0 = ens.members[0]
    g = m0.context(np.asarray(scene.state.box).T).goal(GOAL_VOID_RATIO, void_ratio=10.0)
    g_never = m0.context(np.asarray(scene.state.box).T).goal(GOAL_VOID_RATIO, void_ratio=-1.0)
    out = run_batch(batch, 400, 100, chunk_steps=400, progress=False, stop=(stage_done, stack([g, g_never])))
    assert out.members[0].steps == 100 and out.members[0].stopped
    assert out.members[1].steps == 400 and not out.members[1].stopped
    assert out.batch_steps == 400


SHARDED = textwrap.dedent("""
    import json, sys
    import os
    import jax
    jax.config.update("jax_enable_x64", True)
    if os.environ.get("JAXDEM_TEST_COMPILATION_CACHE"):  # the session's cache (tests/conftest.py)
        jax.config.update("jax_compilation_cache_dir", os.environ["JAXDEM_TEST_COMPILATION_CACHE"])
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    sys.path.insert(0, {tests!r})
    from test_ensemble import sharded_case
    assert len(jax.devices()) == 2, jax.devices()
    print(json.dumps(sharded_case(jax.devices())))
""")


def sharded_case(devices) -> list[dict]:
    """The three members' first compaction, each to its own void ratio (member k's target reached
    later for larger k), batched over ``devices``: per member its steps, stress rows and positions."""
    from jaxdem.engine.ensemble import stack
    from jaxdem.lab.goals import stage_done
    cfgs = [member_cfg(*m) for m in MEMBERS]
    protos = [Protocol(c, s, progress=False) for c, s in zip(cfgs, member_scenes(cfgs))]
    goals = [p.begin_stage(0, c["stages"][0]) for p, c in zip(protos, cfgs)]
    goals = [g.set(void_ratio=g.void_ratio + (0.5, 0.3, 0.0)[k]) for k, g in enumerate(goals)]
    res = run_batch(Batch.of([p.scene for p in protos]), 4000, 100, chunk_steps=1000, progress=False,
                    stop=(stage_done, stack(goals)), devices=devices)
    return [dict(steps=r.steps, stress=np.asarray(r.history["stress"]).ravel().tolist(),
                 position=np.asarray(r.scene.state.position).ravel().tolist()) for r in res.members]


@RUNS  # after the runs, on their worker: the scenes it builds are then in the compilation cache
def test_sharded_over_two_host_devices_equals_one_device():
    """Three members on two forced host devices (padded to four), in a process of its own (the
    device count is fixed when JAX starts), against all on this process's one device: the same
    per-member program, bitwise; the members stop at their own goals."""
    import jax
    env = dict(os.environ, XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2")
    code = SHARDED.format(tests=os.path.dirname(__file__))
    proc = subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    one_device = sharded_case(jax.devices()[:1])     # while the subprocess runs
    stdout, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, stderr[-3000:]
    sharded = json.loads(stdout.strip().splitlines()[-1])
    assert len({m["steps"] for m in one_device}) == 3, [m["steps"] for m in one_device]
    for a, b in zip(sharded, one_device):
        assert a["steps"] == b["steps"]
        assert a["stress"] == b["stress"]
        assert a["position"] == b["position"]


# ----------------------------------------------------------------------------- the [ensemble] table
def _sweep(**ensemble):
    from jaxdem.io.config import load_config
    toml = lambda v: ("{" + ", ".join(f'"{k}" = {json.dumps(x)}' for k, x in v.items()) + "}"
                      if isinstance(v, dict) else json.dumps(v))
    sets = [f"ensemble.{k}={toml(v)}" for k, v in ensemble.items()]
    return load_config(os.path.join(os.path.dirname(__file__), "..", "configs", "friction_sweep_2d.toml"),
                       ["ensemble.friction=[0.5]", "ensemble.seed=[1]", "ensemble.rotation=[\"free\"]"] + sets)


def test_ensemble_members_are_the_product_or_the_zip():
    from jaxdem.io.config.ensemble import members
    ms = members(_sweep(friction=[0.1, 0.3], seed=[1, 2, 3]))
    assert [(m.values["friction"], m.values["seed"]) for m in ms] == [(a, b) for a in (0.1, 0.3) for b in (1, 2, 3)]
    # friction goes to the stage that switches to the shearing friction, rotation to the first stage after
    # the last compaction: the preparation is the same for every member of a seed
    m = members(_sweep(friction=[0.3], rotation=["blocked"]))[0]
    assert m.cfg["stages"][2]["friction"] == 0.3 and m.cfg["stages"][2]["rotation_blocked"] is True
    assert m.cfg["stages"][0]["friction"] == 0.035 and "rotation_blocked" not in m.cfg["stages"][0]
    ms = members(_sweep(friction=[0.1, 0.3], seed=[4, 5], rotation=["free", "blocked"], zip=True))
    assert [(m.values["friction"], m.values["seed"], m.values["rotation_blocked"]) for m in ms] == \
        [(0.1, 4, False), (0.3, 5, True)]
    from jaxdem.io.config import load_config
    ms = members(load_config(os.path.join(os.path.dirname(__file__), "..", "configs", "rolling_sweep_2d.toml"),
                             ["ensemble.rolling_friction=[0.0, 0.1]", "ensemble.seed=[1]"]))
    assert [m.cfg["stages"][2]["rolling_friction"] for m in ms] == [0.0, 0.1]
    assert all(mat["rolling_friction"] == 0.0 for m in ms for mat in m.cfg["materials"].values())
    assert [m.values["friction"] for m in ms] == [0.5, 0.5]   # in effect at the shear, not varied
    ms = members(_sweep(set={"run.damping": [1e4, 3e4]}))
    assert [m.cfg["run"]["damping"] for m in ms] == [1e4, 3e4]


@pytest.mark.parametrize("ensemble, key", [
    ({"friction": [0.1, 0.3], "seed": [1, 2, 3], "zip": True}, "ensemble.zip"),
    ({"friction": [-0.1]}, "ensemble.friction[0]"),
    ({"rotation": ["spinning"]}, "ensemble.rotation[0]"),
    ({"rolling_friction": [0.1]}, "ensemble.rolling_friction"),   # contact.rolling is false
    ({"set": {"run.damping": [-1.0]}}, "ensemble member 0 (friction = 0.5, rotation = \"free\", seed = 1, "
                                       "run.damping = -1.0): run.damping"),
])
def test_bad_ensembles_are_config_errors_naming_the_key(ensemble, key):
    from jaxdem.io.config import ConfigError
    from jaxdem.io.config.ensemble import members
    with pytest.raises(ConfigError) as err:
        members(_sweep(**ensemble))
    assert err.value.key == key, str(err.value)


def test_an_interrupted_ensemble_stops_at_a_chunk_boundary():
    """SIGINT/SIGTERM (caught by catch_signals) stop an ensemble before its next chunk: it raises
    RunInterrupted with the signal's exit code and, without a checkpoint callback, writes nothing. (Its
    own scenes, not the module's runs: under xdist a module fixture runs once per worker that needs it.)"""
    import signal
    from jaxdem.engine.signals import RunInterrupted, clear_interrupt, request_interrupt
    batch = Batch.of(member_scenes([member_cfg(*m) for m in MEMBERS[:2]]))
    request_interrupt(signal.SIGTERM)
    try:
        with pytest.raises(RunInterrupted) as err:
            run_batch(batch, 200, 100, progress=False)
    finally:
        clear_interrupt()
    assert err.value.exit_code == 143 and "not checkpointed" in str(err.value)


def _assert_same_members(ref, other):
    for k, (a, b) in enumerate(zip(ref.members, other.members)):
        _assert_same_protocol(a, b, k)
        assert set(a.roses) == set(b.roses)
    for sa, sb in zip(ref.stage_stats, other.stage_stats):
        assert {k: v for k, v in sa.items() if "time" not in k} == {k: v for k, v in sb.items() if "time" not in k}


@RUNS
def test_a_checkpointed_ensemble_resumes_bitwise(runs):
    """The ensemble's checkpoints (every 1000 steps: in the preparation, run as two groups, and in the
    shear, run as three), read back from their files into a fresh ensemble of freshly built scenes:
    each continuation ends bitwise where the uninterrupted ensemble ends."""
    from jaxdem.io.checkpoint import load_ensemble_checkpoint
    cfgs, _, ref = runs
    stages = sorted({k for k, _ in ref.written})
    assert 1 in stages and 3 in stages, ref.written   # mid-preparation (two groups) and mid-shear (three)
    for stage in (1, 3):
        path = next(p for k, p in ref.written if k == stage)
        scenes = member_scenes(cfgs)
        snap = load_ensemble_checkpoint(path, scenes)
        assert snap.stage == stage and len(snap.groups) == (2 if stage == 1 else 3)
        again = EnsembleProtocol(cfgs, scenes, progress=False).run_all(resume=snap)
        _assert_same_members(ref, again)


def test_an_ensemble_run_writes_one_summary_entry_per_member_and_seed_means(tmp_path):
    """``jaxdem run`` of an ensemble config: ``members`` (one entry per member, its values and its
    measures) and ``by_point`` (the seed means and standard errors over the seeds of each point),
    the history tagged by member, and a rate over the stages' wall time."""
    from jaxdem import api
    from jaxdem.io.output import read_result
    raw = member_cfg(1, 0.3)
    raw["ensemble"] = {"friction": [0.1, 0.5], "seed": [1, 2]}
    summary = api.run(validate_config(raw), out=tmp_path / "ens.h5")
    assert summary["n_members"] == 4 and len(summary["members"]) == 4
    keys = ("friction", "rolling_friction", "rotation_blocked", "seed", "peak_friction_angle_deg",
            "residual_friction_angle_deg", "dilatancy_angle_deg", "critical_void_ratio")
    assert all(all(k in m for k in keys) for m in summary["members"])
    assert sorted((m["friction"], m["seed"]) for m in summary["members"]) == [(0.1, 1), (0.1, 2), (0.5, 1), (0.5, 2)]
    peaks = {m["friction"]: [] for m in summary["members"]}
    for m in summary["members"]:
        peaks[m["friction"]].append(m["peak_friction_angle_deg"])
    assert len(summary["by_point"]) == 2
    for p in summary["by_point"]:
        v = np.array(peaks[p["friction"]])
        assert p["n"] == 2 and p["peak_friction_angle_deg"] == pytest.approx(v.mean(), rel=1e-12)
        assert p["peak_friction_angle_deg_se"] == pytest.approx(v.std(ddof=1) / np.sqrt(2), rel=1e-9)
    assert len({p["peak_friction_angle_deg"] for p in summary["by_point"]}) == 2   # the frictions differ
    res = read_result(tmp_path / "ens.h5")
    assert sorted(np.unique(res["history"]["member"])) == [0, 1, 2, 3]
    assert summary["particle_steps_per_s"] == pytest.approx(
        summary["n_particles"] * summary["member_steps"] / summary["stages_wall_time_s"], rel=1e-12)
