"""The README and docs/ against the committed result files (no simulation runs here).

(a) every path under experiments/results/ cited in README.md or docs/*.md exists;
(b) every number of the Table I/II rows in README.md and docs/laboratory.md equals the value in
    the HDF5 summary of that test, rounded as printed (the column layout is spelled out here,
    independently of experiments/docs_tables.py);
(c) README.md has at most 250 lines and its first two code blocks are the main job and the
    test command, the second identical to the last command line of .ci/run;
(d) no file says "session";
(e) every table block printed by experiments/docs_tables.py appears unchanged in its file.
"""
from __future__ import annotations

import glob
import json
import re
import sys
from pathlib import Path

import h5py
import pytest

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "results"
sys.path.insert(0, str(ROOT / "experiments"))

import docs_tables  # noqa: E402
import reproduce_tables  # noqa: E402

README = ROOT / "README.md"
LABORATORY = ROOT / "docs" / "laboratory.md"
DOCS = [README, *sorted((ROOT / "docs").glob("*.md"))]
LAB = ["biaxial_2d_dense", "biaxial_2d_loose", "triaxial_3d_dense", "triaxial_3d_loose"]

MAIN_JOB = ("python3 -m venv .venv && .venv/bin/pip install -e . && "
            ".venv/bin/jaxdem run configs/quickstart.toml")
TESTS = ('python3 -m venv .venv && .venv/bin/pip install -q -e ".[test]" && '
         ".venv/bin/python -m pytest -q")

NUMBER = re.compile(r"-?[0-9]+(?:\.[0-9]+)?")
PAPER = "paper"
# The numbers of a README results row: (summary key or PAPER key, scale, decimals) of the "ours" cell,
# then of the "paper" cell.
README_OURS = [("initial_void_ratio", 1, 3), ("initial_coordination_number", 1, 3),
               ("isotropic_stress_pa", 1e-3, 1), ("peak_friction_angle_deg", 1, 1),
               ("residual_friction_angle_deg", 1, 1)]
README_PAPER = [("initial_void_ratio", 1, 3), ("initial_coordination_number", 1, 3),
                ("isotropic_stress_pa", 1e-3, 0)]
# The numbers of a full Table I/II row of docs/laboratory.md, after the test name, in order.
LAB_ROW = [("isotropic_stress_pa", 1e-3, 1), (PAPER, "isotropic_stress_pa", 1e-3, 0),
           ("initial_void_ratio", 1, 3), (PAPER, "initial_void_ratio", 1, 3),
           ("initial_coordination_number", 1, 3), (PAPER, "initial_coordination_number", 1, 3),
           ("initial_coordination_number_no_rattlers", 1, 3),
           ("peak_friction_angle_deg", 1, 1), ("residual_friction_angle_deg", 1, 1),
           ("axial_strain_at_peak", 1, 3), ("final_void_ratio", 1, 3),
           ("max_unbalanced_force_index", 1, 3), ("wall_time_s", 1, 0)]
LAB_HEADER = "| test | isotropic stress (kPa) ours / paper | e0 ours / paper |"


def h5_summary(name: str) -> dict:
    with h5py.File(RESULTS / f"{name}.h5", "r") as f:
        s = f.attrs["summary"]
    return json.loads(s.decode() if isinstance(s, bytes) else s)


def cells(line: str) -> list[str]:
    return [c.strip() for c in line.strip().strip("|").split("|")]


def decimals(token: str) -> int:
    return len(token.split(".")[1]) if "." in token else 0


def check_numbers(where: str, tokens: list[str], expected: list[tuple[str, float, int]]) -> None:
    assert len(tokens) == len(expected), f"{where}: numbers {tokens}, expected {[e[0] for e in expected]}"
    for tok, (what, value, dec) in zip(tokens, expected):
        assert decimals(tok) == dec, f"{where}: {what} printed as {tok}, expected {dec} decimals"
        assert float(tok) == round(value, dec), f"{where}: {what} printed as {tok}, the result file gives {value!r}"


def test_paper_values_are_the_paper_tables():
    assert docs_tables.PAPER == reproduce_tables.PAPER


# (a) -----------------------------------------------------------------------------------------

LINK = re.compile(r"\]\(([^)\s]+)\)")
CITED = re.compile(r"(?:\.\./)*experiments/results/[^\s`)\]\"'<>|]*")


def _expand(path: str) -> list[str]:
    m = re.search(r"\{([^}]*)\}", path)
    if not m:
        return [path]
    return [q for alt in m.group(1).split(",") for q in _expand(path[:m.start()] + alt + path[m.end():])]


def cited_paths(doc: Path) -> list[tuple[str, Path]]:
    """(as written, resolved) for every experiments/results/ path a file cites."""
    text = doc.read_text()
    out = []
    for target in LINK.findall(text):  # links and images resolve against the file's folder
        if "experiments/results/" in target:
            out.append((target, (doc.parent / target.split("#")[0]).resolve()))
    for token in CITED.findall(LINK.sub("]()", text)):  # backticked or bare paths: from the repository root
        token = token.rstrip(".,;:")
        out.append((token, ROOT / re.sub(r"^(\.\./)+", "", token)))
    return out


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_cited_result_files_exist(doc):
    missing = []
    for written, path in cited_paths(doc):
        for q in _expand(str(path)):
            # a file, a folder, a glob pattern, or an output stem (`--out experiments/results/peers`)
            if not (Path(q).exists() or glob.glob(q) or ("*" not in q and glob.glob(glob.escape(q) + ".*"))):
                missing.append(written)
    assert not missing, f"{doc.name} cites missing result files: {missing}"


def test_the_docs_cite_result_files():
    written = {w for doc in (README, LABORATORY, ROOT / "docs" / "performance.md", ROOT / "docs" / "validation.md")
               for w, _ in cited_paths(doc)}
    assert len(written) > 30, written
    assert "experiments/results/biaxial_2d_dense_curves.png" in written


# (b) -----------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", LAB)
def test_readme_table_row_matches_the_result_file(name):
    s, paper = h5_summary(name), reproduce_tables.PAPER[name]
    rows = [line for line in README.read_text().splitlines()
            if line.startswith("|") and f"`jaxdem run configs/{name}.toml`" in line]
    assert len(rows) == 1, f"README.md: {len(rows)} result rows for {name}"
    c = cells(rows[0])
    check_numbers(f"README.md, {name}, ours", NUMBER.findall(c[2]),
                  [(k, s[k] * scale, d) for k, scale, d in README_OURS])
    check_numbers(f"README.md, {name}, paper", NUMBER.findall(c[3]),
                  [("paper " + k, paper[k] * scale, d) for k, scale, d in README_PAPER])


def laboratory_rows() -> dict[str, str]:
    lines = LABORATORY.read_text().splitlines()
    rows = {}
    for i, line in enumerate(lines):
        if line.startswith(LAB_HEADER):
            for row in lines[i + 2:]:
                if not row.startswith("|"):
                    break
                name = cells(row)[0]
                assert name not in rows, f"docs/laboratory.md: two Table rows for {name}"
                rows[name] = row
    return rows


@pytest.mark.parametrize("name", LAB)
def test_laboratory_table_row_matches_the_result_file(name):
    s, paper = h5_summary(name), reproduce_tables.PAPER[name]
    rows = laboratory_rows()
    assert name in rows, f"docs/laboratory.md has no Table I/II row for {name}"
    expected = [(f"paper {e[1]}", paper[e[1]] * e[2], e[3]) if e[0] == PAPER else (e[0], s[e[0]] * e[1], e[2])
                for e in LAB_ROW]
    check_numbers(f"docs/laboratory.md, {name}", [t for c in cells(rows[name])[1:] for t in NUMBER.findall(c)],
                  expected)


@pytest.mark.parametrize("name", LAB + [n + "_half_rate" for n in LAB if n.endswith("dense")])
def test_table_results_record_a_clean_commit(name):
    """The Table I/II result files were written by committed code: a commit, and no tracked file
    differing from it."""
    v = h5_summary(name)["versions"]
    assert v.get("commit") and len(v["commit"]) == 40, v
    assert v.get("dirty") is False, f"{name}.h5 was written from a working tree with uncommitted changes"


def test_laboratory_has_exactly_the_four_table_rows():
    assert sorted(laboratory_rows()) == sorted(LAB)


# (c) -----------------------------------------------------------------------------------------

def code_blocks(text: str) -> list[str]:
    return [m.group(1).strip() for m in re.finditer(r"^```[^\n]*\n(.*?)^```", text, re.S | re.M)]


def test_readme_length():
    n = len(README.read_text().splitlines())
    assert n <= 250, f"README.md has {n} lines (at most 250)"


def test_readme_starts_with_the_two_commands():
    blocks = code_blocks(README.read_text())
    ci = [line.strip() for line in (ROOT / ".ci" / "run").read_text().splitlines()
          if line.strip() and not line.lstrip().startswith("#")]
    assert blocks[0] == MAIN_JOB
    assert blocks[1] == TESTS
    assert blocks[1] == ci[-1], "the README's test command must be the last command of .ci/run"


# (d) -----------------------------------------------------------------------------------------

@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_no_session(doc):
    hits = [i + 1 for i, line in enumerate(doc.read_text().splitlines()) if "session" in line.lower()]
    assert not hits, f"{doc.name} says 'session' on lines {hits}"


# (e) -----------------------------------------------------------------------------------------

@pytest.mark.parametrize("block", list(docs_tables.BLOCKS))
def test_generated_block_is_current(block):
    path = ROOT / docs_tables.BLOCKS[block][0]
    text = path.read_text()
    assert docs_tables.marker(block) in text, f"{path.name} lacks the block {block}"
    assert docs_tables.block(block) in text, (
        f"{path.name}: block {block} differs from the result files; paste the output of "
        f"`.venv/bin/python experiments/docs_tables.py {block}`")


def test_the_tables_count_lost_confinement_by_the_summarys_rule():
    from jaxdem.lab.report import CONFINEMENT_LOST
    assert docs_tables.CONFINEMENT_LOST == CONFINEMENT_LOST
