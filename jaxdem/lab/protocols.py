r"""Laboratory protocols in the periodic cell: preparation, biaxial/triaxial shear, unloading.

A protocol is a list of stages (``[[stages]]`` in the config), all run on one
compiled step: stages only change traced values — the servo ``Control``, the
friction table, the damping — and a traced ``Goal`` that ends the stage.

Stage kinds (reference paper §3–§4):

``compaction``  isotropic: with ``target_stress``, every axis is stress controlled
                (servo, |rate| ≤ ``strain_rate``) until the stress is within
                ``stress_tol`` of the target and the unbalanced-force index is
                below ``unbalanced_force_tol``; without it, every axis shortens at
                ``strain_rate`` until the void ratio reaches ``target_void_ratio``.
``equilibrate`` hold the current stresses until the unbalanced-force index is small.
``set_friction`` change the friction coefficient of every material (no steps).
``shear``       biaxial (2D) / axisymmetric triaxial (3D) compression: ``axis``
                shortens at ``strain_rate``, the other axes hold the isotropic stress
                of the preparation (or ``target_stress``), until ``axial_strain``.
``unload``      the axis lengthens at ``strain_rate``, lateral stresses held, until
                the axial stress is back at the lateral one (isotropic state).

Every stage records the history of :mod:`jaxdem.engine.record` plus the stage
index; strains are engineering strains measured from the start of each stage,
compression positive.

A protocol can be checkpointed and resumed like an explicit run: each checkpoint
of the running stage (:mod:`jaxdem.engine.checkpoint`) also carries the protocol's
bookkeeping (:meth:`Protocol.bookkeeping`: the stage and its ``Goal``, the rows of
the finished stages, their boxes, the fabric roses, the isotropic stress, the step
count), and :meth:`Protocol.run_all` with ``resume`` continues from it; the result
is bitwise that of the uninterrupted protocol.
"""
from __future__ import annotations

import dataclasses as std_dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax_md import dataclasses

from jaxdem.engine import make_scene, run
from jaxdem.engine.forces import evaluate
from jaxdem.engine.state import Control
from jaxdem.measure.contacts import rose_histogram
from jaxdem.measure.conventions import mobilised_friction_angle_deg

GOAL_VOID_RATIO, GOAL_STRESS, GOAL_AXIAL_STRAIN, GOAL_UNLOADED, GOAL_EQUILIBRIUM = range(5)


@dataclasses.dataclass
class Goal:
    """Traced end condition of a stage (one predicate serves every stage kind)."""

    kind: jnp.ndarray           # one of the GOAL_* codes
    void_ratio: jnp.ndarray
    stress: jnp.ndarray         # (dim,) compression-positive targets
    stress_tol: jnp.ndarray
    ufi_tol: jnp.ndarray
    axis_mask: jnp.ndarray      # (dim,) one-hot loading axis
    axial_strain: jnp.ndarray
    box0: jnp.ndarray           # (dim, dim) box at the stage start (columns)
    solids: jnp.ndarray         # solids volume (3D) / area (2D)


def void_ratio_of_box(box, solids):
    """e = (V_cell − V_s)/V_s; in 2D the cell area against the disc cross-sections."""
    return (jnp.abs(jnp.linalg.det(box)) - solids) / solids


def axial_strain_of_box(box, box0, axis_mask):
    """Engineering strain of the loading axis since the stage start, compression positive."""
    lengths = jnp.sqrt(jnp.sum(box**2, axis=0))
    lengths0 = jnp.sqrt(jnp.sum(box0**2, axis=0))
    return jnp.sum(axis_mask * (1.0 - lengths / lengths0))


def stage_done(goal: Goal, params, state, row):
    """The one stop predicate of every stage (traced)."""
    s = jnp.diagonal(row["stress"])
    equilibrated = row["unbalanced_force_index"] < goal.ufi_tol
    at_stress = jnp.all(jnp.abs(s - goal.stress) <= goal.stress_tol * goal.stress)
    e = void_ratio_of_box(state.box, goal.solids)
    strain = axial_strain_of_box(state.box, goal.box0, goal.axis_mask)
    axial = jnp.sum(goal.axis_mask * s)
    lateral = jnp.sum((1.0 - goal.axis_mask) * s) / jnp.maximum(jnp.sum(1.0 - goal.axis_mask), 1.0)
    return jnp.select(
        [goal.kind == GOAL_VOID_RATIO, goal.kind == GOAL_STRESS, goal.kind == GOAL_AXIAL_STRAIN,
         goal.kind == GOAL_UNLOADED],
        [e <= goal.void_ratio, at_stress & equilibrated, strain >= goal.axial_strain, axial <= lateral],
        equilibrated)


def _with_friction(scene, mu):
    """Same scene, every pair's (and wall's) friction set to ``mu`` (traced: no recompiling)."""
    p = scene.params
    pairs = dataclasses.replace(p.pairs, friction=jnp.full_like(p.pairs.friction, mu))
    walls = dataclasses.replace(p.walls, friction=jnp.full_like(p.walls.friction, mu))
    return _with_params(scene, pairs=pairs, walls=walls)


def _with_params(scene, **changes):
    from dataclasses import replace
    return replace(scene, params=dataclasses.replace(scene.params, **changes))


def _strains(box_rows, box0_rows):
    """Engineering strain tensors (compression positive) of recorded boxes against box0."""
    f = np.einsum("rij,jk->rik", np.swapaxes(box_rows, 1, 2), np.linalg.inv(box0_rows.T))
    eps = 0.5 * (f + np.swapaxes(f, 1, 2)) - np.eye(f.shape[-1])
    return -eps


def build_lab_scene(cfg: dict):
    """Generated sample of ``[sample]`` in its periodic cell, ready to compact."""
    from jaxdem.api import sample_arrays, scene_kwargs
    s = cfg["sample"]
    dim = cfg["dim"]
    box_rows, position, radius = sample_arrays(cfg)
    names = list(cfg["materials"])
    species = np.full(len(radius), names.index(s["material"]), np.int32)
    kw = scene_kwargs(cfg)
    # The cell will shrink: size neighbor cells for the densest state we can expect.
    dense_fraction = 0.86 if dim == 2 else 0.66
    factor = (s["solid_fraction"] / dense_fraction) ** (1.0 / dim) * 0.97
    return make_scene(position=position, radius=radius, species=species, box_rows=box_rows,
                      thickness=s.get("thickness"), deforming=True, force_all_features=True,
                      alloc_box_factor=factor, **kw)


class Protocol:
    """Runs the stages of a lab config on one scene and collects the history.

    Args:
        ke_limit: kinetic energy (J) at which a stage stops as unstable (None = no limit).
        checkpoint_every: steps between periodic checkpoints (0 = off).
        on_checkpoint: receives every checkpoint (:class:`~jaxdem.engine.checkpoint.RunSnapshot`
            of the running stage, with :meth:`bookkeeping` as its ``meta``/``arrays``):
            periodic ones, the last completed chunk of an interrupted run and the last
            good state before a guard fires.
    """

    def __init__(self, cfg: dict, scene=None, progress: bool | None = None, *, ke_limit: float | None = None,
                 checkpoint_every: int = 0, on_checkpoint=None):
        self.started = time.perf_counter()
        self.prior_wall_time_s = 0.0
        self.cfg = cfg
        self.scene = scene if scene is not None else build_lab_scene(cfg)
        self.dim = cfg["dim"]
        self.progress = cfg["run"]["progress"] if progress is None else progress
        self.ke_limit = ke_limit
        self.checkpoint_every = checkpoint_every
        self.on_checkpoint = on_checkpoint
        r = np.asarray(self.scene.params.radius)
        self.solids = float(np.sum(np.pi * r**2) if self.dim == 2 else np.sum(4 / 3 * np.pi * r**3))
        self.rows: list[dict] = []
        self.stage_box0: dict = {}
        self.stage_info: list[dict] = []
        self.roses: dict = {}
        self.iso_stress = None
        self.steps = 0
        features, space = self.scene.features, self.scene.space
        self._evaluate = jax.jit(lambda p, st: evaluate(features, space, p, st, virial=True))

    @property
    def wall_time_s(self) -> float:
        """Wall time of the protocol so far, over all its sessions (resumes)."""
        return self.prior_wall_time_s + time.perf_counter() - self.started

    # ----------------------------------------------------------------- helpers
    def _dtype(self):
        return self.scene.dtype

    def _control(self, stress_mask, target, rate, max_rate):
        f = lambda a: jnp.asarray(np.broadcast_to(np.asarray(a, float), (self.dim,)), self._dtype())
        servo = self.cfg["servo"]
        return Control(f(stress_mask), f(target), f(rate), jnp.asarray(servo["gain"], self._dtype()),
                       jnp.asarray(max_rate, self._dtype()))

    def _goal(self, kind, *, void_ratio=0.0, stress=0.0, stress_tol=0.01, ufi_tol=0.01, axis=0, axial_strain=0.0):
        f = lambda a: jnp.asarray(a, self._dtype())
        mask = np.zeros(self.dim)
        mask[axis] = 1.0
        return Goal(jnp.asarray(kind, jnp.int32), f(void_ratio), f(np.broadcast_to(stress, (self.dim,))),
                    f(stress_tol), f(ufi_tol), f(mask), f(axial_strain), self.scene.state.box, f(self.solids))

    def current_stress(self):
        c = self._evaluate(self.scene.params, self.scene.state)
        from jaxdem.engine.step import cell_stress
        return np.asarray(cell_stress(self.scene.features, self.scene.params, self.scene.state, c)), c

    def rose(self, name: str, bins: int = 18):
        """Contact-orientation histogram of the current state, stored under ``name``."""
        _, c = self.current_stress()
        edges, density = rose_histogram(np.asarray(c.pairs.normal), np.asarray(c.pairs.active), bins, self.dim)
        self.roses[name] = {"edges": edges, "density": density}

    # ----------------------------------------------------------------- stages
    def _targets(self, index: int, st: dict):
        """(servo Control, Goal) of stage ``index`` from the current state."""
        kind = st["kind"]
        rate = st.get("strain_rate", self.cfg["servo"]["max_strain_rate"])
        ufi_tol = st.get("unbalanced_force_tol", 0.01)
        axis = st.get("axis", 0)
        lateral = np.ones(self.dim)
        lateral[axis] = 0.0
        target = st.get("target_stress", self.iso_stress if self.iso_stress else 0.0)
        if kind == "compaction" and "target_stress" in st:
            control = self._control(1.0, st["target_stress"], 0.0, rate)
            goal = self._goal(GOAL_STRESS, stress=st["target_stress"], ufi_tol=ufi_tol)
        elif kind == "compaction":
            if "target_void_ratio" not in st:
                raise ValueError(f"stages[{index}]: a compaction needs target_stress or target_void_ratio")
            control = self._control(0.0, 0.0, -rate, rate)
            goal = self._goal(GOAL_VOID_RATIO, void_ratio=st["target_void_ratio"])
        elif kind == "equilibrate":
            if not target:
                raise ValueError(f"stages[{index}]: equilibrate needs target_stress (or a previous compaction)")
            control = self._control(1.0, target, 0.0, rate)
            goal = self._goal(GOAL_STRESS, stress=target, ufi_tol=ufi_tol)
        elif kind in ("shear", "unload"):
            if not target:
                raise ValueError(f"stages[{index}]: {kind} needs target_stress (or a previous compaction)")
            sign = -1.0 if kind == "shear" else 1.0
            # The lateral servo must be able to outrun the axial rate (dilatancy).
            lateral_max = max(self.cfg["servo"]["max_strain_rate"], 4.0 * rate)
            control = self._control(lateral, target, sign * rate * (1 - lateral), lateral_max)
            if kind == "shear":
                goal = self._goal(GOAL_AXIAL_STRAIN, axis=axis, axial_strain=st.get("axial_strain", 0.2))
            else:
                goal = self._goal(GOAL_UNLOADED, axis=axis)
        else:  # pragma: no cover - validated by the config schema
            raise ValueError(f"unknown stage kind {kind!r}")
        return control, goal

    def run_stage(self, index: int, st: dict, resume=None):
        """Run stage ``index``; with ``resume`` (a snapshot taken in this stage, see
        :meth:`restore`) continue it from there: its params (servo, friction, damping)
        and ``Goal`` are the snapshot's."""
        kind = st["kind"]
        run_cfg = self.cfg["run"]
        record_every = st.get("record_every", run_cfg["record_every"])
        max_steps = st.get("max_steps", 2_000_000)
        if resume is None:
            if "friction" in st:
                self.scene = _with_friction(self.scene, st["friction"])
            if "damping" in st:
                self.scene = _with_params(self.scene, damping=jnp.asarray(st["damping"], self._dtype()))
            if kind == "set_friction":
                self.stage_info.append({"index": index, "kind": kind, "steps": 0})
                return
            control, goal = self._targets(index, st)
            self.scene = _with_params(self.scene, control=control)
            self.stage_box0[index] = np.asarray(self.scene.state.box).T
        else:
            goal = Goal(**{name: jnp.asarray(a) for name, a in resume.arrays["goal"].items()})

        def on_checkpoint(snap):
            snap.meta, snap.arrays = self.bookkeeping(index, goal)
            if self.on_checkpoint is not None:
                self.on_checkpoint(snap)

        out = run(self.scene, max_steps, record_every, chunk_steps=run_cfg["chunk_steps"], progress=self.progress,
                  stop=(stage_done, goal), label=f"stage {index} {kind}", ke_limit=self.ke_limit,
                  checkpoint_every=self.checkpoint_every, on_checkpoint=on_checkpoint, resume=resume)
        self.scene = out.scene
        self.steps += out.steps
        self.rows.append(self._stage_rows(index, out.history))
        if kind == "compaction" and "target_stress" in st:
            self.iso_stress = st["target_stress"]
        info = {"index": index, "kind": kind, "steps": out.steps, "wall_time_s": out.wall_time_s,
                "reached": out.stopped, "final_void_ratio": float(void_ratio_of_box(self.scene.state.box,
                                                                                    self.solids))}
        if not out.stopped:
            info["warning"] = f"stage ended at max_steps={max_steps} before its goal"
        self.stage_info.append(info)

    def _stage_rows(self, index: int, h: dict) -> dict:
        """The runner's rows of stage ``index`` with the stage index and the strain since its start."""
        h = dict(h)
        h["stage"] = np.full(len(h["step"]), index, np.int32)
        h["strain"] = _strains(h["box"], self.stage_box0[index])
        return h

    def run_all(self, resume=None):
        """Run every stage; with ``resume`` (a checkpoint's snapshot, see :meth:`restore`)
        the rest of the protocol from it."""
        stages = self.cfg["stages"]
        kinds = [s["kind"] for s in stages]
        first = 0 if resume is None else self.restore(resume)
        for k in range(first, len(stages)):
            st = stages[k]
            continued = resume if k == first else None
            if st["kind"] == "shear" and continued is None:
                self.rose("after_compaction")
            self.run_stage(k, st, continued)
            if st["kind"] == "shear":
                self.rose("end_of_loading")
            if st["kind"] == "unload":
                self.rose("after_unloading")
        if "shear" not in kinds:
            self.rose("final")
        return self

    # ----------------------------------------------------------------- checkpoints
    def bookkeeping(self, stage: int, goal: Goal) -> tuple[dict, dict]:
        """``(meta, arrays)`` of a checkpoint taken in ``stage``: what :meth:`restore`
        needs, besides the scene and the stage's rows so far, to continue the protocol."""
        meta = {"protocol": self.cfg["experiment"], "stage": int(stage), "stage_info": self.stage_info,
                "iso_stress": self.iso_stress, "steps": int(self.steps), "wall_time_s": self.wall_time_s}
        arrays = {"goal": {f.name: np.asarray(getattr(goal, f.name)) for f in std_dataclasses.fields(goal)},
                  "rows": {f"{k:03d}": rows for k, rows in enumerate(self.rows)},
                  "stage_box0": {f"{k:03d}": box for k, box in self.stage_box0.items()},
                  "roses": self.roses}
        return meta, arrays

    def restore(self, snap) -> int:
        """Take over the scene and bookkeeping of a checkpoint's snapshot (written through
        ``on_checkpoint``); returns the stage it was taken in."""
        meta, arrays = snap.meta, snap.arrays
        self.scene = snap.scene
        self.stage_info = list(meta["stage_info"])
        self.iso_stress = meta["iso_stress"]
        self.steps = int(meta["steps"])
        self.prior_wall_time_s = float(meta["wall_time_s"])
        self.rows = [arrays["rows"][k] for k in sorted(arrays.get("rows", {}))]
        self.stage_box0 = {int(k): box for k, box in arrays.get("stage_box0", {}).items()}
        self.roses = dict(arrays.get("roses", {}))
        return int(meta["stage"])

    # ----------------------------------------------------------------- results
    def history(self, rows: list[dict] | None = None) -> dict:
        """``/history`` of the finished stages (or of ``rows``); empty without any record."""
        rows = self.rows if rows is None else rows
        if not rows:
            return {}
        names = set.intersection(*(set(r) for r in rows))
        h = {k: np.concatenate([r[k] for r in rows]) for k in sorted(names)}
        h["void_ratio"] = (np.abs(np.linalg.det(h["box"])) - self.solids) / self.solids
        # volumetric strain of each stage from its start, -ΔV/V0 (contraction positive)
        vol = np.abs(np.linalg.det(h["box"]))
        h["volumetric_strain"] = np.zeros_like(vol)
        for k in np.unique(h["stage"]):
            rows = h["stage"] == k
            v0 = np.abs(np.linalg.det(self.stage_box0[int(k)]))
            h["volumetric_strain"][rows] = 1.0 - vol[rows] / v0
        h["mobilised_friction_angle_deg"] = np.array([float(mobilised_friction_angle_deg(s)) for s in h["stress"]])
        h["cell"] = h.pop("box")
        return h

    def summary(self, h: dict) -> dict:
        cfg = self.cfg
        shear_idx = [i["index"] for i in self.stage_info if i["kind"] == "shear"]
        s = {"experiment": cfg["experiment"], "dim": self.dim, "n_particles": self.scene.n,
             "precision": cfg["precision"], "dt_s": float(self.scene.params.dt), "steps": self.steps,
             "stages": self.stage_info}
        if not shear_idx:
            return s
        k = shear_idx[0]
        rows = h["stage"] == k
        axis = cfg["stages"][k].get("axis", 0)
        strain = h["strain"][rows][:, axis, axis]
        phi = h["mobilised_friction_angle_deg"][rows]
        ev = h["volumetric_strain"][rows]
        residual_from = strain.max() * (1 - cfg["output"]["residual_fraction"])
        late = strain >= residual_from
        after1 = strain >= 0.01
        # isotropic state: the last record before shearing (the end of preparation)
        before = np.nonzero(h["stage"] < k)[0]
        stress0 = np.diagonal(h["stress"][before[-1]] if before.size else h["stress"][rows][0])
        e0 = h["void_ratio"][before[-1]] if before.size else h["void_ratio"][rows][0]
        z0 = h["coordination_number"][before[-1]] if before.size else h["coordination_number"][rows][0]
        z0nr = (h["coordination_number_no_rattlers"][before[-1]] if before.size
                else h["coordination_number_no_rattlers"][rows][0])
        lat = [d for d in range(self.dim) if d != axis]
        ipk = int(np.argmax(phi))
        s.update({
            "isotropic_stress_pa": float(np.mean(stress0)),
            "initial_void_ratio": float(e0),
            "initial_coordination_number": float(z0),
            "initial_coordination_number_no_rattlers": float(z0nr),
            "peak_friction_angle_deg": float(phi[ipk]),
            "axial_strain_at_peak": float(strain[ipk]),
            "residual_friction_angle_deg": float(np.mean(phi[late])),
            "residual_fraction": cfg["output"]["residual_fraction"],
            "final_void_ratio": float(h["void_ratio"][rows][-1]),
            "final_coordination_number": float(h["coordination_number"][rows][-1]),
            "final_axial_strain": float(strain[-1]),
            "final_volumetric_strain": float(ev[-1]),
            "lateral_stress_mean_deviation": float(np.mean(np.abs(
                np.diagonal(h["stress"][rows], axis1=1, axis2=2)[:, lat] / self.iso_stress - 1.0))
                if self.iso_stress else float("nan")),
            "max_unbalanced_force_index": float(np.max(h["unbalanced_force_index"][rows][after1]))
            if after1.any() else float("nan"),
            "mean_unbalanced_force_index": float(np.mean(h["unbalanced_force_index"][rows][after1]))
            if after1.any() else float("nan"),
            "strain_convention": "engineering, from the start of the shear stage, compression positive",
        })
        return s


def run_lab(cfg: dict, *, checkpoint_path=None, resume=None):
    """Run a biaxial/triaxial config; returns (history, final, trajectory, summary, extra groups).

    Args:
        checkpoint_path: where checkpoints go (every ``run.checkpoint_every`` steps, on an
            interruption, and the last good state when a guard fires); None = nowhere.
        resume: a checkpoint file of this config to continue from (the result is bitwise
            that of the uninterrupted protocol).

    Guards as in explicit runs: NaN/inf and a kinetic energy above ``run.ke_limit``
    (default :data:`jaxdem.api.KE_LIMIT_FACTOR` x :func:`jaxdem.api.energy_budget` of
    the generated sample; 0 = off) raise :class:`jaxdem.engine.SimulationError`; an
    interruption raises :class:`jaxdem.engine.runner.RunInterrupted`. Both carry
    ``partial``: the (history, final, trajectory, summary, extra) of the last good
    state, the finished stages and the records of the running one, summary
    ``"complete": false``.

    Raises:
        CheckpointError: ``resume`` is unreadable, not a lab protocol's checkpoint, or
            was written for a different config.
    """
    from jaxdem.api import check_resume_config, check_time_step, default_ke_limit, energy_budget
    from jaxdem.engine.checkpoint import CheckpointError, load_checkpoint, read_checkpoint, save_checkpoint
    from jaxdem.engine.runner import RunInterrupted, SimulationError
    from jaxdem.io.config import dump_toml
    data = None
    if resume is not None:
        data = read_checkpoint(resume)
        check_resume_config(data["config"], cfg, resume)
        if "protocol" not in data["meta"].get("caller", {}):
            raise CheckpointError(f"cannot resume from {resume}: it is not the checkpoint of a lab protocol")
    scene, crit, notes = check_time_step(cfg, build_lab_scene(cfg))
    # no energy source but the quasi-static deformation of the cell: the budget of the sample at the start
    budget = energy_budget(cfg, scene, 0)
    ke_limit = default_ke_limit(cfg, budget)
    config_text = dump_toml(cfg) if checkpoint_path is not None else None
    on_checkpoint = None if checkpoint_path is None else (
        lambda snap: save_checkpoint(checkpoint_path, snap, config_text))

    proto = Protocol(cfg, scene, ke_limit=ke_limit, checkpoint_every=cfg["run"]["checkpoint_every"],
                     on_checkpoint=on_checkpoint)
    snap = load_checkpoint(resume, scene, data) if data is not None else None
    base = {"critical_dt_s": crit, "ke_limit_j": ke_limit, "energy_budget_j": budget["total"]}
    if notes:
        base["warnings"] = notes
    if snap is not None:
        base["resumed_from_step"] = snap.step
    start_step = snap.step if snap is not None else int(scene.state.step)
    try:
        proto.run_all(resume=snap)
    except (RunInterrupted, SimulationError) as err:
        if err.snapshot is not None:
            if checkpoint_path is not None:
                err.checkpoint = str(checkpoint_path)
            err.partial = _lab_result(proto, base, start_step, err.snapshot, err)
        raise
    return _lab_result(proto, base, start_step)


def _lab_result(proto: Protocol, base: dict, start_step: int, snap=None, err=None):
    """(history, final, trajectory, summary, extra) of the protocol; with ``snap`` (the
    last good state of the stage that was stopped by ``err``) of the run so far, the
    finished stages plus the records of that stage (summary ``"complete": false``)."""
    from jaxdem.api import final_arrays
    from jaxdem.engine.runner import RunInterrupted
    rows, scene, steps = list(proto.rows), proto.scene, proto.steps
    if snap is not None:
        scene = snap.scene
        steps += snap.step - snap.origin_step
        if snap.history:
            rows.append(proto._stage_rows(snap.meta["stage"], snap.history))
    h = proto.history(rows)
    summary = {**proto.summary(h), **base, "steps": steps}
    session_wall = time.perf_counter() - proto.started
    summary["wall_time_s"] = proto.wall_time_s
    summary["particle_steps_per_s"] = scene.n * (int(scene.state.step) - start_step) / session_wall
    if snap is None:
        summary.update({"complete": True, "interrupted": False})
    else:
        interrupted = isinstance(err, RunInterrupted)
        summary.update({"complete": False, "interrupted": interrupted, "failed": not interrupted, "error": str(err),
                        "checkpoint": err.checkpoint, "running_stage": snap.meta["stage"],
                        "steps_in_stage": snap.step - snap.origin_step})
        if not interrupted:
            summary["failure"] = {"step": err.step, "particle": err.particle, "quantity": err.quantity,
                                  "value": err.value}
    extra = {"fabric": {f"rose_{k}_{part}": v[part] for k, v in proto.roses.items() for part in ("edges", "density")}}
    return h, final_arrays(scene), None, summary, extra
