"""Joint estimation of m plane homographies: "weighted" over m, "ml" against it, and the
range-constrained vec(M) formulation against the η formulation.

    python benchmarks/bench_joint.py [--quick]

Scenes of the SPEC §5 protocol (`SceneConfig.szpak(m, 50)`, σ = 1 px), one noisy draw. Every
estimator is `jax.jit(lambda x, xp: joint_homographies((x, xp, mask), method=..., throw=False))`
(covariance included, it is always computed), compiled by a first call that is timed apart,
then timed as the median of repeated calls with `block_until_ready`. Peak memory: the growth
of the process's maximum resident set size over the call (the compiled program, its buffers,
and the intermediate arrays; JAX's own start-up is excluded).

Part 3 shows that the two formulations of the weighted fit agree to first order: the
linearised *range-constrained* weighted rank-3 approximation of the pair matrix M (App. A with
the correction `vec(M − X) = Φ δη` in the range of its covariance, SPEC §6: minimise
`δηᵀ C_η⁺ δη` subject to `(M − Φ δη) N(t) = 0` with the structured kernel `N(t)`, solved in
closed form for δη and over t numerically) and the η-space fit of `joint_homographies`. At
σ → 0 the two translation directions differ by O(σ²) while each is O(σ) off the truth.
"""

import argparse
import resource
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

from hetero_h._jaxcompat import start_cpu_backend_single_threaded  # noqa: E402

start_cpu_backend_single_threaded()  # jax 0.10.2 CPU deadlock work-around (see _jaxcompat)

import hetero_h as hh  # noqa: E402
from hetero_h import rank4  # noqa: E402
from hetero_h import synthetic as syn  # noqa: E402


def maxrss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def timed(f, *args, repeats=5):
    r0 = maxrss_mb()
    t0 = time.perf_counter()
    jax.block_until_ready(f(*args))
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        times.append(time.perf_counter() - t0)
    return compile_s, statistics.median(times), maxrss_mb() - r0


def scene(m, n=50, sigma=1.0, seed=0):
    sc = syn.random_scene(jax.random.key(seed), syn.SceneConfig.szpak(m, n))
    x, xp = sc.noisy(jax.random.key(seed + 1), sigma=sigma)
    return sc, x, xp


def estimator(method, m, n=50):
    mask = jnp.ones((m, n), bool)
    return jax.jit(lambda x, xp: hh.joint_homographies((x, xp, mask), method=method, throw=False))


def range_constrained_t(Ht, Ct, t0):
    """Linearised range-constrained WLRA of M in the joint frame: for a direction t, the least
    `δηᵀ C⁺ δη` with `(M − Φ δη) N(t) = 0` is `rᵀ (A C Aᵀ)⁺ r` (`r = vec(M N)`,
    `A = (Nᵀ-right-multiplication) Φ`); minimised over t on the sphere from `t0`."""
    from scipy.optimize import minimize

    M = np.asarray(rank4.pair_matrix(Ht))
    Phi = np.asarray(rank4.pair_matrix_jacobian(Ht).as_matrix())  # (18P, 9m), vec(M) row-major
    C = np.zeros((Phi.shape[1],) * 2)
    for i, Ci in enumerate(np.asarray(Ct)):
        C[9 * i:9 * i + 9, 9 * i:9 * i + 9] = Ci
    P = M.shape[0]
    B = np.linalg.svd(np.eye(3) - np.outer(t0, t0))[0][:, :2]

    def cost(u):
        t = t0 + B @ u
        N = np.asarray(rank4.translation_kernel(jnp.asarray(t / np.linalg.norm(t))))  # (6, 3)
        r = (M @ N).ravel()
        A = np.einsum("pak,ab->pbk", Phi.reshape(P, 6, -1), N).reshape(P * 3, -1)  # vec(Φδη N)
        S = A @ C @ A.T
        return float(r @ np.linalg.lstsq(S, r, rcond=1e-12)[0])

    u = minimize(cost, np.zeros(2), method="Nelder-Mead", options=dict(xatol=1e-12, fatol=1e-14, maxiter=4000)).x
    t = t0 + B @ u
    return t / np.linalg.norm(t)


def angle(a, b):
    return float(np.degrees(np.arccos(min(1.0, abs(np.dot(a, b)) / (np.linalg.norm(a) * np.linalg.norm(b))))))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="m = 3, 10 only")
    args = ap.parse_args()
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, float64, 50 points per plane, σ = 1 px")
    print("\n| method | m | compile (s) | time (ms) | peak memory growth (MB) |\n|---|---|---|---|---|")
    times = {}
    for m in ([3, 10] if args.quick else [3, 10, 50, 200]):
        _, x, xp = scene(m)
        for method in ["weighted"] + (["ml"] if m <= 10 else []):
            c, t, mem = timed(estimator(method, m), x, xp)
            times[method, m] = t
            print(f"| {method} | {m} | {c:.1f} | {1e3 * t:.1f} | {mem:.0f} |")
    print("\n| m | ml / weighted time |\n|---|---|")
    for m in (3, 10):
        print(f"| {m} | {times['ml', m] / times['weighted', m]:.1f} |")
    if not args.quick:
        print(f"\ngrowth 50 → 200 planes: ×{times['weighted', 200] / times['weighted', 50]:.2f} for ×4 planes")

    print("\nPart 3: range-constrained vec(M) WLRA (linearised) vs the η fit, 3 planes, translation "
          "directions in the joint frame (degrees)\n")
    print("| σ (px) | η fit vs truth | range-constrained vs truth | η vs range-constrained |\n|---|---|---|---|")
    for sigma in (0.01, 0.03, 0.1):
        sc, x, xp = scene(3, sigma=sigma, seed=5)
        mask = jnp.ones(x.shape[:2], bool)
        T, Tp = hh.joint.joint_normalization((x, xp, mask))
        Ti = jnp.linalg.inv(T)
        H, C = hh.joint_homographies((x, xp, mask), method="independent", return_cov=True, sigma=sigma)
        to = lambda h, Tp=Tp, Ti=Ti: hh.representative(Tp @ h.reshape(3, 3) @ Ti).reshape(9)  # noqa: E731
        J = jax.vmap(jax.jacfwd(to))(H.reshape(-1, 9))
        Ht = jax.vmap(to)(H.reshape(-1, 9)).reshape(-1, 3, 3)
        Ct = jnp.einsum("mij,mjk,mlk->mil", J, C, J)
        Hw = hh.joint_homographies((x, xp, mask), sigma=sigma)
        t_eta = np.asarray(rank4.translation_direction(jnp.einsum("ab,mbc,cd->mad", Tp, Hw, Ti)))
        t_true = np.asarray(Tp @ sc.Kp @ sc.t)
        t_rc = range_constrained_t(Ht, Ct, t_eta)
        print(f"| {sigma:g} | {angle(t_eta, t_true):.4f} | {angle(t_rc, t_true):.4f} | {angle(t_eta, t_rc):.2e} |")


if __name__ == "__main__":
    main()
