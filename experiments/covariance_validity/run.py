"""Covariance validity: the first-order covariance of §5 against Monte Carlo, DLT and normalised DLT.

Command: `hetero-h experiment covariance_validity [--quick] [--out results]`
(or `python experiments/covariance_validity/run.py [--quick] [--out DIR]`; re-plot the saved
results with `python experiments/covariance_validity/plot.py results/covariance_validity`).

For each scene (five presets of `hetero_h.synthetic`, several random scenes each), each
estimator (raw DLT and normalised DLT, 2 and 3 rows per match) and each noise level σ (i.i.d.
Gaussian on all four coordinates, 0.05–4 px), the first-order covariance at the noise-free data
(eq. 24 with eq. 16–25 for the DLT, eq. 30–35 for the normalised DLT) is compared with the
covariance of a Monte Carlo of the estimator. Both are measured in two representations:

- `norm`: Hartley-normalised coordinates, `g(H) = rep(T' H T⁻¹)` with the `T`, `T'` of the
  *noise-free* data (one fixed coordinate change per scene, the same for every estimator),
  renormalised to ‖g‖ = 1 and sign-aligned with the truth; the prediction is `G C Gᵀ` with
  `G = ∂g/∂h`. This is the well-conditioned representation of SPEC §4 and the main one.
- `raw`: `h` in pixels, ‖H‖_F = 1 (dominated by the translation entries, shown for reference).

Statistics (Monte Carlo standard errors from the engine's fourth moments): the trace ratio
`tr(C_MC)/tr(C_pred)`, the relative Frobenius error `‖C_MC − C_pred‖_F/‖C_pred‖_F` (with its
noise floor `sqrt(Σ se(C_ij)²)/‖C_pred‖_F`), the RMS ratio `sqrt(E‖h − h_true‖² / tr C_pred)`
(actual error, bias included, against the first-order prediction) and the whitened RMS ratio
`sqrt(tr(C_pred⁺ MSE_MC)/8)` (representation-free to first order). All four estimators see the
same noise (common random numbers); the noise of one scene is the same standard-normal draw
scaled by σ, so the curves vs σ are smooth. Monte Carlo runs are checkpointed under
`out_dir/checkpoints/`, so an interrupted run resumes.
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
from hetero_h.experiment import ClaimRow, ExperimentReport, fmt_range, select, table_head, table_row

NAME = "covariance_validity"
#: measured on this project's machine (2 shared CPU cores, jax 0.10.2, float64)
RUNTIME = {"quick": "40 s CPU", "full": "3.5 min"}
SEED = 2005

#: scene presets: name -> (description, SceneConfig factory)
SCENES = {k: syn.PRESETS[k] for k in ('spread50', 'spread20', 'small_patch', 'strong_perspective', 'near_collinear')}
#: estimators: (name, kind, rows)
ESTIMATORS = (
    ("dlt2", "dlt", 2),
    ("dlt3", "dlt", 3),
    ("ndlt2", "normalized_dlt", 2),
    ("ndlt3", "normalized_dlt", 3),
)
LABELS = {"dlt2": "DLT, 2 rows", "dlt3": "DLT, 3 rows", "ndlt2": "normalised DLT, 2 rows",
          "ndlt3": "normalised DLT, 3 rows"}
REPS = ("norm", "raw")
SIGMAS = (0.05, 0.1, 0.2, 0.35, 0.5, 0.7, 1.0, 1.4, 2.0, 2.8, 4.0)


def settings(quick: bool = False) -> dict:
    """The run configuration (saved with the results)."""
    if quick:
        return dict(scenes=["spread20", "small_patch"], scenes_per_preset=1,
                    sigmas=[0.05, 0.5, 1.0, 4.0], trials=400, chunk_size=400, quick=True)
    return dict(scenes=list(SCENES), scenes_per_preset=3, sigmas=list(SIGMAS), trials=8000,
                chunk_size=2000, quick=False)


# --------------------------------------------------------------------------------------------
# estimators and representation


class AllEstimators(eqx.Module):
    """Monte Carlo output: for every estimator of `ESTIMATORS` (in order) its estimate in
    pixels and in normalised coordinates, each (9,) sign-aligned with the truth; flat (72,).
    The per-scene arrays are leaves, so one compilation serves every scene with the same `n`."""

    frame: ex.TruthFrame

    def __call__(self, x, xp):
        out = []
        for _, kind, rows in ESTIMATORS:
            H = ex.estimator_of(kind)(x, xp, rows=rows)
            out += [ex.align_sign(H.reshape(9), self.frame.h0),
                    ex.align_sign(self.frame.normalized(H), self.frame.g0)]
        return jnp.concatenate(out)

    def describe(self) -> str:
        return f"{NAME}.AllEstimators.v1"


def _block(k: int, rep: str) -> np.ndarray:
    """Indices of estimator `k`'s block in the flat output."""
    start = 18 * k + (0 if rep == "raw" else 9)
    return np.arange(start, start + 9)


@jax.jit
def prepare(x, xp, H0):
    """Per scene, at the noise-free data: its `ex.TruthFrame` (`T'`, `T⁻¹`, the truth in both
    representations, `G = ∂g/∂h`) and `Xi Xiᵀ` (4, 9, 9) of every estimator (one compilation
    per `n`)."""
    XXt = []
    for _, kind, rows in ESTIMATORS:
        Xi = ex.noise_jacobian_of(kind)(x, xp, rows=rows)
        XXt.append(Xi @ Xi.T)
    return ex.normalized_frame(x, xp, H0), jnp.stack(XXt)


# --------------------------------------------------------------------------------------------
# run


def make_scenes(cfg: dict) -> list[dict]:
    """The scenes of the run: preset, index, key, noise-free points and truth."""
    return ex.single_plane_scenes(SCENES, cfg["scenes"], cfg["scenes_per_preset"], jax.random.key(SEED))


def run(out_dir: Path, cfg: dict, progress: bool = True) -> dict:
    """Run the Monte Carlo cells of `cfg` and return the results dict (JSON-ready)."""
    ck_dir = ex.checkpoint_dir(out_dir, "quick" if cfg.get("quick") else "full")
    scenes = make_scenes(cfg)
    cells = []
    scene_info = []
    bar = ex.Progress(len(scenes) * len(cfg["sigmas"]), NAME, progress)
    t0 = time.perf_counter()
    for sc in scenes:
        x, xp, H0 = sc["x"], sc["xp"], sc["H"]
        frame, XX = prepare(x, xp, H0)
        G = np.asarray(frame.G)
        XXt = {name: np.asarray(XX[k]) for k, (name, _, _) in enumerate(ESTIMATORS)}
        sid = f"{sc['preset']}/{sc['index']}"
        scene_info.append(dict(id=sid, preset=sc["preset"], index=sc["index"], fold_in=sc["fold_in"],
                               n=int(x.shape[0]), H=np.asarray(H0),
                               cond_representation=float(np.linalg.cond(np.kron(np.asarray(frame.Tp), np.asarray(frame.Ti).T))),
                               raw_design_sv=np.linalg.svd(np.asarray(hh.design_matrix(x, xp)), compute_uv=False),
                               tr_pred_unit={r: {e: float(np.trace(G @ XXt[e] @ G.T) if r == "norm"
                                                          else np.trace(XXt[e]))
                                                 for e in XXt} for r in REPS}))
        est = AllEstimators(frame)
        for sigma in cfg["sigmas"]:
            bar.cell(f"{sid} σ={sigma:g}")
            res = ex.scene_cell(est, sc, sigma, seed=SEED + 1, trials=cfg["trials"], ck_dir=ck_dir,
                                chunk_size=cfg["chunk_size"])
            for k, (name, _, _) in enumerate(ESTIMATORS):
                C_raw = sigma**2 * XXt[name]
                preds = {"raw": C_raw, "norm": G @ C_raw @ G.T}
                refs = {"raw": np.asarray(frame.h0), "norm": np.asarray(frame.g0)}
                for rep in REPS:
                    # whitened RMS ratio in normalised coordinates only: in pixels the 8th
                    # eigenvalue of C_pred is ~1e-10 of the first
                    st = ex.covariance_vs_mc(res, _block(k, rep), preds[rep], refs[rep],
                                             whitened_rank=8 if rep == "norm" else None)
                    cells.append(dict(scene=sid, preset=sc["preset"], sigma=float(sigma),
                                      estimator=name, rep=rep, n=res.n, n_failed=res.n_failed, **st))
            bar.done()
    bar.close()
    return dict(scenes=scene_info, cells=cells, mc_seconds=time.perf_counter() - t0)


# --------------------------------------------------------------------------------------------
# claims


def _fmt_range(vals, fmt="{:.3f}"):
    return fmt_range(vals, fmt, word="range ", single=True)


def breakdown_sigma(cells, scene, estimator, stat="rms_ratio", tol=0.10, rep="norm"):
    """Smallest σ from which on `stat` stays more than `tol` away from 1 (None: never)."""
    rows = select(cells, sort_by="sigma", scene=scene, estimator=estimator, rep=rep)
    bad = [abs(c[stat] - 1.0) > tol for c in rows]
    for i in range(len(rows)):
        if all(bad[i:]):
            return rows[i]["sigma"]
    return None


def claims(results: dict, cfg: dict) -> tuple[list[ClaimRow], str]:
    cells = results["cells"]
    sig = cfg["sigmas"]
    rows: list[ClaimRow] = []
    spread = [p for p in ("spread50", "spread20") if p in cfg["scenes"]]

    # 1. normalised DLT ≈ 1.00 at σ = 1 on well-spread points
    if 1.0 in sig and spread:
        for est in ("ndlt2", "ndlt3"):
            c1 = [c for c in select(cells, sigma=1.0, estimator=est, rep="norm") if c["preset"] in spread]
            tr = [c["trace_ratio"] for c in c1]
            rm = [c["rms_ratio"] for c in c1]
            se = max(c["trace_ratio_se"] for c in c1)
            ok = all(abs(t - 1) < max(0.05, 3 * c["trace_ratio_se"]) for t, c in zip(tr, c1, strict=True))
            rows.append(ClaimRow(
                f"First-order covariance of the {LABELS[est]} agrees with Monte Carlo at σ = 1 px on "
                "20–50 well-spread points (SPEC §3: trace ratio ≈ 1.00)",
                f"trace ratio tr(C_MC)/tr(C_pred) {_fmt_range(tr)} (MC s.e. ≤ {se:.3f}), RMS ratio "
                f"{_fmt_range(rm)} over {len(c1)} scenes ({', '.join(spread)}), normalised coordinates",
                bool(ok)))

    # 2. raw DLT breaks down much earlier
    if spread and 0.5 in sig and 1.0 in sig:
        parts, earlier = [], True
        for s in (0.5, 1.0):
            for rep in ("norm", "raw"):
                v = [c["rms_ratio"] for c in select(cells, sigma=s, estimator="dlt2", rep=rep)
                     if c["preset"] in spread]
                parts.append(f"σ = {s:g}: {_fmt_range(v, '{:.2f}')} ({rep})")
            d = [c["rms_ratio"] for c in select(cells, sigma=s, estimator="dlt2", rep="norm")
                 if c["preset"] in spread]
            nd = [c["rms_ratio"] for c in select(cells, sigma=s, estimator="ndlt2", rep="norm")
                  if c["preset"] in spread]
            earlier &= bool(np.median(d) > np.median(nd))
        rows.append(ClaimRow(
            "Raw DLT in pixels breaks down much earlier than the normalised DLT: MC RMS ≈ 1.35× "
            "first-order at σ = 0.5 px, ≈ 2.5× at 1 px (SPEC §3)",
            "RMS ratio of the 2-row DLT on the well-spread scenes, median (range) over scenes: "
            + "; ".join(parts) + ". Normalised DLT at σ = 1: "
            + _fmt_range([c["rms_ratio"] for c in select(cells, sigma=1.0, estimator="ndlt2", rep="norm")
                          if c["preset"] in spread], "{:.3f}")
            + ". The DLT's excess is mostly bias (second order) and varies strongly from scene to "
            "scene (it depends on where the points lie relative to the pixel origin)",
            bool(earlier)))

    # 3. small-noise limit: first order exact as σ → 0
    s0 = min(sig)
    for fam, ests in (("normalised DLT", ("ndlt2", "ndlt3")), ("raw DLT (pixels)", ("dlt2", "dlt3"))):
        c0 = [c for c in select(cells, sigma=s0, rep="norm") if c["estimator"] in ests]
        ok = [abs(c["trace_ratio"] - 1) < max(0.05, 3 * c["trace_ratio_se"]) for c in c0]
        worst = max(c0, key=lambda c: abs(c["trace_ratio"] - 1))
        bad = sorted({c["preset"] for c, o in zip(c0, ok, strict=True) if not o})
        rows.append(ClaimRow(
            f"§5 assumes small noise: the first-order covariance is exact as σ → 0 — {fam}, "
            f"checked at σ = {s0:g} px",
            f"trace ratio within 5 % (or 3 s.e.) of 1 on {sum(ok)}/{len(c0)} scene/estimator pairs"
            + (f"; fails on {', '.join(bad)}" if bad else "")
            + f"; worst {worst['scene']} {LABELS[worst['estimator']]}: {worst['trace_ratio']:.4g} ± "
            f"{worst['trace_ratio_se']:.2g}; relative Frobenius error median "
            f"{np.median([c['frob_err'] for c in c0]):.3f} (MC noise floor "
            f"{np.median([c['frob_floor'] for c in c0]):.3f})",
            bool(all(ok))))

    # 4. where first order breaks down (illustration): breakdown σ for the hard cases
    parts = []
    for preset in cfg["scenes"]:
        for est in ("dlt2", "ndlt2"):
            bs = [breakdown_sigma(cells, s["id"], est) for s in results["scenes"] if s["preset"] == preset]
            txt = ", ".join(f"> {max(sig):g}" if b is None else f"{b:g}" for b in bs)
            parts.append(f"{preset} {est}: {txt}")
    rows.append(ClaimRow(
        "Range of validity of the first-order analysis (illustration; the report gives none)",
        "σ (px) from which the RMS ratio (normalised coordinates) stays > 10 % away from 1, per "
        f"scene ('> {max(sig):g}': within 10 % over the whole grid): " + "; ".join(parts),
        None))

    # 5. three rows cost accuracy (SPEC §1): predicted trace, normalised DLT
    ratio3 = [s["tr_pred_unit"]["norm"]["ndlt3"] / s["tr_pred_unit"]["norm"]["ndlt2"]
              for s in results["scenes"]]
    rows.append(ClaimRow(
        "Three rows per match (eq. 10) re-weight the equations and cost accuracy (SPEC §1)",
        f"first-order tr(C) of the normalised DLT, 3 rows / 2 rows: {_fmt_range(ratio3)} over "
        f"{len(ratio3)} scenes; 3-row > 2-row on {sum(r > 1 for r in ratio3)}/{len(ratio3)}",
        bool(np.median(ratio3) > 1.0)))
    return rows, _table(results, cfg)


def _table(results, cfg) -> str:
    cells = results["cells"]
    show = [s for s in (0.2, 0.5, 1.0, 2.0) if s in cfg["sigmas"]] or cfg["sigmas"]
    lines = [
        "Trace ratio tr(C_MC)/tr(C_pred) / RMS ratio sqrt(MSE_MC/tr C_pred), normalised "
        "coordinates, median over the scenes of each preset; breakdown σ: smallest σ from "
        "which the RMS ratio stays > 10 % from 1 (per scene).",
        "",
        *table_head("scene", "estimator", *(f"σ = {s:g}" for s in show), "breakdown σ"),
    ]
    for preset in cfg["scenes"]:
        for est, _, _ in ESTIMATORS:
            vals = []
            for s in show:
                c = select(cells, preset=preset, sigma=s, estimator=est, rep="norm")
                vals.append(f"{np.median([x['trace_ratio'] for x in c]):.3f} / "
                            f"{np.median([x['rms_ratio'] for x in c]):.3f}")
            bs = [breakdown_sigma(cells, sc["id"], est) for sc in results["scenes"] if sc["preset"] == preset]
            bt = ", ".join("—" if b is None else f"{b:g}" for b in bs)
            lines.append(table_row(preset, LABELS[est], *vals, bt))
    return "\n".join(lines)


def _raw_note(results) -> str:
    cond = [s["cond_representation"] for s in results["scenes"]]
    by = {}
    for s in results["scenes"]:
        by.setdefault(s["preset"], []).append(s["cond_representation"])
    return (
        "The pixel representation (‖H‖_F = 1, figure `covariance_validity_raw.png`) is shown for "
        "reference only: the linear map between it and the normalised one has condition number "
        f"{min(cond):.1e}–{max(cond):.1e} over these scenes (median per preset: "
        + ", ".join(f"{p} {np.median(v):.1e}" for p, v in by.items())
        + "), so errors that are tiny and Gaussian in normalised coordinates become heavy-tailed "
        "on the unit sphere in pixels (small patch: a normalised error of 1.6e-6 can be a pixel-"
        "representation error of order 1), and its trace and RMS ratios are not a test of the "
        "first-order analysis. In normalised coordinates the raw DLT's breakdown is its own: its "
        "design matrix in pixels has s8 ≈ 0.02–0.07 on the small patch while the noise moves its "
        "entries by σ·|x′| ≈ 25 at σ = 0.05 px, far outside the range of eq. 16."
    )


def main(out_dir: Path, quick: bool = False, cfg: dict | None = None) -> ExperimentReport:
    out_dir = ex.start(out_dir)
    cfg = cfg or settings(quick)
    results = ex.timed(run, out_dir, cfg)
    config = dict(cfg, scene_presets={k: SCENES[k][0] for k in cfg["scenes"]},
                  estimators=[list(e) for e in ESTIMATORS], noise="iid Gaussian, all four coordinates",
                  representation="norm: rep(T' H T^-1) with the noise-free T, T'; raw: pixels, ||H||_F=1")
    rows, table = claims(results, cfg)
    text = (
        f"{len(results['scenes'])} scenes ({', '.join(cfg['scenes'])}; {cfg['scenes_per_preset']} "
        f"random scene(s) each), {cfg['trials']} Monte Carlo trials per σ, σ ∈ "
        f"{{{', '.join(f'{s:g}' for s in cfg['sigmas'])}}} px, seed {SEED}. "
        + ex.runtime_note(results["mc_seconds"], RUNTIME) + "\n\n" + table + "\n\n" + _raw_note(results)
    )
    return ex.finish(NAME, out_dir, config, SEED, results, rows, text, plot=ex.plot_module(__file__).plot)


if __name__ == "__main__":
    ex.script_main(main, NAME, __doc__)
