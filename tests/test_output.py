"""Tests of jaxdem.io.output: atomic HDF5 result files and their XDMF index."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET

import h5py
import numpy as np
import pytest

from jaxdem.io import read_result, write_result

CONFIG = 'dim = 3\nprecision = "float64"\n'


def _run_data(dim=3, frames=4, n=5, records=6, seed=0):
    rng = np.random.default_rng(seed)
    history = {
        "step": np.arange(records, dtype=np.int64) * 100,
        "time": np.arange(records) * 1e-6,
        "stress": rng.random((records, dim, dim)),
        "strain": rng.random((records, dim, dim)),
        "void_ratio": rng.random(records),
        "jammed": np.array([False, True] * (records // 2)),
        "stage": np.array(["compaction"] * (records - 1) + ["shear"]),
    }
    final = {
        "position": rng.random((n, dim)),
        "radius": rng.random(n) + 0.5,
        "velocity": rng.random((n, dim)),
        "angular_velocity": rng.random((n, 3) if dim == 3 else n),
        "cell": np.eye(dim),
    }
    trajectory = {
        "time": np.arange(frames) * 1e-5,
        "position": rng.random((frames, n, dim)),
        "velocity": rng.random((frames, n, dim)),
        "angular_velocity": rng.random((frames, n, 3) if dim == 3 else (frames, n)),
        "radius": final["radius"],
    }
    return history, final, trajectory


def _assert_group_equal(got, want):
    assert set(got) == set(want)
    for k, v in want.items():
        g = got[k]
        if np.asarray(v).dtype.kind == "U":
            assert g.tolist() == np.asarray(v).tolist()
        else:
            np.testing.assert_array_equal(g, v)
            assert g.dtype == np.asarray(v).dtype
            assert g.shape == np.asarray(v).shape


def test_round_trip_all_groups(tmp_path):
    history, final, trajectory = _run_data()
    extra = {"stages": {"start_step": np.array([0, 300]), "big": np.arange(20_000, dtype=np.float32)}}
    summary = {"peak_friction_angle_deg": 31.5, "jammed": True, "steps": 600, "name": "x",
               "per_stage": [1.0, np.float64(2.0)], "n": np.int64(3)}
    target = tmp_path / "deep" / "nested" / "run.h5"
    out = write_result(target, history=history, final=final, config_toml=CONFIG, summary=summary,
                       trajectory=trajectory, extra=extra)
    assert out == target and target.is_file()
    r = read_result(target)
    assert set(r) == {"history", "final", "trajectory", "config", "summary", "stages"}
    _assert_group_equal(r["history"], history)
    _assert_group_equal(r["final"], final)
    _assert_group_equal(r["trajectory"], trajectory)
    _assert_group_equal(r["stages"], extra["stages"])
    assert r["config"] == CONFIG
    assert r["summary"] == {"peak_friction_angle_deg": 31.5, "jammed": True, "steps": 600, "name": "x",
                            "per_stage": [1.0, 2.0], "n": 3}
    with h5py.File(target) as f:
        assert f["stages/big"].compression == "gzip"
        assert f["history/stress"].compression is None
        assert isinstance(f.attrs["config"], str)
    assert sorted(p.name for p in target.parent.iterdir()) == ["run.h5", "run.xdmf"]


def test_without_trajectory_no_xdmf(tmp_path):
    history, final, _ = _run_data()
    target = tmp_path / "run.h5"
    write_result(target, history=history, final=final, config_toml=CONFIG, summary={})
    r = read_result(target)
    assert "trajectory" not in r and r["summary"] == {}
    assert [p.name for p in tmp_path.iterdir()] == ["run.h5"]


def test_summary_nan_becomes_null(tmp_path):
    history, final, _ = _run_data()
    target = tmp_path / "run.h5"
    summary = {"peak": float("nan"), "inf": float("inf"), "ninf": -np.inf, "f32": np.float32("nan"),
               "nested": {"a": [1.0, float("nan")]}, "ok": 1.5}
    write_result(target, history=history, final=final, config_toml=CONFIG, summary=summary)
    with h5py.File(target) as f:
        raw = f.attrs["summary"]
    assert "NaN" not in raw and "Infinity" not in raw
    assert json.loads(raw) == {"peak": None, "inf": None, "ninf": None, "f32": None,
                               "nested": {"a": [1.0, None]}, "ok": 1.5}
    assert read_result(target)["summary"]["peak"] is None


@pytest.mark.parametrize("existing", [False, True])
def test_atomic_on_failure(tmp_path, monkeypatch, existing):
    history, final, trajectory = _run_data()
    target = tmp_path / "run.h5"
    if existing:
        write_result(target, history={"step": np.arange(2)}, final={}, config_toml="old", summary={"v": 1},
                     trajectory=trajectory)
        old_xdmf = (tmp_path / "run.xdmf").read_text()
    real = h5py.Group.create_dataset
    calls = {"n": 0}

    def failing(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise OSError("disk full (simulated)")
        return real(self, *args, **kwargs)

    monkeypatch.setattr(h5py.Group, "create_dataset", failing)
    with pytest.raises(OSError, match="simulated"):
        write_result(target, history=history, final=final, config_toml=CONFIG, summary={"v": 2},
                     trajectory=trajectory)
    monkeypatch.undo()
    assert calls["n"] == 3
    names = sorted(p.name for p in tmp_path.iterdir())
    if existing:
        assert names == ["run.h5", "run.xdmf"]
        r = read_result(target)
        assert r["config"] == "old" and r["summary"] == {"v": 1}
        assert (tmp_path / "run.xdmf").read_text() == old_xdmf
    else:
        assert names == []


def test_bad_names_write_nothing(tmp_path):
    history, final, _ = _run_data()
    with pytest.raises(ValueError):
        write_result(tmp_path / "a.h5", history=history, final=final, config_toml="", summary={},
                     extra={"history": {"x": np.zeros(2)}})
    with pytest.raises(ValueError):
        write_result(tmp_path / "b.h5", history={"a/b": np.zeros(2)}, final=final, config_toml="", summary={})
    assert list(tmp_path.iterdir()) == []


def _slab(item):
    """(start, stride, count, dataset reference, dataset dims) of a HyperSlab DataItem."""
    assert item.get("ItemType") == "HyperSlab"
    sel, data = list(item)
    rank = len(data.get("Dimensions").split())
    assert sel.get("Dimensions") == f"3 {rank}" and sel.get("Format") == "XML"
    numbers = [int(x) for x in sel.text.split()]
    assert data.get("Format") == "HDF"
    return (numbers[:rank], numbers[rank:2 * rank], numbers[2 * rank:], data.text.strip(),
            tuple(int(x) for x in data.get("Dimensions").split()))


@pytest.mark.parametrize("dim", [2, 3])
def test_xdmf(tmp_path, dim):
    frames, n = 4, 5
    history, final, trajectory = _run_data(dim=dim, frames=frames, n=n)
    target = tmp_path / "run.h5"
    write_result(target, history=history, final=final, config_toml=CONFIG, summary={}, trajectory=trajectory)
    root = ET.parse(tmp_path / "run.xdmf").getroot()
    assert root.tag == "Xdmf" and root.get("Version", "").startswith("3")
    (collection,) = root.find("Domain")
    assert collection.get("GridType") == "Collection" and collection.get("CollectionType") == "Temporal"
    grids = collection.findall("Grid")
    assert len(grids) == frames
    with h5py.File(target) as h5:
        for k, grid in enumerate(grids):
            assert float(grid.find("Time").get("Value")) == pytest.approx(trajectory["time"][k])
            topo = grid.find("Topology")
            assert topo.get("TopologyType") == "Polyvertex" and topo.get("NumberOfElements") == str(n)
            geom = grid.find("Geometry")
            assert geom.get("GeometryType") == ("XYZ" if dim == 3 else "XY")
            start, stride, count, ref, dims = _slab(geom.find("DataItem"))
            assert ref == "run.h5:/trajectory/position" and dims == (frames, n, dim)
            assert start == [k, 0, 0] and stride == [1, 1, 1] and count == [1, n, dim]
            sel = tuple(slice(s, s + c * st, st) for s, c, st in zip(start, count, stride))
            np.testing.assert_array_equal(h5["trajectory/position"][sel][0], trajectory["position"][k])
            attrs = {a.get("Name"): a for a in grid.findall("Attribute")}
            assert set(attrs) == {"velocity", "radius", "angular_velocity"}
            assert attrs["velocity"].get("AttributeType") == "Vector"
            start, _, count, ref, dims = _slab(attrs["velocity"].find("DataItem"))
            assert ref == "run.h5:/trajectory/velocity" and start[0] == k and count == [1, n, dim]
            start, _, count, ref, dims = _slab(attrs["angular_velocity"].find("DataItem"))
            assert ref == "run.h5:/trajectory/angular_velocity" and start[0] == k
            if dim == 3:
                assert attrs["angular_velocity"].get("AttributeType") == "Vector" and count == [1, n, 3]
            else:
                assert attrs["angular_velocity"].get("AttributeType") == "Scalar" and count == [1, n]
            rad = attrs["radius"].find("DataItem")
            assert attrs["radius"].get("AttributeType") == "Scalar"
            assert rad.text.strip() == "run.h5:/trajectory/radius" and rad.get("Dimensions") == str(n)
            for ref in root.iter("DataItem"):
                if ref.get("Format") == "HDF":
                    name = ref.text.split(":", 1)[1]
                    assert name in h5 and h5[name].shape == tuple(int(x) for x in ref.get("Dimensions").split())


def test_xdmf_radius_from_final(tmp_path):
    history, final, trajectory = _run_data(dim=2)
    del trajectory["radius"]
    write_result(tmp_path / "r.h5", history=history, final=final, config_toml="", summary={},
                 trajectory=trajectory)
    root = ET.parse(tmp_path / "r.xdmf").getroot()
    refs = {d.text.strip() for d in root.iter("DataItem") if d.get("Format") == "HDF"}
    assert "r.h5:/final/radius" in refs


def test_bad_trajectory_shape_writes_nothing(tmp_path):
    history, final, trajectory = _run_data()
    trajectory["position"] = trajectory["position"][:, :, :1]
    with pytest.raises(ValueError):
        write_result(tmp_path / "r.h5", history=history, final=final, config_toml="", summary={},
                     trajectory=trajectory)
    assert list(tmp_path.iterdir()) == []
