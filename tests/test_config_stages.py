"""Every stage error of a shipped config is caught on load, before anything runs.

For each shipped config with stages (configs/*.toml, configs/bench/*.toml), with one stage of
every kind it lacks appended, and for each of its stages: remove each required key (the
model's required keys and its exactly-one-of groups) and push each numeric key just beyond
each bound of its range, the ranges and required keys read from the schema
(:data:`jaxdem.io.config.STAGE_MODELS`), not copied here. ``jaxdem run`` (in-process, through
:func:`jaxdem.cli.main`) must exit with 2, print one line naming the dotted key, write nothing
and never reach :func:`jaxdem.api.run`.
"""
from __future__ import annotations

import contextlib
import io
import math
import sys
import tomllib
from pathlib import Path

import pytest
import tomli_w

from jaxdem.io.config import STAGE_MODELS, load_config, validate_config
from jaxdem.io.config.schema import Int, Real, Table, spec_of

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = [p for p in sorted((ROOT / "configs").glob("*.toml")) + sorted((ROOT / "configs" / "bench").glob("*.toml"))
           if tomllib.loads(p.read_text()).get("stages")]


def _numeric_keys(model: type[Table]) -> dict[str, Real | Int]:
    return {name: spec for name, info in model.model_fields.items()
            if isinstance(spec := spec_of(info), (Real, Int))}


def _beyond(spec: Real | Int, dim: int) -> list[float | int]:
    """Values just outside each finite bound of the key's range in ``dim`` dimensions."""
    rng = spec.range_for(dim)
    if rng is None:
        return []
    out: list[float | int] = []
    if math.isfinite(rng.lo):
        if isinstance(spec, Int):
            out.append(math.floor(rng.lo) if rng.lo_open else math.ceil(rng.lo) - 1)
        else:
            out.append(rng.lo if rng.lo_open else math.nextafter(rng.lo, -math.inf))
    if math.isfinite(rng.hi):
        if isinstance(spec, Int):
            out.append(math.ceil(rng.hi) if rng.hi_open else math.floor(rng.hi) + 1)
        else:
            out.append(rng.hi if rng.hi_open else math.nextafter(rng.hi, math.inf))
    return out


def _inside(spec: Real | Int, dim: int) -> float | int:
    """A value inside the key's range."""
    rng = spec.range_for(dim)
    lo = rng.lo if rng is not None else -math.inf
    hi = rng.hi if rng is not None else math.inf
    if math.isfinite(lo) and math.isfinite(hi):
        x = 0.5 * (lo + hi)
    elif math.isfinite(lo):
        x = lo + 1.0
    elif math.isfinite(hi):
        x = hi - 1.0
    else:
        x = 1.0
    return round(x) if isinstance(spec, Int) else x


def _required(model: type[Table]) -> list[str]:
    return [name for name, info in model.model_fields.items() if info.is_required()]


def _minimal_stage(kind: str, dim: int) -> dict:
    """A valid stage of ``kind``: its required keys and the first key of each one-of group, inside their ranges."""
    model = STAGE_MODELS[kind]
    numeric = _numeric_keys(model)
    stage = {"kind": kind}
    for name in _required(model) + [group[0] for group in getattr(model, "one_of", ())]:
        if name != "kind":
            stage[name] = _inside(numeric[name], dim)
    return stage


def _kinds(dim: int) -> set[str]:
    """The stage kinds a config of dimension ``dim`` may use (a model's ``dims``, default both)."""
    return {k for k, m in STAGE_MODELS.items() if dim in getattr(m, "dims", (2, 3))}


def _base(path: Path) -> dict:
    raw = tomllib.loads(path.read_text())
    present = {st["kind"] for st in raw["stages"]}
    raw["stages"] += [_minimal_stage(kind, raw["dim"]) for kind in STAGE_MODELS
                      if kind not in present and kind in _kinds(raw["dim"])]
    return raw


def _mutations(raw: dict):
    """(description, mutated raw or None, --set overrides, dotted key the message must name, whether the
    error is reported under that key: not for a key of an exactly-one-of group, reported under the
    group's first key with every key of the group named)."""
    dim = raw["dim"]
    for k, st in enumerate(raw["stages"]):
        model = STAGE_MODELS[st["kind"]]
        prefix = f"stages[{k}]"
        for name in _required(model):
            mutated = {**raw, "stages": [dict(s) for s in raw["stages"]]}
            del mutated["stages"][k][name]
            yield f"{prefix} {st['kind']}: without {name}", mutated, [], f"{prefix}.{name}", True
        for group in getattr(model, "one_of", ()):
            for name in group:
                if name in st and not any(other in st for other in group if other != name):
                    mutated = {**raw, "stages": [dict(s) for s in raw["stages"]]}
                    del mutated["stages"][k][name]
                    yield f"{prefix} {st['kind']}: without {name}", mutated, [], f"{prefix}.{name}", False
        for name, spec in _numeric_keys(model).items():
            for value in _beyond(spec, dim):
                yield (f"{prefix} {st['kind']}: {name} = {value!r}", None, [f"{prefix}.{name}={value!r}"],
                       f"{prefix}.{name}", True)


def _cli(argv) -> tuple[int, str, str]:
    from jaxdem.cli import main
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(argv)
    return rc, out.getvalue(), err.getvalue()


@pytest.fixture
def no_run(monkeypatch):
    """``jaxdem.api.run`` replaced by a failure: a rejected config must never get there."""
    import jaxdem.api

    calls = []

    def fake_run(cfg, *args, **kwargs):
        calls.append(cfg)
        pytest.fail(f"jaxdem.api.run was called (the config was accepted): stages {cfg['stages']}")

    monkeypatch.setattr(jaxdem.api, "run", fake_run)
    return calls


def test_every_shipped_config_with_stages_is_covered():
    names = {p.relative_to(ROOT).as_posix() for p in SHIPPED}
    assert {"configs/quickstart.toml", "configs/biaxial_2d_dense.toml", "configs/triaxial_3d_loose.toml",
            "configs/bench/random_3d.toml"} <= names
    for path in SHIPPED:  # the base of the mutations is valid, with every stage kind of its dimension in it
        raw = _base(path)
        assert {st["kind"] for st in raw["stages"]} == _kinds(raw["dim"])
        validate_config(raw, base_dir=path.parent)
    assert {"stress_path"} == set(STAGE_MODELS) - _kinds(2)        # the one 3D-only kind


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_stage_mutations_fail_on_load_with_exit_2(path, tmp_path, no_run):
    jax_before = "jax" in sys.modules
    raw = _base(path)
    base = tmp_path / path.name
    base.write_text(tomli_w.dumps(raw))
    out = tmp_path / "out" / "result.h5"

    # the control: the unmutated file loads (each error below comes from its mutation)
    assert [st["kind"] for st in load_config(base)["stages"]] == [st["kind"] for st in raw["stages"]]

    mutations = list(_mutations(raw))
    n = 0
    for what, mutated, overrides, key, exact in mutations:
        config = base
        if mutated is not None:
            config = tmp_path / "mutated.toml"
            config.write_text(tomli_w.dumps(mutated))
        argv = ["run", str(config), "--out", str(out)]
        for o in overrides:
            argv += ["--set", o]
        rc, stdout, err = _cli(argv)
        message = err.strip()
        assert rc == 2, f"{what}: exit {rc}, {message}"
        assert "\n" not in message and key in message, f"{what}: {message}"
        assert message.startswith(f"config error: {key}" if exact else f"config error: {key.split('.')[0]}."), \
            f"{what}: {message}"
        assert not no_run, f"{what}: reached jaxdem.api.run"
        assert not out.parent.exists(), f"{what}: wrote {list(out.parent.iterdir())}"
        assert stdout == "", f"{what}: printed {stdout!r}"
        n += 1
    assert n == len(mutations)
    # every stage lost its kind and had each of its numeric keys pushed out of range
    for k, st in enumerate(raw["stages"]):
        keys = {key for _, _, _, key, _ in mutations if key.startswith(f"stages[{k}].")}
        assert {f"stages[{k}].kind"} | {f"stages[{k}].{name}" for name in _numeric_keys(STAGE_MODELS[st["kind"]])} \
            <= keys, (k, st["kind"])
    if not jax_before:  # loading (and failing) never imports JAX
        assert "jax" not in sys.modules


def _compatible(st: dict, name: str) -> bool:
    """Whether stage ``st`` may take ``name`` besides its own keys (a compaction takes one target)."""
    model = STAGE_MODELS[st["kind"]]
    for group in getattr(model, "one_of", ()):
        if name in group and name not in st:
            return False
    return not (st["kind"] == "compaction" and name == "unbalanced_force_tol" and "target_stress" not in st)


def _just_inside(spec: Real | Int, dim: int) -> list[float | int]:
    rng = spec.range_for(dim)
    out: list[float | int] = []
    step = (lambda x, d: x + d) if isinstance(spec, Int) else (lambda x, d: math.nextafter(x, d * math.inf))
    if math.isfinite(rng.lo):
        out.append(step(rng.lo, 1) if rng.lo_open else (math.ceil(rng.lo) if isinstance(spec, Int) else rng.lo))
    if math.isfinite(rng.hi):
        out.append(step(rng.hi, -1) if rng.hi_open else (math.floor(rng.hi) if isinstance(spec, Int) else rng.hi))
    return out


def test_mutation_values_come_from_the_schema():
    """The bounds used above are the schema's: just beyond each bound fails, just inside it loads."""
    from jaxdem.io.config.schema import Shear

    axis = _numeric_keys(Shear)["axis"]
    assert _beyond(axis, 2) == [-1, 2] and _beyond(axis, 3) == [-1, 3]
    assert _beyond(_numeric_keys(Shear)["axial_strain"], 3) == [0.0, 1.0]
    assert _beyond(_numeric_keys(Shear)["friction"], 3) == [-5e-324]
    n = 0
    for path in SHIPPED:
        raw = _base(path)
        for k, st in enumerate(raw["stages"]):
            for name, spec in _numeric_keys(STAGE_MODELS[st["kind"]]).items():
                if not _compatible(st, name):
                    continue
                if name == "rolling_friction" and not raw.get("contact", {}).get("rolling"):
                    continue   # a stage's rolling friction needs rolling resistance compiled in
                if name == "restitution":
                    continue   # its lower bound is the contact model's (test_a_stage_restitution_...)
                for value in _just_inside(spec, raw["dim"]):
                    ok = {**raw, "stages": [dict(s) for s in raw["stages"]]}
                    ok["stages"][k][name] = value
                    assert validate_config(ok)["stages"][k][name] == value, (path.name, k, name, value)
                    n += 1
    assert n > 100


def test_a_stage_restitution_is_bounded_by_the_contact_model_and_needs_the_dashpot():
    """A stage's (or an ensemble's) restitution is at least the model's smallest (as a material's)
    and needs contact.dashpot; tangential_stiffness_ratio needs contact.tangential; an ensemble's
    list of either lands on the first stage after the last compaction."""
    from jaxdem.io.config import ConfigError, load_config
    from jaxdem.io.config.core import apply_overrides
    from jaxdem.io.config.ensemble import members
    from jaxdem.io.config.schema import MIN_RESTITUTION
    path = Path(__file__).resolve().parents[1] / "configs" / "calibrate_friction_2d.toml"
    e_min = MIN_RESTITUTION["hertz_mindlin"]
    assert load_config(path, [f"stages[2].restitution={e_min!r}"])["stages"][2]["restitution"] == e_min
    cases = [([f"stages[2].restitution={math.nextafter(e_min, 0)!r}"], "stages[2].restitution"),
             (["stages[2].restitution=0.5", "contact.dashpot=false", "materials.quartz.restitution=1.0"],
              "stages[2].restitution"),
             (["stages[3].tangential_stiffness_ratio=0.5", "contact.tangential=false"],
              "stages[3].tangential_stiffness_ratio"),
             (["ensemble.restitution=[0.5]", "contact.dashpot=false", "materials.quartz.restitution=1.0"],
              "ensemble.restitution"),
             (["ensemble.restitution=[0.5, 0.01]"], "ensemble.restitution[1]")]
    for sets, key in cases:
        raw = tomllib.loads(path.read_text())
        for table in ("calibration", "target"):
            raw.pop(table)
        with pytest.raises(ConfigError) as err:
            validate_config(apply_overrides(raw, sets))
        assert err.value.key == key, (sets, str(err.value))
    raw = tomllib.loads(path.read_text())
    for table in ("calibration", "target"):
        raw.pop(table)
    raw["ensemble"] = {"restitution": [0.2, 0.7], "tangential_stiffness_ratio": [0.5]}
    got = members(validate_config(raw))
    assert [(m.values["restitution"], m.values["tangential_stiffness_ratio"]) for m in got] == [(0.2, 0.5), (0.7, 0.5)]
    for m, e in zip(got, (0.2, 0.7)):
        assert m.cfg["stages"][2]["restitution"] == e and m.cfg["stages"][2]["tangential_stiffness_ratio"] == 0.5
        assert all(st.get("restitution") is None for k, st in enumerate(m.cfg["stages"]) if k != 2)
