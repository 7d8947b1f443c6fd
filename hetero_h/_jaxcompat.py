"""Work-arounds for known JAX problems (explicit calls only: nothing here runs on import)."""

import os

import jax


def start_cpu_backend_single_threaded(cpu: int | None = None) -> bool:
    """Start JAX's CPU backend with a one-thread intra-op pool, if it is not running yet.

    On jax 0.10.2 (CPU) the batched LAPACK kernels (SVD, QR) split their batch over XLA's
    intra-op pool and wait for the pieces (`jax::ParallelBatchMap`); when every worker is such a
    waiting kernel (two independent batched SVDs of one `jit(vmap)` graph on a 2-thread pool),
    nothing is left to run the pieces and the call never returns (native stacks of hung runs:
    `lapack_dgesdd_ffi → ParallelBatchMap → BlockingCounter::Wait`, with or without
    `--xla_cpu_multi_thread_eigen=false`). The pool is sized by the CPU affinity when the
    backend starts, so this pins the calling thread to one CPU for that moment and restores the
    affinity at once (measurements: `docs/design.md`, "Measurements behind design choices").

    The threads XLA creates then (its pool, the dispatch threads) inherit that one-CPU affinity;
    left so, every such process would compute on the same CPU (the lowest one) whatever the
    number of cores. So, once the backend runs, their affinity is widened again to the
    process's CPUs (the pool keeps its one thread; the scheduler places it), unless `cpu` is
    given: then they stay on that CPU (one-thread processes pinned one per core).

    Call it before the first JAX computation (the CLI, the experiments and the test suite do).
    **Returns:** True if the backend was started here with one thread, False if it was already
    running (then this does nothing) or the platform has no CPU affinity.
    """
    if not hasattr(os, "sched_getaffinity"):
        return False
    from jax._src import xla_bridge

    if getattr(xla_bridge, "_backends", None):
        return False
    cpus = os.sched_getaffinity(0)
    if cpu is not None and cpu not in cpus:
        raise ValueError(f"cpu must be one of this process's CPUs {sorted(cpus)}, got {cpu!r}")
    before = _threads()
    try:
        os.sched_setaffinity(0, {min(cpus) if cpu is None else cpu})
        jax.devices()
    finally:
        os.sched_setaffinity(0, cpus)
        if cpu is None:
            for tid in _threads() - before:
                try:
                    os.sched_setaffinity(tid, cpus)
                except OSError:  # a thread that has ended meanwhile
                    pass
    return True


def _threads() -> set[int]:
    """Ids of this process's threads (Linux; empty elsewhere)."""
    try:
        return {int(t) for t in os.listdir("/proc/self/task")}
    except OSError:
        return set()
