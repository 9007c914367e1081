"""The local-friction study (reference paper §3.2, Figs. 6-7) from an ensemble's result file.

    .venv/bin/python -m jaxdem run configs/friction_sweep_2d.toml --out experiments/results/friction_sweep_2d.h5
    .venv/bin/python experiments/friction_study.py experiments/results/friction_sweep_2d.h5

Writes beside the result file the figures of :func:`jaxdem.plot.plot_ensemble` (the paper's
Figs. 6 and 7, as ``jaxdem plot`` does) and ``<name>.md`` (the ``by_point`` table of the summary). Only what the run measured is drawn:
the literature values of the paper's Fig. 7 are a figure without numbers in the paper's text,
so its qualitative statements are listed under the table instead.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

PAPER = ("Paper (§3.2): the peak angle rises with the friction, non-linearly; the residual (constant-volume) "
         "angles come together; the critical void ratio and the dilatancy grow with the friction; blocking "
         "rotations strongly raises the peak and residual strength and the dilatancy slope.")


def table(summary: dict) -> str:
    cols = [("friction", "μ", "{:.1f}"), ("rotation_blocked", "rotations", None),
            ("peak_friction_angle_deg", "φ_peak (°)", "{:.2f}"), ("residual_friction_angle_deg", "φ_res (°)", "{:.2f}"),
            ("dilatancy_angle_deg", "ψ_max (°)", "{:.2f}"), ("critical_void_ratio", "e_crit", "{:.4f}"),
            ("mean_unbalanced_force_index", "mean UFI", "{:.4f}")]
    lines = ["| " + " | ".join(c[1] for c in cols) + " | seeds |", "|" + "---|" * (len(cols) + 1)]
    for p in summary["by_point"]:
        cells = []
        for key, _, fmt in cols:
            if key == "rotation_blocked":
                cells.append("blocked" if p[key] else "free")
                continue
            v, se = p.get(key), p.get(f"{key}_se")
            if v is None:
                cells.append("–")
            elif key == "friction":
                cells.append(fmt.format(v))
            else:
                cells.append(fmt.format(v) + ("" if se is None else " ± " + fmt.format(se)))
        lines.append("| " + " | ".join(cells) + f" | {p['n']} |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("result", type=Path)
    args = ap.parse_args(argv)
    import matplotlib
    matplotlib.use("Agg")
    from jaxdem.io.output import read_result
    from jaxdem.plot import plot_ensemble

    res = read_result(args.result)
    summary = res["summary"]
    stem = args.result.with_suffix("")
    stem = args.result.with_suffix("")
    for f in plot_ensemble(res, stem):
        print("wrote", f)
    v = summary.get("versions", {})
    text = (f"# {args.result.name}\n\nCommand: `.venv/bin/python -m jaxdem run <config> --out {args.result}` then "
            f"`.venv/bin/python experiments/friction_study.py {args.result}`.\n\n"
            f"{summary['n_members']} members of {summary['n_particles']} particles, one batched program: wall "
            f"{summary['wall_time_s']:.0f} s; commit {v.get('commit')} (dirty: {v.get('dirty')}), jax "
            f"{v.get('jax')}, {v.get('device')}.\n\n" + table(summary) + "\n\n" + PAPER + "\n")
    Path(f"{stem}.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
