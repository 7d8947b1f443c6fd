"""Efficiency of the joint estimators against the KCR bound of the consistent model (issue 27
item 3): Monte Carlo MSE of `joint_homographies(method="ml")` and `"weighted"` over
`trace(kcr_bound_joint)`, per scene.

    python benchmarks/kcr_joint_check.py [--scenes 20] [--trials 300] [--sigma 1.0] [--seed 0]

Scenes of the SPEC §5 protocol (`SceneConfig.szpak()`: 4 planes × 50 points, every point
visible; scene `k` from `jax.random.key(seed + k)`, the invisible ones skipped), i.i.d. noise of
`sigma` px on all four coordinates, `trials` draws per scene (the same draws for both
estimators). Each estimator is one `jax.jit` of a `lax.map` of `joint_homographies(...,
throw=False)` over the draws (single instances, no batched LAPACK; compiled once, all scenes
share the shape); draws whose status is not OK are left out and counted.

The error is measured in the jointly normalised frame of the noise-free points (SPEC §3: the
Hartley frame; `JointBound.frame`, fixed per scene): `e_i = rep(T' Ĥ_i T⁻¹) − rep(T' H_i T⁻¹)`
(unit Frobenius norm, the sign of the truth), `MSE = mean over draws of Σ_i ‖e_i‖²`, against
`tr JointBound.H_normalized`. The same in the pixel representative (`JointBound.H`) is printed
beside it (SPEC §3 warns that the pixel chart leaves the first-order regime). Per scene the
ratio and its standard error `sd(Σ_i ‖e_i‖²) / √trials / tr`; over the scenes the median, the
range, and the mean of the ratios with the standard error `√(Σ s.e.²) / scenes` (the noise of
the Monte Carlo only; the scenes are the population, not a sample of it).

With `--pose` the same for the calibrated pose (`joint_pose(method)` against
`kcr_bound_joint(..., K1=, K2=).pose`): `--planes m` planes of 50 points with K and K' known
(`SceneConfig.szpak(m, 50)`, as the `pose` experiment), `e = θ̂ − θ` for `θ = (rotation
vector, t, N_1 … N_m)` (`experiment.pose_truth`), `MSE = mean over draws of ‖e‖²` over the
bound's trace; each estimator one `jit` of a `vmap` of `joint_pose(..., throw=False)` over the
draws. The plain ratio needs ~2000 draws a scene to resolve 1 % (one draw's ‖e‖² has a spread
about equal to its mean), so a second column uses the first-order error as a control variate:
`e₁ = L n`, `L` the derivative of the estimator at the noise-free points (`jax.jacfwd`
through the whole call, the solver differentiated implicitly), `E‖e₁‖² = tr C₁` with `C₁` the
first-order covariance (`info.cov` at the noise-free points, = the bound for "ml"), so
`MSE = tr C₁ + E(‖e‖² − ‖e₁‖²)`; the difference is O(σ⁴) a draw (odd moments vanish), with a
far smaller spread than ‖e‖², and the same expectation: the estimate is unbiased for the same
MSE, only its noise is smaller.
"""

import argparse
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

from hetero_h._jaxcompat import start_cpu_backend_single_threaded  # noqa: E402

start_cpu_backend_single_threaded()  # jax 0.10.2 CPU deadlock work-around (see _jaxcompat)

import hetero_h as hh  # noqa: E402
from hetero_h import experiment as ex  # noqa: E402
from hetero_h import synthetic as syn  # noqa: E402
from hetero_h.pose import rotation_vector  # noqa: E402

METHODS = ("ml", "weighted")


def _estimator(method, sigma):
    def one(a):
        x, xp, mask = a
        Hs, info = hh.joint_homographies((x, xp, mask), method=method, sigma=sigma, throw=False, return_info=True)
        return Hs, info.status

    return jax.jit(lambda x, xp, mask: jax.lax.map(one, (x, xp, mask)))


def _to_frame(Hs, fr):
    """`rep(T' H T⁻¹)` of a stack (..., 3, 3), flattened (..., 9)."""
    G = jnp.einsum("ab,...bc,cd->...ad", fr.Tp, Hs, fr.Ti)
    G = G / jnp.linalg.norm(G, axis=(-2, -1), keepdims=True)
    return (G * jnp.sign(jnp.linalg.det(G))[..., None, None]).reshape(*G.shape[:-2], 9)


def _sq_errors(H_est, H_true):
    """Σ_i ‖e_i‖² per draw for unit vectors (T, m, 9) against (m, 9), sign-aligned."""
    s = jnp.sign(jnp.sum(H_est * H_true, axis=-1, keepdims=True))
    return jnp.sum((s * H_est - H_true) ** 2, axis=(-2, -1))


def _pose_theta(method, sigma, x, xp, mask, K1, K2):
    """`(θ, status)` of one `joint_pose` call, `θ = (rotation vector, t, N_1 … N_m)`."""
    R, t, N, info = hh.joint_pose((x, xp, mask), K1, K2, method=method, sigma=sigma, throw=False,
                                  return_cov=False)
    return jnp.concatenate([rotation_vector(R), t, N.reshape(-1)]), info.status


def _pose_estimator(method, sigma):
    return jax.jit(jax.vmap(functools.partial(_pose_theta, method, sigma), in_axes=(0, 0, 0, None, None)))


def _pose_first_order(method, sigma, x0, xp0, mask, K1, K2, dx, dxp):
    """Per draw `e₁ = L n` (the derivative of θ̂ at the noise-free points along the draw's noise)
    and `tr C₁` (the first-order covariance at the noise-free points)."""
    def theta(z):
        return _pose_theta(method, sigma, x0 + z[..., :2], xp0 + z[..., 2:], mask, K1, K2)[0]

    J = jax.jacfwd(theta)(jnp.zeros((*x0.shape[:2], 4), x0.dtype))
    *_, info = hh.joint_pose((x0, xp0, mask), K1, K2, method=method, sigma=sigma, throw=False)
    return jnp.einsum("kmnc,tmnc->tk", J, jnp.concatenate([dx, dxp], -1)), jnp.trace(info.cov)


def _ratio(row, key, sq, ok, tr):
    """MSE / tr and its s.e. over the draws with status OK, into `row`; `sq` with NaN elsewhere."""
    sq = np.where(ok, np.asarray(sq), np.nan)
    v = sq[ok]
    row[key], row[key + "_se"] = v.mean() / tr, v.std(ddof=1) / np.sqrt(v.size) / tr
    return sq


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=20)
    ap.add_argument("--trials", type=int, default=300)
    ap.add_argument("--sigma", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--pose", action="store_true", help="the calibrated pose (joint_pose) instead of the homographies")
    ap.add_argument("--planes", type=int, default=4, help="planes per scene (--pose; the homographies: 4)")
    args = ap.parse_args()
    hh.enable_compilation_cache()
    cfg = syn.SceneConfig.szpak(args.planes, 50) if args.pose else syn.SceneConfig.szpak()
    est = {m: (_pose_estimator if args.pose else _estimator)(m, args.sigma) for m in METHODS}
    first_order = {m: jax.jit(functools.partial(_pose_first_order, m, args.sigma)) for m in METHODS}
    frames = (("pose", "θ = (rotvec R, t, N_1 … N_m)"), ("cv", "θ, first order as control variate")) if args.pose else (
        ("norm", "jointly normalised"), ("pix", "pixel representative"))
    t0 = time.time()
    rows, k = [], args.seed
    while len(rows) < args.scenes:
        sc = syn.random_scene(jax.random.key(k), cfg)
        k += 1
        if not bool(np.all(sc.visible)):
            continue
        mask = jnp.ones(sc.x.shape[:2], bool)
        noise = args.sigma * jax.random.normal(jax.random.key(10_000 + k), (args.trials, *sc.x.shape[:2], 4))
        x, xp = sc.x + noise[..., :2], sc.xp + noise[..., 2:]
        masks = jnp.broadcast_to(mask, (args.trials, *mask.shape))
        row, sqs = {"scene": k - 1}, {}
        if args.pose:
            B = hh.kcr_bound_joint(sc.Hs, (sc.x, sc.xp, mask), sigma=args.sigma, K1=sc.K, K2=sc.Kp)
            tr, th0 = np.trace(B.pose), ex.pose_truth(sc)
            for m in METHODS:
                th, status = est[m](x, xp, masks, sc.K, sc.Kp)
                ok = np.asarray(status) == hh.Status.OK
                sq = jnp.sum((th - th0) ** 2, axis=1)
                sqs[m] = _ratio(row, f"{m}_pose", sq, ok, tr)
                e1, tr1 = first_order[m](sc.x, sc.xp, mask, sc.K, sc.Kp, noise[..., :2], noise[..., 2:])
                _ratio(row, f"{m}_cv", sq - jnp.sum(e1**2, axis=1), ok, tr)
                row[f"{m}_cv"] += float(tr1) / tr
                row[f"{m}_failed"] = int((~ok).sum())
        else:
            B = hh.kcr_bound_joint(sc.Hs, (sc.x, sc.xp, mask), sigma=args.sigma)
            ht_n = _to_frame(sc.Hs, B.frame)
            ht_p = jax.vmap(hh.representative)(sc.Hs).reshape(-1, 9)
            tr = np.trace(B.H_normalized)
            for m in METHODS:
                Hs, status = est[m](x, xp, masks)
                ok = np.asarray(status) == hh.Status.OK
                sqs[m] = _ratio(row, f"{m}_norm", _sq_errors(_to_frame(Hs, B.frame), ht_n), ok, tr)
                _ratio(row, f"{m}_pix", _sq_errors(Hs.reshape(args.trials, -1, 9), ht_p), ok, np.trace(B.H))
                row[f"{m}_failed"] = int((~ok).sum())
        d = sqs["weighted"] - sqs["ml"]  # paired: the same draws
        d = d[np.isfinite(d)]
        row["diff"], row["diff_se"] = d.mean() / tr, d.std(ddof=1) / np.sqrt(d.size) / tr
        rows.append(row)
        cols = []
        for m in METHODS:
            f = frames[0][0]
            pix = f", control variate {row[m + '_cv']:.4f} ± {row[m + '_cv_se']:.4f}" if args.pose else (
                f", pixels {row[m + '_pix']:.4f}")
            cols.append(f"{m} {row[f'{m}_{f}']:.4f} ± {row[f'{m}_{f}_se']:.4f} (failed {row[m + '_failed']}{pix})")
        print(f"scene {row['scene']:3d}: " + "  ".join(cols) + f"  [{time.time() - t0:.0f} s]", flush=True)
    what = f"pose, {args.planes} planes × 50 points" if args.pose else "homographies, 4 planes × 50 points"
    print(f"\n{len(rows)} scenes × {args.trials} draws ({what}), σ = {args.sigma} px, {time.time() - t0:.0f} s\n")
    print("| estimator | frame | mean MSE/tr(bound) ± s.e. | median | range | failed draws |")
    print("|---|---|---|---|---|---|")
    for m in METHODS:
        for name, label in frames:
            r = np.array([row[f"{m}_{name}"] for row in rows])
            se = np.sqrt(np.sum(np.array([row[f"{m}_{name}_se"] for row in rows]) ** 2)) / len(rows)
            print(f"| {m} | {label} | {r.mean():.4f} ± {se:.4f} | {np.median(r):.4f} | {r.min():.4f}–{r.max():.4f} | "
                  f"{sum(row[m + '_failed'] for row in rows)} |")
    d = np.array([row["diff"] for row in rows])
    dse = np.sqrt(np.sum(np.array([row["diff_se"] for row in rows]) ** 2)) / len(rows)
    print(f"\nweighted − ml (paired, {frames[0][1]}, in units of the bound): mean {d.mean():.4f} ± {dse:.4f}, "
          f"median {np.median(d):.4f}, range {d.min():.4f}–{d.max():.4f}")
    ses = np.array([row[f"ml_{frames[0][0]}_se"] for row in rows])
    print(f"\nper-scene s.e. ({frames[0][1]}, ml): median {np.median(ses):.4f}, range {ses.min():.4f}–{ses.max():.4f}")


if __name__ == "__main__":
    main()
