"""The local-friction study (reference paper §3.2, Figs. 6-7) from an ensemble's result file.

    .venv/bin/python -m jaxdem run configs/friction_sweep_2d.toml --out out/friction_sweep_2d.h5
    .venv/bin/python experiments/friction_study.py out/friction_sweep_2d.h5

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


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("result", type=Path)
    ap.add_argument("--by", default="friction", choices=("friction", "rolling_friction"),
                    help="the value the table and figures are drawn against")
    args = ap.parse_args(argv)
    import matplotlib
    matplotlib.use("Agg")
    from jaxdem.io.output import read_result
    from jaxdem.plot import plot_ensemble
    sys.path.insert(0, str(ROOT / "experiments"))
    from docs_tables import sweep_points

    res = read_result(args.result)
    summary = res["summary"]
    stem = args.result.with_suffix("")
    for f in plot_ensemble(res, stem, by=args.by):
        print("wrote", f)
    v = summary.get("versions", {})
    text = (f"# {args.result.name}\n\nCommand: `.venv/bin/python -m jaxdem run <config> --out {args.result}` then "
            f"`.venv/bin/python experiments/friction_study.py {args.result}`.\n\n"
            f"{summary['n_members']} members of {summary['n_particles']} particles, one batched program: "
            f"{summary.get('stages_wall_time_s', summary['wall_time_s']):.0f} s of wall time over its stages "
            f"(every session of a resumed run); commit {v.get('commit')} (dirty: {v.get('dirty')}), jax "
            f"{v.get('jax')}, {v.get('device')}.\n\n" + sweep_points(summary, args.by) + ("\n\n" + PAPER if args.by == "friction" else "")
            + "\n")
    Path(f"{stem}.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
