"""A silo discharge from its config: grains, walls, gate, liquid bridges, the protocol, the result groups."""
from __future__ import annotations

import math
from datetime import datetime, timezone

import numpy as np

from jaxdem.app.scenes import scene_kwargs
from jaxdem.engine import make_scene
from jaxdem.engine.scene import Capillary, Segment
from jaxdem.silo import measure
from jaxdem.silo.geometry import fill_positions, random_diameters, silo_geometry
from jaxdem.silo.protocol import SiloSettings, run_silo

#: Pair capacity and slot-map width of the packed silo (2D: about 3 pairs within the skin per grain,
#: up to 9 per grain with the wider skin of liquid bridges), allocated from the start so that the
#: filling does not grow the list (each growth is a new compilation).
PAIRS_PER_GRAIN = 4
SLOTS_PER_GRAIN = 12

#: Gap between grains, and between grains and walls, at insertion, as a fraction of D0.
INSERTION_GAP = 0.05


def build_silo(cfg: dict):
    """``(scene, geometry, settings)`` of a silo config."""
    s = cfg["silo"]
    d_min, d_max = s["diameters"]
    d0 = 0.5 * (d_min + d_max)
    n = s["n_particles"]
    diam = random_diameters(n, d_min, d_max, cfg["seed"])
    radius = 0.5 * diam
    kw = scene_kwargs(cfg)
    skin = cfg["neighbors"]["skin"] * 2.0 * d_max
    cap = None
    c = cfg.get("capillary")
    if c is not None and c["water_content"] > 0:
        cap = Capillary(c["water_content"], c["surface_tension"], math.radians(c["contact_angle_deg"]),
                        c["liquid_density"], c["bridges_per_grain"], c["law"])
    # parking sites farther apart than the largest list radius (skin widened by liquid bridges: ≤ 0.5 d_max)
    spacing = 1.01 * (d_max + skin + 0.5 * d_max) + 1e-12
    geom, park = silo_geometry(s["width_ratio"] * d0, s["height_ratio"] * d0, s["opening_ratio"] * d0,
                               s["bottom_angle_deg"], s["exit_depth_ratio"] * d0, n, spacing)
    position = fill_positions(geom, radius, INSERTION_GAP * d0, cfg["seed"])
    names = list(cfg["materials"])
    species = np.full(n, names.index(s["material"]), np.int32)
    wm = s["wall_material"]
    segs = [Segment(a, b, wm, on=True) for a, b in geom.segments]
    scene = make_scene(position=position, radius=radius, species=species, segments=segs, capillary=cap,
                       exit_level=geom.exit_level, park_position=park, domain=geom.domain,
                       min_pair_capacity=PAIRS_PER_GRAIN * n, min_pair_width=SLOTS_PER_GRAIN, **kw)
    if scene.setup.skin + scene.setup.r_contact > spacing:
        raise ValueError(f"internal: parking lattice spacing {spacing:.3g} m below the neighbor-list radius "
                         f"{scene.setup.skin + scene.setup.r_contact:.3g} m")
    g = abs(cfg["run"]["gravity"][-1])
    settings = SiloSettings(
        fill_time=s["fill_time"], discharge_time=s["discharge_time"], jam_time=s["jam_time"],
        v_rest=s["rest_velocity_ratio"] * math.sqrt(g * d0), check_interval=s["check_interval"],
        frame_interval=s["frame_interval"], record_every=cfg["run"]["record_every"], mean_diameter=d0,
        progress=cfg["run"]["progress"])
    return scene, geom, settings


def run_silo_config(cfg: dict, **_unused):
    """Run a silo config: ``(history, final, trajectory, summary, extra groups)``."""
    from jaxdem.app.scenes import final_arrays
    scene, geom, settings = build_silo(cfg)
    res = run_silo(scene, geom, settings)
    d0 = settings.mean_diameter
    summary = {"experiment": "silo", "dim": 2, "n_particles": scene.n, "precision": cfg["precision"],
               "dt_s": float(scene.params.dt), "opening_ratio": cfg["silo"]["opening_ratio"],
               "opening_m": geom.opening, "mean_diameter_m": d0,
               "water_content": (cfg.get("capillary") or {}).get("water_content", 0.0),
               "capillary": scene.features.capillary or "none", "snapshot": res.snapshot_label,
               "arch_size": measure.arch_size(geom, d0), "stages": res.stages,
               "steps": int(res.scene.state.step), "neighbor_rebuilds": int(res.scene.state.rebuilds),
               "complete": True, "date": datetime.now(timezone.utc).isoformat(timespec="seconds")}
    summary.update(res.summary)
    summary["particle_steps_per_s"] = scene.n * summary["steps"] / max(summary["wall_time_s"]
                                                                         - summary["compile_time_s"], 1e-9)
    final = final_arrays(res.scene)
    pos, vel = res.snapshot["position"], res.snapshot["velocity"]
    present = pos[:, 1] >= geom.exit_level
    xe, ye, vx, vy, count = measure.velocity_field(pos, vel, present, geom, 2.0 * d0)
    fin_contacts = res.final_contacts
    extra = {
        "silo": {"segment_start": np.array([a for a, _ in geom.segments]),
                 "segment_end": np.array([b for _, b in geom.segments]), "gate": np.asarray(geom.GATE),
                 "exit_level": np.asarray(geom.exit_level), "y_orifice": np.asarray(geom.y_orifice),
                 "width": np.asarray(geom.width), "opening": np.asarray(geom.opening)},
        "snapshot": res.snapshot,
        "velocity_field": {"x_edges": xe, "y_edges": ye, "vx": vx, "vy": vy, "count": count},
        "frames": {"time": res.frames["time"], "position": res.frames["position"],
                   "radius": np.asarray(scene.params.radius, np.float32)},
        "final_contacts": fin_contacts,
    }
    return res.history, final, None, summary, extra
