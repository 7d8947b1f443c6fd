"""Noise level σ̂ of eq. 40 against the truth: over n, σ, scene type and unequal view noise.

Command: `hetero-h experiment noise_level [--quick] [--out results]`
(or `python experiments/noise_level/run.py [--quick] [--out DIR]`).

For each scene type (`SceneConfig.single_plane`, `.small_patch`, `.strong_perspective` of
`hetero_h.synthetic`: well-spread points, a 80-px patch, a strongly slanted close plane), a few
random scenes are drawn with `max(n)` points each; the first `n` points of each scene are used
(they are uniform in the scene's region as well). Per Monte Carlo trial Gaussian noise is added
(`hetero_h.montecarlo.run`, trial `t` uses `fold_in(key, t)`, the same draws for every noise level:
common random numbers), the normalised DLT (2 rows) is fitted and the noise level estimated:

- `eq40`: σ̂ of eq. 40 (`hetero_h.estimate_noise_level`, with the normalised DLT's `Ξ`); for
  unequal noise with the right ratio `λ = σ1/σ2` (→ `σ̂1`, `σ̂2`) and with the wrong `λ = 1`;
- `transfer`: `sqrt(RSS/(2n − 8))` of the one-sided transfer residuals `π(H x_i) − x'_i`, the
  "simple" estimate. Both views' noise enters those residuals, so it estimates about `√2 σ`;
  `transfer/√2` (assumes `∂π/∂x ≈ I`) is reported as well;
- `sampson`: `sqrt(Σ_i s_i² / (2n − 8))` with the Sampson errors `s_i` of the fit (the ML /
  Sampson flavour of SPEC §4; i.i.d. noise only).

Reported: the bias `mean(σ̂/σ) − 1` pooled over scenes with its Monte Carlo standard error, and
`mean(σ̂²/σ²) − 1`. Even an exactly unbiased σ̂² gives `E σ̂ < σ` (Jensen): for `σ̂² ~ σ² χ²_k/k`,
`k = 2n − 8`, `E σ̂/σ = c(k) = sqrt(2/k) Γ((k+1)/2)/Γ(k/2)` (0.969 for n = 8, 0.9973 for n = 50);
the figure shows that reference.

Resumable: every (scene type, n) is one Monte Carlo run with a checkpoint under
`out_dir/checkpoints/{quick,full}/`; an interrupted run continues where it stopped.
"""

import dataclasses
import math
import warnings
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import hetero_h as hh
from hetero_h import experiment as ex
from hetero_h import montecarlo as mc
from hetero_h import synthetic as syn
from hetero_h.experiment import ClaimRow, ExperimentReport, consistent_verdict, verdict
from hetero_h.noise_level import residual_matrix_norm2

NAME = "noise_level"
SEED = 2005
MAX_BATCH = 512

SCENE_TYPES = {
    "well_spread": "single_plane",
    "small_patch": "small_patch",
    "strong_perspective": "strong_perspective",
}


@dataclasses.dataclass(frozen=True)
class Config:
    """Sizes of a run. `trials` maps n to the Monte Carlo trials per scene and noise setting."""

    ns: tuple[int, ...] = (8, 12, 20, 50, 100, 200)
    sigmas: tuple[float, ...] = (0.1, 0.3, 1.0, 3.0)
    unequal: tuple[tuple[float, float], ...] = ((0.5, 1.0), (2.0, 1.0))  # (σ1, σ2)
    scene_types: tuple[str, ...] = tuple(SCENE_TYPES)
    scenes: int = 10
    trials: tuple[tuple[int, int], ...] = ((8, 1200), (12, 1200), (20, 1200), (50, 1200),
                                           (100, 300), (200, 160))
    mode: str = "full"

    def trials_for(self, n: int) -> int:
        return dict(self.trials)[n]


FULL = Config()
QUICK = Config(ns=(8, 50), scenes=3, trials=((8, 60), (50, 40)), mode="quick")


# --------------------------------------------------------------------------------------------
# the Monte Carlo pieces (PyTrees with array leaves: one compilation per point count n)


class BatchNoise(eqx.Module):
    """Gaussian noise for a batch of instances `X` (B, n, 2): σ1[b] in view 1, σ2[b] in view 2."""

    sigma1: jax.Array
    sigma2: jax.Array

    def __call__(self, key, X, XP):
        e = jax.random.normal(key, X.shape[:-1] + (4,), X.dtype)
        return (X + self.sigma1[:, None, None] * e[..., :2],
                XP + self.sigma2[:, None, None] * e[..., 2:])

    def describe(self) -> str:
        return f"BatchNoise({np.asarray(self.sigma1).tolist()}, {np.asarray(self.sigma2).tolist()})"


OUTPUTS = ("eq40_sigma1", "eq40_sigma2", "eq40_lambda1", "transfer", "sampson")


class NoiseEstimates(eqx.Module):
    """Per instance b: σ̂1, σ̂2 of eq. 40 with `λ = lam[b]`, σ̂ of eq. 40 with λ = 1, and the
    simple transfer and Sampson estimates (the order of `OUTPUTS`)."""

    lam: jax.Array

    def __call__(self, X, XP):
        def one(x, xp, lam):
            n = x.shape[0]
            H = hh.normalized_dlt(x, xp)
            Xi = hh.normalized_dlt_noise_jacobian(x, xp)
            a = hh.estimate_noise_level(x, xp, H, view_ratio=lam, noise_jacobian=Xi)
            # the same residuals with λ = 1: only ‖Q W‖_F changes (eq. 40)
            q1 = residual_matrix_norm2(H, x, Xi, jnp.ones((4,), x.dtype))
            dof = 2 * n - 8
            samp = jnp.sqrt(jnp.sum(hh.sampson_error(H, x, xp) ** 2) / dof)
            return jnp.stack([a.sigma1, a.sigma2, jnp.sqrt(a.rss / q1), jnp.sqrt(a.rss / dof), samp])

        return jax.vmap(one)(X, XP, self.lam)

    def describe(self) -> str:
        return f"NoiseEstimates(normalized_dlt, lam={np.asarray(self.lam).tolist()})"


def _named(a) -> dict:
    return dict(zip(OUTPUTS, np.asarray(a).tolist(), strict=True))


def jensen_factor(k: int) -> float:
    """`E sqrt(χ²_k / k)`: the mean of σ̂/σ for an exactly unbiased σ̂² with k dof."""
    return math.exp(0.5 * math.log(2.0 / k) + math.lgamma((k + 1) / 2) - math.lgamma(k / 2))


def _scene_config(kind: str, n: int) -> syn.SceneConfig:
    return getattr(syn.SceneConfig, SCENE_TYPES[kind])(n=n)


def draw_scenes(key, kind: str, count: int, n: int):
    """`count` visible random scenes of one type with n points: (count, n, 2) each."""
    cfg = _scene_config(kind, n)
    xs, xps = [], []
    i = 0
    while len(xs) < count:
        sc = syn.random_scene(jax.random.fold_in(key, i), cfg)
        i += 1
        if bool(sc.visible.all()):
            xs.append(np.asarray(sc.x[0]))
            xps.append(np.asarray(sc.xp[0]))
        if i > 10 * count + 10:
            raise RuntimeError(f"could not draw {count} visible {kind} scenes")
    return np.stack(xs), np.stack(xps)


def noise_settings(cfg: Config):
    """`[(label, σ1, σ2, λ)]`: the i.i.d. levels, then the unequal ones (λ = σ1/σ2)."""
    out = [(f"iid {s:g}", s, s, 1.0) for s in cfg.sigmas]
    out += [(f"s1={a:g},s2={b:g}", a, b, a / b) for a, b in cfg.unequal]
    return out


def _run_checked(est, X, XP, noise, *, trials, key, chunk, path, desc):
    """`mc.run` with a checkpoint; a stale checkpoint (other configuration) is discarded."""
    try:
        return mc.run(est, X, XP, noise, trials=trials, key=key, chunk_size=chunk,
                      checkpoint=path, desc=desc)
    except ValueError as err:
        if "checkpoint" not in str(err):
            raise
        warnings.warn(f"discarding a stale checkpoint: {err}", stacklevel=2)
        Path(path).unlink(missing_ok=True)  # other processes of a distributed run have none
        return mc.run(est, X, XP, noise, trials=trials, key=key, chunk_size=chunk,
                      checkpoint=path, desc=desc)


def simulate(out_dir: Path, cfg: Config) -> dict:
    """Every (scene type, n) Monte Carlo; returns the per-setting summaries."""
    settings = noise_settings(cfg)
    S, C = cfg.scenes, len(settings)
    s1 = np.repeat([s[1] for s in settings], S)  # instance b = c * S + s
    s2 = np.repeat([s[2] for s in settings], S)
    lam = np.repeat([s[3] for s in settings], S)
    noise = BatchNoise(jnp.asarray(s1), jnp.asarray(s2))
    est = NoiseEstimates(jnp.asarray(lam))
    ck_dir = ex.checkpoint_dir(out_dir, cfg.mode)
    key = jax.random.key(SEED)
    nmax = max(cfg.ns)
    results = []
    for ti, kind in enumerate(cfg.scene_types):
        Xs, XPs = draw_scenes(jax.random.fold_in(key, 1000 + ti), kind, S, nmax)
        for n in cfg.ns:
            T = cfg.trials_for(n)
            X = jnp.asarray(np.tile(Xs[:, :n], (C, 1, 1)))
            XP = jnp.asarray(np.tile(XPs[:, :n], (C, 1, 1)))
            # ≤ MAX_BATCH fits per jit(vmap) call (memory; batches of thousands of these fits
            # hung on jax 0.10.2 CPU with the library's SVD before commit 4814e11)
            chunk = int(min(T, max(1, MAX_BATCH // (S * C))))
            r = _run_checked(est, X, XP, noise, trials=T, key=jax.random.fold_in(key, 10 * n + ti),
                             chunk=chunk, path=ck_dir / f"{kind}_n{n}.npz",
                             desc=f"{kind} n={n}")
            mean = r.mean.reshape(C, S, len(OUTPUTS))
            var = np.diag(r.cov).reshape(C, S, len(OUTPUTS))
            N = r.n
            for c, (label, a, b, lm) in enumerate(settings):
                truth = np.array([a, b, b, b, b])  # σ̂(λ=1) is compared with σ2 (also below)
                m = mean[c] / truth  # (S, k): per-scene mean of σ̂/σ
                v = var[c] / truth**2
                pooled = m.mean(axis=0)
                se = np.sqrt(v.sum(axis=0) / N) / S
                sq = (v * (N - 1) / N + m**2).mean(axis=0)  # mean of σ̂²/σ²
                se_sq = np.sqrt((4 * m**2 * v).sum(axis=0) / N) / S
                results.append({
                    "scene": kind, "n": n, "setting": label, "sigma1": a, "sigma2": b,
                    "lambda": lm, "trials_per_scene": N, "scenes": S, "failed": r.n_failed,
                    "dof": 2 * n - 8, "jensen": jensen_factor(2 * n - 8),
                    "ratio": _named(pooled),
                    "ratio_se": _named(se),
                    "ratio_sq": _named(sq),
                    "ratio_sq_se": _named(se_sq),
                    "sd_per_trial": _named(np.sqrt(v.mean(axis=0))),
                    "per_scene_eq40": m[:, 1].tolist(),
                })
    return {"settings": [s[0] for s in settings], "rows": results}


# --------------------------------------------------------------------------------------------
# claims


def _fmt_bias(r, out="eq40_sigma2"):
    return f"{100 * (r['ratio'][out] - 1):+.2f} ± {100 * r['ratio_se'][out]:.2f}%"


def claims(res: dict, cfg: Config) -> list[ClaimRow]:
    rows = res["rows"]
    out = []
    n_ref = 50 if 50 in cfg.ns else max(cfg.ns)
    big = [s for s in cfg.sigmas if 0.3 <= s <= 3.0]

    # SPEC §3: < 0.5 % at 50 points, σ = 0.3–3 px (well-spread scenes)
    for kind in cfg.scene_types:
        sel = [r for r in ex.select(rows, scene=kind, n=n_ref) if r["setting"].startswith("iid")
               and r["sigma2"] in big]
        if not sel:
            continue
        worst_sq = max(abs(r["ratio_sq"]["eq40_sigma2"] - 1) for r in sel)
        detail = "; ".join(f"σ={r['sigma2']:g}: {_fmt_bias(r)}" for r in sel)
        out.append(ClaimRow(
            f"SPEC §3: σ̂ (eq. 40) unbiased to < 0.5% at {n_ref} points, σ = 0.3–3 px ({kind})",
            f"mean σ̂/σ − 1: {detail} (Jensen reference {100 * (sel[0]['jensen'] - 1):+.2f}%); "
            f"max |mean σ̂²/σ² − 1| = {100 * worst_sq:.2f}%; {sel[0]['trials_per_scene']} trials × "
            f"{cfg.scenes} scenes",
            verdict(((r["ratio"]["eq40_sigma2"] - 1, r["ratio_se"]["eq40_sigma2"]) for r in sel),
                    0.005),
        ))

    # report §5.3: "very accurate" — σ̂² (what eq. 40 estimates) over every n ≥ 20, σ, scene
    iid = [r for r in rows if r["setting"].startswith("iid")]
    big_n = [r for r in iid if r["n"] >= 20]
    if big_n:
        dev = [abs(r["ratio_sq"]["eq40_sigma2"] - 1) for r in big_n]
        worst = big_n[int(np.argmax(dev))]
        small = [r for r in iid if r["n"] == min(cfg.ns)]
        dev_s = [abs(r["ratio_sq"]["eq40_sigma2"] - 1) for r in small]
        worst_s = small[int(np.argmax(dev_s))]
        jens = max(abs(r["ratio"]["eq40_sigma2"] - r["jensen"]) for r in big_n)
        chi2 = sum(((r["ratio_sq"]["eq40_sigma2"] - 1) / r["ratio_sq_se"]["eq40_sigma2"]) ** 2
                   for r in big_n)
        sd8 = [r["sd_per_trial"]["eq40_sigma2"] for r in small]
        sd50 = [r["sd_per_trial"]["eq40_sigma2"] for r in iid if r["n"] == n_ref]
        out.append(ClaimRow(
            "report §5.3: \"The estimate is very accurate in our experiment\" (i.i.d. noise; judged "
            "on σ̂², n ≥ 20, every σ and scene type, 1%)",
            f"max |mean σ̂²/σ² − 1| = {100 * max(dev):.2f}% ({worst['scene']}, n={worst['n']}, "
            f"σ={worst['sigma2']:g}); χ² of the {len(big_n)} deviations/s.e. = {chi2:.0f}; mean "
            f"σ̂/σ within {100 * jens:.2f}% of the Jensen factor "
            f"E√(χ²ₖ/k). At n = {min(cfg.ns)}: up to {100 * max(dev_s):.1f}% "
            f"({worst_s['scene']}, σ={worst_s['sigma2']:g}). Precision is that of 2n − 8 dof: sd "
            f"of σ̂/σ per fit ≈ {np.mean(sd8):.2f} at n={min(cfg.ns)}, {np.mean(sd50):.3f} at "
            f"n={n_ref}",
            consistent_verdict([(r["ratio_sq"]["eq40_sigma2"] - 1, r["ratio_sq_se"]["eq40_sigma2"])
                                for r in big_n], 0.01),
        ))

    # Jensen at the smallest n
    n0 = min(cfg.ns)
    sel = [r for r in ex.select(rows, scene=cfg.scene_types[0], n=n0) if r["setting"].startswith("iid")]
    if sel:
        out.append(ClaimRow(
            f"bias of σ̂ at small n is the Jensen bias of an unbiased σ̂² (n = {n0}, "
            f"{cfg.scene_types[0]})",
            "; ".join(f"σ={r['sigma2']:g}: σ̂/σ {r['ratio']['eq40_sigma2']:.4f} ± "
                      f"{r['ratio_se']['eq40_sigma2']:.4f}, σ̂²/σ² {r['ratio_sq']['eq40_sigma2']:.4f}"
                      for r in sel) + f" (c({2 * n0 - 8}) = {sel[0]['jensen']:.4f})",
            None,
        ))

    # unequal views
    for a, b in cfg.unequal:
        label = f"s1={a:g},s2={b:g}"
        sel = ex.select(rows, scene=cfg.scene_types[0], n=n_ref, setting=label)
        if not sel:
            continue
        r = sel[0]
        ok = verdict([(r["ratio"]["eq40_sigma2"] - 1, r["ratio_se"]["eq40_sigma2"])], 0.01)
        if ok and abs(r["ratio"]["eq40_lambda1"] - 1) < 0.05:
            ok = False  # the wrong λ should visibly fail
        wrong2 = r["ratio"]["eq40_lambda1"]
        wrong1 = wrong2 * b / a
        out.append(ClaimRow(
            f"§5.3 unequal views (σ1 = {a:g}, σ2 = {b:g} px): with the right λ = {a / b:g} both "
            f"σ̂1, σ̂2 are unbiased; λ = 1 is not ({cfg.scene_types[0]}, n = {n_ref})",
            f"right λ: σ̂1/σ1 − 1 = {_fmt_bias(r, 'eq40_sigma1')}, σ̂2/σ2 − 1 = "
            f"{_fmt_bias(r, 'eq40_sigma2')}; λ = 1: σ̂/σ2 = {wrong2:.3f}, σ̂/σ1 = {wrong1:.3f} "
            f"(rms σ = {math.sqrt((a * a + b * b) / 2) / b:.3f} σ2)",
            ok,
        ))

    # simple estimates
    sel = [r for r in ex.select(rows, scene=cfg.scene_types[0], n=n_ref) if r["setting"] == "iid 1"]
    if sel:
        r = sel[0]
        t = r["ratio"]["transfer"]
        out.append(ClaimRow(
            f"comparison at σ = 1 px, n = {n_ref} ({cfg.scene_types[0]}): simple estimates",
            f"eq. 40: {r['ratio']['eq40_sigma2']:.4f}; Sampson sqrt(RSS/(2n−8)): "
            f"{r['ratio']['sampson']:.4f} ± {r['ratio_se']['sampson']:.4f}; one-sided transfer "
            f"sqrt(RSS/(2n−8)): {t:.3f} (÷√2: {t / math.sqrt(2):.4f}), all as mean σ̂/σ",
            None,
        ))
    return out


# --------------------------------------------------------------------------------------------
# entry point


def main(out_dir: Path, quick: bool = False, config: Config | None = None) -> ExperimentReport:
    out_dir = ex.start(out_dir)
    cfg = config or (QUICK if quick else FULL)
    res = ex.timed(simulate, out_dir, cfg)
    conf = dataclasses.asdict(cfg) | {
        "estimator": "normalized_dlt (2 rows), Xi = normalized_dlt_noise_jacobian (eq. 16)",
        "noise": "Gaussian, sigma1 on view 1, sigma2 on view 2; common random numbers",
        "scene_presets": {k: SCENE_TYPES[k] for k in cfg.scene_types},
        "quick": quick,
    }
    rows = claims(res, cfg)
    text = (
        f"σ̂ of eq. 40 from the normalised DLT's transfer residuals, {cfg.scenes} random scenes per "
        f"type, n ∈ {list(cfg.ns)}, σ ∈ {list(cfg.sigmas)} px i.i.d. and (σ1, σ2) ∈ "
        f"{[list(u) for u in cfg.unequal]} px; bias = mean σ̂/σ − 1 pooled over scenes ± its "
        f"Monte Carlo standard error. Simulation time {res['seconds']:.0f} s."
    )
    return ex.finish(NAME, out_dir, conf, SEED, res, rows, text, plot=ex.plot_module(__file__).plot)


if __name__ == "__main__":
    ex.script_main(main, NAME, __doc__)
