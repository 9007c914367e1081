"""Signals to a real ``python -m jaxdem run`` process, and ``--resume``.

SIGINT during a run: exit 130, a valid partial HDF5 (``"complete": false``,
``"interrupted": true``), a checkpoint beside it and the exact resume command on stderr.
Running that command finishes the run; the final file is bitwise the uninterrupted
run's in /history, /final and /trajectory (the uninterrupted run is made in this
process: same config, same machine, same result, which also checks that results do
not depend on the process). SIGTERM (exit 143) through the real handler is tested
in-process in test_robust_resume.py. (Marked slow, so not run by default: SIGKILL leaves
the last checkpoint intact and no result file, and ``--resume`` completes from it.)
"""
from __future__ import annotations

import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from jaxdem.api import run
from jaxdem.io.checkpoint import read_checkpoint
from jaxdem.io.config import load_config
from jaxdem.io.output import read_result

ROOT = Path(__file__).parents[1]

# frictionless (the cheapest compile); friction and tangential history are in test_robust_resume.py
GLASS = {"young_modulus": 4.8e10, "poisson_ratio": 0.2, "density": 2800.0, "friction": 0.0, "restitution": 0.8}


def cluster_scene() -> dict:
    """Four spheres in a tetrahedron (all pairs always in the neighbor list) above a floor."""
    e = 0.0205
    pos = np.array([[0, 0, 0], [e, 0, 0], [e / 2, e * np.sqrt(3) / 2, 0],
                    [e / 2, e * np.sqrt(3) / 6, e * np.sqrt(2 / 3)]]) + [0, 0, 0.0102]
    return {
        "dim": 3, "precision": "float64", "materials": {"glass": GLASS},
        "particles": {"material": "glass", "radius": [0.01] * 4, "position": pos.tolist(),
                      "velocity": [[0.3, 0.1, 0.0], [-0.3, 0.0, 0.05], [0.0, -0.2, 0.0], [0.05, 0.0, -0.3]],
                      "angular_velocity": [[0.0, 0.0, 2.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]},
        "walls": [{"point": [0.0, 0.0, 0.0], "normal": [0.0, 0.0, 1.0]}],
        "run": {"dt_factor": 0.3, "steps": 30000, "record_every": 50, "trajectory": True, "trajectory_every": 500,
                "gravity": [0.0, 0.0, -9.81], "chunk_steps": 1000, "checkpoint_every": 2000, "progress": False},
    }


def _ckpt_step(path: Path) -> int:
    try:
        return read_checkpoint(path)["meta"]["step"]
    except Exception:  # not there yet
        return -1


def _start(args, cwd):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen(args, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def _signal_when(proc, ckpt: Path, after_step: int, sig, timeout=240.0):
    """Send ``sig`` once the run wrote a checkpoint beyond ``after_step``; return (rc, out, err)."""
    t0 = time.monotonic()
    while _ckpt_step(ckpt) <= after_step:
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"run ended (rc {proc.returncode}) before it could be signalled:\n{err[-3000:]}")
        if time.monotonic() - t0 > timeout:
            proc.kill()
            pytest.fail("no checkpoint appeared")
        time.sleep(0.02)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=timeout)
    return proc.returncode, out, err


def _resume_args(err: str):
    line = err.split("resume with:\n", 1)[1].splitlines()[0].strip()
    words = shlex.split(line)
    assert words[:2] == ["jaxdem", "run"] and "--resume" in words
    return [sys.executable, "-m", "jaxdem"] + words[1:]


def _compare(a: dict, b: dict):
    for group in ("history", "final", "trajectory"):
        assert set(a[group]) == set(b[group]), group
        for name in b[group]:
            assert np.array_equal(a[group][name], b[group][name]), (group, name)
    assert a["summary"]["steps"] == b["summary"]["steps"]


@pytest.fixture()
def cluster(tmp_path):
    cfg_path = tmp_path / "cluster.toml"
    cfg_path.write_text(tomli_w.dumps(cluster_scene()))
    ref = run(load_config(cfg_path), out=tmp_path / "ref.h5")
    assert ref["complete"] is True
    return cfg_path, read_result(tmp_path / "ref.h5"), tmp_path / "part.h5", tmp_path / "part.ckpt.h5"


# slow (about 2 min): the CLI end to end; the resume is bitwise at the API level in test_robust_resume.py
@pytest.mark.slow
def test_sigint_then_resume_is_bitwise(cluster):
    cfg_path, expected, out, ckpt = cluster
    # 1. SIGINT
    proc = _start([sys.executable, "-m", "jaxdem", "run", str(cfg_path), "--out", str(out)], ROOT)
    rc, stdout, err = _signal_when(proc, ckpt, -1, signal.SIGINT)
    assert rc == 130, err
    assert "interrupted by SIGINT" in err and "resume with:" in err
    part = read_result(out)
    s = part["summary"]
    assert s["complete"] is False and s["interrupted"] is True and s["checkpoint"] == str(ckpt)
    n = len(part["history"]["step"])
    assert 0 < n < len(expected["history"]["step"])
    meta = read_checkpoint(ckpt)["meta"]
    assert meta["reason"] == "interrupted" and meta["records_done"] == n
    assert stdout.strip().splitlines()[-1].startswith("{")   # the partial summary line

    # 2. resume to the end with the printed command
    done = subprocess.run(_resume_args(err), cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    final = read_result(out)
    assert final["summary"]["complete"] is True and final["summary"]["resumed_from_step"] == meta["step"]
    assert not ckpt.exists()
    _compare(final, expected)


@pytest.mark.slow
def test_sigkill_leaves_a_usable_checkpoint(cluster):
    cfg_path, expected, out, ckpt = cluster
    # SIGKILL: no chance to clean up; the last checkpoint (atomic writes) must survive
    proc = _start([sys.executable, "-m", "jaxdem", "run", str(cfg_path), "--out", str(out)], ROOT)
    rc, _, _ = _signal_when(proc, ckpt, -1, signal.SIGKILL)
    assert rc == -signal.SIGKILL
    killed = read_checkpoint(ckpt)["meta"]
    assert killed["reason"] == "periodic" and killed["step"] >= 2000
    assert not out.exists()   # no result file that could look complete
    # resume from the default checkpoint beside --out
    done = subprocess.run([sys.executable, "-m", "jaxdem", "run", str(cfg_path), "--out", str(out), "--resume"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    final = read_result(out)
    assert final["summary"]["complete"] is True and final["summary"]["resumed_from_step"] == killed["step"]
    _compare(final, expected)


def test_resume_refuses_a_changed_config(tmp_path, capsys):
    from jaxdem import cli
    from jaxdem.app.scenes import build_scene
    from jaxdem.io.checkpoint import RunSnapshot, save_checkpoint
    from jaxdem.io.config import dump_toml
    cfg_path = tmp_path / "c.toml"
    cfg_path.write_text(tomli_w.dumps(cluster_scene()))
    cfg = load_config(cfg_path)
    scene = build_scene(cfg)
    save_checkpoint(tmp_path / "c.ckpt.h5", RunSnapshot(scene=scene, history={}, trajectory=None, records_done=0,
                                                        origin_step=0, steps=30000, record_every=50),
                    dump_toml(cfg))
    rc = cli.main(["run", str(cfg_path), "--out", str(tmp_path / "c.h5"), "--set", "run.damping=1.0", "--resume"])
    assert rc == 2
    assert "run.damping" in capsys.readouterr().err
    assert not (tmp_path / "c.h5").exists()
    rc = cli.main(["run", str(cfg_path), "--out", str(tmp_path / "d.h5"), "--resume"])
    assert rc == 2 and "does not exist" in capsys.readouterr().err
