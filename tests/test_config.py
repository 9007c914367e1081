"""Tests of jaxdem.io.config: TOML configs validated on load."""

from __future__ import annotations

import copy
import pickle
import subprocess
import sys
import tomllib
from pathlib import Path

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jaxdem.io.config import ConfigError, apply_overrides, dump_toml, load_config, validate_config

SPEC_SCENE = """\
dim = 3                       # 2 or 3
precision = "float64"         # or "float32"
[materials.glass]             # any number of named materials
young_modulus = 4.8e10
poisson_ratio = 0.2
density = 2800.0
friction = 0.35
restitution = 1.0             # requested normal coefficient of restitution
[contact]
model = "hertz_mindlin"       # or "linear"
[particles]
material = "glass"            # one name, or one per particle
radius = [0.01, 0.01]
position = [[0.0, 0.0, 0.0], [0.0201, 0.0, 0.0]]
velocity = [[10.0, 0.0, 0.0], [-10.0, 0.0, 0.0]]
angular_velocity = [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]   # in 2D one number per particle
[cell]                        # optional periodic cell: rows are the cell vectors (m); absent = free space
box = [[0.1, 0.0, 0.0], [0.0, 0.1, 0.0], [0.0, 0.0, 0.1]]
[[walls]]                     # optional, any number: an infinite plane (a line in 2D)
point = [0.0, 0.0, -0.05]
normal = [0.0, 0.0, 1.0]
material = "rigid"            # or a name from [materials]
[run]
dt = 2.0e-8                   # s; or dt_factor = 0.1 (fraction of the critical time step)
duration = 1.0e-4             # s; or steps = N
record_every = 1
trajectory = true             # write /trajectory/{time, position, velocity, angular_velocity}
damping = 0.0                 # Cundall global damping coefficient alpha (1/s)
gravity = [0.0, 0.0, -9.81]   # optional, m/s^2
"""


def spec_raw() -> dict:
    return tomllib.loads(SPEC_SCENE)


def scene_2d() -> dict:
    return {
        "dim": 2,
        "title": "three disks",
        "materials": {
            "glass": {"shear_modulus": 2.0e10, "poisson_ratio": 0.2, "density": 2800.0, "friction": 0.3},
            "steel": {"young_modulus": 2.1e11, "poisson_ratio": 0.3, "density": 7800, "restitution": 0.8},
        },
        "contact": {"model": "linear", "normal_stiffness": 1.0e6, "tangential_stiffness_ratio": 0.5},
        "particles": {
            "material": ["glass", "steel", "glass"],
            "radius": [0.01, 0.02, 0.01],
            "position": [[0.0, 0.0], [0.05, 0.0], [0.1, 0.0]],
            "angular_velocity": [0.0, 1.0, -2.0],
        },
        "walls": [{"point": [0.0, -0.1], "normal": [0.0, 2.0], "material": "steel"}],
        "run": {"steps": 1000, "dt_factor": 0.1, "gravity": [0.0, -9.81]},
    }


def sample_2d() -> dict:
    return {
        "dim": 2,
        "experiment": "biaxial",
        "seed": 7,
        "materials": {"sand": {"young_modulus": 7e10, "poisson_ratio": 0.25, "density": 2650.0, "friction": 0.5}},
        "sample": {"n_particles": 400, "diameters": [1e-3, 2e-3], "number_fractions": [0.25, 0.75]},
        "servo": {"gain": 10.0},
        "stages": [
            {"kind": "compaction", "target_stress": 1e5, "friction": 0.0, "max_steps": 100000},
            {"kind": "set_friction", "friction": 0.5},
            {"kind": "shear", "strain_rate": 0.01, "axial_strain": 0.15, "axis": 1},
        ],
        "output": {"residual_fraction": 0.25},
    }


def sample_3d() -> dict:
    return {
        "dim": 3,
        "experiment": "triaxial",
        "materials": {"sand": {"young_modulus": 7e10, "poisson_ratio": 0.25, "density": 2650.0}},
        "sample": {},
        "neighbors": {"skin": 0.5},
        "stages": [{"kind": "equilibrate", "target_stress": 5e4, "unbalanced_force_tol": 1e-3, "damping": 0.7}],
    }


def err(raw, **kw) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        validate_config(raw, **kw)
    e = info.value
    assert e.key and e.key in str(e)
    assert "\n" not in str(e)
    return e


# --------------------------------------------------------------------------- valid configs


def test_spec_scene_loads_and_fills_defaults(tmp_path):
    path = tmp_path / "scene.toml"
    path.write_text(SPEC_SCENE)
    cfg = load_config(path)
    assert cfg["dim"] == 3 and cfg["precision"] == "float64" and cfg["seed"] == 0
    assert cfg["experiment"] == "explicit"
    glass = cfg["materials"]["glass"]
    assert glass["young_modulus"] == 4.8e10
    assert glass["shear_modulus"] == pytest.approx(4.8e10 / (2 * 1.2))
    assert glass["friction"] == 0.35 and glass["restitution"] == 1.0
    assert cfg["contact"] == {"model": "hertz_mindlin", "rotation": True, "tangential": True, "dashpot": True,
                              "rolling": False, "rotation_blocked": False}
    p = cfg["particles"]
    assert p["radius"] == [0.01, 0.01] and p["position"][1] == [0.0201, 0.0, 0.0]
    assert cfg["cell"]["box"][2] == [0.0, 0.0, 0.1]
    assert cfg["walls"] == [{"point": [0.0, 0.0, -0.05], "normal": [0.0, 0.0, 1.0], "material": "rigid"}]
    run = cfg["run"]
    assert run["dt"] == 2e-8 and "dt_factor" not in run
    assert run["duration"] == 1e-4 and "steps" not in run
    assert run["record_every"] == 1 and run["trajectory_every"] == 1 and run["trajectory"] is True
    assert run["damping"] == 0.0 and run["local_damping"] == 0.0 and run["gravity"] == [0.0, 0.0, -9.81]
    assert run["chunk_steps"] == 2000 and run["progress"] is True and run["checkpoint_every"] == 0
    assert cfg["neighbors"] == {"skin": 0.1, "capacity_multiplier": 1.5, "format": "ordered_sparse", "build": "auto",
                                "order": "auto"}
    assert cfg["servo"] == {"gain": 20.0, "max_strain_rate": 1.0}
    assert cfg["output"] == {"residual_fraction": 0.2}
    assert cfg["stages"] == []
    assert "sample" not in cfg and "title" not in cfg


def test_minimal_defaults():
    raw = {
        "dim": 3,
        "materials": {"m": {"young_modulus": 1e9, "poisson_ratio": 0.3, "density": 1000}},
        "particles": {"material": "m", "radius": [1], "position": [[0, 0, 0]]},
        "run": {"steps": 5},
    }
    cfg = validate_config(raw)
    assert cfg["particles"]["velocity"] == [[0.0, 0.0, 0.0]]
    assert cfg["particles"]["angular_velocity"] == [[0.0, 0.0, 0.0]]
    assert cfg["particles"]["radius"] == [1.0] and isinstance(cfg["particles"]["radius"][0], float)
    assert cfg["materials"]["m"]["density"] == 1000.0 and isinstance(cfg["materials"]["m"]["density"], float)
    assert cfg["run"]["dt_factor"] == 0.2 and cfg["run"]["record_every"] == 100
    assert cfg["run"]["trajectory_every"] == 100 and cfg["run"]["trajectory"] is False
    assert "gravity" not in cfg["run"] and "cell" not in cfg and cfg["walls"] == []
    assert raw["particles"]["radius"] == [1]  # input not modified


def test_2d_scene():
    cfg = validate_config(scene_2d())
    assert cfg["title"] == "three disks"
    assert cfg["materials"]["glass"]["young_modulus"] == pytest.approx(2 * 2.0e10 * 1.2)
    assert cfg["materials"]["steel"]["restitution"] == 0.8
    assert cfg["particles"]["velocity"] == [[0.0, 0.0]] * 3
    assert cfg["particles"]["angular_velocity"] == [0.0, 1.0, -2.0]
    assert cfg["walls"][0]["normal"] == [0.0, 1.0]  # normalised
    assert cfg["contact"]["normal_stiffness"] == 1e6
    assert cfg["run"]["dt_factor"] == 0.1


def test_sample_configs():
    cfg = validate_config(sample_2d())
    s = cfg["sample"]
    assert s["material"] == "sand" and s["solid_fraction"] == 0.4
    assert s["thickness"] == pytest.approx(0.25e-3 + 1.5e-3)
    assert cfg["stages"][2]["axis"] == 1 and cfg["stages"][0]["target_stress"] == 1e5
    assert cfg["servo"] == {"gain": 10.0, "max_strain_rate": 1.0}
    assert "steps" not in cfg["run"] and cfg["run"]["dt_factor"] == 0.2

    cfg = validate_config(sample_3d())
    s = cfg["sample"]
    assert s["n_particles"] == 1000 and s["diameters"] == [4e-4, 5e-4, 6e-4]
    assert s["number_fractions"] == [0.5, 0.3, 0.2] and s["solid_fraction"] == 0.3
    assert "thickness" not in s


def test_dump_toml_round_trips():
    for raw in (spec_raw(), scene_2d(), sample_2d(), sample_3d()):
        cfg = validate_config(raw)
        text = dump_toml(cfg)
        again = validate_config(tomllib.loads(text))
        assert again == cfg
        assert validate_config(cfg) == cfg  # idempotent


# --------------------------------------------------------------------------- bad input


def test_unknown_key_did_you_mean():
    raw = spec_raw()
    raw["run"]["dtt"] = 1.0
    e = err(raw)
    assert e.key == "run.dtt"
    assert str(e) == "config error: run.dtt: unknown key (did you mean 'run.dt'?)"
    raw = spec_raw()
    raw["materials"]["glass"]["poison_ratio"] = 0.3
    assert "did you mean 'materials.glass.poisson_ratio'?" in str(err(raw))
    raw = spec_raw()
    raw["partciles"] = raw.pop("particles")
    assert err(raw).key == "partciles"
    raw = spec_raw()
    raw["walls"][0]["norml"] = [0, 0, 1]
    e = err(raw)
    assert e.key == "walls[0].norml" and "walls[0].normal" in str(e)


def test_out_of_range_poisson():
    raw = spec_raw()
    raw["materials"]["glass"]["poisson_ratio"] = 0.5
    e = err(raw)
    assert e.key == "materials.glass.poisson_ratio"
    assert str(e) == "config error: materials.glass.poisson_ratio = 0.5: must be in [0, 0.5)"


def test_negative_dt_message():
    raw = spec_raw()
    raw["run"]["dt"] = -1.0
    assert str(err(raw)) == "config error: run.dt = -1.0: must be > 0"


def test_negative_radius():
    raw = spec_raw()
    raw["particles"]["radius"] = [0.01, -0.01]
    e = err(raw)
    assert e.key == "particles.radius[1]" and "must be > 0" in str(e)


def test_mismatched_lengths():
    raw = spec_raw()
    raw["particles"]["position"].append([0.05, 0.0, 0.0])
    assert err(raw).key == "particles.position"
    raw = spec_raw()
    raw["particles"]["velocity"] = [[0.0, 0.0, 0.0]]
    assert err(raw).key == "particles.velocity"
    raw = spec_raw()
    raw["particles"]["material"] = ["glass"]
    assert err(raw).key == "particles.material"


def test_wrong_vector_length():
    raw = spec_raw()
    raw["particles"]["position"][1] = [0.02, 0.0]
    e = err(raw)
    assert e.key == "particles.position[1]" and "3 numbers" in str(e)


def test_unknown_material():
    raw = spec_raw()
    raw["particles"]["material"] = "glas"
    e = err(raw)
    assert e.key == "particles.material" and "did you mean 'glass'" in str(e)
    raw = scene_2d()
    raw["particles"]["material"][2] = "wood"
    assert err(raw).key == "particles.material[2]"
    raw = spec_raw()
    raw["walls"][0]["material"] = "wood"
    assert err(raw).key == "walls[0].material"
    raw = sample_2d()
    raw["sample"]["material"] = "clay"
    assert err(raw).key == "sample.material"


def test_dt_and_dt_factor_both():
    raw = spec_raw()
    raw["run"]["dt_factor"] = 0.1
    e = err(raw)
    assert e.key == "run.dt_factor" and "run.dt" in str(e)
    raw = spec_raw()
    raw["run"]["steps"] = 10
    assert err(raw).key == "run.steps"


def test_explicit_needs_duration_or_steps():
    raw = spec_raw()
    del raw["run"]["duration"]
    assert err(raw).key == "run.steps"
    raw = spec_raw()
    del raw["run"]
    assert err(raw).key == "run.steps"


def test_bool_is_not_a_number():
    raw = spec_raw()
    raw["materials"]["glass"]["density"] = True
    e = err(raw)
    assert e.key == "materials.glass.density"
    assert str(e) == "config error: materials.glass.density = true: must be a number > 0"
    raw = spec_raw()
    raw["run"]["record_every"] = True
    assert err(raw).key == "run.record_every"
    raw = spec_raw()
    raw["dim"] = True
    assert err(raw).key == "dim"


def test_string_for_number_and_int_rules():
    raw = spec_raw()
    raw["run"]["dt"] = "2e-8"
    assert err(raw).key == "run.dt"
    raw = spec_raw()
    raw["run"]["record_every"] = 2.5
    assert "integer" in str(err(raw))
    raw = spec_raw()
    raw["run"]["record_every"] = 2.0
    assert validate_config(raw)["run"]["record_every"] == 2
    raw = spec_raw()
    raw["run"]["dt"] = float("nan")
    assert err(raw).key == "run.dt"
    raw = spec_raw()
    raw["run"]["dt"] = 10**400
    assert err(raw).key == "run.dt"


def test_2d_angular_velocity_as_vectors():
    raw = scene_2d()
    raw["particles"]["angular_velocity"] = [[0.0, 0.0, 1.0]] * 3
    e = err(raw)
    assert e.key == "particles.angular_velocity[0]" and "2D" in str(e)


def test_dim_and_precision():
    raw = spec_raw()
    raw["dim"] = 4
    assert err(raw).key == "dim"
    raw = spec_raw()
    del raw["dim"]
    assert str(err(raw)) == "config error: dim: required key is missing"
    raw = spec_raw()
    raw["precision"] = "float16"
    assert err(raw).key == "precision"


def test_materials_checks():
    raw = spec_raw()
    raw["materials"]["rigid"] = copy.deepcopy(raw["materials"]["glass"])
    assert err(raw).key == "materials.rigid"
    raw = spec_raw()
    raw["materials"]["1glass"] = copy.deepcopy(raw["materials"]["glass"])
    assert err(raw).key == "materials.1glass"
    raw = spec_raw()
    del raw["materials"]["glass"]["young_modulus"]
    assert err(raw).key == "materials.glass.young_modulus"
    raw = spec_raw()
    raw["materials"]["glass"]["shear_modulus"] = 1e9  # inconsistent with E
    assert err(raw).key == "materials.glass.shear_modulus"
    raw = spec_raw()
    raw["materials"]["glass"]["shear_modulus"] = 4.8e10 / 2.4  # consistent: accepted
    validate_config(raw)
    raw = spec_raw()
    del raw["materials"]["glass"]["density"]
    assert err(raw).key == "materials.glass.density"
    raw = spec_raw()
    raw["materials"] = {}
    assert err(raw).key == "materials"
    raw = spec_raw()
    raw["materials"]["glass"]["restitution"] = 0.0
    assert err(raw).key == "materials.glass.restitution"


def test_contact_checks():
    raw = spec_raw()
    raw["contact"]["normal_stiffness"] = 1e5
    e = err(raw)
    assert e.key == "contact.normal_stiffness" and "linear" in str(e)
    raw = spec_raw()
    raw["contact"]["model"] = "hooke"
    assert err(raw).key == "contact.model"


def test_cell_checks():
    raw = spec_raw()
    raw["cell"]["box"][0][1] = 0.01
    e = err(raw)
    assert e.key == "cell.box[0][1]" and "lower triangular" in str(e)
    raw = spec_raw()
    raw["cell"]["box"][1][0] = 0.01  # tilted second vector: allowed
    validate_config(raw)
    raw = spec_raw()
    raw["cell"]["box"][2][2] = -0.1
    assert err(raw).key == "cell.box"
    raw = spec_raw()
    raw["cell"]["box"] = raw["cell"]["box"][:2]
    assert err(raw).key == "cell.box"


def test_wall_checks():
    raw = spec_raw()
    raw["walls"][0]["normal"] = [0.0, 0.0, 0.0]
    assert err(raw).key == "walls[0].normal"
    raw = spec_raw()
    raw["walls"] = {"point": [0, 0, 0], "normal": [0, 0, 1]}
    assert err(raw).key == "walls"
    raw = spec_raw()
    del raw["walls"][0]["point"]
    assert err(raw).key == "walls[0].point"


def test_sample_checks():
    raw = sample_2d()
    raw["sample"]["number_fractions"] = [0.3, 0.6]
    assert err(raw).key == "sample.number_fractions"
    raw = sample_2d()
    raw["sample"]["number_fractions"] = [1.0]
    assert err(raw).key == "sample.number_fractions"
    raw = sample_2d()
    raw["sample"]["solid_fraction"] = 0.55  # fine in 2D
    validate_config(raw)
    raw = sample_3d()
    raw["sample"]["solid_fraction"] = 0.55  # too dense in 3D
    assert "(0, 0.5]" in str(err(raw))
    raw = sample_3d()
    raw["sample"]["thickness"] = 1e-3
    assert err(raw).key == "sample.thickness"
    raw = sample_2d()
    del raw["experiment"]
    assert err(raw).key == "experiment"
    raw = sample_2d()
    raw["materials"]["clay"] = dict(raw["materials"]["sand"])
    assert err(raw).key == "sample.material"
    raw = sample_2d()
    raw["sample"]["n_particles"] = 1
    assert err(raw).key == "sample.n_particles"


def test_particles_xor_sample():
    raw = spec_raw()
    raw["sample"] = {}
    assert err(raw).key == "particles"
    raw = spec_raw()
    del raw["particles"]
    assert err(raw).key == "particles"


def test_stage_checks():
    raw = sample_2d()
    raw["stages"][2]["axis"] = 2
    e = err(raw)
    assert e.key == "stages[2].axis" and "[0, 1]" in str(e)
    raw = sample_2d()
    raw["stages"][0]["kind"] = "crush"
    assert err(raw).key == "stages[0].kind"
    raw = sample_2d()
    raw["stages"][1]["frction"] = 0.3
    assert "did you mean 'stages[1].friction'" in str(err(raw))
    raw = sample_2d()
    del raw["stages"][0]["kind"]
    assert err(raw).key == "stages[0].kind"


def test_error_is_picklable_value_error():
    raw = spec_raw()
    raw["run"]["dt"] = -1.0
    e = err(raw)
    assert isinstance(e, ValueError)
    e2 = pickle.loads(pickle.dumps(e))
    assert str(e2) == str(e) and e2.key == e.key


def test_weird_keys_stay_on_one_line():
    raw = spec_raw()
    raw["run"]["a\nb"] = 1
    e = err(raw)
    assert e.key == 'run."a\\nb"'
    raw = spec_raw()
    raw["dt\n"] = 1  # a trailing newline is not a bare key either
    assert err(raw).key == '"dt\\n"'
    raw = spec_raw()
    raw["materials"]["glass\n"] = raw["materials"]["glass"]
    e = err(raw)
    assert e.key == 'materials."glass\\n"' and "identifiers" in str(e)


# --------------------------------------------------------------------------- particles from files


def _arrays(n=3, dim=3):
    rng = np.random.default_rng(0)
    return {
        "position": rng.random((n, dim)),
        "radius": np.full(n, 0.01),
        "velocity": rng.random((n, dim)),
        "angular_velocity": rng.random((n, 3) if dim == 3 else n),
    }


def _file_scene(file, dim=3):
    return {
        "dim": dim,
        "materials": {"glass": {"young_modulus": 1e9, "poisson_ratio": 0.2, "density": 2500}},
        "particles": {"material": "glass", "file": file},
        "run": {"steps": 3},
    }


@pytest.mark.parametrize("dim", [2, 3])
def test_particles_from_npz(tmp_path, dim):
    arrays = _arrays(dim=dim)
    del arrays["velocity"]
    np.savez(tmp_path / "p.npz", **arrays)
    (tmp_path / "scene.toml").write_text(dump_toml(_file_scene("p.npz", dim)))
    cfg = load_config(tmp_path / "scene.toml")
    p = cfg["particles"]
    assert p["file"] == str((tmp_path / "p.npz").resolve())
    np.testing.assert_array_equal(p["position"], arrays["position"])
    np.testing.assert_array_equal(p["angular_velocity"], arrays["angular_velocity"])
    assert p["velocity"].shape == (3, dim) and not p["velocity"].any()
    again = validate_config(tomllib.loads(dump_toml(cfg)))
    np.testing.assert_array_equal(again["particles"]["position"], p["position"])
    assert validate_config(cfg)["particles"]["file"] == p["file"]


def test_particles_from_h5_final_group(tmp_path):
    arrays = _arrays(n=4)
    with h5py.File(tmp_path / "prev.h5", "w") as f:
        f.create_dataset("radius", data=np.ones(2))  # top level ignored when /final exists
        g = f.create_group("final")
        for k, v in arrays.items():
            g.create_dataset(k, data=v)
    cfg = validate_config(_file_scene("prev.h5"), base_dir=tmp_path)
    np.testing.assert_array_equal(cfg["particles"]["radius"], arrays["radius"])
    with h5py.File(tmp_path / "top.h5", "w") as f:
        for k, v in arrays.items():
            f.create_dataset(k, data=v)
    cfg = validate_config(_file_scene("top.h5"), base_dir=tmp_path)
    assert cfg["particles"]["position"].shape == (4, 3)


def test_particles_file_errors(tmp_path):
    e = err(_file_scene("missing.npz"), base_dir=tmp_path)
    assert e.key == "particles.file" and "not found" in str(e)
    arrays = _arrays()
    arrays["velocity"] = arrays["velocity"][:2]
    np.savez(tmp_path / "bad.npz", **arrays)
    e = err(_file_scene("bad.npz"), base_dir=tmp_path)
    assert e.key == "particles.file" and "velocity" in str(e)
    np.savez(tmp_path / "nopos.npz", radius=np.ones(3))
    assert "position" in str(err(_file_scene("nopos.npz"), base_dir=tmp_path))
    np.savez(tmp_path / "p.npz", **_arrays(dim=3))
    assert "(3, 2)" in str(err(_file_scene("p.npz", dim=2), base_dir=tmp_path))
    (tmp_path / "p.txt").write_text("1 2 3")
    assert err(_file_scene("p.txt"), base_dir=tmp_path).key == "particles.file"
    (tmp_path / "junk.h5").write_text("not hdf5")
    assert "cannot read" in str(err(_file_scene("junk.h5"), base_dir=tmp_path))
    raw = _file_scene("p.npz")
    raw["particles"]["radius"] = [0.01] * 3
    assert err(raw, base_dir=tmp_path).key == "particles.radius"


# --------------------------------------------------------------------------- overrides and loading


def test_overrides_coerce_types():
    raw = apply_overrides(spec_raw(), ["run.steps=10", "run.progress=false", "contact.model=linear",
                                       "run.gravity=[0, 0, -1]", "title=a = b", "seed = 3"])
    assert raw["run"]["steps"] == 10 and isinstance(raw["run"]["steps"], int)
    assert raw["run"]["progress"] is False
    assert raw["contact"]["model"] == "linear"
    assert raw["run"]["gravity"] == [0, 0, -1]
    assert raw["title"] == "a = b" and raw["seed"] == 3
    del raw["run"]["duration"]
    cfg = validate_config(raw)
    assert cfg["run"]["steps"] == 10 and cfg["run"]["gravity"] == [0.0, 0.0, -1.0]


def test_override_on_load_and_conflicts(tmp_path):
    path = tmp_path / "scene.toml"
    path.write_text(SPEC_SCENE.replace("duration = 1.0e-4", ""))
    cfg = load_config(path, ["run.steps=10", "materials.glass.friction=0.5"])
    assert cfg["run"]["steps"] == 10 and cfg["materials"]["glass"]["friction"] == 0.5


def test_override_creates_tables_and_indexes_arrays():
    raw = apply_overrides(spec_raw(), ["servo.gain=5", "neighbors.skin=0.1", "walls[0].normal=[0, 0, 2]"])
    assert raw["servo"] == {"gain": 5} and raw["neighbors"] == {"skin": 0.1}
    cfg = validate_config(raw)
    assert cfg["servo"]["gain"] == 5.0 and cfg["walls"][0]["normal"] == [0.0, 0.0, 1.0]
    with pytest.raises(ConfigError) as info:
        apply_overrides(spec_raw(), ["walls[3].normal=[0, 0, 1]"])
    assert info.value.key == "walls[3]"


def test_override_value_injection_is_a_string():
    raw = apply_overrides(spec_raw(), ["title=1\nseed = 4"])
    assert raw["title"] == "1\nseed = 4" and "seed" not in raw


def test_bad_override_syntax():
    for bad in ("run.steps", "", "run..steps=3", "=3"):
        with pytest.raises(ConfigError) as info:
            apply_overrides(spec_raw(), [bad])
        assert info.value.key.startswith("--set") and info.value.key in str(info.value)
    with pytest.raises(ConfigError) as info:
        apply_overrides(spec_raw(), ["run.dt.x=3"])
    assert info.value.key == "run.dt"


def test_override_of_unknown_key(tmp_path):
    path = tmp_path / "scene.toml"
    path.write_text(SPEC_SCENE)
    with pytest.raises(ConfigError) as info:
        load_config(path, ["run.stepz=10"])
    assert info.value.key == "run.stepz" and "did you mean 'run.steps'" in str(info.value)


def test_load_errors(tmp_path):
    with pytest.raises(ConfigError) as info:
        load_config(tmp_path / "nope.toml")
    assert "not found" in str(info.value)
    bad = tmp_path / "bad.toml"
    bad.write_text("dim = = 3\n")
    with pytest.raises(ConfigError) as info:
        load_config(bad)
    assert "invalid TOML" in str(info.value) and "\n" not in str(info.value)


def test_config_module_is_import_light(tmp_path):
    """Importing the config package, validating every shipped config, ``jaxdem config KEY`` and
    writing the reference page import neither JAX nor h5py nor tomli_w."""
    root = Path(__file__).resolve().parents[1]
    page = tmp_path / "configuration.md"
    code = (
        "import sys, pathlib\n"
        "import jaxdem.io.config as c\n"
        "for p in sorted(pathlib.Path('configs').rglob('*.toml')): c.load_config(p)\n"
        "from jaxdem.cli import main\n"
        "assert main(['config', 'stages.shear.axis']) == 0\n"
        "from jaxdem.io.config.__main__ import main as write_reference\n"
        f"assert write_reference(['--write', {str(page)!r}]) == 0\n"
        "bad = [m for m in ('jax', 'jaxlib', 'h5py', 'tomli_w') if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert page.read_text(encoding="utf-8") == (root / "docs" / "configuration.md").read_text(encoding="utf-8")


# --------------------------------------------------------------------------- property test

_SCALARS = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(10**20), max_value=10**20),
    st.integers(min_value=10**300, max_value=10**400),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=8),
    st.sampled_from([-1, 0, 0.5, 1.0, 1, 2, 3, -1e-9, 1e308, "float32", "glass", "linear", "shear", "rigid"]),
)
_VALUES = st.recursive(
    _SCALARS,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
    max_leaves=8,
)
_BASES = (spec_raw, scene_2d, sample_2d, sample_3d)


def _paths(node, prefix=()):
    """All (path, node) pairs below the root."""
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for k, v in items:
        yield prefix + (k,), v
        yield from _paths(v, prefix + (k,))


def _get(root, path):
    for k in path:
        root = root[k]
    return root


def _mutate(data, raw):
    op = data.draw(st.sampled_from(["delete", "set", "add", "resize"]))
    paths = [p for p, _ in _paths(raw)]
    if op == "delete" and paths:
        path = data.draw(st.sampled_from(paths))
        parent = _get(raw, path[:-1])
        del parent[path[-1]]
    elif op == "set" and paths:
        path = data.draw(st.sampled_from(paths))
        _get(raw, path[:-1])[path[-1]] = data.draw(_VALUES)
    elif op == "add":
        tables = [()] + [p for p, v in _paths(raw) if isinstance(v, dict)]
        table = _get(raw, data.draw(st.sampled_from(tables)))
        table[data.draw(st.text(min_size=1, max_size=10))] = data.draw(_VALUES)
    else:
        lists = [p for p, v in _paths(raw) if isinstance(v, list) and v]
        if lists:
            lst = _get(raw, data.draw(st.sampled_from(lists)))
            if data.draw(st.booleans()):
                lst.append(copy.deepcopy(data.draw(st.sampled_from(lst))))
            else:
                lst.pop(data.draw(st.integers(0, len(lst) - 1)))


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_mutations_raise_only_config_error(data):
    raw = data.draw(st.sampled_from(_BASES))()
    for _ in range(data.draw(st.integers(1, 3))):
        _mutate(data, raw)
    try:
        cfg = validate_config(raw)
    except ConfigError as e:
        assert isinstance(e.key, str) and e.key
        assert e.key in str(e)
        assert "\n" not in str(e)
    else:
        assert isinstance(cfg, dict)
        text = dump_toml(cfg)
        assert validate_config(tomllib.loads(text)) == cfg


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_rejected_configs_exit_2_through_the_cli_and_write_nothing(data):
    """The user's path: a malformed TOML file given to ``jaxdem run`` exits 2 with one
    line naming the key, and creates no output file (nor its checkpoint)."""
    import contextlib
    import io
    import tempfile

    import tomli_w

    from jaxdem.cli import main
    raw = data.draw(st.sampled_from(_BASES))()
    for _ in range(data.draw(st.integers(1, 3))):
        _mutate(data, raw)
    try:
        text = tomli_w.dumps(raw)
    except (TypeError, ValueError):
        return  # not representable in TOML (None, NaN keys, ...): a user cannot write it
    try:
        validate_config(tomllib.loads(text))
    except ConfigError as e:
        key = e.key
    else:
        return  # a valid config would run a simulation: not this test's business
    with tempfile.TemporaryDirectory() as d:
        path, out = Path(d) / "c.toml", Path(d) / "out" / "r.h5"
        path.write_text(text)
        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            rc = main(["run", str(path), "--out", str(out)])
        assert rc == 2
        message = err.getvalue().strip()
        assert key in message and "\n" not in message
        assert not out.parent.exists() or not any(out.parent.iterdir())


@pytest.mark.parametrize("dim, e, ok", [(2, 0.05, False), (2, 0.2, True), (3, 0.17, False), (3, 0.64, True),
                                        (3, 2.5, False)])
def test_void_ratio_targets_must_be_geometrically_possible(dim, e, ok):
    raw = sample_2d() if dim == 2 else sample_3d()
    raw["sample"]["solid_fraction"] = 0.3  # gas at e = 2.33
    raw["stages"] = [{"kind": "compaction", "target_void_ratio": e}]
    if ok:
        assert validate_config(raw)["stages"][0]["target_void_ratio"] == e
    else:
        with pytest.raises(ConfigError, match=r"stages\[0\]\.target_void_ratio"):
            validate_config(raw)


# --------------------------------------------------------------------------- stage kinds


def _lab(stages, dim=2, **top) -> dict:
    raw = sample_2d() if dim == 2 else sample_3d()
    raw["stages"] = stages
    raw.update(top)
    return raw


#: The keys of each stage kind's resolved dict (the consumer reads them with st[key]).
RUNNING = {"kind", "strain_rate", "max_steps", "record_every"}
RESOLVED_KEYS = {
    "compaction (target_stress)": RUNNING | {"target_stress", "unbalanced_force_tol"},
    "compaction (target_void_ratio)": RUNNING | {"target_void_ratio"},
    "equilibrate": RUNNING | {"unbalanced_force_tol"},
    "shear": RUNNING | {"axis", "axial_strain"},
    "unload": RUNNING | {"axis"},
    "set_friction": {"kind", "friction"},
}


def test_resolved_stages_carry_every_key_their_kind_reads():
    raw = _lab([{"kind": "compaction", "target_void_ratio": 1.0}, {"kind": "compaction", "target_stress": 1e5},
                {"kind": "equilibrate"}, {"kind": "shear"}, {"kind": "unload"},
                {"kind": "set_friction", "friction": 0.2}])
    raw["servo"] = {"max_strain_rate": 3.5}
    raw["run"] = {"record_every": 40}
    stages = validate_config(raw)["stages"]
    got = [set(s) for s in stages]
    assert got == [RESOLVED_KEYS[k] for k in ("compaction (target_void_ratio)", "compaction (target_stress)",
                                               "equilibrate", "shear", "unload", "set_friction")]
    for s in stages[:5]:  # defaults from other tables, and the schema's own
        assert s["strain_rate"] == 3.5 and s["record_every"] == 40 and s["max_steps"] == 2_000_000
    assert stages[1]["unbalanced_force_tol"] == 0.01 and stages[2]["unbalanced_force_tol"] == 0.01
    assert stages[3]["axis"] == 0 and stages[3]["axial_strain"] == 0.2 and stages[4]["axis"] == 0
    # given values win over the defaults
    raw["stages"][3].update(strain_rate=0.5, record_every=7, max_steps=9, axis=1, axial_strain=0.1)
    s = validate_config(raw)["stages"][3]
    assert (s["strain_rate"], s["record_every"], s["max_steps"], s["axis"], s["axial_strain"]) == (0.5, 7, 9, 1, 0.1)


def test_compaction_needs_exactly_one_target():
    e = err(_lab([{"kind": "set_friction", "friction": 0.0}, {"kind": "compaction", "strain_rate": 1.0}]))
    assert str(e) == ("config error: stages[1].target_stress: required key is missing: a compaction needs "
                      "stages[1].target_stress or stages[1].target_void_ratio (exactly one)")
    e = err(_lab([{"kind": "compaction", "target_stress": 1e5, "target_void_ratio": 1.0}]))
    assert str(e) == ("config error: stages[0].target_void_ratio = 1.0: give only one of stages[0].target_stress "
                      "and stages[0].target_void_ratio (a compaction ends at one target)")
    e = err(_lab([{"kind": "compaction", "target_void_ratio": 1.0, "unbalanced_force_tol": 0.01}]))
    assert e.key == "stages[0].unbalanced_force_tol" and "only allowed with target_stress" in str(e)


@pytest.mark.parametrize("kind", ["equilibrate", "shear", "unload"])
def test_holding_stages_need_a_stress(kind):
    e = err(_lab([{"kind": kind}]))
    assert e.key == "stages[0].target_stress" and "no earlier compaction has a target_stress" in str(e)
    # a compaction to a void ratio holds no stress, nor does one that comes later
    e = err(_lab([{"kind": "compaction", "target_void_ratio": 1.0}, {"kind": kind},
                  {"kind": "compaction", "target_stress": 1e5}]))
    assert e.key == "stages[1].target_stress"
    assert validate_config(_lab([{"kind": kind, "target_stress": 2e5}]))["stages"][0]["target_stress"] == 2e5
    assert "target_stress" not in validate_config(_lab([{"kind": "compaction", "target_stress": 1e5},
                                                        {"kind": kind}]))["stages"][1]


def test_set_friction_needs_friction_and_stage_keys_belong_to_their_kind():
    e = err(_lab([{"kind": "set_friction"}]))
    assert str(e) == "config error: stages[0].friction: required key is missing"
    e = err(_lab([{"kind": "compaction", "target_stress": 1e5, "axis": 1}]))
    assert e.key == "stages[0].axis" and "shear, unload stages do" in str(e)
    e = err(_lab([{"kind": "set_friction", "friction": 0.1, "strain_rate": 1.0}]))
    assert e.key == "stages[0].strain_rate" and "set_friction" in str(e)
    e = err(_lab([{"kind": "shear", "target_stress": 1e5, "axis": 2}]))  # 2D: axis in [0, 1]
    assert str(e) == "config error: stages[0].axis = 2: must be in [0, 1]"
    validate_config(_lab([{"kind": "shear", "target_stress": 1e5, "axis": 2}], dim=3))
    e = err(_lab(["compaction"]))
    assert str(e) == 'config error: stages[0] = "compaction": must be a table'
    e = err(_lab([{"kind": "crush"}]))
    assert str(e).startswith('config error: stages[0].kind = "crush": must be one of \'compaction\'')


# --------------------------------------------------------------------------- restitution and dashpot


def test_min_restitution_constants_are_the_dashpot_tables():
    from jaxdem.io.config.schema import CONTACT_EXPONENT, MIN_RESTITUTION
    from jaxdem.physics.contact import NormalLaw
    from jaxdem.physics.restitution import min_restitution

    assert set(MIN_RESTITUTION) == set(CONTACT_EXPONENT) == {law.value for law in NormalLaw}
    for model, exponent in CONTACT_EXPONENT.items():
        assert NormalLaw(model).exponent == exponent
        # the table is a root of a numerical integration: its last digit follows the CPU's vector units
        assert MIN_RESTITUTION[model] == pytest.approx(min_restitution(exponent), rel=1e-14)


@pytest.mark.parametrize("model", ["linear", "hertz_mindlin"])
def test_restitution_below_the_dashpot_minimum(model):
    from jaxdem.io.config.schema import MIN_RESTITUTION

    bound = MIN_RESTITUTION[model]
    raw = spec_raw()
    raw["contact"]["model"] = model
    raw["materials"]["glass"]["restitution"] = bound
    assert validate_config(raw)["materials"]["glass"]["restitution"] == bound
    raw["materials"]["glass"]["restitution"] = float(np.nextafter(bound, 0.0))
    e = err(raw)
    assert e.key == "materials.glass.restitution" and model in str(e) and "must be in [0.02" in str(e)
    # the bound printed is safe: every value at or above it is accepted
    printed = float(str(e).split("must be in [")[1].split(",")[0])
    assert printed >= bound
    raw["materials"]["glass"]["restitution"] = printed
    validate_config(raw)


def test_dashpot_key():
    raw = scene_2d()  # steel has restitution 0.8
    assert validate_config(raw)["contact"]["dashpot"] is True
    raw["contact"]["dashpot"] = False
    e = err(raw)
    assert e.key == "materials.steel.restitution" and "contact.dashpot = false" in str(e)
    raw["materials"]["steel"]["restitution"] = 1.0
    assert validate_config(raw)["contact"]["dashpot"] is False
    raw["contact"]["dashpot"] = 0
    assert str(err(raw)) == "config error: contact.dashpot = 0: must be true or false"


def test_rolling_and_rotation_blocked_keys():
    from jaxdem.app.scenes import materials_from_config, scene_kwargs

    cfg = validate_config(spec_raw())
    assert cfg["contact"]["rolling"] is False and cfg["contact"]["rotation_blocked"] is False
    assert cfg["materials"]["glass"]["rolling_friction"] == 0.0
    raw = spec_raw()
    raw["contact"].update(rolling=True, rotation_blocked=True)
    raw["materials"]["glass"]["rolling_friction"] = 0.05
    cfg = validate_config(raw)
    kw = scene_kwargs(cfg)   # what make_scene receives
    assert kw["rolling"] is True and kw["rotation_blocked"] is True and kw["pair_kernel"] == "auto"
    assert materials_from_config(cfg)["glass"].rolling_friction == 0.05
    # rolling needs rotations, and the tangential spring that rotations need
    for key in ("rotation", "tangential"):
        bad = copy.deepcopy(raw)
        bad["contact"][key] = False
        e = err(bad)
        assert e.key in ("contact.rolling", "contact.rotation_blocked") and f"contact.{key} = true" in str(e)
    bad = copy.deepcopy(raw)
    bad["contact"].update(rolling=False, rotation_blocked=False)
    assert err(bad).key == "materials.glass.rolling_friction"   # μ_r > 0 needs the rolling law
    bad["materials"]["glass"]["rolling_friction"] = 0.0
    bad["contact"].update(rotation=False, rotation_blocked=True)
    e = err(bad)
    assert e.key == "contact.rotation_blocked" and "contact.rotation = true" in str(e)
    # both pair passes have the rolling law
    for kernel in ("fused", "xla"):
        ok = copy.deepcopy(raw)
        ok["run"]["pair_kernel"] = kernel
        validate_config(ok)
    bad = copy.deepcopy(raw)
    bad["materials"]["glass"]["rolling_friction"] = -0.1
    assert err(bad).key == "materials.glass.rolling_friction"
    bad["materials"]["glass"]["rolling_friction"] = 0.1
    bad["contact"]["rolling"] = 1
    assert str(err(bad)) == "config error: contact.rolling = 1: must be true or false"


def test_the_fused_pass_takes_rolling_resistance_and_liquid_bridges():
    """Neither is a reason to leave the fused pass: "auto" picks it on the CPU, and a wet silo
    config asking for it is valid."""
    import jax

    from jaxdem.engine import Material, fused, make_scene
    from jaxdem.engine.scene import Capillary
    from jaxdem.io.config import load_config

    if fused.available():
        for kw in (dict(rolling=True), dict(capillary=Capillary(water_content=0.003))):
            scene = make_scene(dim=2, position=[[0.0, 0.0], [1.9e-3, 0.0]], radius=[1e-3, 1e-3], species=[0, 0],
                               materials={"g": Material(1e9, 0.2, 2500.0, friction=0.5, rolling_friction=0.1)},
                               species_names=["g"], **kw)
            assert scene.features.fused_pairs is (jax.default_backend() == "cpu"), kw
    cfg = load_config("configs/silo_2d_b4_wet.toml", ["run.pair_kernel=fused"])
    assert cfg["capillary"]["water_content"] > 0 and cfg["run"]["pair_kernel"] == "fused"


# --------------------------------------------------------------------------- reference page and `jaxdem config`

DOC_PAGE = Path(__file__).resolve().parents[1] / "docs" / "configuration.md"


def test_reference_page_is_generated_from_the_schema():
    from jaxdem.io.config import reference_markdown
    from jaxdem.io.config.reference import REGENERATE

    assert DOC_PAGE.read_text(encoding="utf-8") == reference_markdown(), (
        f"docs/configuration.md differs from the schema; regenerate it with `.venv/bin/{REGENERATE}`")


def test_reference_page_lists_every_key_of_every_table():
    from jaxdem.io.config import TABLES, reference_markdown
    from jaxdem.io.config.reference import _heading, _prefix

    page = reference_markdown()
    for table, model in TABLES.items():
        assert f"## {_heading(table)}\n" in page
        section = page.split(f"## {_heading(table)}\n", 1)[1].split("\n## ", 1)[0]
        for name in model.model_fields:
            if table == "" and name not in ("dim", "precision", "seed", "title", "experiment"):
                assert f"- `{name}`: " in section  # the tables, listed under the top level
                continue
            dotted = f"{_prefix(table)}.{name}" if table else name
            rows = [r for r in section.splitlines() if r.startswith(f"| `{dotted}` |")]
            assert len(rows) == 1, (table, name)
            assert len(cells(rows[0])) == 5 and cells(rows[0])[4], (table, name)  # a meaning for every key
    assert "| `stages[].axis` | integer | 0 | in [0, 1] (2D), in [0, 2] (3D) |" in page
    assert "| `sample.solid_fraction` | number | 0.4 (2D), 0.3 (3D) | in (0, 0.6] (2D), in (0, 0.5] (3D) |" in page
    assert "| `contact.dashpot` | boolean | true |" in page


def cells(row: str) -> list[str]:
    return [c.strip() for c in row.strip().strip("|").split("|")]


def _cli(*argv) -> tuple[int, str, str]:
    import contextlib
    import io

    from jaxdem.cli import main
    out, errs = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(errs):
        rc = main(list(argv))
    return rc, out.getvalue(), errs.getvalue()


def test_cli_config_subcommand():
    from jaxdem.io.config import reference_markdown

    rc, out, _ = _cli("config", "run.dt")
    assert rc == 0 and out.startswith("run.dt ") and "> 0" in out and "Time step" in out
    rc, out, _ = _cli("config", "run")
    assert rc == 0 and out.startswith("## `[run]`") and out in reference_markdown()
    rc, out, _ = _cli("config", "stages.shear")
    assert rc == 0 and '`kind = "shear"`' in out and "`stages[].axial_strain`" in out and out in reference_markdown()
    rc, out, _ = _cli("config", "stages[3].axis")
    assert rc == 0 and '"shear"' in out and '"unload"' in out and '"compaction"' not in out
    rc, out, _ = _cli("config", "materials.glass.restitution")
    assert rc == 0 and out.startswith("materials.<name>.restitution ") and "contact.dashpot" in out
    rc, out, _ = _cli("config")
    assert rc == 0 and "[run]" in out and "[stages]" in out and "set_friction" in out
    rc, out, errs = _cli("config", "run.dtt")
    assert rc == 2 and out == "" and errs.strip() == "config error: run.dtt: unknown key (did you mean 'run.dt'?)"
    rc, _, errs = _cli("config", "stages.shaer")
    assert rc == 2 and "did you mean 'stages.shear'?" in errs
