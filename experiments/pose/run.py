"""Camera motion from homographies with its uncertainty: one plane against the joint pose of m planes.

Command: `hetero-h experiment pose [--quick] [--out results]`
(or `python experiments/pose/run.py [--quick] [--out DIR]`).

Synthetic protocol only (SPEC §5, `SceneConfig.szpak(m, 50)`: calibrated cameras with K, K′
known, rotations ≤ 10°, 50 points per plane; AdelaideRMF ships no calibration, so no pose
can be checked there). Per (m, σ, method) `scenes` scenes × `trials` Monte Carlo draws
(i.i.d. N(0, σ²) on all four coordinates, σ given to the estimators), one jitted `vmap` per
(m, method) with σ traced:

- **one plane** (every plane of the scene alone): `hh.fit(x, xp, sigma=σ)` and
  `decompose_homography(H, K, K′, x=, xp=, cov=fit.cov)`; the solution cheirality *selects*
  (what a caller gets: its rotation error, NEES of its rotation-vector block, whether the pick
  is ambiguous or wrong), and, for the comparison with the joint pose, the passing solution
  nearest the truth (an oracle for the twofold ambiguity, which favours the single plane);
- **joint** ([`hetero_h.pose.joint_pose`][], "weighted" and "ml"): rotation and
  translation-direction errors, the NEES of the rotation block and of the whole
  `θ = (rotvec R, t, N_1 … N_m)` (pseudo-inverse, rank 5 + 3m) with the covariance *at the
  estimate* (also on the well-conditioned scenes alone, `WELL_CONDITIONED_DEG`), and the mean squared error of θ against the trace of
  [`hetero_h.kcr_bound_joint`][]'s pose bound at the truth (the same chart).

Per-cell results are cached in `out_dir/checkpoints/<mode>/` (stop and rerun to resume).
"""

import json
import time

import jax
import jax.numpy as jnp
import numpy as np

import hetero_h as hh
from hetero_h import experiment as ex
from hetero_h import synthetic as syn
from hetero_h.experiment import ClaimRow
from hetero_h.pose import decompose_homography, joint_pose, rotation_vector

NAME = "pose"
SEED = 2005
METHODS = ("weighted", "ml")
GROSS = 21.108  # the 99.99 % point of χ²₃: a rotation error its own covariance calls impossible
VERSION = 10  # of the per-cell statistics (cached cells of another version are recomputed)
#: a scene is *well-conditioned* at σ when the first-order standard deviation of its translation
#: direction (from the KCR pose bound at the truth) is at most this many degrees: beyond it the
#: direction's error is no longer small on the sphere and the first-order NEES grows (chosen on
#: the 10 scenes of m = 2, σ = 1 px, checked on 40 other scenes: README)
WELL_CONDITIONED_DEG = 3.0


def settings(quick: bool) -> dict:
    if quick:
        return dict(m_values=[2], sigmas=[1.0], methods=["weighted"], scenes=2, trials=8, points=50, quick=True)
    # "ml" (a bundle adjustment per draw, 10–40× the cost of "weighted") over the whole σ sweep at
    # m = 2 only; at larger m at σ = 1 px, where the bound is compared
    return dict(m_values=[2, 4, 8], sigmas=[0.25, 0.5, 1.0, 2.0, 4.0], methods=list(METHODS), scenes=10,
                trials=50, points=50, ml_sweep_m=[2], ml_sigmas=[1.0], quick=False)


def _single(sc, x, xp, sigma):
    """One plane alone: the selected solution's rotation error, its rotation NEES, whether the
    pick was ambiguous, and the oracle error (passing solution nearest the truth; the nearest
    of all four, negated, when none passes)."""
    f = hh.fit(x, xp, sigma=sigma, throw=False)
    Rs, _, _, info = decompose_homography(f.H, sc.K, sc.Kp, x=x, xp=xp, cov=f.cov)
    a = jax.vmap(lambda Rk: ex.rotation_error(Rk, sc.R))(Rs)
    k = jnp.maximum(info.selected, 0)
    e = rotation_vector(Rs[k]) - rotation_vector(sc.R)
    C = info.cov_selected[:3, :3]
    nees = e @ jnp.linalg.solve(C, e)
    oracle = jnp.where(jnp.any(info.passes), jnp.min(jnp.where(info.passes, a, jnp.inf)), -jnp.min(a))
    return a[k], nees, info.ambiguous, oracle


def _trial(method, sc, x, xp, sigma):
    m, n = x.shape[:2]
    R, t, N, info = joint_pose((x, xp, jnp.ones((m, n), bool)), sc.K, sc.Kp, method=method, sigma=sigma,
                               throw=False)
    e = jnp.concatenate([rotation_vector(R), t, N.reshape(-1)]) - ex.pose_truth(sc)
    tt = sc.t / jnp.linalg.norm(sc.t)
    t_err = jnp.arccos(jnp.clip(t @ tt, -1.0, 1.0))
    nees_rot = e[:3] @ jnp.linalg.solve(info.cov[:3, :3], e[:3])
    singles = jax.vmap(lambda a, b: _single(sc, a, b, sigma))(x, xp)
    return dict(rot=ex.rotation_error(R, sc.R), t=t_err, e=e, cov=info.cov, status=info.status, nees_rot=nees_rot,
                ambiguous=info.ambiguous,
                single_rot=singles[0], single_nees=singles[1], single_ambiguous=singles[2], single_oracle=singles[3])


def _mean_se(v):
    v = np.asarray(v, float)
    v = v[np.isfinite(v)]
    return (float(v.mean()), float(v.std(ddof=1) / np.sqrt(v.size))) if v.size > 1 else (float("nan"), float("nan"))


def scenes(m, cfg):
    keys = jax.random.split(jax.random.fold_in(jax.random.key(SEED), m), cfg["scenes"])
    scs = jax.vmap(lambda k: syn.random_scene(k, syn.SceneConfig.szpak(m, cfg["points"])))(keys)
    if not bool(np.all(np.asarray(scs.visible))):
        raise RuntimeError(f"m = {m}: a scene without a visible placement")
    return scs


def _bound_traces(scs, m):
    """Per scene, from the KCR pose bound at unit σ (it scales as σ²): its trace, and the
    first-order standard deviation of the translation direction (rad; √ of the trace of its
    3 × 3 block, the unit vector's tangent plane)."""
    tr, t_std = [], []
    for s in range(scs.x.shape[0]):
        sc = jax.tree.map(lambda a, s=s: a[s], scs)
        b = hh.kcr_bound_joint(sc.Hs, (sc.x, sc.xp, jnp.ones(sc.x.shape[:2], bool)), sigma=1.0, K1=sc.K, K2=sc.Kp)
        tr.append(float(jnp.trace(b.pose)))
        t_std.append(float(jnp.sqrt(jnp.trace(b.pose[3:6, 3:6]))))
    return np.array(tr), np.array(t_std)


def cell(m, method, sigma, scs, program, bound_tr, t_std, cfg):
    """The statistics of one (m, method, σ) over `scenes × trials` draws (module docstring);
    `bound_tr`, `t_std` (S,): `_bound_traces` of the scenes."""
    S, T = cfg["scenes"], cfg["trials"]
    kx = jax.random.fold_in(jax.random.key(SEED + 1), 1000 * m + int(round(100 * sigma)))
    z = sigma * jax.random.normal(kx, (2, S, T) + scs.x.shape[1:])
    t0 = time.perf_counter()
    r = jax.block_until_ready(program(scs, scs.x[:, None] + z[0], scs.xp[:, None] + z[1], jnp.asarray(sigma)))
    secs = time.perf_counter() - t0
    r = {k: np.asarray(v) for k, v in r.items()}
    ok = r["status"] == 0
    # a gross error: the rotation outside the 99.99 % ellipse of its own first-order covariance
    # (the wrong one of the two motions, or a breakdown of first order); counted, and left out of
    # the NEES, the RMS errors and the MSE (each is also given over all draws)
    good = ok & (r["nees_rot"] <= GROSS)
    dim = 5 + 3 * m
    well = np.degrees(np.asarray(t_std) * sigma) <= WELL_CONDITIONED_DEG  # (S,)
    nees = ex.nees(r["e"].reshape(-1, r["e"].shape[-1]), r["cov"].reshape(-1, dim + 1, dim + 1)).reshape(S, T)
    rot, rot_all = np.where(good, r["rot"], np.nan), np.where(ok, r["rot"], np.nan)
    rms_joint = np.sqrt(np.nanmean(rot_all**2, axis=1))  # (S,): every draw, for the gain
    oracle = np.abs(r["single_oracle"])  # (S, T, m)
    best = np.sqrt(np.mean(oracle**2, axis=1)).min(axis=1)  # best plane per scene
    e2 = lambda w: np.nanmean(np.where(w[..., None], r["e"], np.nan) ** 2, axis=1).sum(axis=1)  # noqa: E731 (S,) tr MSE
    eff, eff_all = e2(good) / (bound_tr * sigma**2), e2(ok) / (bound_tr * sigma**2)
    sel = r["single_rot"]  # (S, T, m)
    right = ~(sel > oracle + 1e-9)  # cheirality picked the solution nearest the truth
    deg = float(np.rad2deg(1.0))
    se = lambda v: float(np.std(v, ddof=1) / np.sqrt(v.size)) if v.size > 1 else float("nan")  # noqa: E731
    return dict(
        m=m, method=method, sigma=sigma, scenes=S, trials=T, failed=int((~ok).sum()), seconds=secs,
        gross=float(np.mean(ok & ~good)),
        # joint_pose's own flag (the other motion within Δχ² < 9), overall and on the gross draws
        ambiguous=float(np.mean(r["ambiguous"][ok])),
        gross_flagged=float(np.mean(r["ambiguous"][ok & ~good])) if np.any(ok & ~good) else float("nan"),
        rms_rot_joint_deg=float(deg * np.sqrt(np.nanmean(rot**2))),
        rms_rot_joint_all_deg=float(deg * np.sqrt(np.nanmean(rot_all**2))),
        rms_t_joint_deg=float(deg * np.sqrt(np.nanmean(np.where(good, r["t"], np.nan) ** 2))),
        rms_rot_best_single_deg=float(deg * np.sqrt(np.mean(best**2))),
        gain=dict(zip(("median", "min", "max"), map(float, (np.median(rms_joint / best), np.min(rms_joint / best),
                                                            np.max(rms_joint / best))), strict=True)),
        nees_rot=_mean_se(np.where(good, r["nees_rot"], np.nan) / 3),
        nees_full=_mean_se(np.where(good, nees, np.nan) / dim),
        nees_full_median=float(np.nanmedian(np.where(ok, nees, np.nan)) / dim),
        # on the well-conditioned scenes (WELL_CONDITIONED_DEG) and on the others
        well_scenes=int(well.sum()),
        nees_full_well=_mean_se(np.where(good & well[:, None], nees, np.nan) / dim),
        nees_full_ill=_mean_se(np.where(good & ~well[:, None], nees, np.nan) / dim),
        # σ at which each scene's translation-direction std reaches WELL_CONDITIONED_DEG: min, median, max
        sigma_break=[float(f(np.radians(WELL_CONDITIONED_DEG) / np.asarray(t_std))) for f in (np.min, np.median, np.max)],
        mse_over_bound=dict(median=float(np.median(eff)), mean=float(np.mean(eff)), se=se(eff)),
        mse_over_bound_all=dict(median=float(np.median(eff_all)), mean=float(np.mean(eff_all)), se=se(eff_all)),
        single=dict(rms_rot_selected_deg=float(deg * np.sqrt(np.mean(sel**2))),
                    wrong_pick=float(np.mean(~right)),
                    ambiguous=float(np.mean(r["single_ambiguous"])),
                    nees_rot=_mean_se(r["single_nees"][right] / 3)),
    )


def run(out_dir, cfg, progress=True):
    ck = ex.checkpoint_dir(out_dir, "quick" if cfg["quick"] else "full")
    fp = json.dumps(dict({k: cfg[k] for k in ("scenes", "trials", "points")}, version=VERSION), sort_keys=True)
    jobs = [(m, meth, s) for m in cfg["m_values"] for meth in cfg["methods"] for s in cfg["sigmas"]
            if meth != "ml" or m in cfg.get("ml_sweep_m", cfg["m_values"]) or s in cfg.get("ml_sigmas", cfg["sigmas"])]
    cells, programs, scs_of, bounds = [], {}, {}, {}
    with ex.Progress(len(jobs), NAME, enabled=progress and not cfg["quick"]) as bar:
        for m, meth, s in jobs:
            path = ck / f"m{m}_{meth}_s{s:g}.json"
            if path.exists() and json.loads(path.read_text()).get("fingerprint") == fp:
                cells.append(json.loads(path.read_text())["cell"])
                bar.done()
                continue
            bar.cell(f"m={m} {meth} σ={s:g}")
            if m not in scs_of:
                scs_of[m] = scenes(m, cfg)
                bounds[m] = _bound_traces(scs_of[m], m)
            if (m, meth) not in programs:
                one = lambda sc, x, xp, sg, meth=meth: _trial(meth, sc, x, xp, sg)  # noqa: E731
                programs[(m, meth)] = jax.jit(jax.vmap(jax.vmap(one, in_axes=(None, 0, 0, None)),
                                                       in_axes=(0, 0, 0, None)))
            c = cell(m, meth, s, scs_of[m], programs[(m, meth)], *bounds[m], cfg)
            path.write_text(json.dumps(dict(fingerprint=fp, cell=c)))
            cells.append(c)
            bar.done()
    return dict(cells=cells)


def claims(results, cfg):
    cells = results["cells"]
    lines = ["| m | σ (px) | method | rot. RMS joint / best plane (°) | gain median [min, max] | t RMS (°) | "
             "gross (flagged) | ambiguous | NEES rot / 3 | NEES θ / (5+3m) (median, all) | NEES θ well-cond. (scenes) / others | "
             "MSE / KCR (all draws) | one plane: NEES rot / 3, wrong pick, ambiguous |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for c in cells:
        g, s1 = c["gain"], c["single"]
        lines.append(
            f"| {c['m']} | {c['sigma']:g} | {c['method']} | {c['rms_rot_joint_deg']:.3f} / {c['rms_rot_best_single_deg']:.3f} | "
            f"{g['median']:.2f} [{g['min']:.2f}, {g['max']:.2f}] | {c['rms_t_joint_deg']:.2f} | {c['gross']:.4f} ({c['gross_flagged']:.2f}) | "
            f"{c['ambiguous']:.4f} | "
            f"{c['nees_rot'][0]:.3f} ± {c['nees_rot'][1]:.3f} | {c['nees_full'][0]:.3f} ± {c['nees_full'][1]:.3f} "
            f"({c['nees_full_median']:.3f}) | {c['nees_full_well'][0]:.3f} ± {c['nees_full_well'][1]:.3f} "
            f"({c['well_scenes']}) / {c['nees_full_ill'][0]:.3f} | {c['mse_over_bound']['mean']:.3f} ± {c['mse_over_bound']['se']:.3f} "
            f"({c['mse_over_bound_all']['mean']:.2f}) | "
            f"{s1['nees_rot'][0]:.3f} ± {s1['nees_rot'][1]:.3f}, {s1['wrong_pick']:.3f}, {s1['ambiguous']:.3f} |")
    rows = []
    K = 2.0  # standard errors either side of a tolerance
    low = [c for c in cells if c["sigma"] <= 1.0]
    if low:
        bad = [c for c in low if abs(c["nees_full_well"][0] - 1) > 0.10 + K * c["nees_full_well"][1]]
        rows.append(ClaimRow(
            "issue 27: first-order joint pose covariance, NEES within 10 % of its dimension at σ ≤ 1 px on "
            f"well-conditioned scenes (first-order std of the translation direction ≤ {WELL_CONDITIONED_DEG:g}°)",
            "; ".join(f"m={c['m']} {c['method']} σ={c['sigma']:g}: {c['nees_full_well'][0]:.3f}±"
                      f"{c['nees_full_well'][1]:.3f} ({c['well_scenes']} of {c.get('scenes', '?')} scenes)"
                      for c in low), None if cfg["quick"] else not bad))
        rows.append(ClaimRow(
            "first-order joint pose covariance on all scenes at σ ≤ 1 px (NEES / (5 + 3m); a measurement)",
            "; ".join(f"m={c['m']} {c['method']} σ={c['sigma']:g}: {c['nees_full'][0]:.3f}±{c['nees_full'][1]:.3f}"
                      for c in low), None))
    if low:
        rows.append(ClaimRow(
            "joint pose: no gross errors at σ ≤ 1 px (rotation outside its own 99.99 % ellipse in ≤ 0.1 % of draws)",
            "; ".join(f"m={c['m']} {c['method']} σ={c['sigma']:g}: {c['gross']:.4f}" for c in low),
            None if cfg["quick"] else all(c["gross"] <= 0.001 for c in low)))
    gains = [c for c in cells]
    if gains:
        rows.append(ClaimRow(
            "issue 27: the joint pose's rotation error is below the best single plane's (RMS over draws, oracle "
            "single-plane choice)",
            "; ".join(f"m={c['m']} {c['method']} σ={c['sigma']:g}: {c['gain']['median']:.2f}" for c in gains),
            None if cfg["quick"] else all(c["gain"]["max"] < 1 for c in gains)))
    at1 = [c for c in cells if np.isclose(c["sigma"], 1.0)]
    if at1:
        tol = {"ml": 0.01, "weighted": 0.02}
        rows.append(ClaimRow(
            "issue 27: at σ = 1 px the pose MSE is within 1 % (ml) / 2 % (weighted) of kcr_bound_joint",
            "; ".join(f"m={c['m']} {c['method']}: {c['mse_over_bound']['mean']:.4f}±{c['mse_over_bound']['se']:.4f}"
                      for c in at1),
            None if cfg["quick"] else all(c["mse_over_bound"]["mean"] - 1 <= tol[c["method"]] + K * c["mse_over_bound"]["se"]
                                          for c in at1)))
    brk = {}
    for c in sorted(cells, key=lambda c: c["sigma"]):
        key = (c["m"], c["method"])
        if key not in brk and c["nees_full"][0] > 1.10 + K * c["nees_full"][1]:
            brk[key] = c["sigma"]
    rows.append(ClaimRow(
        "where the first-order pose covariance breaks (first σ with NEES > 1.1 × its dimension; a measurement)",
        "; ".join(f"m={m} {meth}: {brk.get((m, meth), 'none up to ' + format(max(cfg['sigmas']), 'g'))}"
                  for m in cfg["m_values"] for meth in cfg["methods"]), None))
    first = {c["m"]: c for c in cells if "sigma_break" in c}
    if first:
        rows.append(ClaimRow(
            f"σ at which a scene's translation-direction std reaches {WELL_CONDITIONED_DEG:g}° (per-scene break; "
            "min / median / max over the scenes, px; a measurement)",
            "; ".join(f"m={m}: " + " / ".join(f"{v:.2f}" for v in c["sigma_break"]) for m, c in sorted(first.items())),
            None))
    return rows, "\n".join(lines)


def main(out_dir, quick: bool = False, cfg: dict | None = None):
    out_dir = ex.start(out_dir)
    cfg = cfg or settings(quick)
    results = ex.timed(run, out_dir, cfg)
    rows, table = claims(results, cfg)
    text = (f"Synthetic protocol only (SPEC §5; AdelaideRMF has no calibration). {cfg['scenes']} scenes × "
            f"{cfg['trials']} draws per cell, seed {SEED}; angles in degrees; NEES and MSE / bound with their "
            f"standard errors.\n\n{table}")
    return ex.finish(NAME, out_dir, cfg, SEED, results, rows, text, plot=ex.plot_module(__file__).plot)


if __name__ == "__main__":
    ex.script_main(main, NAME, __doc__)
