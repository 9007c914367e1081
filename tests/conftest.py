import os
import shutil
import tempfile

# The suite compiles with XLA's classic CPU emitters. Its programs are many, small and run few steps,
# and these compile in about two thirds of the time: the whole suite, caches warm, ran in 404 s
# against 606 s with the default emitters. The library never sets this flag: for long runs the
# default emitters step faster (a 10,000-disc 2D step about 1.5x), and the benchmarks and experiments
# run with them. Set XLA_FLAGS with this flag yourself to test on the other emitters. Read when
# JAX starts its CPU backend, so before anything here computes.
_EMITTERS = "--xla_cpu_use_fusion_emitters"
if _EMITTERS not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_EMITTERS}=false".strip()

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)

# One persistent compilation cache per test session, shared by the xdist workers: many tests
# build scenes whose step programs are the same XLA program (new closures, equal HLO), which
# jit's in-memory cache cannot see. The controller makes the folder and removes it at the end;
# the workers inherit its path through the environment.
_CACHE_ENV = "JAXDEM_TEST_COMPILATION_CACHE"
_OWNER = _CACHE_ENV not in os.environ
if _OWNER:
    os.environ[_CACHE_ENV] = tempfile.mkdtemp(prefix="jaxdem-test-jit-")
jax.config.update("jax_compilation_cache_dir", os.environ[_CACHE_ENV])
# the CLI's own cache (jaxdem.app.cache), for the tests that run it in this process: the same folder
os.environ.setdefault("JAXDEM_CACHE_DIR", os.environ[_CACHE_ENV])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


@pytest.hookimpl(tryfirst=True)   # before xdist's own hook reads the groups
def pytest_collection_modifyitems(config, items):
    """A module-scoped fixture is built once per worker that runs a test using it: the tests that
    share one run on one worker (grouped by module, unless they name their own group), so its
    simulation and the fused specialisations it compiles are made once, not on both workers."""
    for item in items:
        if item.get_closest_marker("xdist_group") is not None:
            continue
        info = getattr(item, "_fixtureinfo", None)
        defs = info.name2fixturedefs.values() if info is not None else ()
        if any(d[-1].scope == "module" for d in defs):
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))


def pytest_unconfigure(config):
    if _OWNER and not hasattr(config, "workerinput"):
        shutil.rmtree(os.environ[_CACHE_ENV], ignore_errors=True)


# JAXDEM_TEST_FUSED_LOG=<file>: append one line per fused-pass target a test process registers
# (dtype and feature flags, seconds to compile or load its handler, the test): which tests bring
# which compiled specialisations of the fused kernel.
if os.environ.get("JAXDEM_TEST_FUSED_LOG"):
    import time as _time

    from jaxdem.engine import fused as _fused

    _plain_target = _fused._target

    def _logged_target(dtype, flags):
        new = _fused._TARGET.format(__import__("numpy").dtype(dtype).name, flags) not in _fused._registered
        t0 = _time.perf_counter()
        name = _plain_target(dtype, flags)
        if new:
            with open(os.environ["JAXDEM_TEST_FUSED_LOG"], "a") as f:
                f.write(f"{name} {_time.perf_counter() - t0:.2f} {os.getpid()} "
                        f"{os.environ.get('PYTEST_CURRENT_TEST', '?')}\n")
        return name

    _fused._target = _logged_target
