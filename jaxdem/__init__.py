"""jaxdem: a differentiable discrete-element simulator for granular materials, in JAX.

``import jaxdem`` gives the same operations as the ``jaxdem`` command:
:func:`load_config`, :func:`run`, :func:`build_scene`.
"""
__version__ = "0.1.0"

from jaxdem.api import ConfigError, build_scene, load_config, run, validate_config, versions  # noqa: E402

__all__ = ["ConfigError", "build_scene", "load_config", "run", "validate_config", "versions", "__version__"]
