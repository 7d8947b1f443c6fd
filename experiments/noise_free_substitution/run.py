"""Noise-free substitution (§5.1.2): covariance from noisy data, eq. 26, and the radial correction.

Command: `hetero-h experiment noise_free_substitution [--quick] [--out results]`
(or `python experiments/noise_free_substitution/run.py [--quick] [--out DIR]`; re-plot the saved
results with `python experiments/noise_free_substitution/plot.py results/noise_free_substitution`).

The analysis of §5 is evaluated at the noise-free data; in practice only the noisy data are
available (§5.1.2). For each scene, noise level σ (i.i.d., all four coordinates) and estimator
(normalised DLT and raw DLT, 2 rows per match) this experiment measures:

1. **Eq. 26** per trial and direction `i = 1..8`: `|eᵀu_i − eᵀũ_i| / |eᵀu_i|` with
   `e = h̃ − h` (the estimate's error, pixels, ‖H‖_F = 1), `u_i` the singular vectors of the
   first-order covariance at the noise-free data and `ũ_i` those at the noisy data (signs
   aligned with `u_i`, singular vectors of `Xi` rather than eigenvectors of `Xi Xiᵀ`, so that
   the tiny directions are accurate), for the report's Jacobian (eq. 16, `exact=False`) and the
   exact one (`exact=True`). Median over trials. The 9th direction needs no simulation: with
   `ũ_9 = h̃`, `u_9 = h` and unit vectors, `eᵀu_9 = h̃ᵀh − 1 = −eᵀũ_9`, so eq. 26 is exactly 2.
2. **Radial correction** (eq. 27–29): along `h` the unit-norm estimate is shrunk,
   `h̃ᵀh = 1 − ½‖e‖²`; the report predicts the shrink `E(c) = ½ tr C` and the variance
   `var(c) = ½ Σ σ_j⁴` (`hetero_h.radial_correction`), where the uncorrected first-order model
   predicts 0 and 0. Compared with a large Monte Carlo: shrink `1 − E[h̃ᵀh]`, `var(h̃ᵀh)`, and
   the full mean `E[h̃]` against `h` and against `(1 − E(c)) h`.
3. **Which covariance estimate is better**: the first-order covariance at the noise-free data
   (not available in practice) and at the noisy data of each trial (eq. 16 and exact
   Jacobian), each against the Monte Carlo covariance; relative Frobenius error and trace
   ratio in Hartley-normalised coordinates `rep(T' H T⁻¹)` (noise-free `T`, `T'`, SPEC §4),
   median over trials.

Monte Carlo runs are checkpointed under `out_dir/checkpoints/`, so an interrupted run resumes.
"""

import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import hetero_h as hh
from hetero_h import experiment as ex
from hetero_h import montecarlo as mc
from hetero_h import synthetic as syn
from hetero_h.experiment import (
    ClaimRow,
    ExperimentReport,
    align_sign,
    fmt_range,
    median_of,
    select,
    table_head,
    table_row,
)

NAME = "noise_free_substitution"
#: measured on this project's machine (2 shared CPU cores, jax 0.10.2, float64)
RUNTIME = {"quick": "35 s CPU", "full": "3.3 min"}
SEED = 2605

SCENES = syn.PRESETS
#: (name, kind, rows)
ESTIMATORS = (("ndlt2", "normalized_dlt", 2), ("dlt2", "dlt", 2))
LABELS = {"ndlt2": "normalised DLT", "dlt2": "DLT (pixels)"}
JACOBIANS = (("approx", False), ("exact", True))
SIGMAS = (0.05, 0.1, 0.2, 0.5, 1.0, 2.0)


def settings(quick: bool = False) -> dict:
    if quick:
        return dict(scenes=["spread50"], scenes_per_preset=1, sigmas=[0.05, 1.0],
                    trials_diag=40, trials_mc=1000, chunk_size=1000, quick=True)
    return dict(scenes=list(SCENES), scenes_per_preset=2, sigmas=list(SIGMAS),
                trials_diag=200, trials_mc=40000, chunk_size=5000, quick=False)


# --------------------------------------------------------------------------------------------
# estimators


def _directions(Xi):
    """Left singular vectors of `Xi` (9, 9), descending: the principal directions of
    `C = Xi Xiᵀ` (u_9 is the null direction), computed without squaring the condition number."""
    U, s, _ = jnp.linalg.svd(Xi, full_matrices=False)
    return U, s


class Estimates(eqx.Module):
    """Large Monte Carlo: per estimator the estimate in pixels (9), in normalised coordinates
    (9), `h̃ᵀh` and `g̃ᵀg` (1 each), sign-aligned with the truth; flat (2 · 20,)."""

    frame: ex.TruthFrame

    def __call__(self, x, xp):
        f = self.frame
        out = []
        for _, kind, rows in ESTIMATORS:
            h = align_sign(ex.estimator_of(kind)(x, xp, rows=rows).reshape(9), f.h0)
            g = align_sign(f.normalized(h), f.g0)
            out += [h, g, (h @ f.h0)[None], (g @ f.g0)[None]]
        return jnp.concatenate(out)

    def describe(self) -> str:
        return f"{NAME}.Estimates.v2"


class Diagnostics(eqx.Module):
    """Per trial, per estimator and Jacobian (order of `ESTIMATORS`, `JACOBIANS`): eq. 26 for
    i = 1..8 (8), the covariance at the noisy data for unit σ in normalised coordinates (81),
    and `½ tr C̃` (1, the radial shrink per σ² from the noisy data); flat (2 · 2 · 90,)."""

    frame: ex.TruthFrame
    U0: jax.Array  # (2, 9, 9): directions u_i at the noise-free data, per estimator

    def __call__(self, x, xp):
        out = []
        for k, (_, kind, rows) in enumerate(ESTIMATORS):
            h = align_sign(ex.estimator_of(kind)(x, xp, rows=rows).reshape(9), self.frame.h0)
            e = h - self.frame.h0
            G = self.frame.jacobian(h)
            U0 = self.U0[k]
            p0 = e @ U0
            for _, exact in JACOBIANS:
                Xi = ex.noise_jacobian_of(kind)(x, xp, rows=rows, exact=exact)
                U, _ = _directions(Xi)
                U = U * jnp.where(jnp.sum(U * U0, axis=0) < 0, -1.0, 1.0)
                m26 = jnp.abs(p0 - e @ U) / jnp.abs(p0)
                C = Xi @ Xi.T
                Cn = G @ C @ G.T
                out += [m26[:8], Cn.reshape(81), 0.5 * jnp.trace(C)[None]]
        return jnp.concatenate(out)

    def describe(self) -> str:
        return f"{NAME}.Diagnostics.v1"


def _est_block(k):  # Estimates layout: raw (9), norm (9), h̃ᵀh, g̃ᵀg
    b = 20 * k
    return np.arange(b, b + 9), np.arange(b + 9, b + 18), b + 18, b + 19


def _diag_block(k, j):  # Diagnostics layout
    b = 180 * k + 90 * j
    return np.arange(b, b + 8), np.arange(b + 8, b + 89), b + 89


@jax.jit
def prepare(x, xp, H0):
    """At the noise-free data: the scene's `ex.TruthFrame` (`T'`, `T⁻¹`, the truth raw and
    normalised, `G = ∂g/∂h`), and per estimator `Xi Xiᵀ` and the directions `u_i` (one
    compilation per `n`)."""
    XX, U0 = [], []
    for _, kind, rows in ESTIMATORS:
        Xi = ex.noise_jacobian_of(kind)(x, xp, rows=rows)
        XX.append(Xi @ Xi.T)
        U0.append(_directions(Xi)[0])
    return ex.normalized_frame(x, xp, H0), jnp.stack(XX), jnp.stack(U0)


# --------------------------------------------------------------------------------------------
# run


def make_scenes(cfg: dict) -> list[dict]:
    return ex.single_plane_scenes(SCENES, cfg["scenes"], cfg["scenes_per_preset"], jax.random.key(SEED))


def _q(v, q):
    return float(np.quantile(v, q))


def run(out_dir: Path, cfg: dict, progress: bool = True) -> dict:
    ck_dir = ex.checkpoint_dir(out_dir, "quick" if cfg.get("quick") else "full")
    scenes = make_scenes(cfg)
    cells, scene_info = [], []
    bar = ex.Progress(len(scenes) * len(cfg["sigmas"]), NAME, progress)
    t0 = time.perf_counter()
    for sc in scenes:
        x, xp = sc["x"], sc["xp"]
        frame, XX, U0 = prepare(x, xp, sc["H"])
        G, XX, h0n, g0n = np.asarray(frame.G), np.asarray(XX), np.asarray(frame.h0), np.asarray(frame.g0)
        sid = f"{sc['preset']}/{sc['index']}"
        scene_info.append(dict(id=sid, preset=sc["preset"], index=sc["index"], fold_in=sc["fold_in"],
                               n=int(x.shape[0]), H=np.asarray(sc["H"])))
        est_mc = Estimates(frame)
        est_diag = Diagnostics(frame, U0)
        for sigma in cfg["sigmas"]:
            bar.cell(f"{sid} σ={sigma:g}")
            big = ex.scene_cell(est_mc, sc, sigma, seed=SEED + 1, trials=cfg["trials_mc"], ck_dir=ck_dir,
                                name="{stem}_mc", chunk_size=cfg["chunk_size"])
            diag = ex.scene_cell(est_diag, sc, sigma, seed=SEED + 2, trials=cfg["trials_diag"], ck_dir=ck_dir,
                                 name="{stem}_diag", chunk_size=cfg["trials_diag"], store_samples=True)
            Y = diag.samples[np.all(np.isfinite(diag.samples), axis=1)]
            for k, (name, _, _) in enumerate(ESTIMATORS):
                cells.append(dict(scene=sid, preset=sc["preset"], sigma=float(sigma), estimator=name,
                                  **_cell_stats(big, Y, k, sigma, G, XX[k], h0n, g0n)))
            bar.done()
    bar.close()
    return dict(scenes=scene_info, cells=cells, mc_seconds=time.perf_counter() - t0)


def _radial(big: mc.MCResult, a_i: int, C, h) -> dict:
    """MC along-h statistics of one representation vs the radial correction of `C` at `h`."""
    rc = hh.radial_correction(C, h)
    a = ex.mc_block(big, [a_i])
    return dict(
        shrink_mc=1.0 - float(a.mean[0]),
        shrink_mc_se=float(a.se_mean()[0]),
        shrink_pred=float(1.0 - rc.scale),
        var_mc=float(a.cov[0, 0]),
        var_mc_se=float(a.se_cov()[0, 0]),
        var_pred=float(rc.var_c),
        scale=float(rc.scale),
        cov=np.asarray(rc.cov),
    )


def _debias(err, floor):
    """`‖C_true − C‖ / ‖C_MC‖` estimated from `‖C_MC − C‖` by removing the MC noise
    (`E‖C_MC − C‖² = ‖C_true − C‖² + Σ var(C_MC,ij)`); 0 when within the noise."""
    return float(np.sqrt(max(err**2 - floor**2, 0.0)))


def _cell_stats(big: mc.MCResult, Y: np.ndarray, k: int, sigma: float, G, XX, h0, g0) -> dict:
    raw, nrm, a_raw, a_nrm = _est_block(k)
    n = big.n
    C0 = sigma**2 * XX  # first-order covariance at the noise-free data, pixels
    C0n = G @ C0 @ G.T
    C0n = 0.5 * (C0n + C0n.T)
    Cmc = big.cov[np.ix_(nrm, nrm)]
    se_cov = ex.mc_block(big, nrm).se_cov()
    ref = np.linalg.norm(Cmc)
    out: dict = dict(n_mc=n, n_failed_mc=big.n_failed, n_diag=int(Y.shape[0]))
    floor = float(np.linalg.norm(se_cov) / ref)
    out["mc_floor"] = floor
    out["err_noisefree"] = float(np.linalg.norm(C0n - Cmc) / ref)
    out["err_noisefree_debiased"] = _debias(out["err_noisefree"], floor)
    out["trace_noisefree"] = float(np.trace(C0n) / np.trace(Cmc))
    # radial (9th direction) in pixels (the report's representation) and in normalised coordinates
    for rep_name, a_i, C, h, idx in (("raw", a_raw, C0, h0, raw), ("norm", a_nrm, C0n, g0, nrm)):
        r = _radial(big, a_i, C, h)
        mean = big.mean[idx]
        Cm = big.cov[np.ix_(idx, idx)]
        out.update({f"{key}_{rep_name}": r[key] for key in
                    ("shrink_mc", "shrink_mc_se", "shrink_pred", "var_mc", "var_mc_se", "var_pred")})
        out[f"bias_uncorrected_{rep_name}"] = float(np.linalg.norm(mean - h))
        out[f"bias_corrected_{rep_name}"] = float(np.linalg.norm(mean - r["scale"] * h))
        out[f"bias_perp_{rep_name}"] = float(np.linalg.norm((mean - h) - ((mean - h) @ h) * h))
        out[f"cov_err_uncorrected_{rep_name}"] = float(np.linalg.norm(C - Cm) / np.linalg.norm(Cm))
        out[f"cov_err_corrected_{rep_name}"] = float(np.linalg.norm(r["cov"] - Cm) / np.linalg.norm(Cm))
    for j, (jname, _) in enumerate(JACOBIANS):
        m_i, c_i, s_i = _diag_block(k, j)
        M = Y[:, m_i]  # (trials, 8)
        med = np.median(M, axis=0)
        out[f"m26_{jname}_median"] = med.tolist()  # per direction
        out[f"m26_{jname}_pooled_median"] = float(np.median(M))
        out[f"m26_{jname}_worst_median"] = float(med.max())
        Cn = sigma**2 * Y[:, c_i].reshape(-1, 9, 9)
        errs = np.linalg.norm(Cn - Cmc[None], axis=(1, 2)) / ref
        subst = np.linalg.norm(Cn - C0n[None], axis=(1, 2)) / np.linalg.norm(C0n)
        trs = np.trace(Cn, axis1=1, axis2=2) / np.trace(Cmc)
        out[f"err_noisy_{jname}_median"] = float(np.median(errs))
        out[f"err_noisy_{jname}_debiased"] = _debias(float(np.median(errs)), floor)
        out[f"err_noisy_{jname}_q25"] = _q(errs, 0.25)
        out[f"err_noisy_{jname}_q75"] = _q(errs, 0.75)
        out[f"subst_{jname}_median"] = float(np.median(subst))
        out[f"trace_noisy_{jname}_median"] = float(np.median(trs))
        out[f"noisy_{jname}_better_fraction"] = float(np.mean(errs < out["err_noisefree"]))
        out[f"shrink_noisy_{jname}_mean"] = float(sigma**2 * Y[:, s_i].mean())
    return out


# --------------------------------------------------------------------------------------------
# claims and tables


def claims(results: dict, cfg: dict) -> tuple[list[ClaimRow], str]:
    cells = results["cells"]
    sig = cfg["sigmas"]
    rows: list[ClaimRow] = []

    # 1. eq. 26 < 0.01 for i < 9
    for est in ("ndlt2", "dlt2"):
        parts, limits = [], []
        for preset in cfg["scenes"]:
            meds = [median_of(select(cells, preset=preset, sigma=s, estimator=est), "m26_approx_pooled_median")
                    for s in sig]
            ok = [m < 0.01 for m in meds]
            lim = None
            for s, o in zip(sig, ok, strict=True):
                if not o:
                    break
                lim = s
            limits.append((preset, lim))
            parts.append(f"{preset}: " + ", ".join(f"{m:.2g}" for m in meds))
        lim_txt = "; ".join(f"{p} {'never' if lim is None else f'σ ≤ {lim:g}'}" for p, lim in limits)
        rows.append(ClaimRow(
            f"Eq. 26 < 0.01 for i < 9: replacing noise-free by noisy data barely moves the error's "
            f"projections (§5.1.2), {LABELS[est]}",
            "median over trials and directions i < 9 (eq. 16 Jacobian) at σ = "
            + ", ".join(f"{s:g}" for s in sig) + " px — " + "; ".join(parts)
            + f". Below 0.01 only for: {lim_txt}. The exact Jacobian changes these medians by "
            f"{_exact_change(cells, est):.1%} (median relative change)",
            bool(all(lim is not None and lim >= max(sig) for _, lim in limits))))

    # 2. 9th direction
    rows.append(ClaimRow(
        "The 9th direction is 'quite another matter' (§5.1.2)",
        "exactly: with ũ_9 = h̃, u_9 = h and unit vectors, eᵀu_9 = h̃ᵀh − 1 = −eᵀũ_9, so eq. 26 "
        "equals 2 for every trial (no simulation needed)", True))

    # 3. radial correction
    regular = ("spread50", "spread20", "strong_perspective")
    hard = ("small_patch", "near_collinear")
    for est in ("ndlt2", "dlt2"):
        c_all = select(cells, estimator=est)
        c_reg = [c for c in c_all if c["preset"] in regular and c["sigma"] <= 1.0]
        c_hard = [c for c in c_all if c["preset"] in hard]
        parts, ok = [], True
        for rp, lab in (("norm", "normalised coordinates"), ("raw", "pixels")):
            sr = np.array([c[f"shrink_mc_{rp}"] / c[f"shrink_pred_{rp}"] for c in c_reg])
            vr = np.array([c[f"var_mc_{rp}"] / c[f"var_pred_{rp}"] for c in c_reg])
            if sr.size:
                parts.append(f"{lab}: shrink MC/E(c) {fmt_range(sr)}, var MC/var(c) {fmt_range(vr)}")
                if rp == "norm":
                    ok = bool(np.all(np.abs(sr - 1) < 0.1) and np.all(np.abs(vr - 1) < 0.2))
        if c_hard:
            sh = np.array([c["shrink_mc_norm"] / c["shrink_pred_norm"] for c in c_hard])
            parts.append(f"hard cases ({', '.join(p for p in hard if p in cfg['scenes'])}, all σ), "
                         f"normalised: shrink ratio {sh.min():.3g}–{sh.max():.3g}")
        better = np.mean([abs(c["shrink_pred_norm"] - c["shrink_mc_norm"]) < c["shrink_mc_norm"] for c in c_all])
        rows.append(ClaimRow(
            f"Radial correction (eq. 27–29): shrinking the unit-norm estimate by 1 − E(c) and "
            f"setting var(c) along h accounts for the 9th direction, {LABELS[est]}",
            ("on well-spread / strong-perspective scenes at σ ≤ 1 px: " if c_reg else "")
            + "; ".join(parts)
            + f". The corrected mean along h is closer to the Monte Carlo than the uncorrected one "
            f"on {better:.0%} of {len(c_all)} cells (the correction models only the along-h part "
            "of the bias)",
            ok if c_reg else None))

    # 4. which covariance is better
    for est in ("ndlt2", "dlt2"):
        c_all = select(cells, estimator=est)
        parts = []
        for preset in cfg["scenes"]:
            c1 = [c for c in c_all if c["preset"] == preset and c["sigma"] == max(s for s in sig if s <= 1.0)]
            if not c1:
                continue
            parts.append(
                f"{preset}: ‖C̃−C₀‖/‖C₀‖ {median_of(c1, 'subst_approx_median'):.3g} (exact "
                f"{median_of(c1, 'subst_exact_median'):.3g}); vs MC, noise-free {median_of(c1, 'err_noisefree_debiased'):.3f}, "
                f"noisy {median_of(c1, 'err_noisy_approx_debiased'):.3f}, noisy exact "
                f"{median_of(c1, 'err_noisy_exact_debiased'):.3f}")
        s1 = max(s for s in sig if s <= 1.0)
        reg = [c for c in c_all if c["preset"] in regular and c["sigma"] <= 1.0]
        worse = [c for c in c_all if c["err_noisy_approx_debiased"] > c["err_noisefree_debiased"] + 0.05]
        first = {}
        for c in worse:
            first[c["preset"]] = min(first.get(c["preset"], np.inf), c["sigma"])
        where = [f"{p} from σ = {v:g}" for p, v in sorted(first.items())]
        rows.append(ClaimRow(
            f"The covariance from the noisy data can replace the one at the noise-free data "
            f"(§5.1.2), {LABELS[est]}",
            f"normalised coordinates, σ = {s1:g} px, median over trials and scenes — "
            + "; ".join(parts)
            + " (errors vs MC with the MC noise removed). Noisy-data covariance worse than the "
            f"noise-free one by > 0.05 on {len(worse)}/{len(c_all)} cells"
            + (f" ({'; '.join(where)})" if where else ""),
            bool(reg and all(c["subst_approx_median"] < 0.1 for c in reg)) if reg else None))
    return rows, _tables(results, cfg)


def _exact_change(cells, est):
    r = [abs(c["m26_exact_pooled_median"] / c["m26_approx_pooled_median"] - 1)
         for c in select(cells, estimator=est) if c["m26_approx_pooled_median"] > 0]
    return float(np.median(r)) if r else float("nan")


def _tables(results, cfg) -> str:
    cells = results["cells"]
    sig = cfg["sigmas"]
    cols = [f"σ = {s:g}" for s in sig]
    out = []
    out += ["**Eq. 26**, median over trials and directions i < 9 (worst direction's median in "
            "brackets), median over the scenes of a preset.", "",
            *table_head("scene", "estimator", "Jacobian", *cols)]
    for preset in cfg["scenes"]:
        for est, _, _ in ESTIMATORS:
            for jname, _ in JACOBIANS:
                v = [f"{median_of(select(cells, preset=preset, sigma=s, estimator=est), f'm26_{jname}_pooled_median'):.3g} "
                     f"({median_of(select(cells, preset=preset, sigma=s, estimator=est), f'm26_{jname}_worst_median'):.2g})"
                     for s in sig]
                out.append(table_row(preset, LABELS[est], jname, *v))
    out += ["", "**Covariance at the noisy data**: ‖C̃ − C₀‖/‖C₀‖ (the substitution itself: C̃ at "
            "the noisy data of a trial, C₀ at the noise-free data) and the errors against the "
            "Monte Carlo covariance ‖C − C_MC‖/‖C_MC‖ with the MC noise removed "
            "(sqrt(err² − floor²)), normalised coordinates; medians over trials and scenes.", "",
            *table_head("scene", "estimator", "quantity", *cols)]
    quantities = (("subst_approx_median", "‖C̃ − C₀‖/‖C₀‖, eq. 16"),
                  ("subst_exact_median", "‖C̃ − C₀‖/‖C₀‖, exact"),
                  ("err_noisefree_debiased", "vs MC: C₀ (noise-free data)"),
                  ("err_noisy_approx_debiased", "vs MC: C̃, eq. 16"),
                  ("err_noisy_exact_debiased", "vs MC: C̃, exact"),
                  ("mc_floor", "(MC noise floor)"))
    for preset in cfg["scenes"]:
        for est, _, _ in ESTIMATORS:
            for key, lab in quantities:
                v = [f"{median_of(select(cells, preset=preset, sigma=s, estimator=est), key):.3g}" for s in sig]
                out.append(table_row(preset, LABELS[est], lab, *v))
    out += ["", "**Radial correction**: Monte Carlo shrink 1 − E[h̃ᵀh] over the predicted "
            "E(c) = ½ tr C, and MC var(h̃ᵀh) over var(c), in normalised coordinates and in pixels "
            "(the report's representation); 1 means the correction is exact, the uncorrected "
            "first-order model predicts 0 for both. Median over scenes.", "",
            *table_head("scene", "estimator", "ratio", *cols)]
    for preset in cfg["scenes"]:
        for est, _, _ in ESTIMATORS:
            for rp in ("norm", "raw"):
                for lab, a, b in (("shrink", "shrink_mc", "shrink_pred"), ("var", "var_mc", "var_pred")):
                    v = [f"{np.median([c[f'{a}_{rp}'] / c[f'{b}_{rp}'] for c in select(cells, preset=preset, sigma=s, estimator=est)]):.3g}"
                         for s in sig]
                    out.append(table_row(preset, LABELS[est], f"{lab}, {rp}", *v))
    return "\n".join(out)


def main(out_dir: Path, quick: bool = False, cfg: dict | None = None) -> ExperimentReport:
    out_dir = ex.start(out_dir)
    cfg = cfg or settings(quick)
    results = ex.timed(run, out_dir, cfg)
    config = dict(cfg, scene_presets={k: SCENES[k][0] for k in cfg["scenes"]},
                  estimators=[list(e) for e in ESTIMATORS], noise="iid Gaussian, all four coordinates")
    rows, tables = claims(results, cfg)
    text = (
        f"{len(results['scenes'])} scenes ({', '.join(cfg['scenes'])}; {cfg['scenes_per_preset']} "
        f"random scene(s) each), σ ∈ {{{', '.join(f'{s:g}' for s in cfg['sigmas'])}}} px; "
        f"{cfg['trials_diag']} trials for the per-trial quantities (eq. 26, noisy-data covariances), "
        f"{cfg['trials_mc']} for the Monte Carlo covariance and the radial statistics; seed {SEED}. "
        + ex.runtime_note(results["mc_seconds"], RUNTIME) + "\n\n" + tables
    )
    return ex.finish(NAME, out_dir, config, SEED, results, rows, text, plot=ex.plot_module(__file__).plot)


if __name__ == "__main__":
    ex.script_main(main, NAME, __doc__)
