"""A protocol's records as ``/history`` and its summary (peak and residual strength, the preparation's state).

Conventions (SPEC §4): stresses and strains compression positive; strains are
engineering strains from the start of each stage; φ = asin((σ1 − σ3)/(σ1 + σ3)); the
residual value is the mean over the last ``output.residual_fraction`` of the axial strain.
"""
from __future__ import annotations

import math

import numpy as np

from jaxdem.measure.conventions import deviatoric_invariants, mobilised_friction_angle_deg
from jaxdem.lab.stages import path_direction_deg
from jaxdem.measure.deviatoric import b_value, direction_deg, lode_angle_deg, path_direction, stress_ratio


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
    # the invariants of the true-triaxial plots: S_II / I_1 of the stress, e_II of the stage's strain
    i1, s_ii = (np.asarray(x) for x in deviatoric_invariants(h["stress"]))
    h["s_ii_over_i1"] = s_ii / np.where(i1 > 0, i1, np.inf)
    h["deviatoric_strain"] = np.asarray(deviatoric_invariants(h["strain"])[1])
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


#: Deviatoric strain e_II after which a stress path's b, mean stress and unbalanced-force index are judged.
PATH_SETTLED_STRAIN = 0.01

#: Window of e_II over which a path's stresses are averaged before its limit point (their largest S_II/I_1)
#: is taken: the record-to-record fluctuation of a 1000-sphere sample's stress would otherwise bias the
#: largest value upwards.
LIMIT_WINDOW = 0.005


def window_mean(x, values, window: float):
    """Mean of ``values`` (rows) over the records whose ``x`` lies within ``window``/2 of each record's
    (``x`` non-decreasing along the rows, as e_II along a path)."""
    x = np.maximum.accumulate(np.asarray(x, float))
    v = np.asarray(values, float)
    c = np.concatenate([np.zeros((1,) + v.shape[1:]), np.cumsum(v, axis=0)])
    lo = np.searchsorted(x, x - window / 2, side="left")
    hi = np.searchsorted(x, x + window / 2, side="right")
    n = (hi - lo).reshape((-1,) + (1,) * (v.ndim - 1))
    return (c[hi] - c[lo]) / n


def path_summary(cfg: dict, h: dict, k: int, iso_stress: float | None = None) -> dict:
    """Measures of stress-path stage ``k``: how well it held its direction and mean stress (after
    e_II = :data:`PATH_SETTLED_STRAIN`; per record, and ``*_smoothed`` for the stresses averaged over
    :data:`LIMIT_WINDOW` of e_II), its limit point (the largest S_II/I_1 of the stresses averaged
    over :data:`LIMIT_WINDOW` of e_II), its residual S_II/I_1 (mean over the last
    ``output.residual_fraction`` of e_II) and its unbalanced-force index."""
    st = cfg["stages"][k]
    rows = h["stage"] == k
    theta = path_direction_deg(st)
    p_target = st["target_stress"] if st.get("target_stress") is not None else iso_stress
    diag = np.diagonal(h["stress"][rows], axis1=1, axis2=2)       # principal stresses, cell-axis order
    e_ii, ratio = h["deviatoric_strain"][rows], h["s_ii_over_i1"][rows]
    p = diag.mean(axis=1)
    p0 = p_target if p_target is not None else float(p[0])
    settled = e_ii >= PATH_SETTLED_STRAIN
    b_path = round(float(b_value(path_direction(theta))), 12)
    b = b_value(diag)
    turn = (direction_deg(diag) - theta + 180.0) % 360.0 - 180.0
    # the stresses averaged over LIMIT_WINDOW of e_II: the path as the servo holds it, without the
    # record-to-record fluctuation of a small sample's stress (and its sudden rearrangements)
    smooth = window_mean(e_ii, diag, LIMIT_WINDOW)
    b_s = b_value(smooth)
    ipk = int(np.argmax(stress_ratio(smooth)))
    late = e_ii >= e_ii.max() * (1 - cfg["output"]["residual_fraction"])
    ufi = h["unbalanced_force_index"][rows][settled]
    sel = settled if settled.any() else np.ones_like(settled)
    return {
        "stage": k, "direction_deg": float(theta), "b": b_path, "mean_stress_target_pa": float(p0),
        "b_mean": float(np.nanmean(b[sel])), "b_max_deviation": float(np.nanmax(np.abs(b[sel] - b_path))),
        "direction_max_deviation_deg": float(np.max(np.abs(turn[sel]))),
        "mean_stress_max_deviation": float(np.max(np.abs(p[sel] / p0 - 1.0))),
        "mean_stress_mean_deviation": float(np.mean(np.abs(p[sel] / p0 - 1.0))),
        "b_max_deviation_smoothed": float(np.nanmax(np.abs(b_s[sel] - b_path))),
        "mean_stress_max_deviation_smoothed": float(np.max(np.abs(smooth[sel].mean(axis=1) / p0 - 1.0))),
        "limit_point": {
            "b": float(b_value(smooth[ipk])), "direction_deg": float(direction_deg(smooth[ipk])),
            "lode_angle_deg": float(lode_angle_deg(smooth[ipk])), "mean_stress_pa": float(smooth[ipk].mean()),
            "s_ii_over_i1": float(stress_ratio(smooth[ipk])), "principal_stresses_pa": [float(x) for x in smooth[ipk]],
            "deviatoric_strain": float(e_ii[ipk]),
            "friction_angle_deg": float(mobilised_friction_angle_deg(np.diag(smooth[ipk]))),
            "window": LIMIT_WINDOW},
        "residual_s_ii_over_i1": float(np.mean(ratio[late])),
        "final_deviatoric_strain": float(e_ii[-1]),
        "final_volumetric_strain": float(h["volumetric_strain"][rows][-1]),
        "mean_unbalanced_force_index": float(np.mean(ufi)) if ufi.size else float("nan"),
        "max_unbalanced_force_index": float(np.max(ufi)) if ufi.size else float("nan"),
        "settled_from_deviatoric_strain": PATH_SETTLED_STRAIN,
        "conventions": "principal stresses compression positive in cell-axis order; e_II of the engineering "
                       "strains from the stage start; direction in the deviatoric plane from axis 0 towards axis 1",
    }


#: A shear whose lateral stress falls below this fraction of the confining stress, if only for one
#: record, has lost its confinement (``confinement_lost`` in the summary): a collapse faster than the
#: servo's bound (``servo.max_strain_rate``) can follow, after which the mobilised friction angle
#: climbs towards 90° and measures the servo, not the material.
CONFINEMENT_LOST = 0.5


def summary(cfg: dict, stage_info: list[dict], h: dict, *, n_particles: int, dt: float, steps: int,
            iso_stress: float | None) -> dict:
    """The summary of a protocol: its stages and, when it sheared, the measures of the first shear stage
    (and of its first stress path, under ``stress_path``)."""
    dim = cfg["dim"]
    shear_idx = [i["index"] for i in stage_info if i["kind"] == "shear"]
    path_idx = [i["index"] for i in stage_info if i["kind"] == "stress_path"]
    s = {"experiment": cfg["experiment"], "dim": dim, "n_particles": n_particles,
         "precision": cfg["precision"], "dt_s": dt, "steps": steps, "stages": stage_info}
    if path_idx and h and np.any(h["stage"] == path_idx[0]):
        s["stress_path"] = path_summary(cfg, h, path_idx[0], iso_stress)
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
    lateral = np.diagonal(h["stress"][rows], axis1=1, axis2=2)[:, lat]
    confining = iso_stress if iso_stress else float(np.mean(lateral[0]))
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
        "lateral_stress_mean_deviation": float(np.mean(np.abs(lateral / iso_stress - 1.0))
                                               if iso_stress else float("nan")),
        "lateral_stress_min_ratio": float(np.min(lateral) / confining),
        "confinement_lost": bool(np.min(lateral) < CONFINEMENT_LOST * confining),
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
