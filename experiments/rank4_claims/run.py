"""The measurable claims of §1–4 (rank 4, the pair matrix, the subspace, the constrained DLT), judged.

Command: `hetero-h experiment rank4_claims [--quick] [--out results]`
(or `python experiments/rank4_claims/run.py [--quick] [--out DIR]`).

Scenes of the SPEC §5 protocol (`SceneConfig.szpak(m, 50)`). Part A at noise-free data (m = 6):
the homography matrix has rank 4 (§2), M has rank 3 and gives t exactly (§3.2), the subspace
holds every h_i (§3.1). Part B at σ = 1 px, 4 and 8 planes, in the jointly normalised frame
(§4.2): RMS symmetric transfer error on the noise-free matches of the independent normalised
DLT, the plain rank-4 projection (§3.1), the constrained DLT (§4.2) with the *true* subspace,
with the true t but the 4th direction from the noisy homographies, the unweighted translation
route and the weighted fit (SPEC §5), one noisy draw per scene.
"""


import jax
import jax.numpy as jnp
import numpy as np

import hetero_h as hh
from hetero_h import experiment as ex
from hetero_h import rank4
from hetero_h import synthetic as syn
from hetero_h.experiment import ClaimRow

NAME = "rank4_claims"
SEED = 4242
ROUTES = ("independent", "svd", "true_subspace", "true_t", "translation", "weighted")


def settings(quick: bool) -> dict:
    return dict(noise_free_scenes=2 if quick else 10, scenes=2 if quick else 30, m_values=[4] if quick else [4, 10],
                sigma=1.0, points=50, quick=quick)


def _scene(key, m, n):
    return syn.random_scene(key, syn.SceneConfig.szpak(m, n))


def _joint(sc, x, xp):
    """Joint frame `(T, T′)` of the (noisy) points and the true `H̃_i`, `b` there."""
    T, Tp = hh.joint.joint_normalization((x, xp, jnp.ones(x.shape[:2], bool)))
    Ht = jnp.einsum("ab,mbc,cd->mad", Tp, sc.Hs, jnp.linalg.inv(T))
    return T, Tp, Ht, Tp @ sc.Kp @ sc.t


def noise_free(idx, cfg):
    sc = _scene(jax.random.fold_in(jax.random.key(SEED), idx), 6, cfg["points"])
    T, Tp, Ht, b = _joint(sc, sc.x, sc.xp)
    s = np.linalg.svd(np.asarray(rank4.homography_matrix(Ht)), compute_uv=False)
    sM = np.linalg.svd(np.asarray(rank4.pair_matrix(Ht)), compute_uv=False)
    t = np.asarray(rank4.translation_direction(Ht))
    U = np.asarray(rank4.subspace_svd(Ht))
    Hm = np.asarray(rank4.homography_matrix(Ht))
    return dict(scene=idx, sv=(s / s[0]).tolist(), svM=(sM / sM[0]).tolist(),
                t_deg=float(np.degrees(np.arccos(min(1.0, abs(t @ np.asarray(b)) / np.linalg.norm(b))))),
                subspace_residual=float(np.linalg.norm(Hm - U @ (U.T @ Hm)) / np.linalg.norm(Hm)))


@jax.jit
def _constrained(x, xp, U, T, Tp):
    """Constrained DLT of every plane with the joint-frame subspace `U`, pixel representatives."""
    ap = lambda P, a: a @ P[:2, :2].T + P[:2, 2]  # noqa: E731
    Tpi = jnp.linalg.inv(Tp)
    return jax.vmap(lambda a, c: hh.representative(Tpi @ hh.constrained_dlt(ap(T, a), ap(Tp, c), U) @ T))(x, xp)


def noisy(idx, m, cfg):
    key = jax.random.fold_in(jax.random.key(SEED + 1), 1000 * m + idx)
    sc = _scene(key, m, cfg["points"])
    x, xp = sc.noisy(jax.random.fold_in(key, 7), sigma=cfg["sigma"])
    T, Tp, Ht, b = _joint(sc, x, xp)
    pad = (x, xp, jnp.ones(x.shape[:2], bool))
    H = {k: hh.joint_homographies(pad, method=k, throw=False) for k in ("independent", "svd", "translation", "weighted")}
    Hi = jnp.einsum("ab,mbc,cd->mad", Tp, H["independent"], jnp.linalg.inv(T))
    H["true_subspace"] = _constrained(x, xp, rank4.subspace_svd(Ht), T, Tp)
    H["true_t"] = _constrained(x, xp, rank4.subspace_from_translation(Hi, b), T, Tp)
    clean = (sc.x, sc.xp, jnp.ones(sc.x.shape[:2], bool))
    return dict(scene=idx, m=m, **{f"{k}_mse": float(hh.joint.transfer_mse(H[k], clean)) for k in ROUTES})


def run(cfg):
    free = [noise_free(i, cfg) for i in range(cfg["noise_free_scenes"])]
    cells = [noisy(i, m, cfg) for m in cfg["m_values"] for i in range(cfg["scenes"])]
    return dict(noise_free=free, cells=cells)


def ratio(cells, a, b="independent"):
    y = np.array([[c[f"{a}_mse"], c[f"{b}_mse"]] for c in cells])
    mom = type("Moments", (), dict(mean=y.mean(0), cov=np.cov(y.T), n=len(y)))
    return ex.sqrt_with_se(*ex.ratio_of_means(mom, 0, 1))


def claims(results, cfg):
    free, cells = results["noise_free"], results["cells"]
    s5 = max(c["sv"][4] for c in free)
    s4 = min(c["sv"][3] for c in free)
    rows = [ClaimRow("§2: the homographies of m planes span 4 dimensions (noise-free, m = 6)",
                     f"σ5/σ1 ≤ {s5:.1e}, σ4/σ1 ≥ {s4:.1e} over {len(free)} scenes", bool(s5 < 1e-12 < s4))]
    m4 = max(c["svM"][3] for c in free)
    td = max(c["t_deg"] for c in free)
    rows.append(ClaimRow("§3.2, eq. 9: M has rank 3 and its null space gives t exactly (noise-free)",
                         f"σ4/σ1 of M ≤ {m4:.1e}; angle of t ≤ {td:.1e}°", bool(m4 < 1e-12 and td < 1e-6)))
    sr = max(c["subspace_residual"] for c in free)
    rows.append(ClaimRow("§3.1: the SVD subspace contains every h_i (noise-free)", f"relative residual ≤ {sr:.1e}",
                         bool(sr < 1e-12)))
    sv = np.median([c["sv"][:4] for c in free], axis=0) * 2.0
    rows.append(ClaimRow("SPEC §5: joint-frame singular values of the homography matrix ≈ [2.0, 0.12, 0.033, "
                         "0.0008] (4 planes there; here m = 6, scaled to σ1 = 2)",
                         "median " + ", ".join(f"{v:.3g}" for v in sv), None))
    lines = ["| m | " + " | ".join(f"{k} / independent" for k in ROUTES[1:]) + " |", "|---|" + "---|" * (len(ROUTES) - 1)]
    for m in cfg["m_values"]:
        sel = [c for c in cells if c["m"] == m]
        r = {k: ratio(sel, k) for k in ROUTES[1:]}
        lines.append(f"| {m} | " + " | ".join(f"{v:.3f} ± {e:.3f}" for v, e in r.values()) + " |")
        if m == 4:
            v, e = r["svd"]
            rows.append(ClaimRow("§1, §3.1: no gain from the plain rank-4 projection with 4 planes",
                                 f"svd / independent = {v:.6f}", bool(abs(v - 1) < 1e-6)))
            v, e = r["true_subspace"]
            v2, e2 = r["true_t"]
            rows.append(ClaimRow("§4.2 / SPEC §5: the constrained DLT gains with the true subspace, but with "
                                 "the true t and the 4th direction from the noisy homographies it is worse "
                                 "than independent", f"true subspace {v:.3f} ± {e:.3f}; true t {v2:.3f} ± {e2:.3f}",
                                 bool(v + 2 * e < 1 and v2 - 2 * e2 > 1)))
            v, e = r["translation"]
            w, ew = r["weighted"]
            rows.append(ClaimRow("SPEC §5: weighting is the whole point (plain translation route vs the "
                                 "weighted fit, both / independent)", f"{v:.2f} ± {e:.2f} vs {w:.3f} ± {ew:.3f}",
                                 bool(v - 2 * e > 1 > w + 2 * ew)))
        else:
            v, e = r["svd"]
            rows.append(ClaimRow(f"§3.1: the plain rank-4 projection denoises with more planes (m = {m})",
                                 f"svd / independent = {v:.3f} ± {e:.3f}", bool(v + 2 * e < 1) if v < 1 else False))
    return rows, "\n".join(lines)


def main(out_dir, quick: bool = False, cfg: dict | None = None):
    out_dir = ex.start(out_dir)
    cfg = cfg or settings(quick)
    results = ex.timed(run, cfg)
    rows, table = claims(results, cfg)
    text = (f"{len(results['noise_free'])} noise-free scenes (m = 6), {len(results['cells'])} noisy scenes "
            f"(σ = {cfg['sigma']} px, one draw each), seed {SEED}. RMS ratios with paired standard errors:"
            f"\n\n{table}")
    return ex.finish(NAME, out_dir, cfg, SEED, results, rows, text, plot=ex.plot_module(__file__).plot)


if __name__ == "__main__":
    ex.script_main(main, NAME, __doc__)
