r"""Checkpoints: a run's complete state in one HDF5 file, written atomically.

A checkpoint holds everything needed to continue a run bitwise identically:

``/state/leaf_000 ...``   every leaf of the :class:`~jaxdem.engine.state.State` pytree
                          (``jax.tree_util.tree_flatten`` order): positions, velocities,
                          angular velocities, box, strain rate, the neighbor list's
                          ``idx``/``reference_position``/error code, pair and wall
                          tangential history, reference positions/box, step, time,
                          rebuilds;
``/params/leaf_000 ...``  every leaf of :class:`~jaxdem.engine.state.Params` (all of it
                          can change: friction, damping, servo control, ...);
``/neighbor_alloc/*``     the inputs of the last neighbor-list (re)allocation, when the
                          run reallocated (positions, cell and count boxes, extra and
                          minimum capacities);
``/history/*``            the rows recorded so far;
``/trajectory/*``         the trajectory frames so far;
``/extra/*``              the caller's arrays (:attr:`RunSnapshot.arrays`, nested groups),
                          e.g. a lab protocol's finished stages;
attrs ``config``          the resolved TOML text of the run;
attrs ``meta``            JSON: step, records, leaf counts/shapes/dtypes, the neighbor
                          list's static fields, bookkeeping of the runner, and under
                          ``"caller"`` the caller's metadata (:attr:`RunSnapshot.meta`).

Loading needs the scene built from the same config (:func:`load_checkpoint`): its
pytree structures are checked against the stored leaves (number, shapes, dtypes). The
neighbor list's static fields (capacity, cell list) are not arrays: the list is
re-allocated with the scene's ``neighbor_fns`` from the stored allocation inputs (or
taken from the freshly built scene when the run never reallocated), which gives the
same capacity and cell layout, and then its ``idx`` (and every other leaf) is
overwritten by the stored one. Same ``idx``, same capacity and same slot order of the
pair history mean the continued run is bitwise the uninterrupted one.

Files are written to a hidden temporary file beside the target, flushed, fsynced and
moved onto it with :func:`os.replace`: a run killed at any moment (SIGKILL included)
leaves either the previous checkpoint or the new one, never a broken file.
"""
from __future__ import annotations

import json
import os
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import tomllib

from jaxdem.engine.snapshot import RunSnapshot
from jaxdem.io import output
from jaxdem.io.config import ConfigError, dump_toml, validate_config
from jaxdem.space.neighbors import allocate

FORMAT = "jaxdem-checkpoint"
FORMAT_VERSION = 3  # 2: the neighbor list carries its slot map; allocation inputs gained count box and minima;
#                      3: slot-map codes ~s for ends j, empty entries point at the last (padded) slot


class CheckpointError(ValueError):
    """A checkpoint that cannot be used with this scene/config."""


#: Config keys that may differ between a checkpoint and the run that resumes it.
RESUME_MAY_CHANGE = ("run.steps", "run.duration", "run.progress", "run.chunk_steps", "run.checkpoint_every",
                     "run.ke_limit")


def _flat(d, prefix=""):
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flat(v, key + "."))
        else:
            out[key] = v
    return out


def check_resume_config(stored_text: str, cfg: dict, path) -> None:
    """Refuse a checkpoint written for another config (only :data:`RESUME_MAY_CHANGE` may differ)."""
    if not stored_text:
        return
    stored = tomllib.loads(stored_text)
    a, b = _flat(stored), _flat(tomllib.loads(dump_toml(cfg)))
    missing = object()
    diff = sorted(k for k in set(a) | set(b) if a.get(k, missing) != b.get(k, missing) and k not in RESUME_MAY_CHANGE)
    if any(k not in a for k in diff):
        # a key the stored config lacks was added to the schema after the checkpoint was written:
        # that run ran with what the key's default means now, so the default is what it is compared with
        try:
            filled = _flat(tomllib.loads(dump_toml(validate_config(stored))))
        except ConfigError:
            filled = {}
        diff = [k for k in diff if k in a or filled.get(k, missing) != b.get(k, missing)]
    if diff:
        raise CheckpointError(f"cannot resume from {path}: it was written for a different config "
                              f"(differs in {', '.join(diff)}); only {', '.join(RESUME_MAY_CHANGE)} may change")


def default_checkpoint_path(out: str | Path) -> Path:
    """``<out without .h5>.ckpt.h5`` beside the result file."""
    out = Path(out)
    stem = out.name[:-3] if out.name.endswith(".h5") else out.name
    return out.with_name(stem + ".ckpt.h5")


def _leaves(tree):
    import jax
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return [np.asarray(jax.device_get(x)) for x in leaves], treedef


def _describe(arrays) -> list:
    return [[list(a.shape), a.dtype.str] for a in arrays]


def _static_neighbor_fields(nbrs) -> dict:
    cs = nbrs.cell_size
    return {"max_occupancy": None if nbrs.max_occupancy is None else int(nbrs.max_occupancy),
            "cell_list_capacity": None if nbrs.cell_list_capacity is None else int(nbrs.cell_list_capacity),
            "cell_size": None if cs is None else np.asarray(cs, float).tolist(),
            "format": str(nbrs.format)}


def _write_scene(g, scene) -> None:
    """A scene's state and params leaves, and its last neighbor allocation, into HDF5 group ``g``."""
    for group, leaves in (("state", _leaves(scene.state)[0]), ("params", _leaves(scene.params)[0])):
        sub = g.create_group(group)
        for k, a in enumerate(leaves):
            sub.create_dataset(f"leaf_{k:03d}", data=a)
    if scene.order is not None:   # the scene's renumbering (make_scene(order="space"))
        g.create_dataset("particle_order", data=np.asarray(scene.order))
    alloc = scene.info.get("neighbor_alloc")
    if alloc is not None:
        sub = g.create_group("neighbor_alloc")
        sub.create_dataset("position", data=np.asarray(alloc["position"]))
        sub.create_dataset("box", data=np.asarray(alloc["box"]))
        sub.attrs["extra_capacity"] = int(alloc["extra_capacity"])
        sub.create_dataset("count_box", data=np.asarray(alloc["count_box"]))
        sub.attrs["min_capacity"] = int(alloc["min_capacity"])
        for k, v in (alloc.get("sizes") or {}).items():   # the exact sizes the list had (None: no cell list)
            sub.attrs[f"size_{k}"] = -1 if v is None else int(v)
        sub.attrs["min_width"] = int(alloc["min_width"])


def _atomic_write(path: Path, fill) -> Path:
    """Write an HDF5 file by ``fill(h5)`` to a temporary file beside ``path``, fsync it, move it onto ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = output.tmp_path(path)
    try:
        with h5py.File(tmp, "w") as h5:
            fill(h5)
            h5.flush()
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        try:
            tmp.unlink()
        except FileNotFoundError:
            pass
        raise
    return path


def save_checkpoint(path: str | Path, snap: RunSnapshot, config_text: str = "") -> Path:
    """Write ``snap`` to ``path`` atomically (temporary file, fsync, ``os.replace``)."""
    scene = snap.scene
    meta = {
        "step": snap.step, "time": float(np.asarray(scene.state.time)), "records_done": snap.records_done,
        "origin_step": snap.origin_step, "steps": snap.steps, "record_every": snap.record_every,
        "trajectory_every": snap.trajectory_every, "reallocations": snap.reallocations,
        "wall_time_s": snap.wall_time_s, "compile_time_s": snap.compile_time_s, "reason": snap.reason,
        "stopped": snap.stopped, "alloc_box_factor": float(scene.alloc_box_factor),
        "state_leaves": _describe(_leaves(scene.state)[0]), "params_leaves": _describe(_leaves(scene.params)[0]),
        "neighbors": _static_neighbor_fields(scene.state.neighbors), "n_particles": scene.n,
        "caller": snap.meta,
    }

    def fill(h5):
        h5.attrs["format"] = FORMAT
        h5.attrs["format_version"] = FORMAT_VERSION
        h5.attrs["config"] = str(config_text)
        h5.attrs["meta"] = json.dumps(meta)
        _write_scene(h5, scene)
        output.write_group(h5, "history", snap.history or {})
        if snap.trajectory:
            output.write_group(h5, "trajectory", snap.trajectory)
        if snap.arrays:
            output.write_group(h5, "extra", snap.arrays)

    return _atomic_write(Path(path), fill)


def _read_group(group) -> dict:
    """A group as a nested dict of numpy arrays (the inverse of :func:`jaxdem.io.output.write_group`)."""
    return {k: _read_group(v) if isinstance(v, h5py.Group) else np.asarray(v[()]) for k, v in group.items()}


def _read_scene(g) -> dict:
    """``{"state": [arrays], "params": [arrays], "neighbor_alloc": dict | None}`` of a group written by
    :func:`_write_scene`."""
    out = {}
    for group in ("state", "params"):
        sub = g[group]
        out[group] = [np.asarray(sub[f"leaf_{k:03d}"][()]) for k in range(len(sub))]
    out["particle_order"] = np.asarray(g["particle_order"][()]) if "particle_order" in g else None
    if "neighbor_alloc" in g:
        sub = g["neighbor_alloc"]
        out["neighbor_alloc"] = {"position": np.asarray(sub["position"][()]), "box": np.asarray(sub["box"][()]),
                                 "extra_capacity": int(sub.attrs["extra_capacity"]),
                                 "count_box": np.asarray(sub["count_box"][()]),
                                 "min_capacity": int(sub.attrs["min_capacity"]),
                                 "min_width": int(sub.attrs["min_width"])}
        got = {k[5:]: int(v) for k, v in sub.attrs.items() if k.startswith("size_")}
        if got:
            out["neighbor_alloc"]["sizes"] = {k: None if v < 0 else v for k, v in got.items()}
    else:
        out["neighbor_alloc"] = None
    return out


def _open(path, fmt: str, version: int, what: str):
    """An open checkpoint file of format ``fmt``/``version`` and its ``{"meta", "config"}``."""
    path = Path(path)
    try:
        h5 = h5py.File(path, "r")
    except (OSError, FileNotFoundError) as err:
        raise CheckpointError(f"cannot read checkpoint {path}: {err}") from None
    if h5.attrs.get("format") != fmt:
        h5.close()
        raise CheckpointError(f"{path} is not {what}")
    if int(h5.attrs.get("format_version", -1)) != version:
        found = h5.attrs.get("format_version")
        h5.close()
        raise CheckpointError(f"{path}: unsupported checkpoint version {found}")
    config = h5.attrs.get("config", "")
    return h5, {"meta": json.loads(h5.attrs["meta"]),
                "config": config.decode() if isinstance(config, bytes) else str(config)}


def read_checkpoint(path: str | Path) -> dict:
    """The raw contents: ``{"meta", "config", "state": [arrays], "params": [arrays],
    "neighbor_alloc": dict | None, "history": dict, "trajectory": dict | None, "extra": dict}``."""
    h5, out = _open(path, FORMAT, FORMAT_VERSION, "a jaxdem checkpoint")
    with h5:
        out.update(_read_scene(h5))
        out["history"] = {k: np.asarray(v[()]) for k, v in h5["history"].items()} if "history" in h5 else {}
        out["trajectory"] = ({k: np.asarray(v[()]) for k, v in h5["trajectory"].items()}
                             if "trajectory" in h5 else None)
        out["extra"] = _read_group(h5["extra"]) if "extra" in h5 else {}
    return out


def _restore(template, arrays, what: str, path):
    """Unflatten ``arrays`` with the structure of ``template`` after checking them."""
    import jax
    import jax.numpy as jnp
    leaves, treedef = jax.tree_util.tree_flatten(template)
    if len(leaves) != len(arrays):
        raise CheckpointError(f"{path}: the checkpoint's {what} has {len(arrays)} leaves, this scene's "
                              f"{len(leaves)}: it was written for a different scene")
    for k, (ref, a) in enumerate(zip(leaves, arrays)):
        ref_shape = tuple(np.shape(ref))
        ref_dtype = np.dtype(getattr(ref, "dtype", np.asarray(ref).dtype))
        if tuple(a.shape) != ref_shape or a.dtype != ref_dtype:
            raise CheckpointError(f"{path}: {what} leaf {k} has shape {tuple(a.shape)} {a.dtype}, this scene "
                                  f"expects {ref_shape} {ref_dtype}: it was written for a different scene")
    return jax.tree_util.tree_unflatten(treedef, [jnp.asarray(a) for a in arrays])


def load_checkpoint(path: str | Path, scene, data: dict | None = None) -> RunSnapshot:
    """Rebuild the :class:`RunSnapshot` of a checkpoint on ``scene`` (built from the same config).

    Raises:
        CheckpointError: unreadable file, or one written for another scene.
    """

    data = read_checkpoint(path) if data is None else data
    meta = data["meta"]
    if int(meta["n_particles"]) != scene.n:
        raise CheckpointError(f"{path}: the checkpoint has {meta['n_particles']} particles, this scene {scene.n}")
    stored, own = data.get("particle_order"), scene.order
    if (stored is None) != (own is None) or (own is not None and not np.array_equal(stored, own)):
        raise CheckpointError(f"{path}: the checkpoint's particles are numbered "
                              f"{'as given' if stored is None else 'along space'}, this scene's "
                              f"{'as given' if own is None else 'along space'}"
                              f"{' in another order' if stored is not None and own is not None else ''}: "
                              f"it was written for a different scene (neighbors.order)")
    alloc = data["neighbor_alloc"]
    if alloc is not None:
        import jax.numpy as jnp
        nbrs = allocate(scene.neighbor_fns, jnp.asarray(alloc["position"]), jnp.asarray(alloc["box"]),
                        scene.space.periodic, extra_capacity=alloc["extra_capacity"],
                        count_box=jnp.asarray(alloc["count_box"]), min_capacity=alloc["min_capacity"],
                        min_width=alloc["min_width"], exact=alloc.get("sizes"))
    else:
        nbrs = scene.state.neighbors
    if _static_neighbor_fields(nbrs) != meta["neighbors"]:
        raise CheckpointError(f"{path}: the neighbor list rebuilt for this scene ({_static_neighbor_fields(nbrs)}) "
                              f"differs from the checkpoint's ({meta['neighbors']})")
    params = _restore(scene.params, data["params"], "params", path)
    import jax.numpy as jnp
    st = scene.state
    slots = nbrs.idx.shape[1]

    def per_slot(a):
        """A per-pair-slot history array (``None`` where the feature is compiled out) at the list's capacity."""
        return None if a is None else jnp.zeros((slots,) + a.shape[1:], a.dtype)

    template = replace(st, neighbors=nbrs, pair_history=per_slot(st.pair_history),
                       pair_rolling=per_slot(st.pair_rolling))
    state = _restore(template, data["state"], "state", path)
    info = dict(scene.info)
    if alloc is not None:
        info["neighbor_alloc"] = alloc
    else:
        info.pop("neighbor_alloc", None)
    scene = replace(scene, state=state, params=params, alloc_box_factor=float(meta["alloc_box_factor"]), info=info)
    return RunSnapshot(scene=scene, history=data["history"], trajectory=data["trajectory"],
                       records_done=int(meta["records_done"]), origin_step=int(meta["origin_step"]),
                       steps=int(meta["steps"]), record_every=int(meta["record_every"]),
                       trajectory_every=int(meta["trajectory_every"]), reallocations=int(meta["reallocations"]),
                       wall_time_s=float(meta["wall_time_s"]), compile_time_s=float(meta["compile_time_s"]),
                       reason=meta["reason"], stopped=bool(meta["stopped"]), meta=meta.get("caller", {}),
                       arrays=data.get("extra", {}))


# ----------------------------------------------------------------------------- ensembles
ENSEMBLE_FORMAT = "jaxdem-ensemble-checkpoint"
ENSEMBLE_FORMAT_VERSION = 1


def save_ensemble_checkpoint(path: str | Path, snap, config_text: str = "") -> Path:
    """Write an ensemble protocol's :class:`~jaxdem.lab.ensemble.EnsembleSnapshot` to ``path``
    atomically: one group per member group (its representative's state, params, neighbor
    allocation, rows of the running stage and protocol bookkeeping), the run's counts in ``meta``."""
    b = snap.batch
    meta = {"stage": int(snap.stage), "groups": [[int(i) for i in g] for g in snap.groups],
            "rebuilds0": [int(x) for x in snap.rebuilds0], "stage_stats": snap.stage_stats,
            "records": np.asarray(b.records).tolist(), "done": np.asarray(b.done).tolist(),
            "origin": np.asarray(b.origin).tolist(), "refresh_steps": int(b.refresh_steps),
            "reallocations": int(b.reallocations), "wall_time_s": float(b.wall_time_s),
            "compile_time_s": float(b.compile_time_s), "reason": b.reason,
            "neighbors": _static_neighbor_fields(b.batch.state.neighbors), "n_particles": b.batch.scene.n,
            "bookkeeping": [m for m, _ in snap.bookkeeping]}

    def fill(h5):
        h5.attrs["format"] = ENSEMBLE_FORMAT
        h5.attrs["format_version"] = ENSEMBLE_FORMAT_VERSION
        h5.attrs["config"] = str(config_text)
        h5.attrs["meta"] = json.dumps(meta)
        for j, scene in enumerate(b.batch.members()):
            g = h5.create_group(f"group_{j:03d}")
            _write_scene(g, scene)
            output.write_group(g, "history", b.parts[j] or {})
            output.write_group(g, "extra", snap.bookkeeping[j][1])

    return _atomic_write(Path(path), fill)


def is_ensemble_checkpoint(path: str | Path) -> bool:
    """Whether ``path`` is an ensemble's checkpoint (False for a single run's, or an unreadable file)."""
    try:
        with h5py.File(path, "r") as h5:
            return h5.attrs.get("format") == ENSEMBLE_FORMAT
    except OSError:
        return False


def read_ensemble_checkpoint(path: str | Path) -> dict:
    """The raw contents: ``{"meta", "config", "groups": [{"state", "params", "neighbor_alloc", "history",
    "extra"}, ...]}``."""
    h5, out = _open(path, ENSEMBLE_FORMAT, ENSEMBLE_FORMAT_VERSION, "the checkpoint of an ensemble")
    meta = out["meta"]
    with h5:
        groups = []
        for j in range(len(meta["groups"])):
            g = h5[f"group_{j:03d}"]
            d = _read_scene(g)
            d["history"] = {k: np.asarray(v[()]) for k, v in g["history"].items()} if "history" in g else {}
            d["extra"] = _read_group(g["extra"]) if "extra" in g else {}
            groups.append(d)
    out["groups"] = groups
    return out


def load_ensemble_checkpoint(path: str | Path, scenes: list, data: dict | None = None):
    """Rebuild the :class:`~jaxdem.lab.ensemble.EnsembleSnapshot` of an ensemble checkpoint on ``scenes``
    (every member's scene, built from the same config as when it was written).

    The members' neighbor lists share one structure (capacity, slot-map width, cell grid: the largest of
    the members', :func:`jaxdem.engine.ensemble.unify_lists`); it is rebuilt from the stored static fields
    and the stored leaves, so the continued batch is bitwise the uninterrupted one.

    Raises:
        CheckpointError: unreadable file, or one written for other members or another scene.
    """
    import dataclasses as std_dataclasses

    import jax

    from jaxdem.engine.ensemble import Batch, BatchSnapshot, stack
    from jaxdem.lab.ensemble import EnsembleSnapshot
    from jaxdem.space.neighbors import PairList, _ValueArray
    data = read_ensemble_checkpoint(path) if data is None else data
    meta = data["meta"]
    groups = meta["groups"]
    if sorted(i for g in groups for i in g) != list(range(len(scenes))):
        raise CheckpointError(f"{path}: the checkpoint's members {groups} are not this ensemble's "
                              f"{len(scenes)} members: it was written for another ensemble")
    if int(meta["n_particles"]) != scenes[0].n:
        raise CheckpointError(f"{path}: the checkpoint has {meta['n_particles']} particles per member, this "
                              f"ensemble {scenes[0].n}")
    stored = meta["neighbors"]
    nb0 = scenes[groups[0][0]].state.neighbors
    if str(nb0.format) != stored["format"]:
        raise CheckpointError(f"{path}: neighbor-list format {stored['format']}, this scene's {nb0.format}")
    fields = {"max_occupancy": stored["max_occupancy"], "cell_list_capacity": stored["cell_list_capacity"],
              "cell_size": None if stored["cell_size"] is None else _ValueArray(np.asarray(stored["cell_size"]))}
    # one list structure for every member (as unify_lists made it), the leaves the stored ones
    template_list = PairList(nb0.idx, nb0.slots, std_dataclasses.replace(nb0.grid, **fields), nb0.overflow)
    members = []
    for j, g in enumerate(groups):
        fresh, d = scenes[g[0]], data["groups"][j]
        leaves, treedef = jax.tree_util.tree_flatten(replace(fresh.state, neighbors=template_list))
        if len(leaves) != len(d["state"]):
            raise CheckpointError(f"{path}: group {j}'s state has {len(d['state'])} leaves, this scene's "
                                  f"{len(leaves)}: it was written for a different scene")
        state = jax.tree_util.tree_unflatten(treedef, [jax.numpy.asarray(a) for a in d["state"]])
        params = _restore(fresh.params, d["params"], "params", path)
        info = dict(fresh.info)
        if d["neighbor_alloc"] is not None:
            info["neighbor_alloc"] = d["neighbor_alloc"]
        members.append(replace(fresh, state=state, params=params, info=info))
    batch = Batch(members, stack([s.params for s in members]), stack([s.state for s in members]))
    snap = BatchSnapshot(batch, [d["history"] for d in data["groups"]], np.asarray(meta["records"]),
                         np.asarray(meta["done"], bool), np.asarray(meta["origin"]), int(meta["refresh_steps"]),
                         int(meta["reallocations"]), float(meta["wall_time_s"]), float(meta["compile_time_s"]),
                         meta["reason"])
    return EnsembleSnapshot(int(meta["stage"]), groups, snap,
                            [(m, d["extra"]) for m, d in zip(meta["bookkeeping"], data["groups"])],
                            meta["rebuilds0"], meta["stage_stats"])
