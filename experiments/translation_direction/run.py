"""Translation direction from several homographies: angular error of t, plain vs weighted, over m and σ.

Command: `hetero-h experiment translation_direction [--quick] [--out results]`
(or `python experiments/translation_direction/run.py [--quick] [--out DIR]`).

Scenes of the SPEC §5 protocol (`SceneConfig.szpak(m, 50)`), one noisy draw each. Every
estimate is a direction `b` in the jointly normalised frame (§4.2, `hetero_h.joint.joint_normalization`)
of the per-plane 2-row normalised DLT estimates; it is compared with the truth as a camera
translation direction, `t ∝ K′⁻¹ T′⁻¹ b`, angle `arccos |⟨t̂, t⟩|` in degrees:

- `plain`: null space of the pair matrix M by SVD (eq. 9, `rank4.translation_direction`);
- `wlra`: the weighted rank-3 approximation of M (App. A) with the joint-frame first-order
  covariances of the per-plane estimates (`rank4.translation_direction(..., Cs=...)`);
- `weighted`, `ml`: the `b` of the consistent fits of `hetero_h.joint_homographies`
  (its homographies are exactly consistent, so the plain M of them returns their `b` exactly).

Anchors (SPEC §5, 4 planes): plain median 1.2° at σ = 0.1 px, 2.7° at 0.3 px, 17.5° at 1 px.
"""

import time

import jax
import jax.numpy as jnp
import numpy as np

import hetero_h as hh
from hetero_h import experiment as ex
from hetero_h import rank4
from hetero_h import synthetic as syn
from hetero_h.experiment import ClaimRow

NAME = "translation_direction"
SEED = 1985
ROUTES = ("plain", "wlra", "weighted", "ml")
ANCHORS = {0.1: 1.2, 0.3: 2.7, 1.0: 17.5}


def settings(quick: bool) -> dict:
    if quick:
        # m = 4 only: the σ sweep runs at m = 4, so every route compiles for one shape
        return dict(m_values=[4], sigmas=[0.3], scenes=2, points=50, quick=True)
    return dict(m_values=[3, 4, 6, 10], sigmas=[0.1, 0.3, 1.0, 3.0], scenes=12, points=50, quick=False)


def joint_frame_estimates(x, xp):
    """Per-plane 2-row normalised DLT estimates in the joint frame `H̃_i = rep(T′ H_i T⁻¹)`, their
    first-order covariances there (unit σ) and `(T, T′)`."""
    pad = (x, xp, jnp.ones(x.shape[:2], bool))
    T, Tp = hh.joint.joint_normalization(pad)
    H, C = hh.joint_homographies(pad, method="independent", return_cov=True, sigma=1.0)
    return (*_to_joint(H, C, T, Tp), T, Tp)


@jax.jit
def _to_joint(H, C, T, Tp):
    to = lambda h: hh.representative(Tp @ h.reshape(3, 3) @ jnp.linalg.inv(T)).reshape(9)  # noqa: E731
    J = jax.vmap(jax.jacfwd(to))(H.reshape(-1, 9))
    return jax.vmap(to)(H.reshape(-1, 9)), jnp.einsum("mij,mjk,mlk->mil", J, C, J)


def _angle(b_joint, Tpi, Kp, t):
    d = np.linalg.solve(np.asarray(Kp), np.asarray(Tpi) @ np.asarray(b_joint))
    c = abs(d @ np.asarray(t)) / (np.linalg.norm(d) * np.linalg.norm(t))
    return float(np.degrees(np.arccos(min(c, 1.0))))


def cell(idx, m, sigma, cfg):
    key = jax.random.fold_in(jax.random.key(SEED), 100_000 * m + 1000 * int(round(10 * sigma)) + idx)
    sc = syn.random_scene(key, syn.SceneConfig.szpak(m, cfg["points"]))
    x, xp = sc.noisy(jax.random.fold_in(key, 7), sigma=sigma)
    ht, Ct, T, Tp = joint_frame_estimates(x, xp)
    Tpi = jnp.linalg.inv(Tp)
    Hs = ht.reshape(-1, 3, 3)
    out, secs = dict(scene=idx, m=m, sigma=sigma), {}
    t0 = time.perf_counter()
    b = {"plain": rank4.translation_direction(Hs)}
    secs["plain"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    b["wlra"] = rank4.translation_direction(Hs, Cs=Ct)
    secs["wlra"] = time.perf_counter() - t0
    for method in ("weighted", "ml"):
        t0 = time.perf_counter()
        Hj = hh.joint_homographies((x, xp, jnp.ones(x.shape[:2], bool)), method=method, throw=False)
        Hjt = jnp.einsum("ab,mbc,cd->mad", Tp, Hj, jnp.linalg.inv(T))
        b[method] = rank4.translation_direction(Hjt)
        secs[method] = time.perf_counter() - t0
    for k in ROUTES:
        out[f"{k}_deg"] = _angle(b[k], Tpi, sc.Kp, sc.t)
        out[f"{k}_s"] = secs[k]
    return out


def run(cfg):
    jobs = [(i, m, 1.0) for m in cfg["m_values"] for i in range(cfg["scenes"])]
    jobs += [(i, 4, s) for s in cfg["sigmas"] if not (np.isclose(s, 1.0) and 4 in cfg["m_values"])
             for i in range(cfg["scenes"])]
    cells = []
    with ex.Progress(len(jobs), NAME, enabled=not cfg["quick"]) as bar:
        for job in jobs:
            cells.append(cell(*job, cfg))
            bar.done()
    return dict(cells=cells)


def medians(cells, key):
    return float(np.median([c[key] for c in cells])) if cells else float("nan")


def claims(results, cfg):
    cells = results["cells"]
    at = lambda m, s: [c for c in cells if c["m"] == m and np.isclose(c["sigma"], s)]  # noqa: E731
    lines = ["| m | σ (px) | " + " | ".join(f"{k} median (°)" for k in ROUTES) + " |", "|---|---|" + "---|" * len(ROUTES)]
    for m, s in sorted({(c["m"], c["sigma"]) for c in cells}):
        lines.append(f"| {m} | {s:g} | " + " | ".join(f"{medians(at(m, s), k + '_deg'):.2f}" for k in ROUTES) + " |")
    rows = []
    anch = [(s, medians(at(4, s), "plain_deg"), a) for s, a in ANCHORS.items() if at(4, s)]
    if anch:
        rows.append(ClaimRow("§3.2.1 / SPEC §5: t from M by plain SVD is very noise-sensitive (4 planes: "
                             "1.2° at σ = 0.1, 2.7° at 0.3, 17.5° at 1 px)",
                             "; ".join(f"σ={s:g}: {v:.1f}° (SPEC {a}°)" for s, v, a in anch),
                             bool(all(0.5 * a < v < 2 * a for s, v, a in anch))))
    cmp = [(m, s, medians(at(m, s), "plain_deg"), medians(at(m, s), "weighted_deg"))
           for m, s in sorted({(c["m"], c["sigma"]) for c in cells})]
    rows.append(ClaimRow("SPEC §5: weighting is essential for t (weighted fit vs plain M, every m and σ)",
                         "; ".join(f"m={m} σ={s:g}: {p:.1f}° → {w:.1f}°" for m, s, p, w in cmp),
                         bool(all(w < 0.5 * p for _, _, p, w in cmp))))
    wl = [(m, s, medians(at(m, s), "wlra_deg"), medians(at(m, s), "plain_deg")) for m, s, _, _ in cmp]
    rows.append(ClaimRow("§3.2.1, App. A: the weighted rank-3 approximation of M improves t over plain SVD",
                         "; ".join(f"m={m} σ={s:g}: {w:.1f}° vs {p:.1f}°" for m, s, w, p in wl),
                         bool(all(w < p for _, _, w, p in wl))))
    ml = [(m, s, medians(at(m, s), "weighted_deg"), medians(at(m, s), "ml_deg")) for m, s, _, _ in cmp]
    rows.append(ClaimRow("the weighted (η-space) fit gives the ML direction (medians within 10%)",
                         "; ".join(f"m={m} σ={s:g}: {w:.2f}° vs {v:.2f}°" for m, s, w, v in ml),
                         bool(all(abs(w - v) <= 0.1 * v + 0.05 for _, _, w, v in ml))))
    return rows, "\n".join(lines)


def main(out_dir, quick: bool = False, cfg: dict | None = None):
    out_dir = ex.start(out_dir)
    cfg = cfg or settings(quick)
    results = ex.timed(run, cfg)
    rows, table = claims(results, cfg)
    text = (f"{len(results['cells'])} scenes, one noisy draw each, seed {SEED}; angles between the "
            f"estimated and the true camera translation direction.\n\n{table}")
    return ex.finish(NAME, out_dir, cfg, SEED, results, rows, text, plot=ex.plot_module(__file__).plot)


if __name__ == "__main__":
    ex.script_main(main, NAME, __doc__)
