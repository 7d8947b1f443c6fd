"""Scale-out of the Monte Carlo: one-thread processes and CPU devices, trials per second.

    python benchmarks/bench_scaleout.py [--quick] [--trials T] [--reps R] [--json PATH]

`montecarlo.run` of the LAPACK-free normalised DLT (`normalized_dlt(x, xp).reshape(9)`, n = 50,
σ = 1 px, with a reference: every moment accumulated) in four layouts, each a set of worker
processes started once (JAX set up before its backend starts, one compiling warm-up run):

- `1 one-thread process`: `hetero_h.scaleout.start()` (the one-thread CPU pool of `_jaxcompat`,
  pinned to the first CPU), `devices=None`;
- `2 one-thread processes`: two such processes under `jax.distributed` (127.0.0.1, gloo), each
  pinned to its own CPU, `devices=jax.devices()` (one CPU device each);
- `1 device (default threads)`: XLA's default intra-op threads, `devices=None`;
- `2 CPU devices (default threads)`: `jax_num_cpu_devices=2`, `devices=jax.devices()`.
- `1 one-thread process pinned to CPU 0`: the one-thread pool left on the lowest CPU, as
  `_jaxcompat` did before (every such process on a machine then shares that CPU).

The timed runs are interleaved (layout A, B, C, D, A, B, ...; idle workers wait on a pipe and
use no CPU), `R` repetitions of `T` trials each; the figure is the median of `MCResult.seconds`
(the slowest process for the two-process layout), with the CPU time all the layout's processes
spent per trial (`time.process_time`, every thread) and the cores that amounts to (CPU time /
wall time): on a loaded machine the wall-time ratios follow the CPU the layout was given, the
CPU time per trial says what the layout costs. Goals (issue 12): two one-thread processes
≥ 1.7× one; two CPU devices ≥ 1.2× one device; ≥ 1e5 trials/s. The load average is printed
before and after: on a shared machine the ratios of one run are what to read.
"""

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
LAYOUTS = {  # name: (processes, worker mode)
    "1 one-thread process": (1, "one_thread"),
    "2 one-thread processes": (2, "distributed"),
    "1 device (default threads)": (1, "default"),
    "2 CPU devices (default threads)": (1, "two_devices"),
    "1 one-thread process pinned to CPU 0": (1, "pinned"),
}
GOALS = {"2 one-thread processes": ("1 one-thread process", 1.7),
         "2 CPU devices (default threads)": ("1 device (default threads)", 1.2)}
TRIALS_GOAL = 1e5


def worker(mode: str, rank: int, port: int, chunk: int) -> None:
    """A worker: set JAX up for `mode`, compile, then run `go T` commands from stdin."""
    sys.path.insert(0, str(ROOT))
    sys.path.insert(0, str(HERE))
    import jax

    jax.config.update("jax_enable_x64", True)
    from hetero_h import scaleout

    if mode == "one_thread":
        scaleout.start()
    elif mode == "pinned":  # the one-thread pool as _jaxcompat left it before (on the lowest CPU)
        from hetero_h._jaxcompat import start_cpu_backend_single_threaded

        start_cpu_backend_single_threaded(cpu=min(os.sched_getaffinity(0)))
    elif mode == "distributed":
        scaleout.initialize(f"127.0.0.1:{port}", 2, rank, timeout=120)
    elif mode == "two_devices":
        jax.config.update("jax_num_cpu_devices", 2)
    devices = None if mode in ("one_thread", "pinned", "default") else jax.devices()
    from bench_montecarlo import estimator, scene

    from hetero_h import montecarlo as mc

    H, x, xp = scene()

    def run(trials):
        return mc.run(estimator, x, xp, mc.iid(1.0), trials=trials, key=jax.random.key(0),
                      chunk_size=chunk, reference=H.reshape(9), progress=False, devices=devices)

    run(chunk * len(devices or [None]))  # compile (`chunk` trials per device and step)
    print(f"ready {jax.devices()}", flush=True)
    for line in sys.stdin:
        cmd = line.split()
        if not cmd or cmd[0] != "go":
            break
        c0 = time.process_time()  # every thread of this process
        r = run(int(cmd[1]))
        cpu = time.process_time() - c0
        assert r.n == int(cmd[1]), r
        print(f"seconds {r.seconds!r} trace {r.trace!r} cpu {cpu!r}", flush=True)


class _Layout:
    def __init__(self, name: str, chunk: int):
        n, mode = LAYOUTS[name]
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        self.name = name
        self.procs = [
            subprocess.Popen([sys.executable, __file__, "--worker", mode, "--rank", str(i), "--port", str(port),
                              "--chunk", str(chunk)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                             text=True, env={**os.environ, "HETERO_H_LOCAL_RANK": str(i)})
            for i in range(n)]
        for p in self.procs:
            line = self._reply(p, "ready")
        self.devices = line.split(" ", 1)[1].strip()
        self.seconds: list[float] = []
        self.cpu: list[float] = []  # CPU seconds of all the layout's processes
        self.trace = None

    def _reply(self, p, word: str) -> str:
        """The worker's next line starting with `word` (gloo prints its own lines on stdout)."""
        for line in p.stdout:
            if line.startswith(word):
                return line
        raise RuntimeError(f"{self.name}: worker exited (status {p.wait()})")

    def rep(self, trials: int) -> None:
        for p in self.procs:
            p.stdin.write(f"go {trials}\n")
            p.stdin.flush()
        out = [self._reply(p, "seconds").split() for p in self.procs]
        self.seconds.append(max(float(o[1]) for o in out))
        self.cpu.append(sum(float(o[5]) for o in out))
        traces = {o[3] for o in out}
        assert len(traces) == 1, f"{self.name}: processes disagree: {traces}"
        self.trace = float(traces.pop())

    def close(self) -> None:
        for p in self.procs:
            p.stdin.write("quit\n")
            p.stdin.flush()
        for p in self.procs:
            p.wait(timeout=60)


def measure(trials: int = 32768, reps: int = 5, chunk: int = 2048, layouts=None) -> dict:
    """Trials per second of each layout (medians of `reps` interleaved runs of `trials`)."""
    names = list(layouts or LAYOUTS)
    load_before = os.getloadavg()
    started = []
    try:
        for name in names:  # one after the other: compilations do not overlap
            started.append(_Layout(name, chunk))
        for _ in range(reps):
            for lay in started:
                lay.rep(trials)
    finally:
        for lay in started:
            lay.close()
    rates = {lay.name: trials / statistics.median(lay.seconds) for lay in started}
    traces = [lay.trace for lay in started]
    return dict(trials=trials, reps=reps, chunk=chunk, load_before=load_before, load_after=os.getloadavg(),
                rates=rates, seconds={lay.name: lay.seconds for lay in started},
                cpu_per_trial={lay.name: statistics.median(lay.cpu) / trials for lay in started},
                devices={lay.name: lay.devices for lay in started},
                trace_spread=(max(traces) - min(traces)) / max(traces))


def report(m: dict) -> str:
    lines = [f"n = 50, {m['trials']} trials per run, chunk {m['chunk']}, median of {m['reps']} interleaved runs; "
             f"load average {m['load_before'][0]:.2f} before, {m['load_after'][0]:.2f} after "
             f"({os.cpu_count()} CPUs)", "",
             "| layout | trials/s | ratio | goal | CPU µs per trial | cores used | seconds per run |",
             "|---|---|---|---|---|---|---|"]
    for name, rate in m["rates"].items():
        base, goal = GOALS.get(name, (None, None))
        ratio = f"{rate / m['rates'][base]:.2f}× {base}" if base in m["rates"] else ""
        lines.append(f"| {name} | {rate:,.0f} | {ratio} | {'' if goal is None else f'≥ {goal}×'} | "
                     f"{m['cpu_per_trial'][name] * 1e6:.1f} | {m['cpu_per_trial'][name] * rate:.2f} | "
                     f"{', '.join(f'{s:.3f}' for s in m['seconds'][name])} |")
    best = max(m["rates"].values())
    lines += ["", f"best {best:,.0f} trials/s = {best / TRIALS_GOAL:.2f}× the 1e5/s goal; relative spread of "
              f"tr(cov) over the layouts {m['trace_spread']:.1e}"]
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="8192 trials, 3 repetitions")
    p.add_argument("--trials", type=int, default=None)
    p.add_argument("--reps", type=int, default=None)
    p.add_argument("--chunk", type=int, default=2048)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    p.add_argument("--rank", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--port", type=int, default=0, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.worker:
        return worker(a.worker, a.rank, a.port, a.chunk)
    t0 = time.perf_counter()
    m = measure(a.trials or (8192 if a.quick else 32768), a.reps or (3 if a.quick else 5), a.chunk)
    print(report(m))
    print(f"\n({time.perf_counter() - t0:.0f} s)")
    if a.json:
        a.json.write_text(json.dumps(m, indent=1))
    return m


if __name__ == "__main__":
    main()
