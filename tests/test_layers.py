"""The package's layers import strictly downwards (function-level imports included).

jaxmd → physics → geometry, space → measure → engine → lab, silo → io, calibrate → app → api, cli, plot

A module may import from its own package and from packages of a lower rank; two
packages of the same rank (geometry and space; io and calibrate) do not import each other. Parsed with
``ast``, so nothing is imported.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "jaxdem"

#: Rank of each top-level module or package of jaxdem (lower = more basic).
RANKS = {"jaxmd": -1, "physics": 0, "geometry": 1, "space": 1, "measure": 2, "engine": 3, "lab": 4, "silo": 4, "io": 5, "calibrate": 5, "app": 6,
         "api": 7, "cli": 8, "plot": 7, "__init__": 9, "__main__": 10}


def _unit(module: str) -> str:
    """``jaxdem.engine.forces`` → ``engine``; ``jaxdem.api`` → ``api``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def _module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__" and len(parts) > 2:
        parts = parts[:-1]
    return ".".join(parts)


def _imports(text: str, name: str, is_package: bool):
    """``(line, imported module)`` of every jaxdem import in the source ``text`` of module
    ``name``, function-level and relative ones included."""
    package = name if is_package else name.rsplit(".", 1)[0]
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == "jaxdem":
                    yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.split(".")[0] != "jaxdem":
                continue
            if target == "jaxdem":   # `from jaxdem import engine`: the names are modules
                for alias in node.names:
                    yield node.lineno, f"jaxdem.{alias.name}"
            else:
                yield node.lineno, target


def _violations(text: str, name: str, is_package: bool) -> list[str]:
    source = _unit(name)
    bad = []
    for line, target in _imports(text, name, is_package):
        unit = _unit(target)
        if unit != source and RANKS[unit] >= RANKS[source]:
            bad.append(f"line {line}: {source} (rank {RANKS[source]}) imports {target} (rank {RANKS[unit]})")
    return bad


# the package's sources (not the fused pass's generated handler modules cached under __pycache__)
FILES = sorted(p for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts)


def test_every_unit_has_a_rank():
    units = {_unit(_module_name(p)) for p in FILES}
    assert units <= set(RANKS), sorted(units - set(RANKS))


@pytest.mark.parametrize("path", FILES, ids=lambda p: str(p.relative_to(PACKAGE)))
def test_imports_go_down(path):
    bad = _violations(path.read_text(), _module_name(path), path.name == "__init__.py")
    assert not bad, "upward or sideways imports:\n" + "\n".join(bad)


def test_the_check_sees_upward_imports():
    """Function-level, relative and sideways imports are all caught (so the test above can fail)."""
    code = ("from jaxdem.physics.vector import safe_norm\n"
            "def f():\n    from jaxdem.app.run import run\n    from ..lab import goals\n"
            "from jaxdem import io\n")
    bad = _violations(code, "jaxdem.engine.probe", False)
    assert sorted(b.split(" imports ")[1].split(" ")[0] for b in bad) == ["jaxdem.app.run", "jaxdem.io", "jaxdem.lab"]
    assert _violations("from jaxdem.space import cell\n", "jaxdem.geometry.probe", False)  # same rank
    assert not _violations("from . import goals\n", "jaxdem.lab.probe", False)


def test_jax_md_is_imported_without_its_heavy_modules_and_still_whole():
    """``jaxdem.jaxmd`` imports jax-md's space, partition and dataclasses without its package
    ``__init__`` (whose rigid-body shapes and e3nn cost about 15 s per process); a program's own
    ``import jax_md`` afterwards still reaches every jax-md module, loaded when named."""
    import subprocess
    import sys
    code = ("import sys, jaxdem.engine; heavy = [m for m in ('jax_md.rigid_body', 'jax_md.energy', 'e3nn_jax') "
            "if m in sys.modules]; assert not heavy, heavy; import jax_md; "
            "assert callable(jax_md.energy.soft_sphere_pair); from jax_md import rigid_body, simulate; "
            "assert 'jax_md.rigid_body' in sys.modules and callable(simulate.nve); "
            "assert jax_md.partition is sys.modules['jax_md.partition']; print('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]
