"""Figures of a result file: the paper's Figs. 3–5 / 8–9 panels and rose diagrams.

``jaxdem plot RESULT.h5`` writes PNGs beside the result (or into ``--outdir``).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def plot_result(path, outdir=None) -> list[str]:
    """Draw the figures of a result; returns the PNG paths."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jaxdem.io.output import read_result
    r = read_result(path)
    h = r["history"]
    summary = r["summary"] if isinstance(r["summary"], dict) else json.loads(r["summary"])
    path = Path(path)
    outdir = Path(outdir) if outdir else path.parent
    outdir.mkdir(parents=True, exist_ok=True)
    stem = path.stem
    files = []
    if summary.get("ensemble"):
        return plot_ensemble(r, outdir / stem)
    if summary.get("calibration") == "calibrate":
        return plot_calibration(r, outdir / stem)
    if summary.get("calibration") == "evaluate":
        return []
    if summary.get("experiment") == "silo":
        return plot_silo(r, summary, outdir / stem)
    if "stage" not in h or "stress" not in h:
        fig, ax = plt.subplots(figsize=(6, 4))
        ax.plot(h["time"], h["kinetic_energy"])
        ax.set_xlabel("time (s)")
        ax.set_ylabel("kinetic energy (J)")
        f = outdir / f"{stem}_energy.png"
        fig.tight_layout()
        fig.savefig(f, dpi=120)
        plt.close(fig)
        return [str(f)]

    shear = [s for s in summary.get("stages", []) if s["kind"] in ("shear", "unload")]
    if shear:
        import tomllib
        stages = tomllib.loads(r["config"]).get("stages", [])
        idx = [s["index"] for s in shear]
        rows = np.isin(h["stage"], idx)
        axis = int(stages[idx[0]].get("axis", 0)) if len(stages) > idx[0] else 0
        # axial strain accumulated over shear + unload, from the start of shearing
        lengths = np.linalg.norm(h["cell"][rows], axis=2)[:, axis]
        eps1 = 1.0 - lengths / lengths[0]
        vol = np.abs(np.linalg.det(h["cell"][rows]))
        eps_v = 1.0 - vol / vol[0]
        s = h["stress"][rows]
        s1 = s[:, axis, axis]
        lat = [d for d in range(s.shape[1]) if d != axis]
        s3 = np.mean(np.stack([s[:, d, d] for d in lat]), axis=0)
        fig, axs = plt.subplots(2, 3, figsize=(13, 7))
        panels = [
            (s1 / s3, r"$\sigma_1/\sigma_3$"),
            (100 * eps_v, r"volumetric strain $\varepsilon_v$ (%), contraction +"),
            (h["void_ratio"][rows], "void ratio e"),
            (h["coordination_number"][rows], "coordination number Z"),
            (h["sliding_ratio"][rows], "sliding-contact ratio"),
            (h["mobilised_friction_angle_deg"][rows], r"mobilised friction angle $\varphi$ (deg)"),
        ]
        for ax, (y, label) in zip(axs.flat, panels):
            ax.plot(100 * eps1, y, lw=1.2)
            ax.set_xlabel(r"axial strain $\varepsilon_1$ (%)")
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
        axs[1, 0].plot(100 * eps1, h["coordination_number_no_rattlers"][rows], lw=1, ls="--",
                       label="without rattlers")
        title = (f"{stem}: {summary.get('experiment')} {summary.get('dim')}D, N={summary.get('n_particles')}, "
                 f"e0={summary.get('initial_void_ratio', float('nan')):.3f}, "
                 f"peak φ={summary.get('peak_friction_angle_deg', float('nan')):.1f}°")
        axs[1, 0].lines[0].set_label("with rattlers")
        axs[1, 0].legend(fontsize=8)
        fig.suptitle(title)
        fig.tight_layout()
        f = outdir / f"{stem}_curves.png"
        fig.savefig(f, dpi=120)
        plt.close(fig)
        files.append(str(f))

    roses = {k[len("rose_"):-len("_density")]: (r["fabric"][f"rose_{k[len('rose_'):-len('_density')]}_edges"],
                                                r["fabric"][k])
             for k in r.get("fabric", {}) if k.endswith("_density")}
    order = {"after_compaction": 0, "end_of_loading": 1, "after_unloading": 2}
    roses = dict(sorted(roses.items(), key=lambda kv: order.get(kv[0], 9)))
    if roses:
        polar = summary.get("dim") == 2
        fig = plt.figure(figsize=(4 * len(roses), 4))
        for k, (name, (edges, dens)) in enumerate(roses.items()):
            ax = fig.add_subplot(1, len(roses), k + 1, projection="polar" if polar else None)
            centres = 0.5 * (edges[1:] + edges[:-1])
            if polar:
                width = edges[1] - edges[0]
                ax.bar(np.concatenate([centres, centres + np.pi]), np.concatenate([dens, dens]), width=width,
                       alpha=0.7, edgecolor="k")
            else:
                ax.bar(np.degrees(centres), dens, width=np.degrees(edges[1] - edges[0]), alpha=0.7, edgecolor="k")
                ax.set_xlabel("angle to axis 1 (deg)")
                ax.set_ylabel("contacts per solid angle (normalised)")
            if polar:
                ax.set_yticklabels([])
            ax.set_title(name.replace("_", " "))
        fig.tight_layout()
        f = outdir / f"{stem}_roses.png"
        fig.savefig(f, dpi=120)
        plt.close(fig)
        files.append(str(f))
    return files


def _shear_curves(history: dict, cfg: dict, member: int):
    """(axial strain, φ, ε_v) of one member's first shear stage."""
    kinds = [s["kind"] for s in cfg["stages"]]
    k = kinds.index("shear")
    axis = cfg["stages"][k]["axis"]
    sel = (history["member"] == member) & (history["stage"] == k)
    return (history["strain"][sel][:, axis, axis], history["mobilised_friction_angle_deg"][sel],
            history["volumetric_strain"][sel])


def plot_ensemble(r: dict, stem, by: str | None = None) -> list[str]:
    """An ensemble's figures (the paper's Figs. 6 and 7): ``<stem>_curves.png``, mobilised friction
    angle and volumetric strain against axial strain, one curve per friction, the first seed,
    rotations free (solid) and blocked (dashed); ``<stem>_trends.png``, peak and residual angles,
    dilatancy angle and critical void ratio against the friction (seed means ± standard errors).
    ``by``: the member value drawn against, ``friction`` or ``rolling_friction`` (default: the one
    that varies, friction when both do)."""
    import tomllib

    import matplotlib.pyplot as plt
    summary, cfg, h = r["summary"], tomllib.loads(r["config"]), r["history"]
    members = summary["members"]
    if any(m.get("stress_path") for m in members):
        return plot_paths(r, stem)
    if by is None:
        by = "rolling_friction" if len({m["friction"] for m in members}) == 1 and \
            len({m["rolling_friction"] for m in members}) > 1 else "friction"
    sym = "μ" if by == "friction" else "μ_r"
    frictions = sorted({m[by] for m in members})
    colors = {mu: plt.cm.viridis(i / max(1, len(frictions) - 1)) for i, mu in enumerate(frictions)}
    seed0 = min(m["seed"] for m in members)

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2))
    for m in members:
        if m["seed"] != seed0:
            continue
        eps, phi, ev = _shear_curves(h, cfg, m["member"])
        ls = "--" if m["rotation_blocked"] else "-"
        label = f"{sym} = {m[by]:g}" + (" blocked" if m["rotation_blocked"] else "")
        a.plot(100 * eps, phi, ls, color=colors[m[by]], lw=1.2, label=label)
        b.plot(100 * eps, 100 * ev, ls, color=colors[m[by]], lw=1.2)
    a.set_xlabel("axial strain ε₁ (%)"), a.set_ylabel("mobilised friction angle φ (°)")
    b.set_xlabel("axial strain ε₁ (%)"), b.set_ylabel("volumetric strain ε_v (%, contraction +)")
    a.legend(fontsize=7, ncol=2)
    fig.suptitle(f"{cfg['dim']}D, {summary['n_particles']} particles, seed {seed0}: solid free rotations, "
                 f"dashed blocked (paper Fig. 6)", fontsize=10)
    fig.tight_layout()
    fig.savefig(f"{stem}_curves.png", dpi=130)

    fig, axes = plt.subplots(1, 3, figsize=(13, 4.0))
    for blocked, marker, color in ((False, "o", "tab:blue"), (True, "s", "tab:orange")):   # one colour per mode
        pts = sorted([p for p in summary["by_point"] if bool(p["rotation_blocked"]) == blocked],
                     key=lambda p: p[by])
        if not pts:
            continue
        mu = [p[by] for p in pts]
        tag = "blocked" if blocked else "free"
        for key, ax, label in (("peak_friction_angle_deg", axes[0], "peak"),
                               ("residual_friction_angle_deg", axes[0], "residual"),
                               ("dilatancy_angle_deg", axes[1], None), ("critical_void_ratio", axes[2], None)):
            y = [np.nan if p[key] is None else p[key] for p in pts]
            e = [0.0 if p[f"{key}_se"] is None else p[f"{key}_se"] for p in pts]
            ax.errorbar(mu, y, yerr=e, marker=marker, capsize=3, ls="-" if label != "residual" else ":",
                        color=color, mfc="white" if label == "residual" else color,
                        label=f"{label}, {tag}" if label else tag)
    axes[0].set_ylabel("friction angle (°)"), axes[1].set_ylabel("max dilatancy angle ψ (°)")
    axes[2].set_ylabel("critical void ratio")
    for ax in axes:
        ax.set_xlabel("inter-particle friction μ" if by == "friction" else "rolling friction μ_r")
        ax.legend(fontsize=7)
    fig.suptitle("seed means ± standard error (paper Fig. 7)", fontsize=10)
    fig.tight_layout()
    fig.savefig(f"{stem}_trends.png", dpi=130)

    plt.close("all")
    return [f"{stem}_curves.png", f"{stem}_trends.png"]


def _fold_lode(theta_deg):
    """Lode angle (0 to 60) of a direction θ of the deviatoric plane (the criteria are isotropic)."""
    return np.abs((np.asarray(theta_deg) + 60.0) % 120.0 - 60.0)


def _path_rows(h: dict, member: int, stage: int):
    sel = (h["member"] == member) & (h["stage"] == stage)
    diag = np.diagonal(h["stress"][sel], axis1=1, axis2=2)
    return sel, diag


def _deviatoric_frame(ax, radius):
    """Axes projections and labels of a deviatoric-plane plot in units of S_II/I_1."""
    for k in range(3):
        t = np.radians(120.0 * k)
        ax.plot([0, radius * np.cos(t)], [0, radius * np.sin(t)], color="0.6", lw=0.8)
        ax.text(1.04 * radius * np.cos(t), 1.04 * radius * np.sin(t), f"σ{k + 1}", ha="center", va="center",
                fontsize=9)
    ax.set_aspect("equal")
    ax.set_xlim(-1.15 * radius, 1.15 * radius), ax.set_ylim(-1.15 * radius, 1.15 * radius)
    ax.set_xticks([]), ax.set_yticks([])


def plot_paths(r: dict, stem) -> list[str]:
    """Figures of an ensemble of stress paths (paper Figs. 10-12, 18): ``<stem>_paths.png``, S_II/I_1
    and the volumetric strain against e_II, one curve per direction (first seed; thin lines the
    others); ``<stem>_plane.png``, the paths and their limit points (seed means ± standard errors)
    in the deviatoric plane with the fitted Mohr–Coulomb, Lade–Duncan and CJS criteria, and, when
    the paths start from a loaded sample, the iso-e_II curves (1, 2, 4, 8 %) of the loading
    surfaces."""
    import tomllib

    import matplotlib.pyplot as plt

    from jaxdem.measure.criteria import CRITERIA, criterion_ratio
    from jaxdem.measure.deviatoric import plane_coordinates
    summary, h = r["summary"], r["history"]
    members = [m for m in summary["members"] if m.get("stress_path")]
    dirs = sorted({round(m["stress_path"]["direction_deg"], 6) for m in members})
    colors = {d: plt.cm.twilight(i / max(1, len(dirs))) if len(dirs) > 6 else plt.cm.viridis(
        i / max(1, len(dirs) - 1)) for i, d in enumerate(dirs)}
    seed0 = min(m["seed"] for m in members)

    def label(m):
        sp = m["stress_path"]
        return f"b = {sp['b']:.3g}" if sp["direction_deg"] <= 60.0 + 1e-9 and len(dirs) <= 6 else \
            f"θ = {sp['direction_deg']:.0f}°"

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2))
    for m in members:
        sp = m["stress_path"]
        sel, _ = _path_rows(h, m["member"], sp["stage"])
        first = m["seed"] == seed0
        c = colors[round(sp["direction_deg"], 6)]
        kw = dict(color=c, lw=1.3 if first else 0.5, alpha=1.0 if first else 0.5)
        a.plot(100 * h["deviatoric_strain"][sel], h["s_ii_over_i1"][sel], label=label(m) if first else None, **kw)
        b.plot(100 * h["deviatoric_strain"][sel], 100 * h["volumetric_strain"][sel], **kw)
    a.set_xlabel("deviatoric strain e_II (%)"), a.set_ylabel("S_II / I_1")
    b.set_xlabel("deviatoric strain e_II (%)"), b.set_ylabel("volumetric strain ε_v (%, contraction +)")
    a.legend(fontsize=7, ncol=2)
    fig.suptitle(f"{summary['n_particles']} spheres, radial paths at constant mean stress: seed {seed0} bold, "
                 f"other seeds thin (paper Fig. 11)", fontsize=10)
    fig.tight_layout()
    fig.savefig(f"{stem}_paths.png", dpi=130)
    files = [f"{stem}_paths.png"]

    fig, ax = plt.subplots(figsize=(6.4, 6.4))
    radius = 0.0
    for m in members:
        sp = m["stress_path"]
        if m["seed"] != seed0:
            continue
        sel, diag = _path_rows(h, m["member"], sp["stage"])
        xy = plane_coordinates(diag) / diag.sum(axis=1)[:, None]
        radius = max(radius, float(np.max(np.hypot(xy[:, 0], xy[:, 1]))))
        ax.plot(xy[:, 0], xy[:, 1], color=colors[round(sp["direction_deg"], 6)], lw=0.8)
    pts = summary.get("limit_points") or []
    for p in pts:
        t = np.radians(p["direction_deg"])
        rr, se = p["s_ii_over_i1"], p["s_ii_over_i1_se"] or 0.0
        ax.errorbar(rr * np.cos(t), rr * np.sin(t), xerr=abs(se * np.cos(t)), yerr=abs(se * np.sin(t)),
                    fmt="o", color="k", ms=4, capsize=2, zorder=5)
    fit = summary.get("criterion_fit") or {}
    theta = np.linspace(0.0, 360.0, 721)
    for name, style in zip(CRITERIA, ("--", "-", ":")):
        if name in fit:
            rr = np.array([criterion_ratio(name, lode, fit[name]) for lode in _fold_lode(theta)])
            ax.plot(rr * np.cos(np.radians(theta)), rr * np.sin(np.radians(theta)), style, lw=1.1,
                    label=f"{name.replace('_', '-')} (rms {100 * fit[name]['rms_relative_error']:.1f} %)")
            radius = max(radius, float(rr.max()))
    levels = [0.01, 0.02, 0.04, 0.08]
    if "shear" in [st.get("kind") for st in tomllib.loads(r["config"]).get("stages", [])]:
        # loading surfaces: the stress where each path first reaches e_II = 1, 2, 4, 8 % (seed means)
        for lev, ls in zip(levels, ("-", "--", "-.", ":")):
            ring = []
            for d in dirs:
                got = []
                for m in members:
                    sp = m["stress_path"]
                    if round(sp["direction_deg"], 6) != d:
                        continue
                    sel, diag = _path_rows(h, m["member"], sp["stage"])
                    e = h["deviatoric_strain"][sel]
                    hit = np.nonzero(e >= lev)[0]
                    if hit.size:
                        got.append(plane_coordinates(diag[hit[0]]) / diag[hit[0]].sum())
                if got:
                    ring.append(np.mean(got, axis=0))
            if len(ring) > 2:
                ring = np.array(ring + ring[:1])
                ax.plot(ring[:, 0], ring[:, 1], ls, color="C3", lw=1.0, label=f"e_II = {100 * lev:g} %")
    _deviatoric_frame(ax, 1.1 * radius if radius > 0 else 0.3)
    ax.legend(fontsize=7, loc="lower left")
    ax.set_title("deviatoric plane, S_II/I_1: paths (seed %d), limit points ± SE" % seed0, fontsize=9)
    fig.tight_layout()
    fig.savefig(f"{stem}_plane.png", dpi=130)
    files.append(f"{stem}_plane.png")
    plt.close("all")
    return files


def plot_calibration(r: dict, stem) -> list[str]:
    """A calibration's iterates: each parameter, and each targeted measure ± its standard error
    with the target, against the forward runs spent (``<stem>_iterates.png``)."""
    import matplotlib.pyplot as plt
    summary, log = r["summary"], r["calibration"]
    cost = np.asarray(log["forward_equivalents"])
    theta, value, se = (np.asarray(log[k]) for k in ("theta", "value", "value_se"))
    measures = summary.get("measures") or ["peak_friction_angle_deg", "residual_friction_angle_deg"]
    targeted = [(j, m) for j, m in enumerate(measures) if m in summary["targets"]]
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    for i, name in enumerate(summary["parameters"]):
        axes[0].plot(cost, theta[:, i], "o-", label=name)
    axes[0].set_xlabel("forward runs of the ensemble")
    axes[0].set_ylabel("parameter")
    axes[0].legend(fontsize=8)
    for j, m in targeted:
        line = axes[1].errorbar(cost, value[:, j], yerr=se[:, j], fmt="o-", capsize=3,
                                label=m.replace("_friction_angle_deg", ""))
        axes[1].axhline(summary["targets"][m], color=line[0].get_color(), ls="--", lw=1, label="target")
    axes[1].set_xlabel("forward runs of the ensemble")
    axes[1].set_ylabel("angle (°) ± SE over the packings")
    axes[1].legend(fontsize=8)
    est = summary.get("estimator") or "no estimator"
    fig.suptitle(f"{summary['optimizer']} ({est}), {len(summary['seeds'])} packings: "
                 + ", ".join(f"{k} = {v:.4f}" for k, v in summary["calibrated"].items()), fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    f = Path(f"{stem}_iterates.png")
    fig.savefig(f, dpi=120)
    plt.close(fig)
    return [str(f)]



def _silo_walls(ax, silo, gate_on: bool):
    for k, (a, b) in enumerate(zip(silo["segment_start"], silo["segment_end"])):
        if k == int(silo["gate"]):
            if gate_on:
                ax.plot([a[0], b[0]], [a[1], b[1]], color="tab:red", lw=2.0, ls="--")
            continue
        ax.plot([a[0], b[0]], [a[1], b[1]], color="k", lw=2.0)


def _silo_grains(ax, position, radius, keep, color="0.75"):
    from matplotlib.collections import EllipseCollection
    d = 2.0 * radius[keep]
    ax.add_collection(EllipseCollection(d, d, np.zeros_like(d), units="xy", offsets=position[keep],
                                        offset_transform=ax.transData, facecolors=color, edgecolors="0.5",
                                        linewidths=0.2))


def _force_chains(ax, position, contacts, keep):
    """Strokes between contacting centres, width ∝ |F_n| (compression black, liquid-bridge tension blue)."""
    from matplotlib.collections import LineCollection
    i, j, f = contacts["i"], contacts["j"], contacts["normal_force"]
    ok = keep[i] & keep[j]
    if not ok.any():
        return
    i, j, f = i[ok], j[ok], f[ok]
    scale = np.max(np.abs(f))
    segs = np.stack([position[i], position[j]], axis=1)
    comp = f > 0
    for sel, color in ((comp, "k"), (~comp, "tab:blue")):
        if sel.any():
            ax.add_collection(LineCollection(segs[sel], linewidths=0.2 + 3.0 * np.abs(f[sel]) / scale,
                                             colors=color))


def plot_silo(r: dict, summary: dict, stem) -> list[str]:
    """Figures of a silo discharge: the packing at the gate's opening, the flow (force chains and
    the velocity field) and the end (Figs. 20–23), the discharged mass against time, and an
    animation of the discharge (GIF)."""
    import matplotlib.pyplot as plt
    from matplotlib import animation

    silo, h, fr = r["silo"], r["history"], r["frames"]
    radius = np.asarray(r["final"]["radius"])
    exit_level = float(silo["exit_level"])
    width, y_o = float(silo["width"]), float(silo["y_orifice"])
    t_open = float(h["time"][np.flatnonzero(h["stage"] == 1)[0]]) - float(h["time_since_opening"][
        np.flatnonzero(h["stage"] == 1)[0]])
    k_open = max(int(np.searchsorted(fr["time"], t_open, side="right") - 1), 0)
    # down to the packing at the gate's opening, and a little room above it
    top = max(float(np.max(fr["position"][k_open][:, 1] + radius)), y_o + 0.2 * width) + 0.1 * width
    files = []
    case = (f"b/D0 = {summary['opening_ratio']:g}, w = {100 * summary['water_content']:.2f} %, "
            f"N = {summary['n_particles']}: {summary['outcome']}")

    fig, axes = plt.subplots(1, 3, figsize=(13, 6.5), sharey=True)
    snap = r["snapshot"]
    final = r["final"]
    panels = [("gate opening, t = 0", fr["position"][k_open], None, None, True),
              (f"{summary.get('snapshot', '')}, t = {float(snap['time']) - t_open:.2f} s", snap["position"],
               {k[8:]: snap[k] for k in snap if k.startswith("contact_")}, snap["velocity"], False),
              (f"end, t = {summary['discharge_time_s']:.2f} s", final["position"], r.get("final_contacts"),
               None, False)]
    vf = r["velocity_field"]
    for ax, (title, pos, contacts, vel, gate) in zip(axes, panels):
        pos = np.asarray(pos, float)
        keep = pos[:, 1] >= exit_level
        _silo_grains(ax, pos, radius, keep, "0.85" if contacts else "0.7")
        if contacts:
            _force_chains(ax, pos, contacts, keep)
        if vel is not None:
            xc = 0.5 * (vf["x_edges"][1:] + vf["x_edges"][:-1])
            yc = 0.5 * (vf["y_edges"][1:] + vf["y_edges"][:-1])
            X, Y = np.meshgrid(xc, yc, indexing="ij")
            # one bin (2 D0) of arrow per sqrt(g D0) of velocity, the same scale in every figure
            d0 = float(summary["mean_diameter_m"])
            v_ref = (9.81 * d0) ** 0.5
            q = ax.quiver(X, Y, vf["vx"], vf["vy"], color="tab:orange", angles="xy", scale_units="xy",
                          scale=v_ref / (2.0 * d0), width=0.004)
            ax.quiverkey(q, 0.75, 0.97, 2.0 * v_ref, f"{2.0 * v_ref:.2f} m/s", labelpos="W", fontproperties={"size": 8})
        _silo_walls(ax, silo, gate)
        ax.set_xlim(-0.05 * width, 1.05 * width)
        ax.set_ylim(y_o - 0.1 * width, top)
        ax.set_aspect("equal")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("x (m)")
    axes[0].set_ylabel("y (m)")
    fig.suptitle(f"{Path(stem).name}: {case} (strokes ∝ normal force; arrows: mean velocity)", fontsize=10)
    fig.tight_layout()
    f = f"{stem}_silo.png"
    fig.savefig(f, dpi=130)
    plt.close(fig)
    files.append(f)

    sel = h["stage"] == 1
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.8))
    t = h["time_since_opening"][sel]
    m = h["discharged_mass_per_m"][sel]
    a1.plot(t, m, label="discharged mass")
    rate = summary.get("mass_flow_rate")
    if rate is not None and np.isfinite(rate):
        lo, hi = 0.2 * m[-1], 0.8 * m[-1]
        w = (m >= lo) & (m <= hi)
        tm, mm = t[w].mean(), m[w].mean()
        a1.plot(t[w], mm + rate * (t[w] - tm), "k--", label=f"steady part: W = {rate:.3g} kg/(s m)")
    a1.set_xlabel("time since the gate opened (s)")
    a1.set_ylabel("discharged mass (kg per m of thickness)")
    a1.legend(fontsize=8)
    ke = np.asarray(h["kinetic_energy"], float)
    floor = 1e-9 * float(np.max(ke)) if np.max(ke) > 0 else 1e-30
    a2.semilogy(h["time"], np.maximum(ke, floor))
    a2.set_ylim(bottom=0.5 * floor)
    a2.axvline(t_open, color="tab:red", ls="--", lw=0.8, label="gate opens")
    a2.set_xlabel("time (s)")
    a2.set_ylabel("kinetic energy (J)")
    a2.legend(fontsize=8)
    fig.suptitle(f"{Path(stem).name}: {case}", fontsize=10)
    fig.tight_layout()
    f = f"{stem}_discharge.png"
    fig.savefig(f, dpi=120)
    plt.close(fig)
    files.append(f)

    fig, ax = plt.subplots(figsize=(4.5, 6.5))
    frames = np.asarray(fr["position"], float)
    times = np.asarray(fr["time"])

    def draw(k):
        ax.clear()
        keep = frames[k][:, 1] >= exit_level
        _silo_grains(ax, frames[k], radius, keep)
        _silo_walls(ax, silo, times[k] < t_open)
        ax.set_xlim(-0.05 * width, 1.05 * width)
        ax.set_ylim(y_o - 0.1 * width, top)
        ax.set_aspect("equal")
        ax.set_axis_off()
        ax.set_title(f"t = {times[k] - t_open:+.2f} s, {int(np.sum(~keep))} out", fontsize=9)

    anim = animation.FuncAnimation(fig, draw, frames=len(frames))
    f = f"{stem}_discharge.gif"
    anim.save(f, writer=animation.PillowWriter(fps=10), dpi=70)
    plt.close(fig)
    files.append(f)
    return files
