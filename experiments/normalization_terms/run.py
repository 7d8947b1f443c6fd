"""Normalisation terms (§5.2): size of the T-terms of eq. 30–35, and isotropic vs per-axis scaling.

Command: `hetero-h experiment normalization_terms [--quick] [--out results]`
(or `python experiments/normalization_terms/run.py [--quick] [--out DIR]`; re-plot the saved
results with `python experiments/normalization_terms/plot.py results/normalization_terms`).

**Part A, T-terms.** The normalised DLT's noise Jacobian (eq. 30) splits into the part with
`T`, `T'` held fixed and the terms through the data dependence of `T`, `T'` (eq. 31–35;
`normalized_dlt_noise_jacobian(..., return_parts=True)` returns `(Xi, Xi_direct, Xi_T)`).
For each scene and σ (i.i.d. noise, all four coordinates) the Jacobian is evaluated at noisy
data and `‖Xi_T‖_F / ‖Xi‖_F` is recorded (median and quartiles over trials), with 2 and with 3
rows per match (the report's eq. 10 has 3), with the report's inner derivative (eq. 16,
`exact=False`) and with the exact one (`exact=True`), plus the
effect of dropping the T-terms on the covariance, `‖C(Xi) − C(Xi_direct)‖_F / ‖C(Xi)‖_F` in
normalised coordinates, and a check of the exact Jacobian against `jax.jacfwd` of the
estimator. At the noise-free data (σ = 0) the T-terms vanish (SPEC §3).

**Part B, per-axis normalisation.** Our normalisation is isotropic (eq. 12, one scale `l` for
both axes, §5.2.1). OpenCV's `findHomography` scales x and y separately (centroid to the origin,
mean absolute deviation 1 per axis). Both are run through the same 2-row DLT on many random
scenes of each preset, with the same noise (common random numbers), and compared by the Monte
Carlo RMS error in the normalised representation `rep(T₀' H T₀⁻¹)` (isotropic `T₀` of the
noise-free data, one fixed coordinate change for every estimator) and the RMS symmetric transfer
error on the noise-free points. A third variant, per-axis scaling to unit RMS per axis,
separates the effect of anisotropy from that of the overall scale. The per-axis estimators
are defined here (`per_axis_normalized_dlt`), not in the library.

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
from hetero_h import synthetic as syn
from hetero_h.experiment import (
    ClaimRow,
    ExperimentReport,
    align_sign,
    fmt_range,
    select,
    table_head,
    table_row,
)

NAME = "normalization_terms"
#: measured on this project's machine (2 shared CPU cores, jax 0.10.2, float64)
RUNTIME = {"quick": "54 s CPU (one compiled Part A program)", "full": "2.4 min"}
SEED = 3205

SCENES = syn.PRESETS
#: Part B variants: name -> description
VARIANTS = {
    "isotropic": "isotropic, RMS distance √2 (eq. 12, §5.2.1; ours)",
    "per_axis_mad": "per axis, mean absolute deviation 1 (OpenCV findHomography)",
    "per_axis_rms": "per axis, RMS 1 per axis",
}
SIGMAS_A = (0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 4.0)


def settings(quick: bool = False) -> dict:
    if quick:
        # Part A (the heavy program: both rows, both inner derivatives and jacfwd) on one scene
        # only: each point count is one more compilation of it
        return dict(scenes=["spread50", "near_collinear"], scenes_a=["near_collinear"], scenes_per_preset_a=1,
                    sigmas_a=[0.1, 1.0], trials_a=20, scenes_per_preset_b=2, sigmas_b=[1.0],
                    trials_b=300, chunk_size=300, quick=True)
    return dict(scenes=list(SCENES), scenes_per_preset_a=2, sigmas_a=list(SIGMAS_A), trials_a=100,
                scenes_per_preset_b=12, sigmas_b=[0.3, 1.0, 3.0], trials_b=2000, chunk_size=2000,
                quick=False)


# --------------------------------------------------------------------------------------------
# per-axis normalisation (experiment-local, not a library feature)


def per_axis_transform(x, stat: str = "mad"):
    """`(T, T⁻¹)` scaling x and y separately: centroid to the origin and, per axis, the mean
    absolute deviation (`"mad"`, as OpenCV's `findHomography`) or the RMS (`"rms"`) to 1."""
    c = jnp.mean(x, axis=0)
    d = x - c
    s = jnp.mean(jnp.abs(d), axis=0) if stat == "mad" else jnp.sqrt(jnp.mean(d**2, axis=0))
    z, o = jnp.zeros((), x.dtype), jnp.ones((), x.dtype)
    T = jnp.array([[1 / s[0], z, -c[0] / s[0]], [z, 1 / s[1], -c[1] / s[1]], [z, z, o]])
    Ti = jnp.array([[s[0], z, c[0]], [z, s[1], c[1]], [z, z, o]])
    return T, Ti


def _apply(T, x):
    return x * jnp.diag(T)[:2] + T[:2, 2]


def per_axis_normalized_dlt(x, xp, *, rows: int = 2, stat: str = "mad"):
    """Normalised DLT with per-axis scaling: `H = T'⁻¹ H̃ T` (eq. 13) with the `T` of
    [`per_axis_transform`][], then the representative (SPEC §1)."""
    T, _ = per_axis_transform(x, stat)
    Tp, Tpi = per_axis_transform(xp, stat)
    Ht = hh.dlt(_apply(T, x), _apply(Tp, xp), rows=rows)
    return hh.representative(Tpi @ Ht @ T)


_VARIANT_FN = {
    "isotropic": lambda x, xp: hh.normalized_dlt(x, xp, rows=2),
    "per_axis_mad": lambda x, xp: per_axis_normalized_dlt(x, xp, rows=2, stat="mad"),
    "per_axis_rms": lambda x, xp: per_axis_normalized_dlt(x, xp, rows=2, stat="rms"),
}


class VariantErrors(eqx.Module):
    """Part B Monte Carlo output, per variant (order of `VARIANTS`): the squared error in
    normalised coordinates `‖g − g₀‖²` and the mean squared symmetric transfer error over the
    noise-free points (px²); flat (2 · len(VARIANTS),)."""

    frame: ex.TruthFrame
    x0: jax.Array
    xp0: jax.Array

    def __call__(self, x, xp):
        out = []
        for name in VARIANTS:
            H = _VARIANT_FN[name](x, xp)
            g = align_sign(self.frame.normalized(H), self.frame.g0)
            ste = hh.symmetric_transfer_error(H, self.x0, self.xp0)
            out += [jnp.sum((g - self.frame.g0) ** 2), jnp.mean(ste**2)]
        return jnp.stack(out)

    def describe(self) -> str:
        return f"{NAME}.VariantErrors.v1"


ROWS_A = (2, 3)


def _sfx(rows: int) -> str:
    return "" if rows == 2 else f"_r{rows}"


class TTerms(eqx.Module):
    """Part A output per trial, for 2 and 3 rows per match and for eq. 16 and the exact inner
    derivative: `‖Xi_T‖/‖Xi‖`, `‖Xi_direct‖/‖Xi‖`, and `‖C(Xi) − C(Xi_direct)‖/‖C(Xi)‖` in
    normalised coordinates; and per rows `‖Xi_exact − jacfwd‖/‖jacfwd‖` (flat (14,), order of
    `A_KEYS`)."""

    frame: ex.TruthFrame

    def __call__(self, x, xp):
        out = []
        for rows in ROWS_A:
            H = hh.normalized_dlt(x, xp, rows=rows)
            G = self.frame.jacobian(H.reshape(9))
            for exact in (False, True):
                Xi, Xd, XT = hh.normalized_dlt_noise_jacobian(x, xp, rows=rows, exact=exact,
                                                              return_parts=True)
                nx = jnp.linalg.norm(Xi)
                C, Cd = G @ Xi @ Xi.T @ G.T, G @ Xd @ Xd.T @ G.T
                out += [jnp.linalg.norm(XT) / nx, jnp.linalg.norm(Xd) / nx,
                        jnp.linalg.norm(C - Cd) / jnp.linalg.norm(C)]
            Xa = hh.autodiff_noise_jacobian(lambda a, b, rows=rows: hh.normalized_dlt(a, b, rows=rows), x, xp)
            Xe = hh.normalized_dlt_noise_jacobian(x, xp, rows=rows, exact=True)
            out.append(jnp.linalg.norm(Xe - Xa) / jnp.linalg.norm(Xa))
        return jnp.stack(out)

    def describe(self) -> str:
        return f"{NAME}.TTerms.v2"


A_KEYS = tuple(
    k + _sfx(rows)
    for rows in ROWS_A
    for k in ("tT_approx", "direct_approx", "cov_change_approx", "tT_exact", "direct_exact",
              "cov_change_exact", "exact_vs_autodiff")
)


_frame = jax.jit(ex.normalized_frame)


@jax.jit
def _noise_free_tterms(x, xp):
    """`‖Xi_T‖/‖Xi‖` at the noise-free data: (rows 2, 3) × (eq. 16, exact)."""
    out = []
    for rows in ROWS_A:
        for exact in (False, True):
            Xi, _, XT = hh.normalized_dlt_noise_jacobian(x, xp, rows=rows, exact=exact,
                                                         return_parts=True)
            out.append(jnp.linalg.norm(XT) / jnp.linalg.norm(Xi))
    return jnp.stack(out)


def part_a_presets(cfg) -> list[str]:
    """The scene presets of Part A (all of `cfg["scenes"]` unless `cfg["scenes_a"]` says)."""
    return list(cfg.get("scenes_a", cfg["scenes"]))


def make_scenes(presets, per_preset, salt) -> list[dict]:
    base = jax.random.fold_in(jax.random.key(SEED), salt)
    return ex.single_plane_scenes(SCENES, presets, per_preset, base, stride=1000)


def _anisotropy(x):
    """Ratio of the per-axis RMS spreads (≥ 1) and of the principal spreads (≥ 1)."""
    d = np.asarray(x) - np.asarray(x).mean(0)
    s = np.sqrt((d**2).mean(0))
    ev = np.sqrt(np.linalg.eigvalsh(d.T @ d / len(d)))
    return float(s.max() / s.min()), float(ev.max() / ev.min())


def run(out_dir: Path, cfg: dict, progress: bool = True) -> dict:
    ck_dir = ex.checkpoint_dir(out_dir, "quick" if cfg.get("quick") else "full")
    scenes_a = make_scenes(part_a_presets(cfg), cfg["scenes_per_preset_a"], 0)
    scenes_b = make_scenes(cfg["scenes"], cfg["scenes_per_preset_b"], 1)
    n_cells = len(scenes_a) * len(cfg["sigmas_a"]) + len(scenes_b) * len(cfg["sigmas_b"])
    bar = ex.Progress(n_cells, NAME, progress)
    t0 = time.perf_counter()

    # Part A
    cells_a, info_a = [], []
    for sc in scenes_a:
        x, xp = sc["x"], sc["xp"]
        frame = _frame(x, xp, sc["H"])
        nf = np.asarray(_noise_free_tterms(x, xp))
        info_a.append(dict(id=sc["id"], preset=sc["preset"], fold_in=sc["fold_in"], n=int(x.shape[0]),
                           tT_noise_free_approx=float(nf[0]), tT_noise_free_exact=float(nf[1]),
                           tT_noise_free_approx_r3=float(nf[2]), tT_noise_free_exact_r3=float(nf[3])))
        est = TTerms(frame)
        for sigma in cfg["sigmas_a"]:
            bar.cell(f"A {sc['id']} σ={sigma:g}")
            r = ex.scene_cell(est, sc, sigma, seed=SEED + 1, trials=cfg["trials_a"], ck_dir=ck_dir,
                              name="A_{stem}", chunk_size=cfg["trials_a"], store_samples=True)
            Y = r.samples[np.all(np.isfinite(r.samples), axis=1)]
            cell = dict(scene=sc["id"], preset=sc["preset"], sigma=float(sigma), n=int(Y.shape[0]))
            for j, k in enumerate(A_KEYS):
                cell[f"{k}_median"] = float(np.median(Y[:, j]))
                cell[f"{k}_q25"] = float(np.quantile(Y[:, j], 0.25))
                cell[f"{k}_q75"] = float(np.quantile(Y[:, j], 0.75))
                cell[f"{k}_max"] = float(np.max(Y[:, j]))
            cells_a.append(cell)
            bar.done()

    # Part B
    cells_b, info_b = [], []
    names = list(VARIANTS)
    for sc in scenes_b:
        x, xp = sc["x"], sc["xp"]
        frame = _frame(x, xp, sc["H"])
        an = _anisotropy(x), _anisotropy(xp)
        info_b.append(dict(id=sc["id"], preset=sc["preset"], fold_in=sc["fold_in"], n=int(x.shape[0]),
                           axis_ratio=[an[0][0], an[1][0]], principal_ratio=[an[0][1], an[1][1]]))
        est = VariantErrors(frame, x, xp)
        for sigma in cfg["sigmas_b"]:
            bar.cell(f"B {sc['id']} σ={sigma:g}")
            r = ex.scene_cell(est, sc, sigma, seed=SEED + 2, trials=cfg["trials_b"], ck_dir=ck_dir,
                              name="B_{stem}", chunk_size=cfg["chunk_size"])
            cell = dict(scene=sc["id"], preset=sc["preset"], sigma=float(sigma), n=r.n,
                        n_failed=r.n_failed)
            for v, name in enumerate(names):
                for q, stat in enumerate(("norm_mse", "transfer_ms")):
                    i = 2 * v + q
                    cell[f"{name}_{stat}"] = float(r.mean[i])
                    cell[f"{name}_{stat}_se"] = float(r.se_mean()[i])
                cell[f"{name}_norm_rms"] = float(np.sqrt(max(r.mean[2 * v], 0.0)))
                cell[f"{name}_transfer_rms"] = float(np.sqrt(max(r.mean[2 * v + 1], 0.0)))
            for name in names[1:]:
                for q, stat in enumerate(("norm_mse", "transfer_ms")):
                    # RMS ratio = sqrt(ratio of mean squares); s.e. by the delta method
                    rms, se = ex.sqrt_with_se(*ex.ratio_of_means(r, 2 * names.index(name) + q, q))
                    cell[f"{name}_vs_isotropic_{stat.split('_')[0]}"] = rms
                    cell[f"{name}_vs_isotropic_{stat.split('_')[0]}_se"] = se
            cells_b.append(cell)
            bar.done()
    bar.close()
    return dict(scenes_a=info_a, cells_a=cells_a, scenes_b=info_b, cells_b=cells_b,
                mc_seconds=time.perf_counter() - t0)


# --------------------------------------------------------------------------------------------
# claims


def claims(results: dict, cfg: dict) -> tuple[list[ClaimRow], str]:
    ca, cb = results["cells_a"], results["cells_b"]
    rows: list[ClaimRow] = []
    sa = cfg["sigmas_a"]
    s1 = 1.0 if 1.0 in sa else max(sa)

    nf = [max(s[f"tT_noise_free_{j}{_sfx(r)}"] for r in ROWS_A for j in ("approx", "exact"))
          for s in results["scenes_a"]]
    rows.append(ClaimRow(
        "At noise-free data the data dependence of T, T' has no first-order effect (SPEC §3: "
        "T-terms ~1e-15 relative)",
        f"‖Xi_T‖/‖Xi‖ at the noise-free data ≤ {max(nf):.1e} over {len(nf)} scenes (2 and 3 rows, "
        "eq. 16 and exact inner derivative)", bool(max(nf) < 1e-10)))

    def med_at(key, s):
        return float(np.median([c[f"{key}_median"] for c in select(ca, sigma=s)]))

    ap2 = max(c["tT_approx_max"] for c in ca)
    cc = max(c[f"cov_change_{j}{_sfx(r)}_median"] for c in select(ca, sigma=s1) for r in ROWS_A
             for j in ("approx", "exact"))
    rows.append(ClaimRow(
        "§5.2: T and T' depend on the measurements, so their errors (eq. 31–35) have to be "
        "added to those of the inner DLT (eq. 30)",
        f"they contribute nothing at first order: zero at the noise-free data (row above). At "
        f"noisy data, with the report's inner derivative (eq. 16): with 2 rows they cancel "
        f"identically (‖Xi_T‖/‖Xi‖ ≤ {ap2:.1e} over {sum(c['n'] for c in ca)} trials up to "
        f"{max(sa):g} px), with the report's 3 rows (eq. 10) they are O(residual): median "
        f"{med_at('tT_approx_r3', s1):.2g} at σ = {s1:g} px (log-log slope "
        f"{_slope(ca, 'tT_approx_r3'):.2f}); dropping them changes C by ≤ {cc:.2%} (median over "
        f"trials, worst scene, any variant) at σ = {s1:g} px",
        False))

    parts = []
    for preset in part_a_presets(cfg):
        v = [f"{np.median([x['tT_exact_median'] for x in select(ca, preset=preset, sigma=s)]):.2g}" for s in sa]
        parts.append(f"{preset}: " + ", ".join(v))
    grows = all(
        np.all(np.diff([x[f"tT_exact{_sfx(r)}_median"] for x in select(ca, scene=sid, sort_by="sigma")]) > 0)
        for sid in {c["scene"] for c in ca} for r in ROWS_A)
    rows.append(ClaimRow(
        "With the exact inner derivative the T-terms are zero at noise-free data and grow with σ "
        "at noisy data (SPEC §3: 'O(residual)')",
        "exact inner derivative, 2 rows, median ‖Xi_T‖/‖Xi‖ at σ = " + ", ".join(f"{s:g}" for s in sa)
        + " px — " + "; ".join(parts) + f". They grow on every scene; log-log slope vs σ (σ ≤ 1): "
        f"2 rows {_slope(ca, 'tT_exact'):.2f} (i.e. ∝ σ², O(residual²)); 3 rows "
        f"{_slope(ca, 'tT_exact_r3'):.2f} (median {med_at('tT_exact_r3', s1):.2g} at σ = {s1:g} px)",
        bool(grows and max(nf) < 1e-10)))

    c1 = [c["cov_change_exact_median"] for c in select(ca, sigma=s1)]
    ad = max(c[f"exact_vs_autodiff{_sfx(r)}_max"] for c in ca for r in ROWS_A)
    rows.append(ClaimRow(
        "Effect of the T-terms on the covariance at noisy data; exact chain of eq. 30–35 = jacfwd "
        "to 1e-13 (SPEC §3)",
        f"dropping Xi_T (exact, 2 rows) changes C (normalised coordinates) by a median "
        f"{np.median(c1):.2%} at σ = {s1:g} px (worst scene {max(c1):.2%}); "
        f"‖Xi_exact − jacfwd‖/‖jacfwd‖ ≤ {ad:.1e} over all trials (2 and 3 rows)",
        bool(ad < 1e-10)))

    # Part B
    for stat, lab in (("norm", "RMS error in normalised coordinates"),
                      ("transfer", "RMS symmetric transfer error")):
        parts, worse, medians = [], [], []
        for preset in cfg["scenes"]:
            for s in cfg["sigmas_b"]:
                c = select(cb, preset=preset, sigma=s)
                r = np.array([x[f"per_axis_mad_vs_isotropic_{stat}"] for x in c])
                iso = np.median([x["isotropic_transfer_rms"] for x in c])
                broken = iso > 20 * s  # the estimator itself has broken down (near-collinear, σ ≥ strip width)
                if not broken:
                    worse += list(r > 1)
                    medians.append(np.median(r))
                parts.append(f"{preset} σ={s:g}: {fmt_range(r)}"
                             + (" [both broken down]" if broken else ""))
        rows.append(ClaimRow(
            f"Isotropic normalisation (eq. 12, §4.1) is the right choice: scaling x and y "
            f"separately (OpenCV findHomography) is no more accurate — {lab}",
            "per-axis / isotropic, median (range) over scenes: " + "; ".join(parts)
            + f". Per-axis worse on {np.mean(worse):.0%} of {len(worse)} scene/σ cells where the "
            "estimators work; the difference is < 1 % except where the points are strongly "
            "anisotropic (near-collinear strips)",
            bool(min(medians) >= 0.995) if medians else None))
    return rows, _tables(results, cfg)


def _slope(ca, key="tT_exact"):
    """Median over scenes of the log-log slope of `key` (median over trials) vs σ, σ ≤ 1."""
    sl = []
    for sid in sorted({c["scene"] for c in ca}):
        c = select(ca, scene=sid, sort_by="sigma")
        s = np.array([x["sigma"] for x in c])
        v = np.array([x[f"{key}_median"] for x in c])
        ok = (v > 0) & (s <= 1.0)
        if ok.sum() >= 2:
            sl.append(np.polyfit(np.log(s[ok]), np.log(v[ok]), 1)[0])
    return float(np.median(sl)) if sl else float("nan")


def _tables(results, cfg) -> str:
    ca, cb = results["cells_a"], results["cells_b"]
    sa = cfg["sigmas_a"]
    out = ["**T-terms**, median over trials (and scenes) of ‖Xi_T‖/‖Xi‖ (2 rows per match unless "
           "said; eq. 16 with 2 rows: max over trials), and the relative change of C when Xi_T is "
           "dropped (exact, 2 rows).", "",
           *table_head("scene", "quantity", "σ = 0", *(f"σ = {s:g}" for s in sa))]
    for preset in part_a_presets(cfg):
        nf = [s for s in results["scenes_a"] if s["preset"] == preset]
        row1 = [f"{max(x['tT_noise_free_exact'] for x in nf):.1e}"]
        row2 = [f"{max(x['tT_noise_free_approx'] for x in nf):.1e}"]
        row3 = ["0"]
        for s in sa:
            c = select(ca, preset=preset, sigma=s)
            row1.append(f"{np.median([x['tT_exact_median'] for x in c]):.3g}")
            row2.append(f"{max(x['tT_approx_max'] for x in c):.1e}")
            row3.append(f"{np.median([x['cov_change_exact_median'] for x in c]):.3g}")
        out.append(table_row(preset, "‖Xi_T‖/‖Xi‖, exact", *row1))
        out.append(table_row(preset, "‖Xi_T‖/‖Xi‖, eq. 16 (max)", *row2))
        out.append(table_row(preset, "ΔC/C without Xi_T, exact", *row3))
        for j, lab in (("approx", "eq. 16"), ("exact", "exact")):
            r = [f"{max(x[f'tT_noise_free_{j}_r3'] for x in nf):.1e}"]
            r += [f"{np.median([x[f'tT_{j}_r3_median'] for x in select(ca, preset=preset, sigma=s)]):.3g}"
                  for s in sa]
            out.append(table_row(preset, f"‖Xi_T‖/‖Xi‖, 3 rows, {lab}", *r))
    sb = cfg["sigmas_b"]
    names = list(VARIANTS)[1:]
    out += ["", "**Per-axis vs isotropic normalisation**: RMS error ratio variant / isotropic "
            "(normalised coordinates; transfer error in brackets), median (min–max) over scenes; "
            "isotropic RMS transfer error in px for scale; axis ratio: median ratio of the "
            "per-axis RMS spreads of the points in view 1.", "",
            *table_head("scene", "σ", "axis ratio", "isotropic transfer RMS (px)", *(VARIANTS[n] for n in names))]
    for preset in cfg["scenes"]:
        ar = np.median([s["axis_ratio"][0] for s in results["scenes_b"] if s["preset"] == preset])
        for s in sb:
            c = select(cb, preset=preset, sigma=s)
            iso = np.median([x["isotropic_transfer_rms"] for x in c])
            cols = []
            for n in names:
                r = np.array([x[f"{n}_vs_isotropic_norm"] for x in c])
                t = np.array([x[f"{n}_vs_isotropic_transfer"] for x in c])
                cols.append(f"{fmt_range(r)} [{np.median(t):.3f}]")
            out.append(table_row(preset, f"{s:g}", f"{ar:.2f}", f"{iso:.3g}", *cols))
    return "\n".join(out)


def main(out_dir: Path, quick: bool = False, cfg: dict | None = None) -> ExperimentReport:
    out_dir = ex.start(out_dir)
    cfg = cfg or settings(quick)
    results = ex.timed(run, out_dir, cfg)
    config = dict(cfg, scene_presets={k: SCENES[k][0] for k in cfg["scenes"]}, variants=VARIANTS,
                  noise="iid Gaussian, all four coordinates", rows=2)
    rows, tables = claims(results, cfg)
    text = (
        f"Part A: {len(results['scenes_a'])} scenes, {cfg['trials_a']} noisy draws per σ. Part B: "
        f"{len(results['scenes_b'])} scenes ({cfg['scenes_per_preset_b']} per preset), "
        f"{cfg['trials_b']} trials per σ with common random numbers; 2 rows per match; seed "
        f"{SEED}. " + ex.runtime_note(results["mc_seconds"], RUNTIME) + "\n\n" + tables
    )
    return ex.finish(NAME, out_dir, config, SEED, results, rows, text, plot=ex.plot_module(__file__).plot)


if __name__ == "__main__":
    ex.script_main(main, NAME, __doc__)
