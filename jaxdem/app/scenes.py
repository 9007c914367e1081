"""Scenes from configs: the one place where a resolved config becomes :func:`jaxdem.engine.make_scene` arguments."""
from __future__ import annotations

import numpy as np

from jaxdem.engine import Material, Segment, Triangle, Wall, make_scene
from jaxdem.lab.sample import cubic_lattice, generate_sample
from jaxdem.space.order import resolve_order


def materials_from_config(cfg: dict):
    """``{name: Material}`` in config order."""
    return {name: Material(m["young_modulus"], m["poisson_ratio"], m["density"], m["friction"], m["restitution"],
                           m["rolling_friction"])
            for name, m in cfg["materials"].items()}


def scene_kwargs(cfg: dict) -> dict:
    """Keyword arguments of :func:`jaxdem.engine.make_scene` shared by every experiment."""
    run, contact, nb = cfg["run"], cfg["contact"], cfg["neighbors"]
    return dict(
        dim=cfg["dim"], precision=cfg["precision"], materials=materials_from_config(cfg),
        species_names=list(cfg["materials"]), model=contact["model"], rotation=contact["rotation"],
        tangential=contact["tangential"], dashpot=contact["dashpot"], rolling=contact["rolling"],
        rotation_blocked=contact["rotation_blocked"],
        linear_stiffness=contact.get("normal_stiffness", 0.0),
        stiffness_ratio=contact.get("tangential_stiffness_ratio"),
        dt=run.get("dt"), dt_factor=run.get("dt_factor"), damping=run["damping"],
        local_damping=run["local_damping"], gravity=run.get("gravity"),
        walls=[Wall(tuple(w["point"]), tuple(w["normal"]), w["material"]) for w in cfg["walls"]],
        skin_ratio=nb["skin"], capacity_multiplier=nb["capacity_multiplier"], neighbor_build=nb["build"],
        pair_kernel=run["pair_kernel"])


def finite_walls(cfg: dict) -> dict:
    """``make_scene``'s ``segments`` (2D) or ``triangles`` (3D) from ``[[facets]]``: a 3D polygon is
    cut into triangles fanning from its first corner."""
    facets = cfg.get("facets", [])
    if not facets:
        return {}
    if cfg["dim"] == 2:
        return {"segments": [Segment(tuple(f["vertices"][0]), tuple(f["vertices"][1]), f["material"], f["on"])
                             for f in facets]}
    from jaxdem.geometry.triangles import polygon_triangles
    return {"triangles": [Triangle(tuple(t[0]), tuple(t[1]), tuple(t[2]), f["material"], f["on"])
                          for f in facets for t in polygon_triangles(f["vertices"])]}


def sample_arrays(cfg: dict):
    """(box rows, positions, radii) of a ``[sample]`` table: random gas or cubic lattice."""
    s = cfg["sample"]
    if s["arrangement"] == "cubic":
        return cubic_lattice(s["n_particles"], s["diameters"][0], cfg["dim"], s["lattice_overlap"])
    return generate_sample(s["n_particles"], s["diameters"], s["number_fractions"], cfg["dim"],
                           s["solid_fraction"], cfg["seed"])


def particle_order(cfg: dict, n: int, users: bool) -> str:
    """``make_scene``'s ``order`` for ``neighbors.order``: ``"auto"`` renumbers along space a scene in
    the user's numbering (``users``: a ``[particles]`` table) from
    :data:`jaxdem.space.order.ORDER_FROM` particles on, and keeps the numbering of a sample jaxdem
    generated (along space already)."""
    order = cfg["neighbors"]["order"]
    if order == "auto" and not users:
        return "input"
    return resolve_order(order, n)


def build_scene(cfg: dict):
    """Scene of an explicit config: ``[particles]``, or a generated ``[sample]`` in its periodic cell.

    With ``neighbors.order`` resolving to ``"space"`` the scene is renumbered
    (:attr:`jaxdem.engine.scene.Scene.order`); :func:`final_arrays` and the run's outputs are in
    the config's numbering."""
    if "sample" in cfg:
        box, position, radius = sample_arrays(cfg)
        names = list(cfg["materials"])
        species = np.full(len(radius), names.index(cfg["sample"]["material"]), np.int32)
        return make_scene(position=position, radius=radius, species=species, box_rows=box,
                          thickness=cfg["sample"].get("thickness"), order=particle_order(cfg, len(radius), False),
                          **scene_kwargs(cfg))
    p = cfg["particles"]
    names = list(cfg["materials"])
    n = len(p["radius"])
    mat = p["material"]
    species = [names.index(mat)] * n if isinstance(mat, str) else [names.index(m) for m in mat]
    box = cfg.get("cell", {}).get("box")
    return make_scene(position=np.asarray(p["position"], float), radius=np.asarray(p["radius"], float),
                      species=species, velocity=np.asarray(p["velocity"], float),
                      angular_velocity=np.asarray(p["angular_velocity"], float), box_rows=box,
                      order=particle_order(cfg, n, True), **finite_walls(cfg), **scene_kwargs(cfg))


def build_lab_scene(cfg: dict):
    """Generated sample of ``[sample]`` in its periodic cell, ready to compact (a lab protocol's scene).

    The cell will shrink: neighbor cells are sized for the densest state to expect
    (solid fraction 0.86 in 2D, 0.66 in 3D). Stages change only traced values (friction,
    damping, the servo), so the features the config switches on serve every stage."""
    s = cfg["sample"]
    dim = cfg["dim"]
    box_rows, position, radius = sample_arrays(cfg)
    names = list(cfg["materials"])
    species = np.full(len(radius), names.index(s["material"]), np.int32)
    kw = scene_kwargs(cfg)
    dense_fraction = 0.86 if dim == 2 else 0.66
    factor = (s["solid_fraction"] / dense_fraction) ** (1.0 / dim) * 0.97
    return make_scene(position=position, radius=radius, species=species, box_rows=box_rows,
                      thickness=s.get("thickness"), deforming=True,
                      alloc_box_factor=factor, **kw)


def final_arrays(scene) -> dict:
    """``/final/*`` datasets of a scene's state, in the caller's numbering (:meth:`Scene.to_user`)."""
    st = scene.state
    user = scene.to_user
    return {"position": user(scene.space.real_position(st.position, st.box)),
            "radius": user(scene.params.radius), "velocity": user(st.velocity),
            "angular_velocity": user(st.angular_velocity), "cell": np.asarray(st.box).T,
            "species": user(scene.params.species)}
