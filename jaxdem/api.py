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
        skin_ratio=nb["skin"], capacity_multiplier=nb["capacity_multiplier"])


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


def run_explicit(cfg: dict) -> tuple[dict, dict, dict | None, dict]:
    """Run an explicit scene; returns (history, final, trajectory, summary)."""
    from jaxdem.engine import run as run_scene
    scene = build_scene(cfg)
    r = cfg["run"]
    dt = scene.info["dt"]
    steps = r["steps"] if "steps" in r else max(1, int(round(r["duration"] / dt)))
    ke0 = float(_ke(scene))
    out = run_scene(scene, steps, r["record_every"], chunk_steps=r["chunk_steps"],
                    trajectory_every=r["trajectory_every"] if r["trajectory"] else 0, progress=r["progress"],
                    label="run", ke_limit=None)
    h = out.history
    traj = out.trajectory
    if traj is not None:
        traj["radius"] = np.asarray(scene.params.radius)
    summary = {
        "experiment": "explicit", "dim": cfg["dim"], "n_particles": scene.n, "precision": cfg["precision"],
        "dt_s": dt, "steps": out.steps, "simulated_time_s": float(out.scene.state.time),
        "initial_kinetic_energy_j": ke0, "final_kinetic_energy_j": float(h["kinetic_energy"][-1]),
        "max_overlap_ratio": float(np.max(h["max_overlap_ratio"])),
        "neighbor_rebuilds": int(out.scene.state.rebuilds),
        "wall_time_s": out.wall_time_s, "compile_time_s": out.compile_time_s,
        "particle_steps_per_s": scene.n * out.steps / max(out.run_time_s, 1e-12),
    }
    return h, final_arrays(out.scene), traj, summary


def _ke(scene):
    from jaxdem.engine.record import kinetic_energy
    return kinetic_energy(scene.params, scene.state)


def run(cfg: dict | str | Path, out: str | Path | None = None, overrides=()) -> dict:
    """Run any experiment from a validated config (or a path), write the HDF5, return the summary."""
    if not isinstance(cfg, dict):
        cfg = load_config(cfg, overrides)
    t0 = time.perf_counter()
    if cfg["experiment"] == "explicit":
        history, final, traj, summary = run_explicit(cfg)
        extra = None
    else:
        from jaxdem.lab.protocols import run_lab
        history, final, traj, summary, extra = run_lab(cfg)
    summary["total_wall_time_s"] = time.perf_counter() - t0
    summary["versions"] = versions()
    if out is not None:
        from jaxdem.io.output import write_result
        write_result(out, history=history, final=final, config_toml=dump_toml(cfg), summary=summary,
                     trajectory=traj, extra=extra)
        summary["output"] = str(out)
    return summary


def summary_line(summary: dict) -> str:
    """The summary JSON as one line (NaN/inf as null)."""
    from jaxdem.io.output import _json_safe
    return json.dumps(_json_safe(summary), allow_nan=False)
