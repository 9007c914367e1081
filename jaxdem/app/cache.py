"""JAX's persistent compilation cache for the ``jaxdem`` command: a second run of the same kind of
scene loads its compiled programs from disk instead of compiling them again.

The cache lives in ``$JAXDEM_CACHE_DIR`` when that is set (empty or ``off``: no cache), else next to
Numba's (``$NUMBA_CACHE_DIR/jaxdem_xla`` when that is set, else ``$XDG_CACHE_HOME/jaxdem/xla``, by
default ``~/.cache/jaxdem/xla``), capped at :data:`MAX_BYTES` (JAX evicts the least recently used
entries). Every program is cached, however short its compile: a run's scene set-up compiles many
small ones. Programs with host callbacks (the binned neighbor search on the CPU) are not cacheable
and are compiled each time. A cached program is the compiled program itself, so results are bitwise
those of a fresh compile.
"""
from __future__ import annotations

import os
from pathlib import Path

#: Largest size of the cache folder (bytes).
MAX_BYTES = 2 * 2**30


def cache_dir() -> Path | None:
    """The folder of the persistent compilation cache, or None when it is switched off."""
    explicit = os.environ.get("JAXDEM_CACHE_DIR")
    if explicit is not None:
        return None if explicit.strip().lower() in ("", "off", "0", "none") else Path(explicit).expanduser()
    numba_dir = os.environ.get("NUMBA_CACHE_DIR")
    if numba_dir:
        return Path(numba_dir) / "jaxdem_xla"
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "jaxdem" / "xla"


def enable_compilation_cache() -> Path | None:
    """Point JAX's persistent compilation cache at :func:`cache_dir` (creating it); returns the
    folder, or None when switched off or not writable (the run then compiles as usual)."""
    folder = cache_dir()
    if folder is None:
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    if not os.access(folder, os.W_OK):
        return None
    import jax
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    jax.config.update("jax_compilation_cache_max_size", MAX_BYTES)
    return folder
