"""Running on many cores, GPUs and hosts: the device layout of the Monte Carlo, set up once.

`montecarlo.run(..., devices=)` splits the trials over any 1-D set of devices, local or spread
over processes (its docstring says how, and what stays identical). This module is the set-up
around it for entry points (the CLI, scripts): it must run **before JAX's backend starts**.

- One process, several devices: [`start`][]`(devices=N)` (N CPU devices with XLA's default
  threads, via `jax_num_cpu_devices`, or N GPUs) and [`select_devices`][]`(N)`. On CPU only
  for LAPACK-free estimators (`montecarlo.lapack_primitives`).
- Several processes: [`initialize`][] calls `jax.distributed.initialize` with JAX's CPU
  collectives set to gloo, then starts a one-thread CPU backend (optionally pinned to the CPU
  of its local rank), so that N one-thread processes on one machine use N cores and batched
  LAPACK cannot deadlock. Every process then runs the same program with
  `devices=jax.devices()`, the global device list.
- On one machine [`launch`][] starts N such processes (`hetero-h ... --processes N`): a free
  port on 127.0.0.1, process 0's output on the terminal, the others' in log files shown if
  they fail; a failed process stops the rest.

Across hosts, run the same command on every host with the coordinator's address (any free port
on process 0's host), the process count and each host's process id, e.g.

    hetero-h reproduce --coordinator host0:8476 --num-processes 2 --process-id 0   # on host0
    hetero-h reproduce --coordinator host0:8476 --num-processes 2 --process-id 1   # on host1

or, under a launcher JAX detects by itself (SLURM, Open MPI, Kubernetes...), `srun hetero-h
reproduce --distributed`. Process 0 writes the results; the others compute the same numbers and
write theirs to a temporary folder.
"""

import contextlib
import os
import re
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ._jaxcompat import start_cpu_backend_single_threaded

__all__ = ["devices_arg", "initialize", "launch", "local_rank", "output_folder", "select_devices", "start"]

_LOCAL_RANK_VARS = ("HETERO_H_LOCAL_RANK", "SLURM_LOCALID", "OMPI_COMM_WORLD_LOCAL_RANK",
                    "MV2_COMM_WORLD_LOCAL_RANK", "LOCAL_RANK")


def devices_arg(text):
    """`--devices` value: `"all"`, or a positive integer (devices per process)."""
    if isinstance(text, str) and text.strip().lower() == "all":
        return "all"
    try:
        n = int(text)
    except (TypeError, ValueError):
        n = 0
    if n < 1:
        raise ValueError(f"devices must be 'all' or a positive integer, got {text!r}")
    return n


def _backend_started() -> bool:
    from jax._src import xla_bridge

    return bool(getattr(xla_bridge, "_backends", None))


def local_rank(process_id: int | None = None) -> int:
    """This process's rank among the processes of its machine: from the launcher's environment
    (`HETERO_H_LOCAL_RANK`, `SLURM_LOCALID`, `OMPI_COMM_WORLD_LOCAL_RANK`, ...), else
    `process_id`, else 0."""
    for var in _LOCAL_RANK_VARS:
        if os.environ.get(var, "").isdigit():
            return int(os.environ[var])
    return int(process_id or 0)


def _own_cpu(rank: int):
    if not hasattr(os, "sched_getaffinity"):
        return None
    cpus = sorted(os.sched_getaffinity(0))
    return cpus[rank % len(cpus)]


def initialize(coordinator_address: str | None = None, num_processes: int | None = None,
               process_id: int | None = None, *, one_thread: bool = True, pin: bool = False,
               timeout: int = 120) -> None:
    """`jax.distributed.initialize(coordinator_address, num_processes, process_id)` with the CPU
    collectives set to gloo (all `None`: JAX detects the cluster, e.g. SLURM), then the backend
    started; with `one_thread` (the default) with a one-thread CPU pool
    (`_jaxcompat.start_cpu_backend_single_threaded`), whose thread the scheduler places on any
    of the process's CPUs, or, with `pin`, keeps on the CPU of this process's
    [`local_rank`][] (one core per process on a dedicated machine; on a shared one the
    scheduler does better). Must run before JAX's backend starts (`RuntimeError` otherwise).
    `timeout`: seconds to wait for the other processes."""
    import jax

    if _backend_started():
        raise RuntimeError("initialize must run before JAX's backend starts (before the first "
                           "jax.devices() or computation)")
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address, num_processes, process_id,
                               initialization_timeout=timeout)
    from jax._src import distributed

    pid = distributed.global_state.process_id
    if one_thread:
        start_cpu_backend_single_threaded(cpu=_own_cpu(local_rank(pid)) if pin else None)
    jax.devices()


def _cpu_devices_requested() -> int:
    import jax

    n = int(jax.config.jax_num_cpu_devices)
    if n > 0:
        return n
    m = re.search(r"--xla_force_host_platform_device_count=(\d+)", os.environ.get("XLA_FLAGS", ""))
    return int(m.group(1)) if m else 1


def start(devices=None, *, coordinator_address: str | None = None, num_processes: int | None = None,
          process_id: int | None = None, distributed: bool = False):
    """Start JAX for an entry point and return the Monte Carlo device list (`None`: one device).

    - `devices`: `None`, `"all"` or N (devices per process; on CPU N devices are created with
      `jax_num_cpu_devices` unless `XLA_FLAGS` asks for them). Several CPU devices run on XLA's
      default threads; otherwise the CPU pool has one thread (`_jaxcompat`).
    - `coordinator_address`, `num_processes`, `process_id`, or `distributed=True` (JAX's cluster
      detection): several processes ([`initialize`][]); `devices` then defaults to `"all"`.
    """
    import jax

    multi = distributed or coordinator_address is not None or num_processes is not None
    spec = devices_arg(devices) if devices is not None else ("all" if multi else None)
    if isinstance(spec, int) and spec > 1 and int(jax.config.jax_num_cpu_devices) < 0 and \
            "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
        jax.config.update("jax_num_cpu_devices", spec)
    many_cpu = (spec == "all" and not multi and _cpu_devices_requested() > 1) or (
        isinstance(spec, int) and spec > 1)
    if multi:
        initialize(coordinator_address, num_processes, process_id, one_thread=not many_cpu)
    elif not many_cpu:
        start_cpu_backend_single_threaded()
    return None if spec is None else select_devices(spec)


def select_devices(spec) -> list:
    """`"all"`: `jax.devices()` (every process's); N: the first N devices of every process, in
    `jax.devices()` order. `ValueError` when a process has fewer than N."""
    import jax

    spec = devices_arg(spec)
    devs = jax.devices()
    if spec == "all":
        return devs
    by_proc: dict[int, list] = {}
    for d in devs:
        by_proc.setdefault(d.process_index, []).append(d)
    short = {p: len(v) for p, v in by_proc.items() if len(v) < spec}
    if short:
        raise ValueError(
            f"devices={spec} per process, but process(es) {sorted(short)} have only "
            f"{min(short.values())} {devs[0].platform} device(s); on CPU set XLA_FLAGS="
            f"--xla_force_host_platform_device_count={spec} before JAX starts (hetero_h.scaleout.start does)"
        )
    return [d for v in by_proc.values() for d in v[:spec]]


@contextlib.contextmanager
def output_folder(out):
    """`out` in process 0 (or a single process); a temporary folder, removed afterwards, in the
    others, so that only one process writes results and checkpoints."""
    import jax

    if out is None:  # a command that writes nothing unless asked (`hetero-h estimate` without --out)
        yield None
        return
    if jax.process_count() == 1 or jax.process_index() == 0:
        yield Path(out)
        return
    with tempfile.TemporaryDirectory(prefix=f"hetero_h_p{jax.process_index()}_") as tmp:
        yield Path(tmp)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _strip(argv: list[str], option: str) -> list[str]:
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == option:
            skip = True
        elif not a.startswith(option + "="):
            out.append(a)
    return out


def launch(argv: list[str], processes: int, *, module: str = "hetero_h", timeout: float | None = None,
           poll: float = 0.2) -> int:
    """Run `python -m module *argv` as `processes` processes on this machine under
    `jax.distributed` (coordinator on a free port of 127.0.0.1; `--processes` is removed from
    `argv` and `--coordinator`, `--num-processes`, `--process-id` added; `HETERO_H_LOCAL_RANK`
    is the process id). Process 0 writes to this terminal; the others' output goes to log
    files, printed if they fail. When one process fails the others are stopped.
    **Returns:** the first non-zero exit status, or 0."""
    if processes < 1:
        raise ValueError(f"processes must be >= 1, got {processes!r}")
    argv = _strip(list(argv), "--processes")
    port = _free_port()
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[1])
    env["PYTHONPATH"] = os.pathsep.join([root, *filter(None, [env.get("PYTHONPATH")])])
    procs, logs = [], []
    with tempfile.TemporaryDirectory(prefix="hetero_h_launch_") as tmp:
        for i in range(processes):
            cmd = [sys.executable, "-m", module, *argv, "--coordinator", f"127.0.0.1:{port}",
                   "--num-processes", str(processes), "--process-id", str(i)]
            penv = {**env, "HETERO_H_LOCAL_RANK": str(i)}
            if i == 0:
                procs.append(subprocess.Popen(cmd, env=penv))
                logs.append(None)
            else:
                log = open(Path(tmp) / f"process{i}.log", "w+")  # noqa: SIM115 - closed below
                procs.append(subprocess.Popen(cmd, env=penv, stdout=log, stderr=subprocess.STDOUT))
                logs.append(log)
        t0, rc = time.monotonic(), 0
        try:
            while any(p.poll() is None for p in procs):
                failed = [p.returncode for p in procs if p.returncode not in (None, 0)]
                if failed or (timeout is not None and time.monotonic() - t0 > timeout):
                    rc = failed[0] if failed else 124
                    break
                time.sleep(poll)
        finally:
            for p in procs:
                if p.poll() is None:
                    p.terminate()
            for p in procs:
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
            rc = rc or next((p.returncode for p in procs if p.returncode), 0)
            for i, log in enumerate(logs):
                if log is None:
                    continue
                if procs[i].returncode:
                    log.seek(0)
                    text = log.read()
                    print(f"--- process {i} (exit {procs[i].returncode}), last lines:\n{text[-4000:]}",
                          file=sys.stderr)
                log.close()
    return int(rc)
