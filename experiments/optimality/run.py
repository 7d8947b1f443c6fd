"""Optimality: RMS error / KCR bound and bias vs σ for DLT, normalised DLT, Sampson, FNS, Gold Standard, hyper-renormalisation and OpenCV.

Command: `hetero-h experiment optimality [--quick] [--out results]`
(or `python experiments/optimality/run.py [--quick] [--out DIR]`; re-plot the saved results
with `python experiments/optimality/plot.py results/optimality`).

For each scene (wide: 50 points over a 640-px image; small patch: 30 points in 80 × 80 px;
strong perspective: 30 points; heteroscedastic per point: the wide geometry with a random full
covariance per point whose scale varies 1–5× across the points; heteroscedastic per view: the wide
geometry with σ1 = σ/2, σ2 = 3σ/2) and each σ (0.1–8 px, the noise scale), a Monte Carlo of every
estimator on the same noise (common random numbers). The weighted estimators (Sampson, FNS,
Gold Standard, hyper-renormalisation, hyper-LS) are given the true per-point covariances; the
DLTs and `cv2.findHomography(method=0)` are not. Errors are measured in Hartley-normalised
coordinates, `g(H) = rep(T' H T⁻¹)` with the noise-free `T`, `T'` (SPEC §4; the pixel
representative is dominated by the translation entries), against `V = G V_KCR Gᵀ`,
`G = ∂g/∂h`: the RMS ratio `sqrt(E‖g − g_true‖² / tr V)` (its Monte Carlo s.e. by the delta
method) and the relative bias `‖E g − g_true‖ / sqrt(tr V)`. Also the difference between the
Gauss–Newton first-order covariance that `FIT_METHODS` returns and the exact implicit derivative
(`jax.jacfwd` of the estimator) at noisy data.
"""

import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import hetero_h as hh
from hetero_h import experiment as ex
from hetero_h import kcr
from hetero_h import montecarlo as mc
from hetero_h import optimal as opt
from hetero_h import synthetic as syn
from hetero_h.experiment import ClaimRow, ExperimentReport, finish, plot_module, start, timed

NAME = "optimality"
RUNTIME = {"quick": "35 s CPU",
           "full": "24.5 min wall on one core (35 cells × 3000 trials, about 35 s a cell, machine shared)"}
SEED = 2012

#: scene name -> (description, SceneConfig factory, noise shape)
SCENES = {
    "wide": ("50 points over a 640-px image, i.i.d.", lambda: syn.SceneConfig.single_plane(n=50), "iid"),
    "small_patch": ("30 points in an 80 × 80 px patch, i.i.d.", lambda: syn.SceneConfig.small_patch(n=30), "iid"),
    "strong_perspective": ("30 points, tilt 45–60°, wide baseline, i.i.d.",
                           lambda: syn.SceneConfig.strong_perspective(n=30), "iid"),
    "hetero_points": ("wide geometry, per-point full covariances, scale 1–5× across points",
                      lambda: syn.SceneConfig.single_plane(n=50), "points"),
    "hetero_views": ("wide geometry, σ1 = σ/2, σ2 = 3σ/2", lambda: syn.SceneConfig.single_plane(n=50), "views"),
}
ESTIMATORS = ("dlt2", "dlt3", "ndlt2", "ndlt3", "sampson", "fns", "gold_standard", "hyper_renormalization",
              "hyper_least_squares")
LABELS = {"dlt2": "DLT, 2 rows", "dlt3": "DLT, 3 rows", "ndlt2": "normalised DLT, 2 rows",
          "ndlt3": "normalised DLT, 3 rows (the report's)", "sampson": "Sampson (LM)", "fns": "FNS",
          "gold_standard": "Gold Standard", "hyper_renormalization": "hyper-renormalisation",
          "hyper_least_squares": "hyper least squares", "cv2": "cv2.findHomography(method=0)"}
WEIGHTED = ("sampson", "fns", "gold_standard", "hyper_renormalization", "hyper_least_squares")
SIGMAS = (0.1, 0.2, 0.5, 1.0, 2.0, 4.0, 8.0)


def settings(quick: bool = False) -> dict:
    if quick:
        return dict(scenes=["wide", "hetero_points"], sigmas=[0.5, 2.0], trials=200,
                    estimators=["dlt2", "ndlt2", "fns"], gn_sigmas=[1.0], gn_samples=1, gn_estimators=["fns"],
                    quick=True)
    return dict(scenes=list(SCENES), sigmas=list(SIGMAS), trials=3000, estimators=list(ESTIMATORS),
                gn_sigmas=[0.1, 1.0], gn_samples=3, gn_estimators=["gold_standard", "fns"], chunk_size=500, quick=False)


def _estimate(name, x, xp, Pi):
    if name.startswith("dlt") or name.startswith("ndlt"):
        f = hh.dlt if name.startswith("dlt") else hh.normalized_dlt
        return f(x, xp, rows=int(name[-1]))
    f = {"sampson": opt.sampson_fit, "fns": opt.fns, "gold_standard": opt.gold_standard,
         "hyper_renormalization": opt.hyper_renormalization, "hyper_least_squares": opt.hyper_least_squares}[name]
    return f(x, xp, point_cov=Pi)


class AllEstimators(eqx.Module):
    """Every estimator of the run in the normalised representation `g`, sign-aligned, flat."""

    names: tuple = eqx.field(static=True)
    Pi: jax.Array
    Tp: jax.Array
    Ti: jax.Array
    g0: jax.Array

    def __call__(self, x, xp):
        return jnp.concatenate([_to_g(_estimate(m, x, xp, self.Pi), self.Tp, self.Ti, self.g0) for m in self.names])

    def describe(self):
        return f"{NAME}.AllEstimators.v1:{','.join(self.names)}"


class PointNoise(eqx.Module):
    """Gaussian noise with per-point covariance `L Lᵀ` (n, 4, 4) over `(x1, x2, x'1, x'2)`."""

    L: jax.Array

    def __call__(self, key, x, xp):
        e = jnp.einsum("pij,pj->pi", self.L, jax.random.normal(key, (x.shape[0], 4), dtype=x.dtype))
        return x + e[:, :2], xp + e[:, 2:]

    def describe(self):
        return f"{NAME}.PointNoise.v1"


def _to_g(H, Tp, Ti, g0=None):
    g = hh.representative(Tp @ H @ Ti).reshape(9)
    return g if g0 is None else jnp.where(g @ g0 < 0, -g, g)


def unit_covariance(kind: str, n: int, key) -> np.ndarray:
    """Noise shape Π/σ² (n, 4, 4) of a scene (noise level σ = 1)."""
    if kind == "iid":
        return np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
    if kind == "views":
        return np.broadcast_to(np.diag([0.25, 0.25, 2.25, 2.25]), (n, 4, 4)).copy()
    k1, k2 = jax.random.split(key)
    B = np.asarray(jax.random.normal(k1, (n, 2, 2, 2)))  # independent views, random anisotropy
    C = B @ np.swapaxes(B, -1, -2) + 0.2 * np.eye(2)
    C = C / (np.trace(C, axis1=-2, axis2=-1)[..., None, None] / 2)  # unit mean variance per view
    scale = np.asarray(jax.random.uniform(k2, (n, 1, 1), minval=1.0, maxval=5.0))
    Pi = np.zeros((n, 4, 4))
    Pi[:, :2, :2], Pi[:, 2:, 2:] = C[:, 0] * scale, C[:, 1] * scale
    return Pi


def make_scenes(cfg):
    out = []
    for i, name in enumerate(cfg["scenes"]):
        key = jax.random.fold_in(jax.random.key(SEED), i)
        sc = syn.random_scene(key, SCENES[name][1]())
        x, xp = sc.plane(0)
        out.append(dict(name=name, x=x, xp=xp, H=sc.Hs[0],
                        Pi1=unit_covariance(SCENES[name][2], x.shape[0], jax.random.fold_in(key, 1))))
    return out


def _cv2_estimates(noisy, Tp, Ti, g0):
    try:
        import cv2
    except ImportError:
        return None
    xs, xps = (np.asarray(a, np.float64) for a in noisy)
    Hs = []
    for a, b in zip(xs, xps, strict=True):
        H, _ = cv2.findHomography(a, b, 0)
        Hs.append(np.full((3, 3), np.nan) if H is None else H)
    return np.asarray(jax.vmap(lambda H: _to_g(H, Tp, Ti, g0))(jnp.asarray(np.stack(Hs))))


def _stats(Y, g0, trV):
    sq = np.sum((Y - g0) ** 2, axis=1)
    mse, se = sq.mean(), sq.std(ddof=1) / np.sqrt(len(sq))
    r = np.sqrt(mse / trV)
    return dict(rms_ratio=float(r), rms_ratio_se=float(0.5 * r * se / mse),
                bias=float(np.linalg.norm(Y.mean(0) - g0) / np.sqrt(trV)))


def gn_vs_exact(sc, sigma, est, samples, key):
    """Relative Frobenius difference (normalised representation) between the Gauss–Newton
    covariance of `FIT_METHODS[est]` and the exact first-order one from `jax.jacfwd`, at noisy data."""
    x, xp = sc["x"], sc["xp"]
    Pi = sigma**2 * sc["Pi1"]
    L = jnp.linalg.cholesky(jnp.asarray(Pi))
    Tp, Ti = hh.normalization_transform(xp), hh.normalization_inverse(x)
    out = []
    for s in range(samples):
        xn, xpn = PointNoise(L)(jax.random.fold_in(key, s), x, xp)
        H, Xi, _ = opt.FIT_METHODS[est](xn, xpn, point_cov=Pi)
        Xa = hh.autodiff_noise_jacobian(lambda a, b: _estimate(est, a, b, Pi), xn, xpn)
        G = jax.jacfwd(lambda h: _to_g(h.reshape(3, 3), Tp, Ti))(H.reshape(9))
        C1, C2 = (G @ hh.homography_covariance(X, point_cov=Pi) @ G.T for X in (Xi, Xa))
        out.append(float(jnp.linalg.norm(C1 - C2) / jnp.linalg.norm(C2)))
    return out


def run(out_dir: Path, cfg: dict, progress: bool = True) -> dict:
    """Run the Monte Carlo cells of `cfg` (each checkpointed under `out_dir/checkpoints`, so a
    stopped run resumes where it stopped) and return the results dict (JSON-ready)."""
    ck_dir = ex.checkpoint_dir(out_dir, "quick" if cfg["quick"] else "full")
    cells, gn, scenes = [], [], []
    t0 = time.perf_counter()
    bar = ex.Progress(len(cfg["scenes"]) * len(cfg["sigmas"]), NAME, progress)
    for sc in make_scenes(cfg):
        x, xp, H = sc["x"], sc["xp"], sc["H"]
        Tp, Ti = hh.normalization_transform(xp), hh.normalization_inverse(x)
        g0 = _to_g(H, Tp, Ti)
        G = np.asarray(jax.jacfwd(lambda h, Tp=Tp, Ti=Ti: _to_g(h.reshape(3, 3), Tp, Ti))(hh.representative(H).reshape(9)))
        scenes.append(dict(name=sc["name"], n=int(x.shape[0]), H=np.asarray(H)))
        key = jax.random.fold_in(jax.random.key(SEED + 1), len(scenes))
        for sigma in cfg["sigmas"]:
            bar.cell(f"{sc['name']} σ={sigma:g}")
            Pi = sigma**2 * sc["Pi1"]
            trV = float(np.trace(G @ np.asarray(kcr.kcr_bound(H, x, xp, point_cov=Pi)) @ G.T))
            noise = PointNoise(jnp.linalg.cholesky(jnp.asarray(Pi)))
            est = AllEstimators(tuple(cfg["estimators"]), jnp.asarray(Pi), Tp, Ti, g0)
            res = mc.run(est, x, xp, noise, trials=cfg["trials"], key=key, progress=False, store_samples=True,
                         chunk_size=cfg.get("chunk_size"),
                         checkpoint=ck_dir / f"{sc['name']}_sigma{sigma:g}.npz")
            Y = res.samples.reshape(cfg["trials"], -1, 9)
            ok = np.all(np.isfinite(Y), axis=2)
            for k, m in enumerate(cfg["estimators"]):
                cells.append(dict(scene=sc["name"], sigma=sigma, estimator=m, failed=int((~ok[:, k]).sum()),
                                  **_stats(Y[ok[:, k], k], np.asarray(g0), trV)))
            keys = jax.vmap(lambda t, key=key: jax.random.fold_in(key, t))(jnp.arange(cfg["trials"]))
            Yc = _cv2_estimates(jax.vmap(noise, in_axes=(0, None, None))(keys, x, xp), Tp, Ti, g0)
            if Yc is not None:
                okc = np.all(np.isfinite(Yc), axis=1)
                cells.append(dict(scene=sc["name"], sigma=sigma, estimator="cv2", failed=int((~okc).sum()),
                                  **_stats(Yc[okc], np.asarray(g0), trV)))
            bar.done()
        for sigma in cfg["gn_sigmas"]:
            for m in cfg["gn_estimators"]:
                d = gn_vs_exact(sc, sigma, m, cfg["gn_samples"], jax.random.fold_in(key, 10_000))
                gn.append(dict(scene=sc["name"], sigma=sigma, estimator=m, rel_diff=d))
    bar.close()
    return dict(scenes=scenes, cells=cells, gn_vs_exact=gn, cv2=any(c["estimator"] == "cv2" for c in cells),
                mc_seconds=time.perf_counter() - t0)


# --------------------------------------------------------------------------------------------
# claims


def _cell(cells, scene, sigma, est):
    return next((c for c in cells if c["scene"] == scene and np.isclose(c["sigma"], sigma) and c["estimator"] == est),
                None)


def _best(cells, scene, sigma, ests):
    cs = [c for c in (_cell(cells, scene, sigma, e) for e in ests) if c is not None]
    return min(cs, key=lambda c: c["rms_ratio"])


def claims(results, cfg):
    cells, rows = results["cells"], []
    ests = [e for e in cfg["estimators"]] + (["cv2"] if results["cv2"] else [])
    upto2 = [s for s in cfg["sigmas"] if s <= 2.0]
    parts, ok = [], True
    for sc in cfg["scenes"]:
        worst = max((_best(cells, sc, s, ests) for s in upto2), key=lambda c: c["rms_ratio"])
        ok &= worst["rms_ratio"] <= 1.01 + 2 * worst["rms_ratio_se"]
        parts.append(f"{sc}: {worst['rms_ratio']:.4f} ± {worst['rms_ratio_se']:.4f} "
                     f"({LABELS[worst['estimator']]}, σ = {worst['sigma']:g})")
    rows.append(ClaimRow("Goal (SPEC §4): the best estimator within 1 % of the KCR bound up to σ = 2 px on every "
                         "scene, homoscedastic and heteroscedastic",
                         "worst over σ ≤ 2 of the best RMS/√tr V_KCR (normalised coordinates, ± MC s.e.): "
                         + "; ".join(parts), bool(ok)))
    homo = [s for s in cfg["scenes"] if SCENES[s][2] == "iid"]
    if homo and 2.0 in cfg["sigmas"] and "ndlt2" in cfg["estimators"]:
        v = [_cell(cells, s, 2.0, "ndlt2") for s in homo]
        rows.append(ClaimRow("On homoscedastic scenes even the normalised DLT is within 1 % of the bound "
                             "(SPEC §4: 1.007 ± 0.008, 20 points, 80-px patch, σ = 2 px)",
                             "normalised DLT (2 rows) at σ = 2: " + "; ".join(
                                 f"{s}: {c['rms_ratio']:.4f} ± {c['rms_ratio_se']:.4f}" for s, c in zip(homo, v, strict=True)),
                             bool(all(c["rms_ratio"] <= 1.01 + 2 * c["rms_ratio_se"] for c in v))))
    het = [s for s in cfg["scenes"] if SCENES[s][2] != "iid"]
    for est in [e for e in ("ndlt2", "ndlt3") if e in cfg["estimators"]]:
        parts = []
        for s in het:
            for sg in upto2:
                c, b = _cell(cells, s, sg, est), _best(cells, s, sg, ests)
                parts.append(f"{s} σ={sg:g}: {c['rms_ratio']:.3f} (best {b['rms_ratio']:.3f}, {LABELS[b['estimator']]})")
        rows.append(ClaimRow(f"Gap of the {LABELS[est]} on the heteroscedastic scenes (measured, to be stated)",
                             "RMS/√tr V_KCR: " + "; ".join(parts), None))
    if "small_patch" in cfg["scenes"] and "dlt2" in cfg["estimators"]:
        v = {s: _cell(cells, "small_patch", s, "dlt2")["rms_ratio"] for s in cfg["sigmas"]}
        rows.append(ClaimRow("The un-normalised DLT is clearly above the bound on a small patch (SPEC §4: 1.25× at "
                             "σ = 0.5 to 3× at σ = 1, 20 points, Kanatani's representation)",
                             "DLT (2 rows), 30 points in 80 px: " + ", ".join(f"σ={s:g}: {r:.2f}" for s, r in v.items()),
                             bool(v.get(1.0, 0) > 1.2) if 1.0 in v else None))
    for m in cfg["gn_estimators"]:
        g = [d for d in results["gn_vs_exact"] if d["estimator"] == m]
        rows.append(ClaimRow(f"{LABELS[m]}: Gauss–Newton covariance (what FIT_METHODS / hh.fit return) vs the exact "
                             "implicit derivative at noisy data (issue: 2–3e-5 wide, σ = 0.1–1; 4e-3 small patch, σ = 1)",
                             "relative Frobenius difference, median over samples: " + "; ".join(
                                 f"{d['scene']} σ={d['sigma']:g}: {np.median(d['rel_diff']):.1e}" for d in g), None))
    if not results["cv2"]:
        rows.append(ClaimRow("cv2.findHomography(method=0) column", "skipped: OpenCV (the `peers` extra) not installed",
                             None))
    return rows


def _table(results, cfg):
    ests = list(cfg["estimators"]) + (["cv2"] if results["cv2"] else [])
    show = [s for s in (0.5, 1.0, 2.0, 8.0) if s in cfg["sigmas"]]
    lines = ["RMS / √tr V_KCR (relative bias) in Hartley-normalised coordinates, per scene and σ (px).", "",
             "| scene | estimator | " + " | ".join(f"σ = {s:g}" for s in show) + " |",
             "|" + "---|" * (len(show) + 2)]
    for sc in cfg["scenes"]:
        for e in ests:
            vals = [(_cell(results["cells"], sc, s, e)) for s in show]
            lines.append(f"| {sc} | {LABELS[e]} | " + " | ".join(
                f"{c['rms_ratio']:.3f} ({c['bias']:.2f})" for c in vals) + " |")
    return "\n".join(lines)


def main(out_dir: Path, quick: bool = False, cfg: dict | None = None) -> ExperimentReport:
    out_dir = start(out_dir)
    cfg = cfg or settings(quick)
    results = timed(run, out_dir, cfg)
    config = dict(cfg, scene_descriptions={k: SCENES[k][0] for k in cfg["scenes"]},
                  representation="rep(T' H T^-1) with the noise-free T, T' (Hartley-normalised)")
    text = (f"{cfg['trials']} Monte Carlo trials per cell, σ ∈ {{{', '.join(f'{s:g}' for s in cfg['sigmas'])}}} px, "
            f"seed {SEED}; run time {results['seconds']:.0f} s (measured: quick {RUNTIME['quick']}, full "
            f"{RUNTIME['full']}, 2 shared CPU cores). Weighted estimators get the true per-point covariances. "
            "Ratios in the Hartley-normalised representation of the noise-free points (SPEC §4).\n\n"
            + _table(results, cfg))
    return finish(NAME, out_dir, config, SEED, results, claims(results, cfg), text, plot=plot_module(__file__).plot)


if __name__ == "__main__":
    from hetero_h.experiment import script_main

    script_main(main, NAME, __doc__)
