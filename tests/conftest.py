"""Session fixtures shared by all tests; the builders live in ``testkit``.

One JAX persistent compilation cache serves the whole test run: many tests compile the
same tiny configs (a new ``prefekf.run`` builds new closures, so JAX's in-memory cache
misses, but the program is the same and the persistent cache hits). A cached executable
is the same binary, so results are unchanged. The folder is a fresh temporary one for
each run (never the user's cache folder: ``enable_compile_cache`` keeps a folder that is
already configured), is handed to every subprocess the tests start through the
environment, and is removed at the end; so is the generated-dataset cache when
``PREFEKF_CACHE_DIR`` is unset, as in CI."""

from __future__ import annotations

import os
import shutil
import tempfile

import pytest

# Tests compile thousands of small programs and run most of them for milliseconds, so
# compilation is most of the suite's time (BENCHMARKS.md, "Test suite"). Two XLA:CPU
# settings make it cheaper and compute the same functions (rounding may differ in the last
# bits, as it does between machines, which no test relies on): LLVM at optimisation level
# 0, and XLA's classic loop emitters for fused elementwise code instead of the newer MLIR
# fusion emitters, which take longer to compile small programs (BENCHMARKS.md, "Test
# suite", measures each).
# Set before JAX starts its CPU backend, and inherited by every subprocess a test starts.
# A flag the developer already set in XLA_FLAGS wins.
_XLA_TEST_FLAGS = ("--xla_backend_optimization_level=0", "--xla_cpu_use_fusion_emitters=false")
for _flag in _XLA_TEST_FLAGS:
    if _flag.split("=")[0] not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_flag}".strip()

from prefekf.data.datasets import make_synthetic  # noqa: E402

#: Set by the process that created the cache folder (pytest, or the xdist controller), so
#: that worker processes and the subprocesses tests start use the same one.
_OWNER = "PREFEKF_TEST_JAX_CACHE_OWNER"
_created: list[str] = []


def pytest_configure(config):
    import jax
    from jax.experimental.compilation_cache import compilation_cache as cc

    folder = os.environ.get("JAX_COMPILATION_CACHE_DIR") if os.environ.get(_OWNER) else None
    if not folder:
        folder = tempfile.mkdtemp(prefix="prefekf-tests-jax-cache-")
        os.environ[_OWNER] = str(os.getpid())
        _created.append(folder)
    if not os.environ.get("PREFEKF_CACHE_DIR"):
        # generated datasets go to a throwaway folder, as in CI, never the user's cache
        os.environ["PREFEKF_CACHE_DIR"] = tempfile.mkdtemp(prefix="prefekf-tests-data-cache-")
        _created.append(os.environ["PREFEKF_CACHE_DIR"])
    # the environment: subprocesses (prefekf run, annotate servers, Ray workers) read it at import
    os.environ["JAX_COMPILATION_CACHE_DIR"] = folder
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    cc.reset_cache()


def pytest_unconfigure(config):
    for folder in _created:
        shutil.rmtree(folder, ignore_errors=True)


@pytest.fixture(scope="session")
def jax_cache_dir() -> str:
    """The run's JAX compilation cache folder (for flags such as ``sweep --jax-cache``)."""
    return os.environ["JAX_COMPILATION_CACHE_DIR"]


@pytest.fixture(scope="session")
def synth():
    return make_synthetic(seed=0)
