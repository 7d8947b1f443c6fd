import collections
import faulthandler
import os

import jax
import pytest

from hetero_h._jaxcompat import start_cpu_backend_single_threaded
from hetero_h.compile_cache import enable_compilation_cache

jax.config.update("jax_enable_x64", True)
# jax 0.10.2 CPU: batched LAPACK kernels can deadlock on a multi-thread pool (see _jaxcompat)
start_cpu_backend_single_threaded()
# the persistent compilation cache outside the clone (HETERO_H_CACHE moves it or turns it off):
# the suite's xdist workers and later runs read back what another compiled
enable_compilation_cache()


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """After each test file, drop JAX's in-memory caches of compiled programs. Each compiled CPU
    program holds ~18 memory mappings while it is cached, and a suite worker runs dozens of
    files: late in the suite a worker reached Linux's `vm.max_map_count` (65 530 mappings;
    64 954 in the hung one), after which XLA's compiler failed and the worker crashed or hung
    (CI of stop 30, and three hangs here). The programs the next file shares come back from the
    persistent compilation cache."""
    yield
    jax.clear_caches()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    """With `$HETERO_H_TEST_TIMEOUT` (seconds; `scripts/test.sh` sets it): a test still running
    after that long has every thread's traceback dumped and its process ended
    (`faulthandler.dump_traceback_later(exit=True)`: a C watchdog thread that needs no GIL, so
    it also ends a hang inside native code that holds the GIL, which `pytest-timeout` cannot);
    under xdist the worker's end reports the test as crashed."""
    limit = float(os.environ.get("HETERO_H_TEST_TIMEOUT", "0") or 0)
    if limit > 0:
        faulthandler.dump_traceback_later(limit, exit=True)
    try:
        yield
    finally:
        if limit > 0:
            faulthandler.cancel_dump_traceback_later()


def pytest_runtest_logreport(report):
    """Record each failed test in `$HETERO_H_FAILED` (set by `scripts/test.sh`; the controller
    only): `crash <node id>` for a test that brought its worker down (a native crash, or the
    `HETERO_H_TEST_TIMEOUT` guard ending a hang), `fail <node id>` for any other failure. The
    script reruns the crashed ones once, serially, and only when nothing else failed."""
    path = os.environ.get("HETERO_H_FAILED")
    if not path or not report.failed or os.environ.get("PYTEST_XDIST_WORKER"):
        return
    crashed = "crashed while running" in str(report.longrepr)
    with open(path, "a") as f:
        f.write(f"{'crash' if crashed else 'fail'} {report.nodeid}\n")


def pytest_collection_modifyitems(config, items):
    """Longest first, for xdist's `--dist loadfile` (which hands whole files to whichever worker
    is free, in this order; `scripts/test.sh` passes `--no-loadscope-reorder` so that xdist keeps
    it): the notebooks and the experiment runs (`test_experiments_*.py`, one subprocess each)
    first, then the other files by their number of tests, most first (xdist's own order), so
    that the suite does not end waiting on one long file."""
    def file_of(item):
        return str(item.path)

    counts = collections.Counter(file_of(item) for item in items)

    def key(item):
        path = file_of(item)
        long = path.endswith(".ipynb") or os.path.basename(path).startswith("test_experiments_")
        return (not long, -counts[path], path)

    items.sort(key=key)
