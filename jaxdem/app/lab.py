"""A lab protocol (``[sample]`` + ``[[stages]]``) from its config to its result: guards, checkpoints, resume."""
from __future__ import annotations

import time

from jaxdem.app.budget import check_time_step, default_ke_limit, energy_budget
from jaxdem.app.scenes import build_lab_scene, final_arrays
from jaxdem.engine.runner import RunInterrupted, SimulationError
from jaxdem.io.checkpoint import CheckpointError, check_resume_config, load_checkpoint, read_checkpoint, save_checkpoint
from jaxdem.io.config import dump_toml
from jaxdem.lab.protocol import Protocol


def run_lab(cfg: dict, *, checkpoint_path=None, resume=None):
    """Run a biaxial/triaxial config; returns (history, final, trajectory, summary, extra groups).

    Args:
        checkpoint_path: where checkpoints go (every ``run.checkpoint_every`` steps, on an
            interruption, and the last good state when a guard fires); None = nowhere.
        resume: a checkpoint file of this config to continue from (the result is bitwise
            that of the uninterrupted protocol).

    Guards as in explicit runs: NaN/inf and a kinetic energy above ``run.ke_limit``
    (default :data:`jaxdem.app.budget.KE_LIMIT_FACTOR` x :func:`jaxdem.app.budget.energy_budget` of
    the generated sample; 0 = off) raise :class:`jaxdem.engine.SimulationError`; an
    interruption raises :class:`jaxdem.engine.runner.RunInterrupted`. Both carry
    ``partial``: the (history, final, trajectory, summary, extra) of the last good
    state, the finished stages and the records of the running one, summary
    ``"complete": false``.

    Raises:
        CheckpointError: ``resume`` is unreadable, not a lab protocol's checkpoint, or
            was written for a different config.
    """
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
    rows, scene, steps = list(proto.rows), proto.scene, proto.steps
    if snap is not None:
        scene = snap.scene
        steps += snap.step - snap.origin_step
        if snap.history:
            rows.append(proto.stage_rows(snap.meta["stage"], snap.history))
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
