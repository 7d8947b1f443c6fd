import os

import jax
import pytest

from hetero_h._jaxcompat import start_cpu_backend_single_threaded
from hetero_h.compile_cache import enable_compilation_cache

jax.config.update("jax_enable_x64", True)
# jax 0.10.2 CPU: programs run inline, not dispatched to a second thread while the next one
# compiles (jax-ml/jax#25861: asynchronous CPU dispatch can hang with callbacks; read when the
# backend starts, so set before it)
jax.config.update("jax_cpu_enable_async_dispatch", False)
# jax 0.10.2 CPU: batched LAPACK kernels can deadlock on a multi-thread pool (see _jaxcompat)
start_cpu_backend_single_threaded()
# the persistent compilation cache outside the clone (HETERO_H_CACHE moves it or turns it off):
# the suite's xdist workers and later runs read back what another compiled
enable_compilation_cache()


@pytest.fixture
def no_cache_writes():
    """Compile without writing the persistent compilation cache (reads stay on): programs with
    `throw=True` under `jit` hold `equinox.error_if`'s callback, and jax 0.10.2 hung serialising
    one into the cache (a suite worker idle in `compilation_cache.put_executable_and_time`, in
    `test_robust_throw.py`; jax skips cache writes only for its older host callbacks). A write is
    skipped below the minimum compile time, so that is raised for the test."""
    key = "jax_persistent_cache_min_compile_time_secs"
    old = getattr(jax.config, key)
    jax.config.update(key, 1e9)
    yield
    jax.config.update(key, old)


def pytest_runtest_logreport(report):
    """Record each failed test in `$HETERO_H_FAILED` (set by `scripts/test.sh`; the controller
    only): `crash <node id>` for a test that brought its worker down (a native crash, or the
    `--timeout` guard ending a hang), `fail <node id>` for any other failure. The script reruns
    the crashed ones once, serially, and only when nothing else failed."""
    path = os.environ.get("HETERO_H_FAILED")
    if not path or not report.failed or os.environ.get("PYTEST_XDIST_WORKER"):
        return
    crashed = "crashed while running" in str(report.longrepr)
    with open(path, "a") as f:
        f.write(f"{'crash' if crashed else 'fail'} {report.nodeid}\n")


def pytest_collection_modifyitems(config, items):
    """Longest first (xdist hands whole files to whichever worker is free, in collection order):
    the notebooks and the experiment runs (`test_experiments_*.py`, one subprocess each, the
    longest files) go to the front, so that the suite does not end waiting on one of them."""
    def long(item):
        path = str(item.path)
        return path.endswith(".ipynb") or os.path.basename(path).startswith("test_experiments_")

    items.sort(key=lambda item: not long(item))
