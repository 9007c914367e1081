"""jaxdem: a differentiable discrete-element simulator for granular materials, in JAX.

``import jaxdem`` gives the same operations as the ``jaxdem`` command:
:func:`load_config`, :func:`run`, :func:`calibrate`, :func:`evaluate`, :func:`build_scene`.
"""
__version__ = "0.1.0"

import os as _os

# XLA:CPU in jaxlib 0.10.2 computes YNNPACK fusions of a small dot followed by a reduction
# wrongly past 128 KiB of output (e.g. |B s|^2 for more than 16384 float64 3-vectors): jax-md
# neighbor lists then drop pairs silently in 3D (tests/test_physics_neighbors.py detects it).
# Turn those fusions off before jax creates its CPU client. Importing jax before jaxdem
# bypasses this: set XLA_FLAGS=--xla_cpu_experimental_ynn_fusion_type= yourself then.
if "xla_cpu_experimental_ynn_fusion_type" not in _os.environ.get("XLA_FLAGS", ""):
    _os.environ["XLA_FLAGS"] = (_os.environ.get("XLA_FLAGS", "") + " --xla_cpu_experimental_ynn_fusion_type=").strip()

from jaxdem.api import (ConfigError, build_scene, calibrate, evaluate, load_config, run,  # noqa: E402
                        validate_config, versions)

__all__ = ["ConfigError", "build_scene", "calibrate", "evaluate", "load_config", "run", "validate_config", "versions",
           "__version__"]
