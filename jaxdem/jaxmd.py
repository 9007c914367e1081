"""The jax-md modules jaxdem uses (``space``, ``partition``, ``dataclasses``), without the cost of
``jax_md/__init__.py``.

That file imports every jax-md submodule: ``rigid_body`` builds its example shapes at import
(about 120 XLA compilations) and ``nn`` pulls in e3nn, flax and scipy.signal, together about 15 s
on 2 cores before any work, paid by every ``jaxdem`` command. When no ``jax_md`` is imported yet,
a package module of the same path is registered instead, whose other submodules load on first
use: a calling program's later ``import jax_md`` then works as before (``jax_md.energy``,
``from jax_md import rigid_body``), each submodule imported when first named. When the program
has imported ``jax_md`` already, that package is used as it is.

Every jaxdem module imports jax-md through this one (``from jaxdem.jaxmd import partition``).
"""
from __future__ import annotations

import importlib
import importlib.util
import sys
import types


class _LazyPackage(types.ModuleType):
    """``jax_md`` with its submodules imported when first named."""

    def __getattr__(self, name: str):
        if name.startswith("__"):
            raise AttributeError(name)
        try:
            return importlib.import_module(f"{self.__name__}.{name}")
        except ModuleNotFoundError as e:
            if e.name != f"{self.__name__}.{name}":
                raise
            raise AttributeError(f"module {self.__name__!r} has no attribute {name!r}") from None


def _register() -> None:
    if "jax_md" in sys.modules:
        return
    spec = importlib.util.find_spec("jax_md")
    if spec is None or spec.submodule_search_locations is None:
        raise ImportError("jaxdem needs jax-md (pip install -e . installs the pinned version)")
    pkg = _LazyPackage("jax_md")
    pkg.__spec__, pkg.__file__, pkg.__package__ = spec, spec.origin, "jax_md"
    pkg.__path__ = list(spec.submodule_search_locations)
    sys.modules["jax_md"] = pkg


_register()

from jax_md import dataclasses, partition, space  # noqa: E402

__all__ = ["dataclasses", "partition", "space"]
