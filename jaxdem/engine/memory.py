"""The process's own memory: what the C heap keeps after large temporaries are freed."""
from __future__ import annotations


def return_free_memory() -> None:
    """Give the C heap's free pages back to the system (glibc's ``malloc_trim``; nothing
    elsewhere). Scene set-up and XLA's compiler free their temporaries into the heap, which
    keeps them resident: at 10⁶ spheres about 160 MiB after a scene's set-up and 190 MiB after
    compiling a chunk, which the chunk's own working set would then come on top of
    (docs/performance.md, neighbor builds and memory). Called after both; it takes
    milliseconds."""
    global _malloc_trim
    if _malloc_trim is None:
        import ctypes
        try:
            _malloc_trim = ctypes.CDLL(None).malloc_trim
            _malloc_trim.argtypes, _malloc_trim.restype = (ctypes.c_size_t,), ctypes.c_int
        except (AttributeError, OSError):   # not glibc
            _malloc_trim = False
    if _malloc_trim:
        _malloc_trim(0)


_malloc_trim = None
