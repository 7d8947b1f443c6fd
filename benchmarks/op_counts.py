"""StableHLO op counts of the library's main programs (compile time tracks op count).

    python benchmarks/op_counts.py [--json PATH]

Each program is lowered (not compiled) on one instance of the shapes the latency budgets name
(n = 50; joint 4 × 50) and the operations of the whole module are counted, private functions
included, once each. Budgets (issue 24) are printed beside the counts.
"""

import argparse
import json
import re
import sys
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import hetero_h as hh  # noqa: E402
from hetero_h import synthetic  # noqa: E402

_OP = re.compile(r"^\s*(?:%[\w#:, %]+ = )?\"?([a-z_]+\.[a-z_.]+)")

BUDGETS = {
    "normalized_dlt": 1200,
    "normalized_dlt_noise_jacobian": 1000,
    "fit": 1500,
    "jacfwd(normalized_dlt)": None,
    "robust_homography": 4000,
    "joint weighted 4x50": 2500,  # session 10b: 3200 (10: 3808, 3889 after the Frame commit); per-plane step ~1230
    "joint ml 4x50": 3500,  # session 10b: 4348 (10: 4947, 5037 after the Frame commit)
}


def count_ops(fn, *args) -> int:
    """Operations in the StableHLO module of `jax.jit(fn)` at `args` (func.return etc. included)."""
    text = jax.jit(fn).lower(*args).as_text()
    return sum(1 for line in text.splitlines() if _OP.match(line) and "func.func" not in line)


def programs():
    scene = synthetic.random_scene(jax.random.key(0), synthetic.SceneConfig.single_plane(n=50))
    x, xp = synthetic.add_noise(jax.random.key(1), *scene.plane(0), sigma=1.0)
    s4 = synthetic.random_scene(jax.random.key(4), synthetic.SceneConfig.szpak(n_planes=4, points_per_plane=50))
    planes = list(zip(*s4.noisy(jax.random.key(5), sigma=1.0), strict=True))
    rng = np.random.default_rng(0)
    out_x = np.asarray(x).copy()
    out_xp = np.asarray(xp).copy()
    out_xp[:15] = rng.uniform(0, 640, (15, 2))
    yield "normalized_dlt", hh.normalized_dlt, (x, xp)
    yield "normalized_dlt_noise_jacobian", hh.normalized_dlt_noise_jacobian, (x, xp)
    yield "fit", lambda a, b: hh.fit(a, b), (x, xp)
    yield "jacfwd(normalized_dlt)", jax.jacfwd(hh.normalized_dlt), (x, xp)
    yield "robust_homography", lambda a, b: hh.robust_homography(a, b, key=jax.random.key(0)), (jnp.asarray(out_x), jnp.asarray(out_xp))
    yield "joint weighted 4x50", lambda p: hh.joint_homographies(p, method="weighted"), (planes,)
    yield "joint ml 4x50", lambda p: hh.joint_homographies(p, method="ml"), (planes,)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="op_counts.py", description=__doc__.splitlines()[0])
    ap.add_argument("--json", default=None)
    ap.add_argument("--only", default=None, help="comma-separated program names")
    args = ap.parse_args(argv)
    only = None if args.only is None else set(args.only.split(","))
    rows = {}
    print("| program | ops | budget |\n|---|---|---|")
    for name, fn, a in programs():
        if only and name not in only:
            continue
        try:
            n = count_ops(fn, *a)
        except Exception as e:  # report, go on
            print(f"| {name} | error: {type(e).__name__}: {e} | |")
            continue
        rows[name] = n
        b = BUDGETS.get(name)
        print(f"| {name} | {n} | {b if b else '—'}{'' if b is None or n <= b else ' **over**'} |", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return rows


if __name__ == "__main__":
    main()
