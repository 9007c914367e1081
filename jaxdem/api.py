"""The Python face of jaxdem: the same operations as the command line.

    >>> import jaxdem
    >>> cfg = jaxdem.load_config("configs/quickstart.toml", ["run.steps=1000"])
    >>> summary = jaxdem.run(cfg, out="out/quick.h5")
"""
from __future__ import annotations

import json
import platform
import time
import warnings
from pathlib import Path

import numpy as np

from jaxdem.io.config import ConfigError, dump_toml, load_config, validate_config

warnings.filterwarnings("ignore", message="scatter inputs have incompatible types", category=FutureWarning)

__all__ = ["ConfigError", "load_config", "validate_config", "build_scene", "run", "versions"]


def versions() -> dict:
    """Versions of the software stack and the device, recorded in every output."""
    import jax
    from importlib.metadata import version

    import jaxdem
    return {"jaxdem": jaxdem.__version__, "jax": jax.__version__, "jaxlib": version("jaxlib"),
            "jax_md": version("jax-md"), "python": platform.python_version(),
            "device": str(jax.devices()[0].device_kind), "platform": jax.default_backend(),
            "machine": platform.machine()}


def materials_from_config(cfg: dict):
    """``{name: Material}`` in config order."""
    from jaxdem.engine import Material
    return {name: Material(m["young_modulus"], m["poisson_ratio"], m["density"], m["friction"], m["restitution"])
            for name, m in cfg["materials"].items()}


def scene_kwargs(cfg: dict) -> dict:
    """Keyword arguments of :func:`jaxdem.engine.make_scene` shared by every experiment."""
    from jaxdem.engine import Wall
    run, contact, nb = cfg["run"], cfg["contact"], cfg["neighbors"]
    return dict(
        dim=cfg["dim"], precision=cfg["precision"], materials=materials_from_config(cfg),
        species_names=list(cfg["materials"]), model=contact["model"], rotation=contact["rotation"],
        tangential=contact["tangential"], linear_stiffness=contact.get("normal_stiffness", 0.0),
        stiffness_ratio=contact.get("tangential_stiffness_ratio"),
        dt=run.get("dt"), dt_factor=run.get("dt_factor", 0.2), damping=run["damping"],
        local_damping=run["local_damping"], gravity=run.get("gravity"),
        walls=[Wall(tuple(w["point"]), tuple(w["normal"]), w["material"]) for w in cfg["walls"]],
        skin_ratio=nb["skin"], capacity_multiplier=nb["capacity_multiplier"],
        pair_kernel=run.get("pair_kernel", "auto"))


def sample_arrays(cfg: dict):
    """(box rows, positions, radii) of a ``[sample]`` table: random gas or cubic lattice."""
    from jaxdem.lab.sample import cubic_lattice, generate_sample
    s = cfg["sample"]
    if s["arrangement"] == "cubic":
        return cubic_lattice(s["n_particles"], s["diameters"][0], cfg["dim"], s["lattice_overlap"])
    return generate_sample(s["n_particles"], s["diameters"], s["number_fractions"], cfg["dim"],
                           s["solid_fraction"], cfg["seed"])


def build_scene(cfg: dict):
    """Scene of an explicit config: ``[particles]``, or a generated ``[sample]`` in its periodic cell."""
    from jaxdem.engine import make_scene
    if "sample" in cfg:
        box, position, radius = sample_arrays(cfg)
        names = list(cfg["materials"])
        species = np.full(len(radius), names.index(cfg["sample"]["material"]), np.int32)
        return make_scene(position=position, radius=radius, species=species, box_rows=box,
                          thickness=cfg["sample"].get("thickness"), **scene_kwargs(cfg))
    p = cfg["particles"]
    names = list(cfg["materials"])
    n = len(p["radius"])
    mat = p["material"]
    species = [names.index(mat)] * n if isinstance(mat, str) else [names.index(m) for m in mat]
    box = cfg.get("cell", {}).get("box")
    return make_scene(position=np.asarray(p["position"], float), radius=np.asarray(p["radius"], float),
                      species=species, velocity=np.asarray(p["velocity"], float),
                      angular_velocity=np.asarray(p["angular_velocity"], float), box_rows=box,
                      **scene_kwargs(cfg))


def final_arrays(scene) -> dict:
    """``/final/*`` datasets of a scene's state."""
    st = scene.state
    return {"position": np.asarray(scene.space.real_position(st.position, st.box)),
            "radius": np.asarray(scene.params.radius), "velocity": np.asarray(st.velocity),
            "angular_velocity": np.asarray(st.angular_velocity), "cell": np.asarray(st.box).T,
            "species": np.asarray(scene.params.species)}


#: Factor between the default kinetic-energy limit of explicit runs and the energy the scene can hold.
KE_LIMIT_FACTOR = 1.0e3
#: Overlap (fraction of the mean radius) of the contact whose elastic energy sets the energy floor.
ELASTIC_SCALE_OVERLAP = 0.01
#: Config keys that may differ between a checkpoint and the run that resumes it.
RESUME_MAY_CHANGE = ("run.steps", "run.duration", "run.progress", "run.chunk_steps", "run.checkpoint_every",
                     "run.ke_limit")


def critical_time_step_of(cfg: dict, scene) -> float:
    """The critical time step of a scene (:func:`jaxdem.engine.scene.critical_time_step`)."""
    from jaxdem.engine.scene import critical_time_step
    from jaxdem.physics.contact import NormalLaw
    mats = materials_from_config(cfg)
    table = {i: mats[name] for i, name in enumerate(cfg["materials"])}
    return float(critical_time_step(NormalLaw(cfg["contact"]["model"]), table, np.asarray(scene.params.species),
                                    np.asarray(scene.params.radius), np.asarray(scene.params.mass),
                                    linear_stiffness=cfg["contact"].get("normal_stiffness", 0.0)))


def energy_budget(cfg: dict, scene, steps: int) -> dict:
    """The energy (J) a scene can hold, by parts; ``ke_limit`` is 1000 x its total.

    Without energy input other than gravity (explicit scenes have no moving
    boundaries), the kinetic energy can never exceed the initial kinetic energy, plus
    the elastic energy stored in the initial overlaps (sphere–sphere and sphere–wall),
    plus the work gravity can do in the run's duration T (bounded by free fall:
    sum m |g| (|v0| T + |g| T^2 / 2)). An elastic floor, N times the energy of a contact
    of two mean spheres at an overlap of 1 % of their radius, keeps the limit meaningful
    for scenes at rest. A numerical instability (time step beyond the critical one)
    multiplies the energy by orders of magnitude within a few steps, so 1000 x this
    budget separates a blow-up from any physical motion with a wide margin.

    Lab tests (a generated sample in a periodic cell, no gravity) take the budget of the
    sample at the start (``steps = 0``): the only energy source is then the quasi-static
    deformation of the cell, and the budget is the elastic scale. 1000 x it is the kinetic
    energy of every particle moving at about 150 m/s (quartz, Hertz-Mindlin); the shipped
    lab tests stay below 1e-5 of it (at most ~1e-5 J, in the shear of the dense biaxial test).
    """
    from jaxdem.physics.contact import NormalLaw
    law = NormalLaw(cfg["contact"]["model"])
    p = law.exponent
    params, state = scene.params, scene.state
    lin = float(cfg["contact"].get("normal_stiffness", 0.0))
    n = scene.n

    def stiffness(e_star, r_star):  # jaxdem.physics.contact.normal_stiffness, in numpy
        if law is NormalLaw.LINEAR:
            return np.full_like(r_star, lin) if lin > 0 else 2.0 * e_star * r_star
        return 4.0 / 3.0 * e_star * np.sqrt(r_star)

    # elastic energy of the initial overlaps, over the neighbor-list pairs (numpy: no compiling)
    radius = np.asarray(params.radius)
    species = np.asarray(params.species)
    x = np.asarray(state.position)
    box = np.asarray(state.box)
    idx = np.asarray(state.neighbors.idx)
    i, j = idx[0], idx[1]
    valid = (i < n) & (j < n)
    i, j = i[valid], j[valid]
    d = x[j] - x[i]
    if scene.space.periodic:
        d = (d - np.round(d)) @ box.T
    dist = np.linalg.norm(d, axis=-1)
    ri, rj = radius[i], radius[j]
    delta = np.maximum(ri + rj - dist, 0.0)
    e_pair = np.asarray(params.pairs.effective_young)[species[i], species[j]]
    u0 = float(np.sum(stiffness(e_pair, ri * rj / (ri + rj)) * delta ** (p + 1) / (p + 1)))
    if scene.features.n_walls:
        xr = x @ box.T if scene.space.periodic else x
        h = np.einsum("nwd,wd->nw", xr[:, None, :] - np.asarray(params.wall_point)[None],
                      np.asarray(params.wall_normal))
        dw = np.maximum(radius[:, None] - h, 0.0)
        kw = stiffness(np.asarray(params.walls.effective_young)[species], np.broadcast_to(radius[:, None], dw.shape))
        u0 += float(np.sum(kw * dw ** (p + 1) / (p + 1)))
    ke0 = float(_ke(scene))
    duration = steps * float(params.dt)
    g = float(np.linalg.norm(np.asarray(params.gravity))) if scene.features.gravity else 0.0
    mass = np.asarray(params.mass)
    speed = np.linalg.norm(np.asarray(state.velocity), axis=-1)
    w_g = float(np.sum(mass * g * (speed * duration + 0.5 * g * duration**2)))
    mats = materials_from_config(cfg).values()
    e_star = max(m.young_modulus / (2.0 * (1.0 - m.poisson_ratio**2)) for m in mats)
    r_mean = float(np.mean(np.asarray(params.radius)))
    k_ref = float(stiffness(np.asarray(e_star), np.asarray(0.5 * r_mean)))
    u_ref = n * k_ref * (ELASTIC_SCALE_OVERLAP * r_mean) ** (p + 1) / (p + 1)
    total = ke0 + u0 + w_g + u_ref
    return {"initial_kinetic": ke0, "initial_elastic": u0, "gravity_work": w_g, "elastic_scale": u_ref,
            "total": total}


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
    import tomllib

    from jaxdem.engine.checkpoint import CheckpointError
    if not stored_text:
        return
    a, b = _flat(tomllib.loads(stored_text)), _flat(tomllib.loads(dump_toml(cfg)))
    missing = object()
    diff = sorted(k for k in set(a) | set(b) if a.get(k, missing) != b.get(k, missing) and k not in RESUME_MAY_CHANGE)
    if diff:
        raise CheckpointError(f"cannot resume from {path}: it was written for a different config "
                              f"(differs in {', '.join(diff)}); only {', '.join(RESUME_MAY_CHANGE)} may change")


def check_time_step(cfg: dict, scene):
    """``(scene, critical time step, warnings)``: the scene gets ``info["critical_dt"]`` (named
    in the guards' messages); a ``run.dt`` above the critical time step is warned about on
    stderr (and returned in ``warnings``), not refused."""
    import sys
    from dataclasses import replace
    dt = scene.info["dt"]
    crit = critical_time_step_of(cfg, scene)
    scene = replace(scene, info={**scene.info, "critical_dt": crit})
    notes = []
    if "dt" in cfg["run"] and dt > crit:
        notes.append(f"run.dt = {dt:.3e} s exceeds the critical time step {crit:.3e} s ({dt / crit:.3g} x): "
                     f"the integration may be unstable (the blow-up guards will stop the run if it explodes)")
        print(f"warning: {notes[-1]}", file=sys.stderr, flush=True)
    return scene, crit, notes


def default_ke_limit(cfg: dict, budget: dict) -> float | None:
    """``run.ke_limit``, by default :data:`KE_LIMIT_FACTOR` x the :func:`energy_budget`; None when 0 (off)."""
    ke_limit = cfg["run"].get("ke_limit")
    if ke_limit is None:
        return KE_LIMIT_FACTOR * budget["total"]
    return None if ke_limit == 0 else ke_limit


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
    from jaxdem.engine import run as run_scene
    from jaxdem.engine.checkpoint import load_checkpoint, read_checkpoint, save_checkpoint
    from jaxdem.engine.runner import RunInterrupted, SimulationError
    scene, crit, notes = check_time_step(cfg, build_scene(cfg))
    r = cfg["run"]
    dt = scene.info["dt"]
    steps = r["steps"] if "steps" in r else max(1, int(round(r["duration"] / dt)))
    budget = energy_budget(cfg, scene, steps)
    ke_limit = default_ke_limit(cfg, budget)
    config_text = dump_toml(cfg)
    snap = None
    if resume is not None:
        data = read_checkpoint(resume)
        check_resume_config(data["config"], cfg, resume)
        snap = load_checkpoint(resume, scene, data)
    on_checkpoint = None if checkpoint_path is None else (
        lambda s: save_checkpoint(checkpoint_path, s, config_text))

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
                        on_checkpoint=on_checkpoint, resume=snap)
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
    if traj is not None:
        traj = dict(traj)
        traj["radius"] = np.asarray(scene.params.radius)
    summary = dict(base)
    summary.update({
        "steps": steps, "simulated_time_s": float(scene.state.time),
        "final_kinetic_energy_j": float(h["kinetic_energy"][-1]) if h else float(_ke(scene)),
        "max_overlap_ratio": float(np.max(h["max_overlap_ratio"])) if h else float("nan"),
        "neighbor_rebuilds": int(scene.state.rebuilds),
        "wall_time_s": wall, "compile_time_s": compile_time,
        "particle_steps_per_s": scene.n * session_steps / max(wall - compile_time, 1e-12),
    })
    summary.update(extra)
    return h, final_arrays(scene), traj, summary


def _ke(scene):
    from jaxdem.engine.record import kinetic_energy
    return kinetic_energy(scene.params, scene.state)


def run(cfg: dict | str | Path, out: str | Path | None = None, overrides=(), *, resume=None,
        checkpoint: str | Path | None = None) -> dict:
    """Run any experiment from a validated config (or a path), write the HDF5, return the summary.

    Args:
        out: result file (written atomically); None = nothing written.
        resume: continue an interrupted run (explicit scene or lab protocol) from a
            checkpoint: a path, or True for the default checkpoint beside ``out``
            (``<out>.ckpt.h5``). It must have been written for this config (only
            :data:`RESUME_MAY_CHANGE` may differ).
        checkpoint: where the run writes its checkpoints (default ``<out>.ckpt.h5``;
            removed once the run completes).

    SIGINT/SIGTERM during the run stop it at the next chunk boundary: a checkpoint and a
    partial result (summary ``"complete": false, "interrupted": true``) are written and
    :class:`jaxdem.engine.runner.RunInterrupted` is raised. A runtime guard raises
    :class:`jaxdem.engine.SimulationError` after writing the last good state as a
    checkpoint and a partial result (``"complete": false``). Completed runs have
    ``"complete": true``.
    """
    from jaxdem.engine.checkpoint import CheckpointError, default_checkpoint_path
    from jaxdem.engine.runner import RunInterrupted, SimulationError, catch_signals
    if not isinstance(cfg, dict):
        cfg = load_config(cfg, overrides)
    ckpt = Path(checkpoint) if checkpoint is not None else (default_checkpoint_path(out) if out is not None else None)
    if resume is True or resume == "":
        if ckpt is None:
            raise CheckpointError("resume needs a checkpoint path (or an output path to find it beside)")
        resume = ckpt
    if resume is not None and not Path(resume).exists():
        raise CheckpointError(f"checkpoint {resume} does not exist")
    t0 = time.perf_counter()
    with catch_signals():
        try:
            if cfg["experiment"] == "explicit":
                history, final, traj, summary = run_explicit(cfg, checkpoint_path=ckpt, resume=resume)
                extra = None
            else:
                from jaxdem.lab.protocols import run_lab
                history, final, traj, summary, extra = run_lab(cfg, checkpoint_path=ckpt, resume=resume)
        except (RunInterrupted, SimulationError) as err:
            partial = getattr(err, "partial", None)
            err.result = None
            if partial is not None:
                h, f, t, s = partial[:4]
                groups = partial[4] if len(partial) > 4 else None  # a lab protocol's fabric
                s["total_wall_time_s"] = time.perf_counter() - t0
                s["versions"] = versions()
                err.partial_summary = s
                if out is not None:
                    from jaxdem.io.output import write_result
                    write_result(out, history=h, final=f, config_toml=dump_toml(cfg), summary=s, trajectory=t,
                                 extra=groups)
                    s["output"] = str(out)
                    err.result = str(out)
            raise
    summary["total_wall_time_s"] = time.perf_counter() - t0
    summary["versions"] = versions()
    if out is not None:
        from jaxdem.io.output import write_result
        write_result(out, history=history, final=final, config_toml=dump_toml(cfg), summary=summary,
                     trajectory=traj, extra=extra)
        summary["output"] = str(out)
        if ckpt is not None and ckpt.exists():
            ckpt.unlink()  # the complete result supersedes it
    return summary


def summary_line(summary: dict) -> str:
    """The summary JSON as one line (NaN/inf as null)."""
    from jaxdem.io.output import _json_safe
    return json.dumps(_json_safe(summary), allow_nan=False)
