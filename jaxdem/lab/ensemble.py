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
from dataclasses import replace

import numpy as np

from jaxdem.engine.ensemble import Batch, run_batch, stack
from jaxdem.lab.goals import stage_done
from jaxdem.lab.protocol import Protocol
from jaxdem.lab.stages import STAGE_KINDS


def _prefix_key(cfg: dict, k: int) -> str:
    """What the state after stage ``k`` depends on: the config with the stages after ``k`` left out
    (and nothing that only labels the output)."""
    c = {key: v for key, v in cfg.items() if key not in ("stages", "output", "ensemble", "member")}
    c["stages"] = cfg["stages"][:k + 1]
    return json.dumps(c, sort_keys=True, default=str)


class EnsembleProtocol:
    """Runs the stages of every member config on its scene, batched.

    Args:
        cfgs: the members' resolved configs (same stage kinds; validated by the caller).
        scenes: the members' generated samples (:func:`jaxdem.app.scenes.build_lab_scene`).
        progress: show a progress bar per stage.
        ke_limit: kinetic-energy limit (J) of every member, a list of one per member, or None.
        devices: devices to shard the member axis over (default: every local device).
    """

    def __init__(self, cfgs: list[dict], scenes: list, progress: bool = True, *, ke_limit=None, devices=None):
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

    @classmethod
    def of(cls, protocols: list[Protocol], progress: bool = True, *, ke_limit=None, devices=None):
        """An ensemble of protocols that already ran some stages (:meth:`Protocol.fork` of prepared
        ones): :meth:`run_stages` continues each from its own state."""
        self = cls.__new__(cls)
        self._take(protocols, progress, ke_limit, devices)
        return self

    def run_stages(self, first: int = 0, last: int | None = None):
        """Run stages ``first`` … ``last - 1`` (default: to the end), with the fabric roses that
        :meth:`run_all` takes around them."""
        stages = self.cfgs[0]["stages"]
        for k in range(first, len(stages) if last is None else last):
            kind = STAGE_KINDS[stages[k]["kind"]]
            if kind.rose_before:
                for m in self.members:
                    m.rose(kind.rose_before)
            self.run_stage(k)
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

    def run_stage(self, k: int):
        st0 = self.cfgs[0]["stages"][k]
        kind = STAGE_KINDS[st0["kind"]]
        groups = self.groups(k)
        goals = [m.begin_stage(k, m.cfg["stages"][k]) for m in self.members]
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
        batch = Batch.of([self.members[r].scene for r in reps])
        rebuilds0 = np.asarray(batch.state.rebuilds)
        ctxs = [self.members[r].context(np.asarray(goals[r].box0)) for r in reps]

        def progress_fn(j, first, last):
            return kind.progress(ctxs[j], sts[j], first, last)

        out = run_batch(batch, steps, every, chunk_steps=cfg["run"]["chunk_steps"],
                        stop=(stage_done, stack([goals[r] for r in reps])), progress=self.progress,
                        progress_fn=progress_fn if kind.progress is not None else None,
                        label=f"stage {k} {st0['kind']} ({len(reps)} runs)",
                        ke_limit=[self.ke_limit[r] for r in reps] if isinstance(self.ke_limit, list) else self.ke_limit,
                        devices=self.devices)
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

    def run_all(self):
        self.run_stages()
        if "shear" not in [s["kind"] for s in self.cfgs[0]["stages"]]:
            for m in self.members:
                m.rose("final")
        return self

    @property
    def wall_time_s(self) -> float:
        return time.perf_counter() - self.started
