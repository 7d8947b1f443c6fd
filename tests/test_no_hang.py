"""Large `jit(vmap(...))` batches complete (SPEC §3: `jnp.linalg.inv` inside `jit(vmap)` of the
normalised DLT hung for batches ≥ 8000 on jax 0.10.2; the library uses closed-form inverses).

A hang inside XLA cannot be interrupted from Python, so the batch runs in a subprocess with a
hard `timeout=`; the pytest-timeout marker is a second guard where that plugin is installed.
"""

import functools
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest

import hetero_h as hh

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = textwrap.dedent(
    """
    import time
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    import hetero_h as hh
    from hetero_h._jaxcompat import start_cpu_backend_single_threaded
    start_cpu_backend_single_threaded()

    B, n = 20000, 10
    rng = np.random.default_rng(0)
    x = rng.uniform(0, 640, (B, n, 2))
    A = np.eye(3) + rng.normal(scale=0.05, size=(B, 3, 3)) * np.array([1, 1, 20, 1, 1, 20, 1e-4, 1e-4, 0]).reshape(3, 3)
    y = np.einsum("bij,bnj->bni", A, np.concatenate([x, np.ones((B, n, 1))], axis=-1))
    xp = y[..., :2] / y[..., 2:] + rng.normal(scale=0.5, size=(B, n, 2))
    x[7, 3, 0] = np.nan          # one non-finite instance
    x[11] = x[11, :1]            # one degenerate (coincident) instance
    for f in (hh.normalized_dlt, hh.dlt):
        g = jax.jit(jax.vmap(lambda a, b: f(a, b, return_info=True)))
        t = time.perf_counter()
        H, info = g(x, xp)
        H.block_until_ready()
        status = np.asarray(info.status)
        assert status[7] == hh.Status.NONFINITE_INPUT and status[11] == hh.Status.DEGENERATE
        ok = np.delete(np.arange(B), [7, 11])
        assert (status[ok] == hh.Status.OK).all(), np.unique(status[ok], return_counts=True)
        assert np.isfinite(np.asarray(H)[ok]).all() and np.isnan(np.asarray(H)[[7, 11]]).all()
        print(f.__name__, B, "instances", round(time.perf_counter() - t, 3), "s (incl. compile)")
    """
)


@pytest.mark.timeout(150)
def test_jit_vmap_batch_of_20000_completes():
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "normalized_dlt 20000 instances" in proc.stdout


_LAPACK = {"lu", "lu_pivots_to_permutation", "triangular_solve", "cholesky", "eigh", "svd", "qr", "householder_product"}


def test_estimators_have_no_matrix_inverse_in_their_graph():
    """No LU (what `jnp.linalg.inv` lowers to) in the estimators or their Jacobians; under
    `vmap` the default normalised DLT, its Jacobians and its noise Jacobian call no LAPACK at
    all (the batched kernels are what deadlocks); one instance takes one unbatched `eigh` and a
    Cholesky refinement (`_moments.eigh_system`), never an inverse."""
    x = np.random.default_rng(1).uniform(0, 640, (10, 2))
    xp = x + 1.0
    svd_route = functools.partial(hh.normalized_dlt, solver="svd")
    for f, uses_svd in ((hh.dlt, True), (svd_route, True), (hh.normalized_dlt, False)):
        for g in (f, jax.jacfwd(f, argnums=(0, 1))):
            prims = _primitives(jax.make_jaxpr(g)(x, xp).jaxpr)
            assert ("svd" in prims) == uses_svd, prims
            assert not prims & {"lu", "lu_pivots_to_permutation"}, prims
    xb, xpb = np.stack([x, x + 3.0]), np.stack([xp, xp - 2.0])
    for g in (hh.normalized_dlt, jax.jacfwd(hh.normalized_dlt, argnums=(0, 1)), hh.normalized_dlt_noise_jacobian,
              lambda a, b: hh.fit(a, b).cov):
        prims = _primitives(jax.make_jaxpr(jax.vmap(g))(xb, xpb).jaxpr)
        assert not prims & _LAPACK, prims & _LAPACK


ESTIMATORS = {
    "dlt": lambda a, b, p: hh.dlt(a, b),
    "normalized_dlt(solver='svd')": lambda a, b, p: hh.normalized_dlt(a, b, solver="svd"),
    "dlt_noise_jacobian": lambda a, b, p: hh.dlt_noise_jacobian(a, b),
    "estimate_noise_level": lambda a, b, p: hh.estimate_noise_level(a, b).sigma,
    "kcr_bound": lambda a, b, p: hh.kcr_bound(hh.normalized_dlt(a, b), a, b, point_cov=p),
    "robust_homography": lambda a, b, p: hh.robust_homography(a, b, key=jax.random.key(0)),
    **{f"fit(method={m!r})": (lambda meth: lambda a, b, p: hh.fit(a, b, method=meth, point_cov=p).cov)(m)
       for m in ("dlt", "normalized_dlt", "gold_standard", "sampson", "fns", "hyper_renormalization",
                 "hyper_least_squares")},
    **{m: (lambda f: lambda a, b, p: f(a, b, point_cov=p))(getattr(hh, m))
       for m in ("gold_standard", "sampson_fit", "fns", "hyper_renormalization", "hyper_least_squares")},
}


@pytest.mark.parametrize("name", sorted(ESTIMATORS))
def test_vmapped_estimators_call_no_batched_lapack(name):
    """Every public single-plane estimator under `vmap` (with per-point covariances where it
    takes them) calls no batched LAPACK kernel, the pattern that deadlocks on jax 0.10.2's CPU
    pool (`benchmarks/soak.py` runs them on the default pool): the small factorisations and
    SVDs take their written-out forms (`hetero_h._linalg.batched_by`). An unbatched LAPACK call
    inside the batch (a constant operand) is allowed."""
    rng = np.random.default_rng(2)
    x = rng.uniform(0, 640, (2, 12, 2))
    xp = 1.01 * x + 3.0 + rng.normal(0.0, 0.5, x.shape)
    P = np.broadcast_to(np.eye(4), (2, 12, 4, 4))
    found = _batched_lapack(jax.make_jaxpr(jax.vmap(ESTIMATORS[name]))(x, xp, P).jaxpr)
    assert not found, found


def _batched_lapack(jaxpr):
    """LAPACK primitives of `jaxpr` (nested ones included) whose operand has a batch axis (more
    than the two matrix axes)."""
    out = set()
    for eqn in jaxpr.eqns:
        if eqn.primitive.name in _LAPACK and eqn.invars[0].aval.ndim > 2:
            out.add(eqn.primitive.name)
        for v in eqn.params.values():
            for item in v if isinstance(v, (list, tuple)) else [v]:
                inner = getattr(item, "jaxpr", item)
                if hasattr(inner, "eqns"):
                    out |= _batched_lapack(inner)
    return out


def _primitives(jaxpr):
    """Names of all primitives in `jaxpr`, nested jaxprs (jit, custom_jvp, …) included."""
    out = set()
    for eqn in jaxpr.eqns:
        out.add(eqn.primitive.name)
        for v in eqn.params.values():
            for item in v if isinstance(v, (list, tuple)) else [v]:
                inner = getattr(item, "jaxpr", item)  # ClosedJaxpr → Jaxpr
                if hasattr(inner, "eqns"):
                    out |= _primitives(inner)
    return out


@pytest.mark.parametrize("method", ["independent", "svd", "translation", "wlra", "weighted", "ml"])
def test_vmapped_joint_fits_call_no_batched_lapack(method):
    """`vmap` over scenes of every joint route (per-point covariances): the per-plane DLTs run in
    a `lax.map` (one instance each), the Gauss–Newton / Levenberg–Marquardt normal equations and
    the covariances use `_linalg.spd_solve`, the noise factors `sqrt_psd` / `pinv_stack`, the
    rank-4 routes `_linalg_extra`: no batched LAPACK kernel anywhere."""
    cfg = hh.synthetic.SceneConfig(n_planes=4, points_per_plane=12)
    scenes = [hh.synthetic.random_scene(jax.random.key(i), cfg) for i in range(2)]
    x = np.stack([np.asarray(s.x) for s in scenes])
    xp = np.stack([np.asarray(s.xp) for s in scenes]) + 0.3
    mask = np.ones(x.shape[:3], bool)
    P = np.broadcast_to(np.eye(4), x.shape[:3] + (4, 4))

    def f(a, b, c, p):
        return hh.joint_homographies((a, b, c), method=method, point_cov=p, throw=False)

    found = _batched_lapack(jax.make_jaxpr(jax.vmap(f))(x, xp, mask, P).jaxpr)
    assert not found, found
