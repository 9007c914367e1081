r"""An ensemble of lab protocols run as one batched program, stage by stage.

Every member is a :class:`~jaxdem.lab.protocol.Protocol` of its own config (the base
config with the member's values, :mod:`jaxdem.io.config.ensemble`), and keeps its own
bookkeeping: stage set-up (friction, damping, servo targets, goal) and take-over of the
result are the single protocol's :meth:`~Protocol.begin_stage` and
:meth:`~Protocol.end_stage`, so a member follows its protocol exactly as a single run
does. Only the stepping is shared: the members of a stage are stacked into a
:class:`~jaxdem.engine.ensemble.Batch` and advanced together by
:func:`~jaxdem.engine.ensemble.run_batch`, each to its own goal (a member at its goal
waits, masked, for the others).

Members whose configs agree up to and including a stage (the same seed, the same
preparation) are in the same state after it, so a stage runs once per *group* of
such members and the group's members take its result: the preparation of a friction
study runs once per seed, the shear once per member. Groups only split as the stages
go on (agreeing up to stage k implies agreeing up to k − 1).
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace

import jax.numpy as jnp
import numpy as np

from jaxdem.engine.ensemble import Batch, BatchSnapshot, run_batch, stack
from jaxdem.engine.snapshot import RunSnapshot
from jaxdem.lab.goals import Goal, stage_done
from jaxdem.lab.protocol import Protocol
from jaxdem.lab.stages import STAGE_KINDS


def _prefix_key(cfg: dict, k: int) -> str:
    """What the state after stage ``k`` depends on: the config with the stages after ``k`` left out
    (and nothing that only labels the output)."""
    c = {key: v for key, v in cfg.items() if key not in ("stages", "output", "ensemble", "member")}
    c["stages"] = cfg["stages"][:k + 1]
    return json.dumps(c, sort_keys=True, default=str)


@dataclass
class EnsembleSnapshot:
    """An ensemble protocol in the middle of a stage: what its checkpoint stores
    (:func:`jaxdem.io.checkpoint.save_ensemble_checkpoint`).

    Attributes:
        stage: the running stage.
        groups: the members in the same state in it (member indices; the first is the group's
            representative, the member that runs).
        batch: the representatives' batched run (:class:`~jaxdem.engine.ensemble.BatchSnapshot`).
        bookkeeping: per group, its representative's :meth:`Protocol.bookkeeping` ``(meta, arrays)``
            in this stage (finished stages' rows and summaries, the stage's goal, roses, ...).
        rebuilds0: per group, its representative's rebuild count at the stage start.
        stage_stats: the ensemble's statistics of the finished stages.
    """

    stage: int
    groups: list
    batch: BatchSnapshot
    bookkeeping: list
    rebuilds0: list
    stage_stats: list


class EnsembleProtocol:
    """Runs the stages of every member config on its scene, batched.

    Args:
        cfgs: the members' resolved configs (same stage kinds; validated by the caller).
        scenes: the members' generated samples (:func:`jaxdem.app.scenes.build_lab_scene`).
        progress: show a progress bar per stage.
        ke_limit: kinetic-energy limit (J) of every member, a list of one per member, or None.
        devices: devices to shard the member axis over (default: every local device).
        checkpoint_every: steps between checkpoints of a running stage (0 = off).
        on_checkpoint: receives an :class:`EnsembleSnapshot` every ``checkpoint_every`` steps and
            before an interruption is raised.
    """

    def __init__(self, cfgs: list[dict], scenes: list, progress: bool = True, *, ke_limit=None, devices=None,
                 checkpoint_every: int = 0, on_checkpoint=None):
        if len(cfgs) != len(scenes) or not cfgs:
            raise ValueError("an ensemble needs one scene per member config, and at least one member")
        kinds = [[st["kind"] for st in c["stages"]] for c in cfgs]
        for k, ks in enumerate(kinds):
            if ks != kinds[0]:
                raise ValueError(f"ensemble member {k} has stages {ks}, member 0 {kinds[0]}: members must run "
                                 f"the same stage kinds")
        lims = ke_limit if isinstance(ke_limit, list) else [ke_limit] * len(cfgs)
        self._take([Protocol(c, s, progress=False, ke_limit=lim) for c, s, lim in zip(cfgs, scenes, lims)],
                   progress, ke_limit, devices)
        self.checkpoint_every, self.on_checkpoint = checkpoint_every, on_checkpoint

    def _take(self, protocols: list[Protocol], progress, ke_limit, devices):
        self.started = time.perf_counter()
        self.members = list(protocols)
        self.cfgs = [m.cfg for m in self.members]
        for m in self.members[1:]:   # one compiled evaluation (stress, fabric roses) for all: same features
            m._evaluate = self.members[0]._evaluate
        self.progress = progress
        self.ke_limit = ke_limit
        self.devices = devices
        self.stage_stats: list[dict] = []
        self.checkpoint_every, self.on_checkpoint = 0, None

    @classmethod
    def of(cls, protocols: list[Protocol], progress: bool = True, *, ke_limit=None, devices=None):
        """An ensemble of protocols that already ran some stages (:meth:`Protocol.fork` of prepared
        ones): :meth:`run_stages` continues each from its own state."""
        self = cls.__new__(cls)
        self._take(protocols, progress, ke_limit, devices)
        return self

    def run_stages(self, first: int = 0, last: int | None = None, resume: EnsembleSnapshot | None = None):
        """Run stages ``first`` … ``last - 1`` (default: to the end), with the fabric roses that
        :meth:`run_all` takes around them; with ``resume``, from the middle of its stage."""
        stages = self.cfgs[0]["stages"]
        if resume is not None:
            first = self.restore(resume)
        for k in range(first, len(stages) if last is None else last):
            kind = STAGE_KINDS[stages[k]["kind"]]
            continued = resume if resume is not None and k == resume.stage else None
            if kind.rose_before and continued is None:
                for m in self.members:
                    m.rose(kind.rose_before)
            self.run_stage(k, continued)
            if kind.rose_after:
                for m in self.members:
                    m.rose(kind.rose_after)
        return self

    @property
    def size(self) -> int:
        return len(self.members)

    def groups(self, k: int) -> list[list[int]]:
        """Members in the same state after stage ``k``, as lists of member indices."""
        by_key: dict[str, list[int]] = {}
        for i, c in enumerate(self.cfgs):
            by_key.setdefault(_prefix_key(c, k), []).append(i)
        return list(by_key.values())

    def restore(self, snap: EnsembleSnapshot) -> int:
        """Take over a checkpoint's state (every member of a group restored from its representative's
        scene and bookkeeping: they agree up to the running stage); returns that stage."""
        self.stage_stats = [dict(s) for s in snap.stage_stats]
        for j, g in enumerate(snap.groups):
            meta, arrays = snap.bookkeeping[j]
            scene = snap.batch.batch.member(j)
            for i in g:
                m = self.members[i]
                m.restore(RunSnapshot(scene=replace(scene, neighbor_fns=m.scene.neighbor_fns), history={},
                                      trajectory=None, records_done=0, origin_step=0, steps=0, record_every=1,
                                      meta=meta, arrays=arrays))
        return snap.stage

    def run_stage(self, k: int, resume: EnsembleSnapshot | None = None):
        st0 = self.cfgs[0]["stages"][k]
        kind = STAGE_KINDS[st0["kind"]]
        groups = self.groups(k)
        if resume is not None:
            if [list(g) for g in resume.groups] != groups:
                raise ValueError(f"the checkpoint's member groups in stage {k} ({resume.groups}) are not this "
                                 f"ensemble's ({groups}): it was written for other members")
            goals = {g[0]: Goal(**{f: jnp.asarray(a) for f, a in resume.bookkeeping[j][1]["goal"].items()})
                     for j, g in enumerate(groups)}
        else:
            goals = dict(enumerate(m.begin_stage(k, m.cfg["stages"][k]) for m in self.members))
        if kind.targets is None:
            self.stage_stats.append({"index": k, "kind": st0["kind"], "groups": len(groups), "batch_steps": 0})
            return
        reps = [g[0] for g in groups]
        cfg = self.cfgs[reps[0]]
        sts = [self.cfgs[r]["stages"][k] for r in reps]
        steps, every = sts[0]["max_steps"], sts[0]["record_every"]
        for r, st in zip(reps, sts):
            if (st["max_steps"], st["record_every"]) != (steps, every):
                raise ValueError(f"ensemble member {r}, stage {k}: max_steps/record_every differ from member "
                                 f"{reps[0]}'s; members of one stage share them")
        if resume is not None:
            batch, rebuilds0 = resume.batch.batch, np.asarray(resume.rebuilds0)
        else:
            batch = Batch.of([self.members[r].scene for r in reps])
            rebuilds0 = np.asarray(batch.state.rebuilds)
        ctxs = [self.members[r].context(np.asarray(goals[r].box0)) for r in reps]

        def progress_fn(j, first, last):
            return kind.progress(ctxs[j], sts[j], first, last)

        def on_checkpoint(snap: BatchSnapshot):
            self.on_checkpoint(EnsembleSnapshot(k, [list(g) for g in groups], snap,
                                                [self.members[r].bookkeeping(k, goals[r]) for r in reps],
                                                [int(x) for x in rebuilds0], [dict(s) for s in self.stage_stats]))

        out = run_batch(batch, steps, every, chunk_steps=cfg["run"]["chunk_steps"],
                        stop=(stage_done, stack([goals[r] for r in reps])), progress=self.progress,
                        progress_fn=progress_fn if kind.progress is not None else None,
                        label=f"stage {k} {st0['kind']} ({len(reps)} runs)",
                        ke_limit=[self.ke_limit[r] for r in reps] if isinstance(self.ke_limit, list) else self.ke_limit,
                        devices=self.devices, checkpoint_every=self.checkpoint_every,
                        on_checkpoint=on_checkpoint if self.on_checkpoint is not None else None,
                        resume=None if resume is None else resume.batch)
        for g, res in zip(groups, out.members):
            for i in g:
                m = self.members[i]
                scene = replace(res.scene, params=m.scene.params, neighbor_fns=m.scene.neighbor_fns)
                m.end_stage(k, m.cfg["stages"][k], replace(res, scene=scene))
        member_steps = [r.steps for r in out.members]
        self.stage_stats.append({
            "index": k, "kind": st0["kind"], "groups": len(groups), "batch_steps": out.batch_steps,
            "member_steps_mean": float(np.mean(member_steps)), "refresh_steps": out.refresh_steps,
            "member_rebuilds_mean": float(np.mean([int(r.scene.state.rebuilds) for r in out.members] - rebuilds0)),
            "wall_time_s": out.wall_time_s, "compile_time_s": out.compile_time_s,
            "reallocations": out.reallocations})

    def run_all(self, resume: EnsembleSnapshot | None = None):
        self.run_stages(resume=resume)
        if "shear" not in [s["kind"] for s in self.cfgs[0]["stages"]]:
            for m in self.members:
                m.rose("final")
        return self

    @property
    def wall_time_s(self) -> float:
        return time.perf_counter() - self.started
