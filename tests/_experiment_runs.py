"""Helpers of the experiment smoke tests (`test_experiments_a.py`, `test_experiments_b.py`).

The experiments run in a subprocess with a hard timeout: a hang inside XLA cannot be interrupted
from Python (jax 0.10.2 CPU: batched LAPACK on a multi-thread pool could wedge), and the
one-thread pool flag only acts before JAX's backend starts, which in pytest has already happened.
"""

import json
import math
import os
import re
import subprocess
import sys

#: the hang guard of every experiment smoke run: far above a run's time on a quiet machine
#: (≤ 2 min), so that a loaded machine (4 min measured at load 12) does not fail it
HANG_GUARD_S = 1200


def run_script(script: str, out, timeout: float = HANG_GUARD_S) -> dict:
    """Run `script` (Python source; argv[1] is `out`) with the one-thread XLA CPU pool; it writes
    `out/summary.json`, which is returned. `timeout` is a hang guard, not a time limit."""
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false").strip()
    proc = subprocess.run([sys.executable, "-c", script, str(out)], env=env, capture_output=True,
                          text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return json.loads((out / "summary.json").read_text())


def load(path) -> dict:
    """A results JSON written by `hetero_h.experiment.save_results`."""
    with open(path, encoding="utf-8") as f:
        return json.load(f)


def finite(v) -> bool:
    """Every float in a nested dict/list structure is finite."""
    if isinstance(v, dict):
        return all(finite(x) for x in v.values())
    if isinstance(v, (list, tuple)):
        return all(finite(x) for x in v)
    if isinstance(v, float):
        return math.isfinite(v)
    return True


def check_claims(rows, expected) -> dict:
    """The claim rows of a quick run are, in order, those of `expected` ((claim prefix, holds)
    pairs: holds True/False is the verdict the quick configuration must give, None an
    illustration, a tuple the verdicts allowed); returns the measured texts in row order."""
    got = [(c, h) for c, _, h in rows]
    assert len(got) == len(expected), [c for c, _ in got]
    out = []
    for (claim, holds), (prefix, want), (_, measured, _) in zip(got, expected, rows, strict=True):
        assert claim.startswith(prefix), (claim, prefix)
        ok = holds in want if isinstance(want, tuple) else holds is want
        assert ok, f"{claim!r}: holds {holds}, expected {want} — measured: {measured}"
        out.append(measured)
    return out


#: a decimal number, as the claim texts write them (`0.074`, `8.8e-16`), as one regex group
NUM = r"([-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?)"


def number(text: str, pattern: str) -> float:
    """The number at `{}` of regex `pattern` (its other parts literal regex) in `text`, a
    claim's measured text."""
    pattern = pattern.replace("{}", NUM)
    m = re.search(pattern, text)
    assert m, f"{pattern!r} not in {text!r}"
    return float(m.group(1))
