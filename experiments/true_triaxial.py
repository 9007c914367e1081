"""True-triaxial paths and induced anisotropy (reference paper §4.2, Figs. 10-18) from ensemble result files.

    .venv/bin/python -m jaxdem run configs/true_triaxial_3d.toml --out out/true_triaxial_3d.h5
    .venv/bin/python -m jaxdem run configs/induced_anisotropy_3d.toml --out out/induced_anisotropy_3d.h5
    .venv/bin/python experiments/true_triaxial.py out/true_triaxial_3d.h5 [--induced out/induced_anisotropy_3d.h5]

Writes beside the first file the figures of :func:`jaxdem.plot.plot_paths` (Figs. 10-12: the
curves against e_II, the paths, limit points and fitted criteria in the deviatoric plane) and
``<name>.md``, the limit points (seed means ± standard errors), the criteria fitted to them with
their errors, and how well each path held its b and its mean stress. With ``--induced``, also the
induced-anisotropy figures (Fig. 18, the loading surfaces, from ``jaxdem.plot``) and
``<induced>_vs_virgin.png`` (Figs. 15-17: for b = 0, 1 and 0.5, every direction from the unloaded
sample against the virgin path of the same b).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _curves(res: dict, member: dict):
    """e_II (%), S_II/I_1, ε_v (%) and the fabric tensor's deviatoric norm along a member's path."""
    from jaxdem.measure.conventions import deviatoric_invariants
    h = res["history"]
    sp = member["stress_path"]
    sel = (h["member"] == member["member"]) & (h["stage"] == sp["stage"])
    fabric = np.asarray(deviatoric_invariants(h["fabric"][sel])[1])
    return 100 * h["deviatoric_strain"][sel], h["s_ii_over_i1"][sel], 100 * h["volumetric_strain"][sel], fabric


def induced_vs_virgin(virgin: dict, induced: dict, out: Path) -> str:
    """Figs. 15-17: for b = 0, 1 and 0.5, each direction of the induced-anisotropy ensemble (seed means
    of the curves are not taken: the first seed is drawn) against the virgin path of the same b."""
    import matplotlib.pyplot as plt

    from jaxdem.measure.deviatoric import b_value, path_direction
    seed = min(m["seed"] for m in induced["summary"]["members"])
    fig, axes = plt.subplots(3, 3, figsize=(14, 10), sharex=True)
    for col, b in enumerate((0.0, 1.0, 0.5)):
        a, v, f = axes[0, col], axes[1, col], axes[2, col]
        for m in virgin["summary"]["members"]:
            if m["seed"] == seed and abs(m["stress_path"]["b"] - b) < 1e-9:
                e, r, ev, fab = _curves(virgin, m)
                a.plot(e, r, "k", lw=2.0, label="virgin")
                v.plot(e, ev, "k", lw=2.0)
                f.plot(e, fab, "k", lw=2.0)
        for m in induced["summary"]["members"]:
            theta = m["stress_path"]["direction_deg"]
            if m["seed"] != seed or abs(float(b_value(path_direction(theta))) - b) > 1e-9:
                continue
            e, r, ev, fab = _curves(induced, m)
            a.plot(e, r, lw=1.2, label=f"from B, θ = {theta:.0f}°")
            v.plot(e, ev, lw=1.2)
            f.plot(e, fab, lw=1.2)
        a.set_title(f"b = {b:g}"), a.set_ylabel("S_II / I_1"), a.legend(fontsize=7)
        v.set_ylabel("volumetric strain ε_v (%, contraction +)")
        f.set_xlabel("deviatoric strain e_II (%)"), f.set_ylabel("fabric anisotropy (deviatoric norm of F)")
    fig.suptitle(f"induced anisotropy (compression along axis 0, the paper's direction 1, to ε₁ = 10 %, unloaded) "
                 f"against virgin paths, "
                 f"seed {seed} (paper Figs. 15-17)", fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=130)
    plt.close(fig)
    return str(out)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("result", type=Path, help="the result of configs/true_triaxial_3d.toml")
    ap.add_argument("--induced", type=Path, help="the result of configs/induced_anisotropy_3d.toml")
    args = ap.parse_args(argv)
    import matplotlib
    matplotlib.use("Agg")
    from jaxdem.io.output import read_result
    from jaxdem.plot import plot_paths
    sys.path.insert(0, str(ROOT / "experiments"))
    from docs_tables import limit_table

    res = read_result(args.result)
    summary = res["summary"]
    stem = args.result.with_suffix("")
    for f in plot_paths(res, stem):
        print("wrote", f)
    v = summary.get("versions", {})
    text = (f"# {args.result.name}\n\nCommand: `.venv/bin/python -m jaxdem run configs/true_triaxial_3d.toml --out "
            f"{args.result}` then `.venv/bin/python experiments/true_triaxial.py {args.result}`.\n\n"
            f"{summary['n_members']} members of {summary['n_particles']} spheres, one batched program: wall "
            f"{summary['wall_time_s']:.0f} s; commit {v.get('commit')} (dirty: {v.get('dirty')}), jax "
            f"{v.get('jax')}, {v.get('device')}.\n\n" + limit_table(summary) + "\n")
    if args.induced is not None:
        ind = read_result(args.induced)
        for f in plot_paths(ind, args.induced.with_suffix("")):
            print("wrote", f)
        print("wrote", induced_vs_virgin(res, ind, Path(f"{args.induced.with_suffix('')}_vs_virgin.png")))
    Path(f"{stem}.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
