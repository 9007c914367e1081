"""Checkpoints, interruption, resume and guards of lab protocols (``experiment = "biaxial"``).

The scene: configs/quickstart.toml cut down to 60 discs, every stage capped at a few
hundred steps (300-step chunks, a record every 50 steps, periodic checkpoints every 500
steps), all five stages (compaction to a void ratio, compaction to a stress,
equilibration, shear, unloading) run once uninterrupted as the reference. Runs
interrupted at chosen chunks (in the first stage; at the chunk whose last record ends a
stage; in the shear, after three finished stages) and resumed with the printed command
are bitwise the reference in /history, /final and /fabric; so is a run that crashed
(no chance to write anything) resumed from its last periodic checkpoint. A checkpoint of
another config is refused; a time step twice the critical one is stopped by the
guards with a partial result. The lab scene is built once per config (``build_lab_scene``
memoised), so that runs share their compilations; fresh scenes and separate processes are
covered for explicit runs by test_robust_cli.py.
"""
from __future__ import annotations

import shlex
import signal
import tomllib
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from jaxdem import api, cli
from jaxdem.app import lab as P
from jaxdem.app.budget import KE_LIMIT_FACTOR, energy_budget
from jaxdem.app.scenes import build_scene
from jaxdem.engine import runner as R
from jaxdem.io.checkpoint import CheckpointError, RunSnapshot, read_checkpoint, save_checkpoint
from jaxdem.io.config import apply_overrides, dump_toml, load_config, validate_config
from jaxdem.io.output import read_result
from test_robust_common import pair_scene

CONFIG = str(Path(__file__).parents[1] / "configs" / "quickstart.toml")
SMALL = ["sample.n_particles=60", "run.record_every=50", "run.chunk_steps=300", "run.progress=false",
         "run.checkpoint_every=500", "stages[0].strain_rate=1000.0", "stages[0].max_steps=2000",
         "stages[1].max_steps=900", "stages[2].max_steps=600", "stages[3].max_steps=900", "stages[4].max_steps=600"]
SETS = [w for o in SMALL for w in ("--set", o)]
GROUPS = ("history", "final", "fabric")


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """(config, reference result, first step of each stage), with scenes memoised per config."""
    built = {}
    original = P.build_lab_scene

    def memoised(cfg):
        key = dump_toml(cfg)
        if key not in built:
            built[key] = original(cfg)
        return built[key]

    P.build_lab_scene = memoised
    try:
        cfg = load_config(CONFIG, SMALL)
        out = tmp_path_factory.mktemp("lab") / "ref.h5"
        summary = api.run(cfg, out=out)
        assert summary["complete"] is True
        ref = read_result(out)
        stage = ref["history"]["stage"]
        starts = {int(k): int(ref["history"]["step"][stage == k][0]) for k in np.unique(stage)}
        yield cfg, ref, starts
    finally:
        P.build_lab_scene = original


def _same(a: dict, b: dict):
    for group in GROUPS:
        assert set(a[group]) == set(b[group]), group
        for name in b[group]:
            assert np.array_equal(a[group][name], b[group][name]), (group, name)
    assert a["summary"]["steps"] == b["summary"]["steps"]


def _interrupt_at(monkeypatch, step: int, how: str):
    """After the first chunk that reaches ``step``: Ctrl-C at once, or what a SIGINT/SIGTERM handler does."""
    fired = []

    def hook(state):
        if int(state.step) >= step and not fired:
            fired.append(int(state.step))
            if how == "ctrl-c":
                raise KeyboardInterrupt
            R.request_interrupt(signal.SIGTERM if how == "sigterm" else signal.SIGINT)

    monkeypatch.setattr(R, "_chunk_hook", hook)
    return fired


def _run_cli(capsys, *args) -> tuple[int, str]:
    rc = cli.main(["run", CONFIG, *SETS, *map(str, args)])
    return rc, capsys.readouterr().err


def _resume_argv(err: str) -> list[str]:
    words = shlex.split(err.split("resume with:\n", 1)[1].splitlines()[0])
    assert words[:2] == ["jaxdem", "run"] and "--resume" in words
    return words[1:] + ["--no-plot"]


def test_reference_run_and_its_energy_guard(lab):
    cfg, ref, starts = lab
    s = ref["summary"]
    assert sorted(starts) == [0, 1, 2, 3, 4] and s["stages"][0]["reached"]   # every stage recorded
    # the default guard: 1000 x the sample's energy budget, far above what the test needs
    budget = energy_budget(cfg, P.build_lab_scene(cfg), 0)["total"]
    assert s["ke_limit_j"] == pytest.approx(KE_LIMIT_FACTOR * budget)
    assert ref["history"]["kinetic_energy"].max() < 1e-3 * s["ke_limit_j"]
    assert set(ref["fabric"]) >= {"rose_after_compaction_density", "rose_end_of_loading_density"}


def test_each_stage_shows_its_goal_as_it_runs(lab, tmp_path, capsys):
    """The bar of each stage words its goal (not the stage's step cap), and says how far it is."""
    cfg, ref, starts = lab
    shown = load_config(CONFIG, [o for o in SMALL if o != "run.progress=false"] + ["run.progress=true"])
    assert api.run(shown, out=tmp_path / "shown.h5")["complete"] is True
    err = capsys.readouterr().err
    for text in ("stage 0 compaction: e ", "stage 1 compaction: p ", " kPa, UFI ", "stage 2 equilibrate: UFI ",
                 "stage 3 shear: ε2 ", " / 10.0 %, φ ", "stage 4 unload: q "):
        assert text in err, (text, err[-2000:])
    assert "/2000" not in err and "step/s" not in err


@pytest.mark.parametrize("at, how, stage", [(600, "sigint", 0), (1200, "ctrl-c", 0), (3000, "sigterm", 3)],
                         ids=["in-first-stage", "chunk-ending-a-stage", "in-shear"])
def test_interrupt_then_resume_is_bitwise(lab, tmp_path, monkeypatch, capsys, at, how, stage):
    cfg, ref, starts = lab
    out, ckpt = tmp_path / "part.h5", tmp_path / "part.ckpt.h5"
    fired = _interrupt_at(monkeypatch, at, how)
    rc, err = _run_cli(capsys, "--out", out, "--no-plot")
    monkeypatch.setattr(R, "_chunk_hook", None)
    assert rc == (143 if how == "sigterm" else 130), err
    assert fired and "resume with:" in err

    # the partial result: every finished stage plus the records of the running one
    part = read_result(out)
    s = part["summary"]
    assert s["complete"] is False and s["interrupted"] is True and s["running_stage"] == stage
    assert s["checkpoint"] == str(ckpt) and s["steps"] == fired[0]
    h = part["history"]
    n = len(h["step"])
    assert 0 < n < len(ref["history"]["step"]) and int(h["step"][-1]) == fired[0]
    assert set(np.unique(h["stage"])) == set(range(stage + 1))
    for name in ref["history"]:
        assert np.array_equal(h[name], ref["history"][name][:n]), name
    meta = read_checkpoint(ckpt)["meta"]
    assert meta["reason"] == "interrupted" and meta["step"] == fired[0] and meta["caller"]["stage"] == stage
    # Ctrl-C right after the chunk whose last record met the stage's goal: nothing of it is left to run
    assert meta["stopped"] == (how == "ctrl-c")

    rc = cli.main(_resume_argv(err))
    assert rc == 0, capsys.readouterr().err
    final = read_result(out)
    assert final["summary"]["complete"] is True and final["summary"]["resumed_from_step"] == fired[0]
    assert not ckpt.exists()
    _same(final, ref)


def test_crash_resumes_from_the_last_periodic_checkpoint(lab, tmp_path, monkeypatch):
    """A run killed without warning (here: an exception the runner does not catch) leaves
    its last periodic checkpoint, taken inside an earlier stage, and no result file."""
    cfg, ref, starts = lab
    out, ckpt = tmp_path / "c.h5", tmp_path / "c.ckpt.h5"

    def crash(state):
        if int(state.step) >= starts[2] + 200:
            raise RuntimeError("simulated crash")

    monkeypatch.setattr(R, "_chunk_hook", crash)
    with pytest.raises(RuntimeError, match="simulated crash"):
        api.run(cfg, out=out)
    monkeypatch.setattr(R, "_chunk_hook", None)
    assert not out.exists()
    data = read_checkpoint(ckpt)
    meta = data["meta"]
    assert meta["reason"] == "periodic" and 0 < meta["step"] < starts[2] + 200
    assert meta["caller"]["stage"] >= 1 and len(data["extra"]["rows"]) == meta["caller"]["stage"]
    summary = api.run(cfg, out=out, resume=True)
    assert summary["complete"] is True and summary["resumed_from_step"] == meta["step"]
    _same(read_result(out), ref)


def test_resume_refuses_another_config(lab, tmp_path, monkeypatch, capsys):
    cfg, ref, starts = lab
    out = tmp_path / "m.h5"
    _interrupt_at(monkeypatch, 600, "sigint")
    rc, _ = _run_cli(capsys, "--out", out, "--no-plot")
    monkeypatch.setattr(R, "_chunk_hook", None)
    assert rc == 130
    before = out.read_bytes()
    rc, err = _run_cli(capsys, "--out", out, "--no-plot", "--set", "run.damping=1.0e4", "--resume")
    assert rc == 2 and "different config" in err and "run.damping" in err
    assert out.read_bytes() == before   # nothing written
    # an explicit run's checkpoint for this lab config
    other = validate_config(pair_scene())
    explicit = tmp_path / "explicit.ckpt.h5"
    save_checkpoint(explicit, RunSnapshot(scene=build_scene(other), history={}, trajectory=None, records_done=0,
                                          origin_step=0, steps=400, record_every=10), dump_toml(other))
    with pytest.raises(CheckpointError, match="different config"):
        api.run(cfg, out=tmp_path / "x.h5", resume=explicit)
    assert not (tmp_path / "x.h5").exists()


def test_blowup_is_stopped_with_a_partial_result(tmp_path, capsys):
    """dt = 2.15 x the critical time step: warned about, stopped by the default guards (exit 1),
    the last good state in the checkpoint and a result file marked incomplete."""
    raw = tomllib.loads(Path(CONFIG).read_text())
    del raw["run"]["dt_factor"]
    raw = apply_overrides(raw, SMALL + ["run.dt=4.5e-7"])
    path = tmp_path / "blowup.toml"
    path.write_text(tomli_w.dumps(raw))
    out = tmp_path / "b.h5"
    rc = cli.main(["run", str(path), "--out", str(out), "--no-plot"])
    err = capsys.readouterr().err
    assert rc == 1, err
    assert "exceeds the critical time step" in err and "simulation failed" in err
    # whichever guard sees the instability first: energy, NaN, or travel of more than R/2 per step
    assert "blew up" in err or "non-finite" in err or "of its radius per step" in err
    part = read_result(out)
    s = part["summary"]
    assert s["complete"] is False and s["failed"] is True and s["warnings"]
    assert s["failure"]["quantity"] in ("kinetic_energy", "position", "velocity")
    assert s["ke_limit_j"] > 0 and s["checkpoint"] == str(tmp_path / "b.ckpt.h5")
    meta = read_checkpoint(tmp_path / "b.ckpt.h5")["meta"]
    assert meta["reason"] == "failed" and meta["step"] < s["failure"]["step"]
    ke = part["history"].get("kinetic_energy", np.zeros(0))
    assert np.all(np.isfinite(ke)) and np.all(ke <= s["ke_limit_j"])
