"""Small scenes shared by the tests/test_robust_*.py files (no tests here)."""
from __future__ import annotations

import copy

GLASS = {"young_modulus": 4.8e10, "poisson_ratio": 0.2, "density": 2800.0, "friction": 0.3, "restitution": 0.8}


def approach_scene(**run) -> dict:
    """Three spheres over a wall, with gravity, friction and damping; the third one flies in
    from afar, so that the neighbor list (capacity multiplier 1) must grow mid-run."""
    raw = {
        "dim": 3, "precision": "float64",
        "materials": {"glass": dict(GLASS)},
        "particles": {"material": "glass", "radius": [0.01, 0.01, 0.008],
                      "position": [[0.0, 0.0, 0.0105], [0.0205, 0.0, 0.0105], [0.08, 0.003, 0.012]],
                      "velocity": [[0.5, 0.0, 0.0], [-0.5, 0.1, 0.0], [-12.0, 0.0, 0.0]],
                      "angular_velocity": [[0.0, 0.0, 5.0], [0.0, 0.0, 0.0], [0.0, 3.0, 0.0]]},
        "walls": [{"point": [0.0, 0.0, 0.0], "normal": [0.0, 0.0, 1.0]}],
        "neighbors": {"capacity_multiplier": 1.0},
        "run": {"dt_factor": 0.3, "steps": 3000, "record_every": 7, "trajectory": True, "trajectory_every": 21,
                "gravity": [0.0, 0.0, -9.81], "chunk_steps": 700, "progress": False},
    }
    raw["run"].update(run)
    return copy.deepcopy(raw)


def pair_scene(**run) -> dict:
    """Two overlapping glass spheres at rest in a small periodic cell (they repel, fly apart
    and meet again through the cell)."""
    raw = {
        "dim": 3, "precision": "float64",
        "materials": {"glass": {"young_modulus": 4.8e10, "poisson_ratio": 0.2, "density": 2800.0}},
        "particles": {"material": "glass", "radius": [0.01, 0.01], "position": [[0, 0, 0], [0.019, 0, 0]],
                      "velocity": [[0, 0, 0], [0, 0, 0]]},
        "cell": {"box": [[0.05, 0, 0], [0, 0.05, 0], [0, 0, 0.05]]},
        "run": {"steps": 400, "record_every": 10, "progress": False},
    }
    raw["run"].update(run)
    return raw


def wall_scene(speed: float, **run) -> dict:
    """One sphere just above a rigid wall, moving down at ``speed``."""
    raw = {
        "dim": 3, "precision": "float64",
        "materials": {"glass": {"young_modulus": 4.8e10, "poisson_ratio": 0.2, "density": 2800.0}},
        "particles": {"material": "glass", "radius": [0.01], "position": [[0.0, 0.0, 0.0101]],
                      "velocity": [[0.0, 0.0, -speed]]},
        "walls": [{"point": [0.0, 0.0, 0.0], "normal": [0.0, 0.0, 1.0]}],
        "run": {"steps": 200, "record_every": 1, "progress": False},
    }
    raw["run"].update(run)
    return raw
