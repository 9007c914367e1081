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
