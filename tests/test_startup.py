"""Start-up: the `jaxdem` command's persistent compilation cache (jaxdem.app.cache) and the
config writer that every run calls.

* the cache folder: $JAXDEM_CACHE_DIR (empty or "off": none), else next to Numba's cache, else the
  user's cache folder;
* a second process running the same scene compiles nothing new (every program of the first is
  found in the cache) and writes a result bitwise equal to the first's;
* writing a config back as TOML takes a time linear in its size (it was quadratic in the number of
  number lists: 17 s for 8,000 spheres), and the text reads back to the same config.
"""
from __future__ import annotations

import os
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest
import tomli_w

from jaxdem.app import cache
from jaxdem.io.config import dump_toml, validate_config
from test_robust_common import pair_scene


def test_the_cache_folder_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("JAXDEM_CACHE_DIR", str(tmp_path / "mine"))
    assert cache.cache_dir() == tmp_path / "mine"
    for off in ("", "off", "OFF", "0"):
        monkeypatch.setenv("JAXDEM_CACHE_DIR", off)
        assert cache.cache_dir() is None and cache.enable_compilation_cache() is None
    monkeypatch.delenv("JAXDEM_CACHE_DIR")
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "numba"))
    assert cache.cache_dir() == tmp_path / "numba" / "jaxdem_xla"
    monkeypatch.delenv("NUMBA_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache.cache_dir() == tmp_path / "xdg" / "jaxdem" / "xla"


def _datasets(path):
    out = {}
    with h5py.File(path) as f:
        f.visititems(lambda k, v: out.__setitem__(k, v[()]) if isinstance(v, h5py.Dataset) else None)
    return out


def test_a_second_run_finds_every_program_in_the_cache(tmp_path):
    cfg = tmp_path / "pair.toml"
    cfg.write_text(tomli_w.dumps(pair_scene(steps=200, record_every=20)))
    env = dict(os.environ, JAXDEM_CACHE_DIR=str(tmp_path / "xla"))
    runs = []
    for k in range(2):
        p = subprocess.run([sys.executable, "-m", "jaxdem", "run", str(cfg), "--out", str(tmp_path / f"run{k}.h5")],
                           env=env, capture_output=True, text=True, timeout=300, cwd=tmp_path)
        assert p.returncode == 0, p.stderr[-2000:]
        runs.append(sorted(x.name for x in (tmp_path / "xla").iterdir()))
    assert len(runs[0]) > 0
    assert runs[1] == runs[0]          # nothing compiled anew: every program came from the cache
    a, b = _datasets(tmp_path / "run0.h5"), _datasets(tmp_path / "run1.h5")
    floats = [k for k, v in a.items() if isinstance(v, np.ndarray) and v.dtype.kind == "f"]
    assert floats
    for k in floats:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.mark.parametrize("n", [4000])
def test_writing_a_large_config_is_linear_and_reads_back(n):
    rng = np.random.default_rng(0)
    raw = pair_scene()
    raw["particles"] = {"material": "glass", "radius": [0.001] * n, "position": (rng.random((n, 3)) * 0.05).tolist(),
                        "velocity": np.zeros((n, 3)).tolist()}
    cfg = validate_config(raw)
    small = validate_config(dict(raw, particles={k: v[: n // 4] if isinstance(v, list) else v
                                                 for k, v in raw["particles"].items()}))
    import tomllib

    def fastest(c):
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            dump_toml(c)
            times.append(time.perf_counter() - t0)
        return min(times)
    text = dump_toml(cfg)
    big_s, small_s = fastest(cfg), fastest(small)
    assert validate_config(tomllib.loads(text)) == cfg
    # 4x the lists: a linear writer takes about 4x the time, a quadratic one 16x
    assert big_s < 10 * max(small_s, 1e-3), (big_s, small_s)


@pytest.mark.skipif(not __import__("jaxdem.engine.fused", fromlist=["x"]).available(), reason="needs numba")
def test_the_driver_compiles_aside_only_where_it_is_not_known_cached(monkeypatch, tmp_path):
    """compile_driver_aside starts one helper process per floating type, none where the driver's
    marker says it was compiled on this machine or where it is turned off; the helper compiles (or
    loads) the driver and writes that marker where this process's handlers live."""
    from jaxdem.engine import fused
    real_folder = fused._handler_folder()
    real = np.float64
    file_name, _ = fused._driver_file(real)
    monkeypatch.setattr(fused, "_handler_folder", lambda: tmp_path)
    monkeypatch.setattr(fused, "_drivers", {})
    monkeypatch.setattr(fused, "_aside", {})
    monkeypatch.setenv("JAXDEM_COMPILE_ASIDE", "0")
    assert not fused.compile_driver_aside(real) and not fused._aside
    monkeypatch.delenv("JAXDEM_COMPILE_ASIDE")
    (tmp_path / file_name).with_suffix(".ready").touch()
    assert not fused.compile_driver_aside(real) and not fused._aside
    (tmp_path / file_name).with_suffix(".ready").unlink()
    assert fused.compile_driver_aside(real)
    assert not fused.compile_driver_aside(real)          # one helper per floating type
    assert fused._aside[real].wait(timeout=300) == 0
    assert (real_folder / file_name).with_suffix(".ready").exists()
