"""A protocol's records as ``/history`` and its summary (peak and residual strength, the preparation's state).

Conventions (SPEC §4): stresses and strains compression positive; strains are
engineering strains from the start of each stage; φ = asin((σ1 − σ3)/(σ1 + σ3)); the
residual value is the mean over the last ``output.residual_fraction`` of the axial strain.
"""
from __future__ import annotations

import math

import numpy as np

from jaxdem.measure.conventions import mobilised_friction_angle_deg


def stage_strains(box_rows, box0_rows, xp=np):
    """Engineering strain tensors (compression positive) of recorded boxes against box0
    (``xp = jax.numpy`` to differentiate them)."""
    f = xp.einsum("rij,jk->rik", xp.swapaxes(box_rows, 1, 2), xp.linalg.inv(box0_rows.T))
    eps = 0.5 * (f + xp.swapaxes(f, 1, 2)) - xp.eye(f.shape[-1])
    return -eps


def history(rows: list[dict], solids: float, stage_box0: dict) -> dict:
    """``/history`` of a protocol's stage rows (each with ``stage`` and ``strain``); empty without any record."""
    if not rows:
        return {}
    names = set.intersection(*(set(r) for r in rows))
    h = {k: np.concatenate([r[k] for r in rows]) for k in sorted(names)}
    vol = np.abs(np.linalg.det(h["box"]))
    h["void_ratio"] = (vol - solids) / solids
    # volumetric strain of each stage from its start, -ΔV/V0 (contraction positive)
    h["volumetric_strain"] = np.zeros_like(vol)
    for k in np.unique(h["stage"]):
        sel = h["stage"] == k
        v0 = np.abs(np.linalg.det(stage_box0[int(k)]))
        h["volumetric_strain"][sel] = 1.0 - vol[sel] / v0
    h["mobilised_friction_angle_deg"] = np.array([float(mobilised_friction_angle_deg(s)) for s in h["stress"]])
    h["cell"] = h.pop("box")
    return h


#: Axial-strain window (engineering) over which the dilatancy rate dε_v/dε_1 is fitted.
DILATANCY_WINDOW = 0.01


def dilatancy_angle_deg(strain, ev, window: float = DILATANCY_WINDOW) -> float:
    """Largest dilatancy angle of a shear: ψ = asin(−r / (2 − r)), r = dε_v/dε_1 (compression
    positive; dilation r < 0, ψ > 0), the rate fitted by least squares over each ``window`` of
    axial strain (centred on every record at least half a window from either end)."""
    strain, ev = np.asarray(strain, float), np.asarray(ev, float)
    best = -np.inf
    for x0 in strain:
        sel = np.abs(strain - x0) <= window / 2
        if x0 - window / 2 < strain[0] or x0 + window / 2 > strain[-1] or sel.sum() < 3:
            continue
        r = np.polyfit(strain[sel], ev[sel], 1)[0]
        best = max(best, math.degrees(math.asin(np.clip(-r / (2.0 - r), -1.0, 1.0))))
    return float(best) if np.isfinite(best) else float("nan")


def summary(cfg: dict, stage_info: list[dict], h: dict, *, n_particles: int, dt: float, steps: int,
            iso_stress: float | None) -> dict:
    """The summary of a protocol: its stages and, when it sheared, the measures of the first shear stage."""
    dim = cfg["dim"]
    shear_idx = [i["index"] for i in stage_info if i["kind"] == "shear"]
    s = {"experiment": cfg["experiment"], "dim": dim, "n_particles": n_particles,
         "precision": cfg["precision"], "dt_s": dt, "steps": steps, "stages": stage_info}
    if not shear_idx:
        return s
    k = shear_idx[0]
    rows = h["stage"] == k
    axis = cfg["stages"][k]["axis"]
    strain = h["strain"][rows][:, axis, axis]
    phi = h["mobilised_friction_angle_deg"][rows]
    ev = h["volumetric_strain"][rows]
    residual_from = strain.max() * (1 - cfg["output"]["residual_fraction"])
    late = strain >= residual_from
    after1 = strain >= 0.01
    # isotropic state: the last record before shearing (the end of preparation)
    before = np.nonzero(h["stage"] < k)[0]
    at0 = before[-1] if before.size else np.nonzero(rows)[0][0]
    lat = [d for d in range(dim) if d != axis]
    ipk = int(np.argmax(phi))
    ufi = h["unbalanced_force_index"][rows][after1]
    s.update({
        "isotropic_stress_pa": float(np.mean(np.diagonal(h["stress"][at0]))),
        "initial_void_ratio": float(h["void_ratio"][at0]),
        "initial_coordination_number": float(h["coordination_number"][at0]),
        "initial_coordination_number_no_rattlers": float(h["coordination_number_no_rattlers"][at0]),
        "peak_friction_angle_deg": float(phi[ipk]),
        "axial_strain_at_peak": float(strain[ipk]),
        "residual_friction_angle_deg": float(np.mean(phi[late])),
        "residual_fraction": cfg["output"]["residual_fraction"],
        "final_void_ratio": float(h["void_ratio"][rows][-1]),
        "final_coordination_number": float(h["coordination_number"][rows][-1]),
        "final_axial_strain": float(strain[-1]),
        "final_volumetric_strain": float(ev[-1]),
        "lateral_stress_mean_deviation": float(np.mean(np.abs(
            np.diagonal(h["stress"][rows], axis1=1, axis2=2)[:, lat] / iso_stress - 1.0))
            if iso_stress else float("nan")),
        "dilatancy_angle_deg": dilatancy_angle_deg(strain, ev),
        "critical_void_ratio": float(np.mean(h["void_ratio"][rows][late])),
        "max_unbalanced_force_index": float(np.max(ufi)) if ufi.size else float("nan"),
        "mean_unbalanced_force_index": float(np.mean(ufi)) if ufi.size else float("nan"),
        "strain_convention": "engineering, from the start of the shear stage, compression positive",
        "critical_void_ratio_convention": "mean void ratio over the residual part of the shear",
        "dilatancy_convention": f"max over the shear of asin(-r/(2-r)), r = d(eps_v)/d(eps_1) fitted over "
                                f"{DILATANCY_WINDOW:g} of axial strain",
    })
    return s
