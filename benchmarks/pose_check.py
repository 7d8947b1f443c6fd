"""Joint calibrated pose (`hetero_h.pose.joint_pose`) against the best single plane's
decomposition, and the NEES of its first-order covariance.

    python benchmarks/pose_check.py [--quick] [--methods weighted ml] [--scenes S] [--trials T] [--out FILE]

Measurement shape: for m = 2, 4, 8 planes and σ = 0.5, 1 px, `S` scenes (default 20) of the
SPEC §5 protocol (`SceneConfig.szpak(m, 50)`: calibrated cameras, K and K′ known, rotations
≤ 10°, 50 points per plane) and `T` Monte Carlo draws per scene (default 25; i.i.d. N(0, σ²)
on all four coordinates, `sigma=σ` given). Per draw:

- the joint pose (`--methods`: "weighted" by default, "ml"): the rotation error `∠(R̂ᵀR)` and the
  NEES `eᵀ C⁺ e` of `θ = (rotvec R, t, N_1 … N_m)` with `C = info.cov` *at the estimate*
  (what a caller gets), pseudo-inverse of rank 5 + 3m;
- every plane alone: its 2-row normalised DLT, `decompose_homography` with its points, and
  the rotation error of the passing solution nearest the truth (an oracle for the twofold
  ambiguity, so the single plane is favoured; in the rare draws where no solution passes,
  the nearest of all four, counted in `single_no_pass`).

Per scene: the RMS rotation error over the draws of the joint pose and of each plane, and the
ratio joint / best plane (the plane of least RMS error in that scene). Reported per (m, σ):
the median and the range of the ratio over scenes, the RMS errors pooled over scenes, and
the mean NEES / (5 + 3m) with its standard error. One jitted `vmap` over all scenes × draws
per (m, method), σ a traced argument; one CPU thread (`start_cpu_backend_single_threaded`).
"""

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

from hetero_h._jaxcompat import start_cpu_backend_single_threaded  # noqa: E402

start_cpu_backend_single_threaded()  # jax 0.10.2 CPU deadlock work-around (see _jaxcompat)

import hetero_h as hh  # noqa: E402
from hetero_h import synthetic as syn  # noqa: E402
from hetero_h.experiment import nees as _nees  # noqa: E402
from hetero_h.experiment import pose_truth as _pose_truth  # noqa: E402
from hetero_h.experiment import rotation_error as _rotation_error  # noqa: E402
from hetero_h.pose import decompose_homography, joint_pose, rotation_vector  # noqa: E402


def _trial(method, sc, x, xp, sigma):
    """One draw of one scene: joint rotation error, the error of θ and its covariance, status;
    per plane the single-plane rotation error (passing solution nearest the truth; when none
    passes, minus the error of the nearest of all four)."""
    m, n = x.shape[:2]
    mask = jnp.ones((m, n), bool)
    R, t, N, info = joint_pose((x, xp, mask), sc.K, sc.Kp, method=method, sigma=sigma, throw=False)
    e = jnp.concatenate([rotation_vector(R), t, N.reshape(-1)]) - _pose_truth(sc)

    def single(xi, xpi):
        H = hh.normalized_dlt(xi, xpi)
        Rs, _, _, pinfo = decompose_homography(H, sc.K, sc.Kp, x=xi, xp=xpi)
        a = jax.vmap(lambda Rk: _rotation_error(Rk, sc.R))(Rs)
        # no solution passes (a noisy DLT, points near the horizon of a plane): the nearest of all four
        return jnp.where(jnp.any(pinfo.passes), jnp.min(jnp.where(pinfo.passes, a, jnp.inf)), -jnp.min(a))

    singles = jax.vmap(single)(x, xp)
    return _rotation_error(R, sc.R), e, info.cov, info.status, singles


def run(m, sigmas, scenes, trials, methods, seed=0):
    cfg = syn.SceneConfig.szpak(n_planes=m, points_per_plane=50)
    keys = jax.random.split(jax.random.key(seed + m), scenes)
    scs = jax.vmap(lambda k: syn.random_scene(k, cfg))(keys)
    assert bool(np.all(np.asarray(scs.visible)))
    out = []
    for method in methods:
        one = lambda sc, x, xp, s, method=method: _trial(method, sc, x, xp, s)  # noqa: E731
        f = jax.jit(jax.vmap(jax.vmap(one, in_axes=(None, 0, 0, None)), in_axes=(0, 0, 0, None)))
        for sigma in sigmas:
            kx = jax.random.key(1000 * m + int(10 * sigma))
            z = sigma * jax.random.normal(kx, (2, scenes, trials) + scs.x.shape[1:])
            x, xp = scs.x[:, None] + z[0], scs.xp[:, None] + z[1]
            t0 = time.perf_counter()
            ang, e, C, status, singles = jax.block_until_ready(f(scs, x, xp, jnp.asarray(sigma)))
            dt = time.perf_counter() - t0  # the first σ includes the compilation
            ang, e, C, status, singles = map(np.asarray, (ang, e, C, status, singles))
            nees = _nees(e.reshape(-1, e.shape[-1]), C.reshape(-1, *C.shape[-2:])).reshape(ang.shape)
            ok = status == 0
            rms_joint = np.sqrt(np.nanmean(np.where(ok, ang, np.nan) ** 2, axis=1))  # (S,)
            single_rms = np.sqrt(np.mean(singles**2, axis=1))  # (S, m); a negative entry: no solution passed
            best = single_rms.min(axis=1)
            ratio = rms_joint / best
            dim = 5 + 3 * m
            nq = nees[ok] / dim
            row = dict(m=m, sigma=sigma, method=method, scenes=scenes, trials=trials, failed=int((~ok).sum()),
                       single_no_pass=int((singles < 0).sum()),
                       ratio_median=float(np.median(ratio)), ratio_min=float(ratio.min()),
                       ratio_max=float(ratio.max()),
                       rms_joint_deg=float(np.rad2deg(np.sqrt(np.mean(rms_joint**2)))),
                       rms_best_single_deg=float(np.rad2deg(np.sqrt(np.mean(best**2)))),
                       nees_over_dim=float(nq.mean()), nees_se=float(nq.std() / np.sqrt(nq.size)),
                       nees_median_over_dim=float(np.median(nq)), seconds=dt)
            out.append(row)
            print(json.dumps(row), flush=True)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="m = 2, 4 only, 5 scenes × 8 draws")
    ap.add_argument("--methods", nargs="+", default=["weighted"], choices=["weighted", "ml"])
    ap.add_argument("--scenes", type=int, default=20)
    ap.add_argument("--trials", type=int, default=25)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    ms, scenes, trials = ((2, 4), 5, 8) if a.quick else ((2, 4, 8), a.scenes, a.trials)
    methods = tuple(a.methods)
    t0 = time.perf_counter()
    rows = [r for m in ms for r in run(m, (0.5, 1.0), scenes, trials, methods)]
    print(f"total {time.perf_counter() - t0:.0f} s")
    print("| m | σ (px) | method | ratio joint / best plane: median [min, max] | RMS joint (°) | RMS best plane (°) | NEES / dim ± s.e. | failed |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['m']} | {r['sigma']} | {r['method']} | {r['ratio_median']:.3f} [{r['ratio_min']:.3f}, "
              f"{r['ratio_max']:.3f}] | {r['rms_joint_deg']:.3f} | {r['rms_best_single_deg']:.3f} | "
              f"{r['nees_over_dim']:.3f} ± {r['nees_se']:.3f} | {r['failed']} |")
    if a.out:
        with open(a.out, "w") as fh:
            json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()
