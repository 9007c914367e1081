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

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def limit_table(summary: dict) -> str:
    """The limit points and the criterion fits of a true-triaxial ensemble, as Markdown."""
    def pm(x, se, scale=1.0, d=3):
        return f"{x * scale:.{d}f}" + ("" if se is None else f" ± {se * scale:.{d}f}")

    rows = ["| b | n | S_II/I_1 at the limit | Lode angle (°) | p (kPa) | σ_I, σ_II, σ_III (kPa) | max b dev. | "
            "max p dev. | mean / max UFI |", "|---|---|---|---|---|---|---|---|---|"]
    for p in sorted(summary["limit_points"], key=lambda p: p["direction_deg"]):
        s = ", ".join(f"{x / 1e3:.1f}" for x in p["principal_stresses_pa"])
        rows.append(f"| {p['path_b']:g} | {p['n']} | {pm(p['s_ii_over_i1'], p['s_ii_over_i1_se'])} | "
                    f"{pm(p['lode_angle_deg'], p['lode_angle_deg_se'], d=1)} | "
                    f"{pm(p['mean_stress_pa'], p['mean_stress_pa_se'], 1e-3, 1)} | {s} | {p['b_max_deviation']:.3f} | "
                    f"{100 * p['mean_stress_max_deviation']:.1f} % | {100 * p['mean_unbalanced_force_index']:.2f} / "
                    f"{100 * p['max_unbalanced_force_index']:.2f} % |")
    fit = summary.get("criterion_fit", {})
    names = {"mohr_coulomb": "Mohr–Coulomb", "lade_duncan": "Lade–Duncan", "cjs": "CJS"}
    params = {"mohr_coulomb": lambda f: f"φ = {f['phi_deg']:.2f}°", "lade_duncan": lambda f: f"k₁ = {f['k1']:.2f}",
              "cjs": lambda f: f"R_c = {f['r_c']:.4f}, γ = {f['gamma']:.3f}"}
    rows += ["", "| criterion | fitted parameters | rms error of S_II/I_1 | largest error |", "|---|---|---|---|"]
    for k, f in fit.items():
        rows.append(f"| {names[k]} | {params[k](f)} | {100 * f['rms_relative_error']:.2f} % | "
                    f"{100 * f['max_relative_error']:.2f} % |")
    return "\n".join(rows)


def _curves(res: dict, member: dict):
    h = res["history"]
    sp = member["stress_path"]
    sel = (h["member"] == member["member"]) & (h["stage"] == sp["stage"])
    return 100 * h["deviatoric_strain"][sel], h["s_ii_over_i1"][sel], 100 * h["volumetric_strain"][sel]


def induced_vs_virgin(virgin: dict, induced: dict, out: Path) -> str:
    """Figs. 15-17: for b = 0, 1 and 0.5, each direction of the induced-anisotropy ensemble (seed means
    of the curves are not taken: the first seed is drawn) against the virgin path of the same b."""
    import matplotlib.pyplot as plt

    from jaxdem.measure.deviatoric import b_value, path_direction
    seed = min(m["seed"] for m in induced["summary"]["members"])
    fig, axes = plt.subplots(2, 3, figsize=(14, 7.5), sharex=True)
    for col, b in enumerate((0.0, 1.0, 0.5)):
        a, v = axes[0, col], axes[1, col]
        for m in virgin["summary"]["members"]:
            if m["seed"] == seed and abs(m["stress_path"]["b"] - b) < 1e-9:
                e, r, ev = _curves(virgin, m)
                a.plot(e, r, "k", lw=2.0, label="virgin")
                v.plot(e, ev, "k", lw=2.0)
        for m in induced["summary"]["members"]:
            theta = m["stress_path"]["direction_deg"]
            if m["seed"] != seed or abs(float(b_value(path_direction(theta))) - b) > 1e-9:
                continue
            e, r, ev = _curves(induced, m)
            a.plot(e, r, lw=1.2, label=f"from B, θ = {theta:.0f}°")
            v.plot(e, ev, lw=1.2)
        a.set_title(f"b = {b:g}"), a.set_ylabel("S_II / I_1"), a.legend(fontsize=7)
        v.set_xlabel("deviatoric strain e_II (%)"), v.set_ylabel("volumetric strain ε_v (%, contraction +)")
    fig.suptitle(f"induced anisotropy (compression along axis 1 to ε₁ = 10 %, unloaded) against virgin paths, "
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
