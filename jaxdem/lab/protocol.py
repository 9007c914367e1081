r"""A laboratory protocol in the periodic cell: its stages run one after the other on one scene.

A protocol is a list of stages (``[[stages]]`` in the config, kinds in
:mod:`jaxdem.lab.stages`), all run on one compiled step: stages only change traced
values — the servo ``Control``, the contact parameters of the pair tables
(:data:`~jaxdem.physics.parameters.CONTACT_PARAMETERS`), the damping — and a traced
:class:`~jaxdem.lab.goals.Goal` that ends the stage.

Every stage records the history of :mod:`jaxdem.engine.record` plus the stage index;
strains are engineering strains measured from the start of each stage, compression
positive (:mod:`jaxdem.lab.report`).

A protocol can be checkpointed and resumed like an explicit run: each checkpoint of the
running stage also carries the protocol's bookkeeping (:meth:`Protocol.bookkeeping`:
the stage and its ``Goal``, the rows of the finished stages, their boxes, the fabric
roses, the isotropic stress, the step count), and :meth:`Protocol.run_all` with
``resume`` continues from it; the result is bitwise that of the uninterrupted protocol.
"""
from __future__ import annotations

import dataclasses as std_dataclasses
import time
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
from jaxdem.jaxmd import dataclasses

from jaxdem.engine.forces import evaluate
from jaxdem.engine.runner import run
from jaxdem.engine.step import cell_stress
from jaxdem.lab import report
from jaxdem.lab.goals import Goal, stage_done, void_ratio_of_box
from jaxdem.lab.stages import STAGE_KINDS, StageContext
from jaxdem.measure.contacts import rose_histogram
from jaxdem.physics.parameters import CONTACT_PARAMETERS
from jaxdem.physics.restitution import damping_ratio_from_restitution


def with_contact_parameter(scene, name: str, value):
    """Same scene with the traced contact parameter ``name``
    (:data:`~jaxdem.physics.parameters.CONTACT_PARAMETERS`) set to ``value`` on every pair and
    wall: no recompiling, and differentiable in ``value`` (the restitution through the dashpot's
    β(e), :func:`~jaxdem.physics.restitution.damping_ratio_from_restitution`)."""
    field = CONTACT_PARAMETERS[name].field

    def fill(table):
        old = getattr(table, field)
        v = jnp.asarray(value, old.dtype)
        if name == "restitution":
            v = damping_ratio_from_restitution(v, scene.features.law.exponent)
        return dataclasses.replace(table, **{field: jnp.full_like(old, v)})

    p = scene.params
    return with_params(scene, pairs=fill(p.pairs), walls=fill(p.walls))


def with_params(scene, **changes):
    """Same scene with some traced parameters changed."""
    return replace(scene, params=dataclasses.replace(scene.params, **changes))


class Protocol:
    """Runs the stages of a lab config on one scene and collects the history.

    Args:
        cfg: the resolved config (its ``stages``, ``servo``, ``run``, ``output``).
        scene: the generated sample in its deforming periodic cell
            (:func:`jaxdem.app.scenes.build_lab_scene`).
        progress: show a progress bar per stage (default ``run.progress``).
        ke_limit: kinetic energy (J) at which a stage stops as unstable (None = no limit).
        checkpoint_every: steps between periodic checkpoints (0 = off).
        on_checkpoint: receives every checkpoint (:class:`~jaxdem.engine.snapshot.RunSnapshot`
            of the running stage, with :meth:`bookkeeping` as its ``meta``/``arrays``):
            periodic ones, the last completed chunk of an interrupted run and the last
            good state before a guard fires.
    """

    def __init__(self, cfg: dict, scene, progress: bool | None = None, *, ke_limit: float | None = None,
                 checkpoint_every: int = 0, on_checkpoint=None):
        self.started = time.perf_counter()
        self.prior_wall_time_s = 0.0
        self.cfg = cfg
        self.scene = scene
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

    def fork(self, cfg: dict) -> "Protocol":
        """A protocol that continues from this one's state and bookkeeping under ``cfg`` (the same
        stages so far; the later ones may differ: a calibration's trial parameters). The scene is
        shared (JAX arrays are immutable); the bookkeeping is copied, so neither sees the other's
        later stages."""
        other = Protocol.__new__(Protocol)
        other.__dict__.update(self.__dict__)
        other.cfg = cfg
        other.started = time.perf_counter()
        other.rows = list(self.rows)
        other.stage_box0 = dict(self.stage_box0)
        other.stage_info = [dict(i) for i in self.stage_info]
        other.roses = dict(self.roses)
        return other

    @property
    def wall_time_s(self) -> float:
        """Wall time of the protocol so far, over all its sessions (resumes)."""
        return self.prior_wall_time_s + time.perf_counter() - self.started

    def current_stress(self):
        """Compression-positive cell stress of the current state, and its contacts."""
        c = self._evaluate(self.scene.params, self.scene.state)
        return np.asarray(cell_stress(self.scene.features, self.scene.params, self.scene.state, c)), c

    def rose(self, name: str, bins: int = 18):
        """Contact-orientation histogram of the current state, stored under ``name``."""
        _, c = self.current_stress()
        edges, density = rose_histogram(np.asarray(c.pairs.normal), np.asarray(c.pairs.active), bins, self.dim)
        self.roses[name] = {"edges": edges, "density": density}

    def context(self, box0) -> StageContext:
        """The :class:`~jaxdem.lab.stages.StageContext` of a stage starting in cell ``box0`` (columns)."""
        servo = self.cfg["servo"]
        return StageContext(self.dim, self.scene.dtype, servo["gain"], servo["max_strain_rate"], self.iso_stress,
                            np.asarray(box0), self.solids)

    # ----------------------------------------------------------------- stages
    def run_stage(self, index: int, st: dict, resume=None):
        """Run stage ``index``; with ``resume`` (a snapshot taken in this stage, see
        :meth:`restore`) continue it from there: its params (servo, friction, damping)
        and ``Goal`` are the snapshot's."""
        goal = self.begin_stage(index, st, resume)
        if goal is None:
            return
        kind = STAGE_KINDS[st["kind"]]
        ctx = self.context(np.asarray(goal.box0))

        def on_checkpoint(snap):
            snap.meta, snap.arrays = self.bookkeeping(index, goal)
            if self.on_checkpoint is not None:
                self.on_checkpoint(snap)

        def progress(first, row):
            return kind.progress(ctx, st, first, row)

        out = run(self.scene, st["max_steps"], st["record_every"], chunk_steps=self.cfg["run"]["chunk_steps"],
                  progress=self.progress, progress_fn=progress if kind.progress is not None else None,
                  stop=(stage_done, goal), label=f"stage {index} {st['kind']}", ke_limit=self.ke_limit,
                  checkpoint_every=self.checkpoint_every, on_checkpoint=on_checkpoint, resume=resume)
        self.end_stage(index, st, out)

    def begin_stage(self, index: int, st: dict, resume=None):
        """Set up stage ``index`` on the scene (friction, damping, servo control) and return
        its :class:`~jaxdem.lab.goals.Goal`; ``None`` for a stage without steps (its info is
        recorded here). With ``resume``, the snapshot's goal."""
        kind = STAGE_KINDS[st["kind"]]
        if resume is not None:
            return Goal(**{name: jnp.asarray(a) for name, a in resume.arrays["goal"].items()})
        for name in CONTACT_PARAMETERS:
            if st.get(name) is not None:
                self.scene = with_contact_parameter(self.scene, name, st[name])
        if "damping" in st:
            self.scene = with_params(self.scene, damping=jnp.asarray(st["damping"], self.scene.dtype))
        if st.get("rotation_blocked") is not None:
            self.scene = with_params(self.scene, rotation_blocked=jnp.asarray(
                1.0 if st["rotation_blocked"] else 0.0, self.scene.params.rotation_blocked.dtype))
        if kind.targets is None:
            self.stage_info.append({"index": index, "kind": st["kind"], "steps": 0})
            return None
        self.stage_box0[index] = np.asarray(self.scene.state.box).T
        control, goal = kind.targets(self.context(self.scene.state.box), st)
        self.scene = with_params(self.scene, control=control)
        return goal

    def end_stage(self, index: int, st: dict, out):
        """Take over the result of stage ``index`` (a :class:`~jaxdem.engine.runner.RunOutput`:
        its scene, steps, rows, whether the goal was reached)."""
        self.scene = out.scene
        self.steps += out.steps
        self.rows.append(self.stage_rows(index, out.history))
        if st["kind"] == "compaction" and "target_stress" in st:
            self.iso_stress = st["target_stress"]
        info = {"index": index, "kind": st["kind"], "steps": out.steps, "wall_time_s": out.wall_time_s,
                "reached": out.stopped,
                "final_void_ratio": float(void_ratio_of_box(self.scene.state.box, self.solids))}
        if not out.stopped:
            info["warning"] = f"stage ended at max_steps={st['max_steps']} before its goal"
        self.stage_info.append(info)

    def stage_rows(self, index: int, h: dict) -> dict:
        """The runner's rows of stage ``index`` with the stage index and the strain since its start."""
        h = dict(h)
        h["stage"] = np.full(len(h["step"]), index, np.int32)
        h["strain"] = report.stage_strains(h["box"], self.stage_box0[index])
        return h

    def run_all(self, resume=None):
        """Run every stage; with ``resume`` (a checkpoint's snapshot, see :meth:`restore`)
        the rest of the protocol from it."""
        stages = self.cfg["stages"]
        first = 0 if resume is None else self.restore(resume)
        for k in range(first, len(stages)):
            st = stages[k]
            kind = STAGE_KINDS[st["kind"]]
            continued = resume if k == first else None
            if kind.rose_before and continued is None:
                self.rose(kind.rose_before)
            self.run_stage(k, st, continued)
            if kind.rose_after:
                self.rose(kind.rose_after)
        if "shear" not in [s["kind"] for s in stages]:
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
        return report.history(self.rows if rows is None else rows, self.solids, self.stage_box0)

    def summary(self, h: dict) -> dict:
        """Summary of the protocol (:func:`jaxdem.lab.report.summary`)."""
        return report.summary(self.cfg, self.stage_info, h, n_particles=self.scene.n,
                              dt=float(self.scene.params.dt), steps=self.steps, iso_stress=self.iso_stress)
