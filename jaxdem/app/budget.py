"""What a scene can hold: its critical time step and its energy budget (the blow-up guard's limit)."""
from __future__ import annotations

import functools
import sys
from dataclasses import replace

import jax
import numpy as np

from jaxdem.app.scenes import materials_from_config
from jaxdem.engine.record import kinetic_energy
from jaxdem.engine.scene import critical_time_step
from jaxdem.geometry import sphere_pairs, sphere_plane
from jaxdem.physics.contact import NormalLaw, normal_stiffness


#: Factor between the default kinetic-energy limit of explicit runs and the energy the scene can hold.
KE_LIMIT_FACTOR = 1.0e3
#: Overlap (fraction of the mean radius) of the contact whose elastic energy sets the energy floor.
ELASTIC_SCALE_OVERLAP = 0.01


# the budget is taken on the host once per run: each piece one compiled program, not its
# operations compiled one by one (see docs/performance.md, "Start-up")
_stiffness_jit = jax.jit(normal_stiffness, static_argnums=0)
_kinetic_energy_jit = jax.jit(kinetic_energy)


@functools.partial(jax.jit, static_argnums=0)
def _overlaps_jit(displacement, position, box, radius, i, j):
    return sphere_pairs(displacement, position, box, radius, i, j).overlap


def critical_time_step_of(cfg: dict, scene) -> float:
    """The critical time step of a scene (:func:`jaxdem.engine.scene.critical_time_step`)."""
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
    law = NormalLaw(cfg["contact"]["model"])
    p = law.exponent
    params, state = scene.params, scene.state
    lin = float(cfg["contact"].get("normal_stiffness", 0.0))
    n = scene.n

    def stiffness(e_star, r_star):
        return np.asarray(_stiffness_jit(law, e_star, r_star, lin))

    # elastic energy of the initial overlaps, over the neighbor-list pairs
    radius = np.asarray(params.radius)
    species = np.asarray(params.species)
    idx = np.asarray(state.neighbors.idx)
    i, j = idx[0], idx[1]
    valid = (i < n) & (j < n)
    i, j = i[valid], j[valid]
    overlap = _overlaps_jit(scene.space.displacement, state.position, state.box, params.radius, i, j)
    delta = np.maximum(np.asarray(overlap), 0.0)
    ri, rj = radius[i], radius[j]
    e_pair = np.asarray(params.pairs.effective_young)[species[i], species[j]]
    u0 = float(np.sum(stiffness(e_pair, ri * rj / (ri + rj)) * delta ** (p + 1) / (p + 1)))
    if scene.features.n_walls:
        xr = np.asarray(scene.space.real_position(state.position, state.box))
        dw = np.maximum(sphere_plane(xr, radius, np.asarray(params.wall_point),
                                     np.asarray(params.wall_normal)).overlap, 0.0)
        kw = stiffness(np.asarray(params.walls.effective_young)[species], np.broadcast_to(radius[:, None], dw.shape))
        u0 += float(np.sum(kw * dw ** (p + 1) / (p + 1)))
    ke0 = float(_kinetic_energy_jit(scene.params, scene.state))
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


def check_time_step(cfg: dict, scene):
    """``(scene, critical time step, warnings)``: the scene gets ``info["critical_dt"]`` (named
    in the guards' messages); a ``run.dt`` above the critical time step is warned about on
    stderr (and returned in ``warnings``), not refused."""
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
