"""An explicit scene (``[particles]``) from its config to its result: guards, checkpoints, resume."""
from __future__ import annotations

import functools

import numpy as np

from jaxdem.app.budget import check_time_step, default_ke_limit, energy_budget
from jaxdem.app.scenes import build_scene, final_arrays
from jaxdem.engine.record import kinetic_energy
from jaxdem.engine.runner import TRAJECTORY_FIELDS, RunInterrupted, SimulationError
from jaxdem.engine.runner import run as run_scene
from jaxdem.io.checkpoint import check_resume_config, load_checkpoint, read_checkpoint, save_checkpoint
from jaxdem.io.config import dump_toml


def run_explicit(cfg: dict, *, checkpoint_path=None, resume=None) -> tuple[dict, dict, dict | None, dict]:
    """Run an explicit scene; returns (history, final, trajectory, summary).

    Args:
        checkpoint_path: where checkpoints go (every ``run.checkpoint_every`` steps, on an
            interruption, and the last good state when a guard fires); None = nowhere.
        resume: a checkpoint file to continue from (bitwise identical to the
            uninterrupted run).

    Guards: NaN/inf, particles through walls, and a kinetic energy above ``run.ke_limit``
    (default :data:`KE_LIMIT_FACTOR` x :func:`energy_budget`; 0 = off) raise
    :class:`jaxdem.engine.SimulationError`; an interruption raises
    :class:`jaxdem.engine.runner.RunInterrupted`. Both carry ``partial``: the
    (history, final, trajectory, summary) of the last good state, summary
    ``"complete": false``. A ``run.dt`` above the critical time step is warned about on
    stderr (and in the summary's ``warnings``), not refused.
    """
    scene, crit, notes = check_time_step(cfg, build_scene(cfg))
    r = cfg["run"]
    dt = scene.info["dt"]
    steps = r["steps"] if "steps" in r else max(1, int(round(r["duration"] / dt)))
    budget = energy_budget(cfg, scene, steps)
    ke_limit = default_ke_limit(cfg, budget)
    config_text = functools.cache(lambda: dump_toml(cfg))   # written with the first checkpoint, if any
    snap = None
    if resume is not None:
        data = read_checkpoint(resume)
        check_resume_config(data["config"], cfg, resume)
        snap = load_checkpoint(resume, scene, data)
    on_checkpoint = None if checkpoint_path is None else (
        lambda s: save_checkpoint(checkpoint_path, s, config_text()))

    base = {"experiment": "explicit", "dim": cfg["dim"], "n_particles": scene.n, "precision": cfg["precision"],
            "dt_s": dt, "critical_dt_s": crit, "ke_limit_j": ke_limit, "energy_budget_j": budget["total"],
            "initial_kinetic_energy_j": budget["initial_kinetic"]}
    if notes:
        base["warnings"] = notes
    if snap is not None:
        base["resumed_from_step"] = snap.step
    try:
        out = run_scene(scene, steps, r["record_every"], chunk_steps=r["chunk_steps"],
                        trajectory_every=r["trajectory_every"] if r["trajectory"] else 0, progress=r["progress"],
                        label="run", ke_limit=ke_limit, checkpoint_every=r["checkpoint_every"],
                        on_checkpoint=on_checkpoint, resume=snap, donate=True)
    except (RunInterrupted, SimulationError) as err:
        if err.snapshot is not None and checkpoint_path is not None:
            err.checkpoint = str(checkpoint_path)
        if err.snapshot is not None:
            s = err.snapshot
            steps_done = s.step - s.origin_step
            extra = {"complete": False, "interrupted": isinstance(err, RunInterrupted),
                     "failed": isinstance(err, SimulationError), "error": str(err),
                     "checkpoint": err.checkpoint, "target_steps": steps}
            if isinstance(err, SimulationError):
                extra["failure"] = {"step": err.step, "particle": err.particle, "quantity": err.quantity,
                                    "value": err.value}
            err.partial = _explicit_result(base, s.scene, s.history, s.trajectory, steps_done, s.wall_time_s,
                                           s.compile_time_s, steps_done, extra)
        raise
    return _explicit_result(base, out.scene, out.history, out.trajectory, out.steps, out.wall_time_s,
                            out.compile_time_s, out.session_steps, {"complete": True, "interrupted": False})


def _explicit_result(base, scene, h, traj, steps, wall, compile_time, session_steps, extra):
    if traj is not None:   # per particle along axis 1 (frames, particles, ...), in the config's numbering
        traj = {k: scene.to_user(v, axis=1) if k in TRAJECTORY_FIELDS else v for k, v in traj.items()}
        traj["radius"] = scene.to_user(scene.params.radius)
    summary = dict(base)
    summary.update({
        "steps": steps, "simulated_time_s": float(scene.state.time),
        "final_kinetic_energy_j": float(h["kinetic_energy"][-1]) if h else float(kinetic_energy(scene.params, scene.state)),
        "max_overlap_ratio": float(np.max(h["max_overlap_ratio"])) if h else float("nan"),
        "neighbor_rebuilds": int(scene.state.rebuilds),
        "wall_time_s": wall, "compile_time_s": compile_time,
        "particle_steps_per_s": scene.n * session_steps / max(wall - compile_time, 1e-12),
    })
    summary.update(extra)
    return h, final_arrays(scene), traj, summary
