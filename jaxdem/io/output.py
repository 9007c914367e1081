"""One HDF5 result file per run, written atomically, plus an XDMF index of its trajectory.

Layout (SPEC §5)::

    /history/<name>      time series, one row per record (step, time, stress (R, d, d), ...)
    /final/<name>        final state (position, radius, velocity, angular_velocity, cell, ...)
    /trajectory/<name>   optional frames: time (F,), position (F, N, dim), velocity (F, N, dim),
                         angular_velocity (F, N, 3) in 3D or (F, N) in 2D, radius (N,)
    /<group>/<name>      extra groups (e.g. per-stage data)
    attrs: config        the resolved TOML text
           summary       JSON object (NaN / inf written as null)

The file is first written to a hidden temporary file beside the target
(``.<name>.tmp-<pid>``), flushed, closed and then moved onto the target with
:func:`os.replace`, so that a reader never sees a half-written result. When a trajectory
is written, ``<path without .h5>.xdmf`` is written beside it the same way: an XDMF 3
temporal collection that ParaView / VisIt open directly, each frame a hyperslab of the
HDF5 datasets.

This module imports only h5py and numpy.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any
from xml.sax.saxutils import escape, quoteattr

import h5py
import numpy as np

__all__ = ["read_result", "write_result", "xdmf_text"]

#: Arrays with more elements than this are gzip-compressed.
COMPRESS_ABOVE = 10_000

FORMAT = "jaxdem-result"
FORMAT_VERSION = 1

_RESERVED = ("history", "final", "trajectory", "config", "summary")


def json_safe(value: Any) -> Any:
    """Converts numpy values to Python ones and NaN / inf to ``None`` (JSON ``null``)."""
    if isinstance(value, Mapping):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Path):
        return str(value)
    return value


def _as_array(group: str, name: str, value: Any) -> np.ndarray:
    if not isinstance(name, str) or not name or "/" in name:
        raise ValueError(f"dataset name {name!r} in /{group} must be a non-empty string without '/'")
    arr = np.asarray(value)
    if arr.dtype.kind == "U":
        arr = arr.astype(object)
    elif arr.dtype.kind == "O" and not all(isinstance(x, str) for x in arr.ravel()):
        raise ValueError(f"/{group}/{name}: only numeric, boolean and string arrays can be stored")
    return arr


def write_group(h5: h5py.Group, group: str, data: Mapping[str, Any]) -> None:
    grp = h5.create_group(group)
    for name, value in data.items():
        if isinstance(value, Mapping):  # nested group
            _as_array(group, name, 0)  # checks the name
            write_group(grp, name, value)
            continue
        arr = _as_array(group, name, value)
        kwargs: dict[str, Any] = {}
        if arr.dtype.kind == "O":
            kwargs["dtype"] = h5py.string_dtype()
        if arr.size > COMPRESS_ABOVE and arr.ndim > 0:
            kwargs.update(compression="gzip", compression_opts=4, shuffle=True)
        grp.create_dataset(name, data=arr, **kwargs)


def tmp_path(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def _remove(path: Path) -> None:
    try:
        path.unlink()
    except FileNotFoundError:
        pass


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _number_type(dtype: np.dtype) -> tuple[str, int]:
    if dtype.kind == "f":
        return "Float", dtype.itemsize
    if dtype.kind == "i":
        return "Int", dtype.itemsize
    if dtype.kind in "ub":
        return "UInt", max(dtype.itemsize, 1)
    raise ValueError(f"cannot describe dtype {dtype} in XDMF")


def _hdf_item(h5_name: str, dataset: str, shape: tuple[int, ...], dtype: np.dtype) -> str:
    number, precision = _number_type(dtype)
    dims = " ".join(map(str, shape))
    ref = escape(f"{h5_name}:{dataset}")
    return (f'<DataItem Dimensions="{dims}" NumberType="{number}" Precision="{precision}" '
            f'Format="HDF">{ref}</DataItem>')


def _frame_slab(h5_name: str, dataset: str, shape: tuple[int, ...], dtype: np.dtype, k: int) -> str:
    """A HyperSlab DataItem selecting frame ``k`` (first axis) of a (F, ...) dataset."""
    rank = len(shape)
    start = " ".join(["%d" % k] + ["0"] * (rank - 1))
    stride = " ".join(["1"] * rank)
    count = " ".join(["1"] + [str(s) for s in shape[1:]])
    return (f'<DataItem ItemType="HyperSlab" Dimensions="{count}" Type="HyperSlab">'
            f'<DataItem Dimensions="3 {rank}" Format="XML">{start} {stride} {count}</DataItem>'
            f'{_hdf_item(h5_name, dataset, shape, dtype)}</DataItem>')


def xdmf_text(h5_name: str, trajectory: Mapping[str, Any], radius_dataset: str = "/trajectory/radius",
              radius: Any = None) -> str:
    """Builds the XDMF 3 text describing the trajectory frames of a result file.

    Args:
        h5_name: File name of the HDF5 result as the XDMF file refers to it (normally the
            bare file name: the XDMF file lies beside it).
        trajectory: The trajectory arrays: ``time`` (F,), ``position`` (F, N, dim) and
            optionally ``velocity`` (F, N, dim), ``angular_velocity`` (F, N, 3) or (F, N),
            ``radius`` (N,).
        radius_dataset: Dataset holding the radii (``/final/radius`` when the trajectory has
            none).
        radius: Radii array used for shape and dtype when ``trajectory`` has no ``radius``.

    Returns:
        The XML text: a temporal collection of one Polyvertex grid per frame.
    """
    pos = np.asarray(trajectory["position"])
    if pos.ndim != 3 or pos.shape[2] not in (2, 3):
        raise ValueError(f"trajectory position must have shape (frames, particles, 2 or 3), got {pos.shape}")
    frames, n, dim = pos.shape
    if "time" in trajectory:
        time = np.asarray(trajectory["time"], dtype=float).reshape(-1)
    else:
        time = np.arange(frames, dtype=float)
    if time.shape[0] != frames:
        raise ValueError(f"trajectory time has {time.shape[0]} entries but position has {frames} frames")
    attrs: list[tuple[str, str, str, np.ndarray]] = []  # (name, attribute type, dataset, array)
    for name in ("velocity", "angular_velocity"):
        if name in trajectory:
            arr = np.asarray(trajectory[name])
            if arr.shape[:2] != (frames, n):
                raise ValueError(f"trajectory {name} has shape {arr.shape}, expected ({frames}, {n}, ...)")
            kind = "Vector" if arr.ndim == 3 else "Scalar"
            attrs.append((name, kind, f"/trajectory/{name}", arr))
    rad = np.asarray(trajectory["radius"]) if "radius" in trajectory else (
        None if radius is None else np.asarray(radius))
    lines = [
        '<?xml version="1.0" encoding="utf-8"?>',
        '<!DOCTYPE Xdmf SYSTEM "Xdmf.dtd" []>',
        '<Xdmf Version="3.0">',
        "  <Domain>",
        '    <Grid Name="trajectory" GridType="Collection" CollectionType="Temporal">',
    ]
    geometry = "XYZ" if dim == 3 else "XY"
    for k in range(frames):
        lines += [
            f'      <Grid Name="frame_{k}" GridType="Uniform">',
            f'        <Time Value={quoteattr(repr(float(time[k])))}/>',
            f'        <Topology TopologyType="Polyvertex" NumberOfElements="{n}" NodesPerElement="1"/>',
            f'        <Geometry GeometryType="{geometry}">'
            f'{_frame_slab(h5_name, "/trajectory/position", pos.shape, pos.dtype, k)}</Geometry>',
        ]
        for name, kind, dataset, arr in attrs:
            lines.append(f'        <Attribute Name="{name}" AttributeType="{kind}" Center="Node">'
                         f'{_frame_slab(h5_name, dataset, arr.shape, arr.dtype, k)}</Attribute>')
        if rad is not None:
            lines.append('        <Attribute Name="radius" AttributeType="Scalar" Center="Node">'
                         f'{_hdf_item(h5_name, radius_dataset, rad.shape, rad.dtype)}</Attribute>')
        lines.append("      </Grid>")
    lines += ["    </Grid>", "  </Domain>", "</Xdmf>", ""]
    return "\n".join(lines)


def _xdmf_path(path: Path) -> Path:
    return path.with_suffix(".xdmf") if path.suffix else path.with_name(path.name + ".xdmf")


def write_result(
    path: str | Path,
    *,
    history: Mapping[str, Any],
    final: Mapping[str, Any],
    config_toml: str,
    summary: Mapping[str, Any],
    trajectory: Mapping[str, Any] | None = None,
    extra: Mapping[str, Mapping[str, Any]] | None = None,
) -> Path:
    """Writes a run's result file atomically (and its XDMF index when there is a trajectory).

    Args:
        path: Target ``.h5`` file; parent folders are created.
        history: Time series, one row per record (``step``, ``time``, ``stress`` (R, d, d), ...).
        final: Final state (``position`` (N, d), ``radius`` (N,), ``velocity``, ``angular_velocity``,
            ``cell``, ...).
        config_toml: The resolved configuration as TOML text (attribute ``config``).
        summary: Scalar results (attribute ``summary``, JSON; NaN and inf become ``null``).
        trajectory: Optional frames: ``time`` (F,), ``position`` (F, N, d), ``velocity`` (F, N, d),
            ``angular_velocity`` (F, N, 3) in 3D or (F, N) in 2D, ``radius`` (N,).
        extra: Further groups, written as ``/<group>/<name>``.

    Returns:
        The path of the written HDF5 file.

    Raises:
        ValueError: For reserved or malformed group / dataset names, or a trajectory of the
            wrong shape. Nothing is written then.
        OSError: If writing fails; the target is left untouched and no temporary file remains.
    """
    path = Path(path)
    extra = dict(extra or {})
    for group in extra:
        if not isinstance(group, str) or not group or "/" in group or group in _RESERVED:
            raise ValueError(f"extra group name {group!r} is reserved or malformed")
    summary_text = json.dumps(json_safe(dict(summary)), allow_nan=False)
    xdmf = None
    if trajectory is not None:
        radius_ds = "/trajectory/radius" if "radius" in trajectory else "/final/radius"
        xdmf = xdmf_text(path.name, trajectory, radius_ds, final.get("radius"))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_path(path)
    xdmf_path = _xdmf_path(path)
    xdmf_tmp = tmp_path(xdmf_path)
    try:
        with h5py.File(tmp, "w") as h5:
            h5.attrs["format"] = FORMAT
            h5.attrs["format_version"] = FORMAT_VERSION
            h5.attrs["config"] = str(config_toml)
            h5.attrs["summary"] = summary_text
            write_group(h5, "history", history)
            write_group(h5, "final", final)
            if trajectory is not None:
                write_group(h5, "trajectory", trajectory)
            for group, data in extra.items():
                write_group(h5, group, data)
            h5.flush()
        _fsync(tmp)
        if xdmf is not None:
            with open(xdmf_tmp, "w", encoding="utf-8") as fh:
                fh.write(xdmf)
                fh.flush()
                os.fsync(fh.fileno())
        os.replace(tmp, path)
        if xdmf is not None:
            os.replace(xdmf_tmp, xdmf_path)
    except BaseException:
        _remove(tmp)
        _remove(xdmf_tmp)
        raise
    return path


def _read_group(group: h5py.Group) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, item in group.items():
        if isinstance(item, h5py.Group):
            out[name] = _read_group(item)
        elif h5py.check_string_dtype(item.dtype) is not None:
            out[name] = np.asarray(item.asstr()[()], dtype=object)
        else:
            out[name] = np.asarray(item[()])
    return out


def read_result(path: str | Path) -> dict[str, Any]:
    """Reads a result file written by :func:`write_result`.

    Args:
        path: The ``.h5`` file.

    Returns:
        ``{"history": {...}, "final": {...}, "trajectory": {...} (only if present),
        "config": str, "summary": dict, <extra group>: {...}, ...}``; datasets as numpy
        arrays (string datasets as object arrays of ``str``).
    """
    with h5py.File(path, "r") as h5:
        out: dict[str, Any] = {"history": {}, "final": {}}
        for name, item in h5.items():
            out[name] = _read_group(item) if isinstance(item, h5py.Group) else np.asarray(item[()])
        config = h5.attrs.get("config", "")
        summary = h5.attrs.get("summary", "{}")
        out["config"] = config.decode() if isinstance(config, bytes) else str(config)
        out["summary"] = json.loads(summary.decode() if isinstance(summary, bytes) else str(summary))
    return out
