"""The shared helpers of `hetero_h.experiment` (and `hetero_h._experiment_plot`) that the
experiments build on: standard errors against numpy and closed forms (and one Monte Carlo of
the delta method), verdicts at their boundaries, cell selection, the coordinate helpers against
numpy and finite differences, and the entry/exit helpers on a toy experiment."""

import json
import math
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hetero_h as hh
from hetero_h import experiment as ex
from hetero_h import montecarlo as mc
from hetero_h._experiment_plot import pyplot, save_figure, style_axes

# --------------------------------------------------------------------------------------------
# standard errors


@pytest.fixture(scope="module")
def mc_result():
    """A real `MCResult` with stored samples: 5 correlated outputs with non-zero third moments
    (a quadratic of the noise), 600 trials, and a reference off the mean."""
    x = jnp.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])

    def est(a, b):
        d = (a - x).reshape(-1)
        return jnp.stack([d[0], d[0] + 0.5 * d[1], d[2] ** 2, d[3] * d[4] + d[0], 2.0 + d[5] + d[1] ** 2])

    ref = jnp.array([0.1, -0.2, 0.5, 0.0, 2.3])
    return mc.run(est, x, x, mc.iid(1.0), trials=600, key=7, store_samples=True, progress=False,
                  reference=ref)


IDX = np.array([1, 2, 4])


def test_mc_block_moments_equal_numpy(mc_result):
    ref = np.array([-0.2, 0.5, 2.3])
    blk = ex.mc_block(mc_result, IDX, reference=ref)
    y = mc_result.samples[:, IDX]
    n = y.shape[0]
    assert blk.n == n == mc_result.n
    np.testing.assert_allclose(blk.mean, y.mean(0), rtol=1e-13)
    np.testing.assert_allclose(blk.cov, np.cov(y, rowvar=False), rtol=1e-12)
    np.testing.assert_allclose(blk.bias, y.mean(0) - ref, rtol=1e-12)
    np.testing.assert_allclose(blk.mse, (y - ref).T @ (y - ref) / n, rtol=1e-12)
    np.testing.assert_allclose(blk.samples, y)
    # the block of the full result's reference-based quantities is the same as the block's own
    np.testing.assert_allclose(blk.mse, mc_result.mse[np.ix_(IDX, IDX)], rtol=1e-12)


def test_mc_block_standard_errors_equal_closed_forms(mc_result):
    """Population moments of the samples (divisor n), the definitions of montecarlo.MCResult:
    se(mean_i) = sd_i/√n; se(C_ij) = sd(d_i d_j)/√n; se(tr C) = sd(‖d‖²)/√n; se(tr MSE) =
    sd(‖y − r‖²)/√n, with d = y − ȳ."""
    ref = np.array([-0.2, 0.5, 2.3])
    blk = ex.mc_block(mc_result, IDX, reference=ref)
    y = mc_result.samples[:, IDX]
    n = y.shape[0]
    d = y - y.mean(0)
    np.testing.assert_allclose(blk.se_mean(), y.std(0, ddof=1) / math.sqrt(n), rtol=1e-12)
    prods = d[:, :, None] * d[:, None, :]
    np.testing.assert_allclose(blk.se_cov(), prods.std(0) / math.sqrt(n), rtol=1e-9)
    assert blk.trace == pytest.approx(np.trace(np.cov(y, rowvar=False)), rel=1e-12)
    assert blk.se_trace() == pytest.approx(np.sum(d**2, 1).std() / math.sqrt(n), rel=1e-9)
    assert blk.mse_trace == pytest.approx(np.mean(np.sum((y - ref) ** 2, 1)), rel=1e-12)
    assert blk.se_mse_trace() == pytest.approx(np.sum((y - ref) ** 2, 1).std() / math.sqrt(n), rel=1e-9)
    # without a reference: no MSE
    plain = ex.mc_block(mc_result, IDX)
    assert plain.mse is None and plain.se_mse_trace() is None
    np.testing.assert_allclose(plain.se_cov(), blk.se_cov())


def test_ratio_of_means_equals_numpy(mc_result):
    y = mc_result.samples
    i, j = 4, 2  # means ≈ 3 and ≈ 1, positively correlated through nothing: independent parts
    R, se = ex.ratio_of_means(mc_result, i, j)
    assert R == pytest.approx(y[:, i].mean() / y[:, j].mean(), rel=1e-13)
    # delta method: var(ȳ_i − R ȳ_j) / ȳ_j², the residual's sample variance (ddof 1) over n
    resid = y[:, i] - R * y[:, j]
    assert se == pytest.approx(resid.std(ddof=1) / math.sqrt(len(y)) / y[:, j].mean(), rel=1e-10)


def test_ratio_of_means_se_matches_the_spread_of_the_ratio():
    """Monte Carlo of the estimator itself: 2000 data sets of n = 400 correlated pairs; the sd
    of the 2000 ratios equals the median delta-method s.e. within 4 s.e. of an sd from 2000
    replicates (1/√(2·2000) = 1.6 % relative; k = 4: 6.3 %) plus 2 % for the O(1/n) terms of
    the delta method."""
    rng = np.random.default_rng(11)
    reps, n = 2000, 400
    z = rng.standard_normal((reps, n, 2))
    a = 3.0 + z[..., 0]
    b = 2.0 + 0.6 * z[..., 0] + 0.8 * z[..., 1]  # corr(a, b) = 0.6: pairing matters
    ratios, ses = [], []
    for k in range(reps):
        y = np.stack([a[k], b[k]], 1)
        res = mc.MCResult(mean=y.mean(0), cov=np.cov(y, rowvar=False), n=n, n_failed=0, trials=n,
                          failed=np.zeros(0, int), m3=np.zeros((2, 2)), m4=np.zeros((2, 2)))
        R, se = ex.ratio_of_means(res, 0, 1)
        ratios.append(R)
        ses.append(se)
    sd = float(np.std(ratios, ddof=1))
    k = 4.0
    assert abs(sd / np.median(ses) - 1) < k / math.sqrt(2 * reps) + 0.02
    # and ignoring the pairing would be visibly wrong (the test can fail)
    unpaired = math.hypot(1 / 2.0, 3.0 / 4.0) / math.sqrt(n)
    assert abs(sd / unpaired - 1) > 0.3


def test_sqrt_with_se_closed_form_and_derivative():
    assert ex.sqrt_with_se(4.0, 0.4) == pytest.approx((2.0, 0.1), rel=1e-15)
    v, se, eps = 2.7, 0.03, 1e-6
    r, r_se = ex.sqrt_with_se(v, se)
    fd = (math.sqrt(v + eps) - math.sqrt(v - eps)) / (2 * eps)  # d sqrt / dv
    assert r == pytest.approx(math.sqrt(v), rel=1e-15)
    assert r_se == pytest.approx(fd * se, rel=1e-8)


# --------------------------------------------------------------------------------------------
# verdicts


def test_verdict_boundaries():
    # |b| + k·se < tol: holds; |b| − k·se > tol: fails; between: undecided
    assert ex.verdict([(0.01, 0.01)], 0.05) is True  # 0.01 + 0.02 < 0.05
    assert ex.verdict([(0.04, 0.01)], 0.05) is None  # 0.06 ≥ 0.05, 0.02 ≤ 0.05
    assert ex.verdict([(-0.08, 0.01)], 0.05) is False  # 0.06 > 0.05
    assert ex.verdict([(0.04, 0.01)], 0.05, k=0.5) is True  # k written by the caller
    assert ex.verdict([(0.08, 0.01)], 0.05, k=4.0) is None
    # joint: any failure fails, all must hold, none is undecided
    assert ex.verdict([(0.0, 0.001), (0.1, 0.001)], 0.05) is False
    assert ex.verdict([(0.0, 0.001), (0.04, 0.01)], 0.05) is None
    assert ex.verdict([(0.0, 0.001), (0.01, 0.001)], 0.05) is True
    assert ex.verdict([], 0.05) is None
    assert ex.verdict(iter([(0.0, 0.001)]), 0.05) is True  # a generator is consumed once


def test_consistent_verdict_chi2():
    from scipy import stats

    se = 0.01
    # 10 cells at 1 s.e. each: χ² = 10, p = 0.44 → consistent; all within tol = 0.05
    assert ex.consistent_verdict([(se, se)] * 10, 0.05) is True
    # 10 cells at 1.8 s.e.: χ² = 32.4, p = 3e-4 < 0.01 → not consistent, none fails: undecided
    assert stats.chi2.sf(32.4, 10) < 0.01
    assert ex.consistent_verdict([(1.8 * se, se)] * 10, 0.05) is None
    assert ex.consistent_verdict([(1.8 * se, se)] * 10, 0.05, p_min=1e-4) is True
    # one cell failing by more than 2 s.e.
    assert ex.consistent_verdict([(se, se)] * 9 + [(0.08, se)], 0.05) is False


# --------------------------------------------------------------------------------------------
# cells and formatting


CELLS = [
    dict(scene="a/0", sigma=0.3, est="x", v=3.0, v_se=0.1),
    dict(scene="a/0", sigma=0.1, est="x", v=1.0),
    dict(scene="a/0", sigma=0.2, est="y", v=2.0, v_se=0.2),
    dict(scene="b/0", sigma=0.1 + 0.2, est="x", v=5.0, v_se=0.5),
]


def test_select_median_series():
    # floats by np.isclose: 0.1 + 0.2 matches 0.3; other values by ==
    assert [c["v"] for c in ex.select(CELLS, sigma=0.3)] == [3.0, 5.0]
    assert [c["v"] for c in ex.select(CELLS, est="x", sort_by="sigma")] == [1.0, 3.0, 5.0]
    assert ex.select(CELLS, est="z") == []
    assert ex.median_of(ex.select(CELLS, est="x"), "v") == 3.0
    assert math.isnan(ex.median_of([], "v"))
    s, v, e = ex.series(CELLS, "sigma", "v", "v_se", scene="a/0", est="x")
    np.testing.assert_array_equal(s, [0.1, 0.3])
    np.testing.assert_array_equal(v, [1.0, 3.0])
    assert math.isnan(e[0]) and e[1] == 0.1
    s2, v2 = ex.series(CELLS, "sigma", "v", scene="a/0")
    np.testing.assert_array_equal(v2, [1.0, 2.0, 3.0])


def test_fmt_range_and_runtime_note():
    assert ex.fmt_range([1.0, 3.0, 2.0]) == "2.000 (1.000–3.000)"
    assert ex.fmt_range([1.0, 3.0, 2.0], "{:.2f}", word="range ") == "2.00 (range 1.00–3.00)"
    assert ex.fmt_range([1.25], single=True) == "1.250"
    assert ex.fmt_range([1.25]) == "1.250 (1.250–1.250)"
    note = ex.runtime_note(12.6, {"quick": "about 20 s", "full": "3 min"})
    assert note.startswith("Monte Carlo time of this run 13 s")
    assert "quick about 20 s, full 3 min (2 shared CPU cores)." in note


# --------------------------------------------------------------------------------------------
# coordinates and estimators


def _scene(seed=3, n=12):
    rng = np.random.default_rng(seed)
    x = rng.uniform(50, 600, (n, 2))
    H = np.array([[1.1, 0.05, 30.0], [-0.08, 0.95, -12.0], [2e-4, -1e-4, 1.0]])
    y = np.c_[x, np.ones(n)] @ H.T
    return jnp.asarray(x), jnp.asarray(y[:, :2] / y[:, 2:]), jnp.asarray(H)


def _np_rep(M):
    M = np.asarray(M) / np.linalg.norm(M)
    return -M if np.linalg.det(M) < 0 else M


def test_normalized_representation_against_numpy_and_scale_invariance():
    x, xp, H = _scene()
    Tp, Ti = hh.normalization_transform(xp), hh.normalization_inverse(x)
    want = _np_rep(np.asarray(Tp) @ np.asarray(H) @ np.asarray(Ti)).reshape(9)
    for lam in (1.0, -3.0, 1e-3):  # λH, any sign (SPEC §1)
        np.testing.assert_allclose(ex.normalized_representation(lam * H, Tp, Ti), want, atol=1e-14)
        np.testing.assert_allclose(ex.normalized_representation((lam * H).reshape(9), Tp, Ti), want,
                                   atol=1e-14)


def test_align_sign():
    ref = jnp.array([1.0, 0.0, 2.0])
    y = jnp.array([-0.5, 3.0, -1.0])
    np.testing.assert_array_equal(ex.align_sign(y, ref), -y)
    np.testing.assert_array_equal(ex.align_sign(-y, ref), -y)


def test_normalized_frame_against_finite_differences():
    x, xp, H = _scene()
    f = jax.jit(ex.normalized_frame)(x, xp, H)
    Tp, Ti, h0, g0, G = f.Tp, f.Ti, f.h0, f.g0, f.G
    np.testing.assert_allclose(Tp, hh.normalization_transform(xp), atol=1e-15)
    np.testing.assert_allclose(np.asarray(Ti) @ np.asarray(hh.normalization_transform(x)), np.eye(3),
                               atol=1e-12)
    np.testing.assert_array_equal(h0, H.reshape(9))
    np.testing.assert_allclose(g0, ex.normalized_representation(H, Tp, Ti), atol=1e-15)
    # G = ∂g/∂h by central differences in numpy (independent of jacfwd)
    Tpn, Tin, h = np.asarray(Tp), np.asarray(Ti), np.asarray(H).reshape(9)
    eps = 1e-9 * np.linalg.norm(h)  # truncation ∝ eps² at |∂²g| up to ~1e5 (the h7, h8 entries)
    fd = np.empty((9, 9))
    for k in range(9):
        e = np.zeros(9)
        e[k] = eps
        fd[:, k] = (_np_rep(Tpn @ (h + e).reshape(3, 3) @ Tin) - _np_rep(Tpn @ (h - e).reshape(3, 3) @ Tin)
                    ).reshape(9) / (2 * eps)
    np.testing.assert_allclose(G, fd, atol=1e-7 * np.abs(fd).max())


def test_estimator_and_jacobian_tables():
    assert ex.estimator_of("dlt") is hh.dlt and ex.estimator_of("normalized_dlt") is hh.normalized_dlt
    assert ex.noise_jacobian_of("dlt") is hh.dlt_noise_jacobian
    assert ex.noise_jacobian_of("normalized_dlt") is hh.normalized_dlt_noise_jacobian
    with pytest.raises(ValueError, match="'ransac'"):
        ex.estimator_of("ransac")
    with pytest.raises(ValueError, match="estimator kind"):
        ex.noise_jacobian_of("ml")


# --------------------------------------------------------------------------------------------
# entry, exit, progress, figures


def test_checkpoint_dir_and_progress(tmp_path):
    d = ex.checkpoint_dir(tmp_path / "exp", "quick")
    assert d == tmp_path / "exp" / "checkpoints" / "quick" and d.is_dir()
    with ex.Progress(3, "x", enabled=False) as bar:  # disabled: a no-op
        bar.cell("a")
        bar.done()
    with ex.Progress(3, "x", enabled=True) as bar:
        bar.cell("first")
        bar.done()
        bar.done()
        assert bar._bar.n == 2 and "first" in bar._bar.postfix
    assert bar._bar is None  # closed on exit


def _toy_plot(results, config, out_dir):
    plt = pyplot()
    fig, ax = plt.subplots()
    ax.plot(results["s"], results["v"], label="v")
    style_axes(ax, title=f"{config['label']}", xlabel="σ (px)", ylabel="v")
    assert ax.get_xscale() == "log" and ax.get_yscale() == "log"
    assert ax.get_title() == config["label"] and ax.get_xlabel() == "σ (px)"
    return [save_figure(fig, out_dir / "toy.png", title="toy", legend_ncol=1)]


def test_finish_and_replot(tmp_path, capsys):
    out = tmp_path / "toy"
    assert ex.start(out) == out and out.is_dir()
    rows = [ex.ClaimRow("a claim", "measured", True)]
    results = {"s": np.array([0.1, 1.0]), "v": [1.0, 2.0]}
    rep = ex.finish("toy", out, {"label": "L", "quick": True}, 5, results, rows, "text", plot=_toy_plot)
    assert rep.name == "toy" and rep.rows == rows and rep.text == "text"
    assert rep.results_path == out / "toy.json" and rep.figures == [out / "toy.png"]
    doc = json.loads(rep.results_path.read_text())
    assert doc["results"]["s"] == [0.1, 1.0] and doc["seed"] == 5 and doc["config"]["label"] == "L"
    png = (out / "toy.png").read_bytes()
    assert png[:4] == b"\x89PNG" and len(png) > 1000
    (out / "toy.png").unlink()
    # re-plot from the folder and from the file: the same figure path, printed
    assert ex.replot_main(_toy_plot, "toy", [str(out)]) == [out / "toy.png"]
    assert (out / "toy.png").is_file()
    assert ex.replot_main(_toy_plot, "toy", [str(out / "toy.json")]) == [out / "toy.png"]
    assert str(out / "toy.png") in capsys.readouterr().out


def test_plot_helpers_import_no_matplotlib():
    code = ("import sys, hetero_h, hetero_h.experiment, hetero_h._experiment_plot; "
            "print('matplotlib' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_frame_methods_match_the_functions():
    x, xp, H = _scene()
    f = ex.normalized_frame(x, xp, H)
    assert isinstance(f, ex.TruthFrame) and isinstance(f.frame, hh.normalization.Frame)
    H2 = H + 0.01 * jnp.arange(9.0).reshape(3, 3)
    np.testing.assert_array_equal(f.normalized(H2), ex.normalized_representation(H2, f.Tp, f.Ti))
    np.testing.assert_allclose(f.jacobian(f.h0), f.G, atol=1e-15)
    # a PyTree: the leaves pass through jit and tree_map
    doubled = jax.tree_util.tree_map(lambda a: 2 * a, f)
    np.testing.assert_array_equal(doubled.g0, 2 * f.g0)


def test_timed_adds_seconds():
    res = ex.timed(lambda a, b=0: {"v": a + b}, 1, b=2)
    assert res["v"] == 3 and 0.0 <= res["seconds"] < 5.0


def test_table_rows():
    assert ex.table_row("a", 1, "σ = 0.5") == "| a | 1 | σ = 0.5 |"
    assert ex.table_head("scene", "x") == ["| scene | x |", "|---|---|"]


def test_scene_cell_common_random_numbers_and_checkpoint(tmp_path):
    x = jnp.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [10.0, 10.0]])
    scene = dict(preset="toy", index=3, fold_in=17, x=x, xp=x + 1.0)

    def est(a, b):
        return jnp.concatenate([(a - x).reshape(-1), (b - x - 1.0).reshape(-1)])

    r1 = ex.scene_cell(est, scene, 1.0, seed=5, trials=16, ck_dir=tmp_path, store_samples=True)
    r2 = ex.scene_cell(est, scene, 2.0, seed=5, trials=16, ck_dir=tmp_path, name="B_{stem}",
                       store_samples=True)
    assert (tmp_path / "toy_3_s1.npz").is_file() and (tmp_path / "B_toy_3_s2.npz").is_file()
    # the same standard-normal draws at every σ (common random numbers): samples scale with σ
    np.testing.assert_allclose(r2.samples, 2.0 * r1.samples, rtol=1e-12, atol=1e-12)
    # the key is fold_in(key(seed), scene["fold_in"])
    direct = mc.run(est, x, x + 1.0, mc.iid(1.0), trials=16, progress=False, store_samples=True,
                    key=jax.random.fold_in(jax.random.key(5), 17))
    np.testing.assert_array_equal(direct.samples, r1.samples)
    other = ex.scene_cell(est, dict(scene, fold_in=18), 1.0, seed=5, trials=16, ck_dir=tmp_path,
                          name="other", store_samples=True)
    assert np.abs(other.samples - r1.samples).max() > 0.1
    # resumed from its checkpoint: the same result
    again = ex.scene_cell(est, scene, 1.0, seed=5, trials=16, ck_dir=tmp_path, store_samples=True)
    np.testing.assert_array_equal(again.mean, r1.mean)


def test_covariance_vs_mc_against_numpy(mc_result):
    ref = np.array([-0.2, 0.5, 2.3])
    y = mc_result.samples[:, IDX]
    n = len(y)
    rng = np.random.default_rng(2)
    A = rng.standard_normal((3, 3))
    C_pred = A @ A.T + np.diag([0.5, 0.2, 0.1])
    st = ex.covariance_vs_mc(mc_result, IDX, C_pred, ref, whitened_rank=3)
    C_mc = np.cov(y, rowvar=False)
    e2 = np.sum((y - ref) ** 2, 1)
    assert st["tr_pred"] == pytest.approx(np.trace(C_pred), rel=1e-14)
    assert st["trace_ratio"] == pytest.approx(np.trace(C_mc) / np.trace(C_pred), rel=1e-12)
    d = y - y.mean(0)
    assert st["trace_ratio_se"] == pytest.approx(np.sum(d**2, 1).std() / math.sqrt(n) / np.trace(C_pred), rel=1e-9)
    assert st["rms_ratio"] == pytest.approx(math.sqrt(e2.mean() / np.trace(C_pred)), rel=1e-12)
    # delta method: se(sqrt(m)) = se(m) / (2 sqrt(m)), m the mean square over tr C_pred
    assert st["rms_ratio_se"] == pytest.approx(
        e2.std() / math.sqrt(n) / np.trace(C_pred) / (2 * st["rms_ratio"]), rel=1e-9)
    assert st["frob_err"] == pytest.approx(np.linalg.norm(C_mc - C_pred) / np.linalg.norm(C_pred), rel=1e-12)
    se_cov = (d[:, :, None] * d[:, None, :]).std(0) / math.sqrt(n)
    assert st["frob_floor"] == pytest.approx(np.linalg.norm(se_cov) / np.linalg.norm(C_pred), rel=1e-9)
    bias = y.mean(0) - ref
    assert st["bias_fraction"] == pytest.approx(bias @ bias / e2.mean(), rel=1e-12)
    # full rank: the whitened RMS ratio is sqrt(E[eᵀ C⁻¹ e] / d)
    wh = np.mean(np.einsum("ti,ij,tj->t", y - ref, np.linalg.inv(C_pred), y - ref)) / 3
    assert st["whitened_rms_ratio"] == pytest.approx(math.sqrt(wh), rel=1e-10)
    assert "whitened_rms_ratio" not in ex.covariance_vs_mc(mc_result, IDX, C_pred, ref)
    # rank r: the pseudo-inverse on the r largest eigenvalues (a null direction is ignored)
    u = np.array([1.0, 2.0, -1.0]) / math.sqrt(6)
    P = np.eye(3) - np.outer(u, u)
    C_sing = P @ C_pred @ P
    st2 = ex.covariance_vs_mc(mc_result, IDX, C_sing, ref, whitened_rank=2)
    wh2 = np.mean(np.einsum("ti,ij,tj->t", y - ref, np.linalg.pinv(C_sing, rcond=1e-10), y - ref)) / 2
    assert st2["whitened_rms_ratio"] == pytest.approx(math.sqrt(wh2), rel=1e-8)


def test_batch_se_definition_and_calibration():
    rng = np.random.default_rng(5)
    trials = [rng.standard_normal(rng.integers(3, 9)) for _ in range(30)]
    # the definition: 15 groups (T // 2) of whole trials from permutation(seed), sd / √G
    parts = np.array_split(np.random.default_rng(0).permutation(30), 15)
    want = np.std([np.median(np.concatenate([trials[i] for i in g])) for g in parts], ddof=1) / math.sqrt(15)
    assert ex.batch_se(np.median, trials) == pytest.approx(want, rel=1e-14)
    assert ex.batch_se(np.median, trials, groups=5, seed=1) != pytest.approx(want, rel=1e-3)
    # calibrated: 1000 replicates of 40 trials × 10 points sharing a per-trial offset (sd 1,
    # so the points of a trial are correlated); the mean batch s.e. of the pooled mean equals the
    # sd of the replicates' pooled means within K = 4 of: s.e. of an sd from 1000 replicates
    # (1/√2000 = 2.2 %), s.e. of the mean of 1000 s.e.s from 19 dof (0.16/√1000 = 0.5 %), plus
    # 1.4 % for the bias of an sd from 20 groups (c4(20) = 0.987)
    reps, T, m = 1000, 40, 10
    vals = rng.standard_normal((reps, T, m)) + rng.standard_normal((reps, T, 1))
    means = vals.reshape(reps, -1).mean(1)
    ses = np.array([ex.batch_se(np.mean, list(v)) for v in vals])
    ratio = ses.mean() / means.std(ddof=1)
    assert abs(ratio - 1) < 4 * (1 / math.sqrt(2 * reps) + 0.16 / math.sqrt(reps)) + 0.014
    # ignoring the correlation (s.e. from all 400 points as if independent) is too small: 0.43
    naive = np.mean([v.std(ddof=1) / math.sqrt(v.size) for v in vals.reshape(reps, -1)])
    assert naive / means.std(ddof=1) < 0.6


def test_pose_truth_and_rotation_error_against_numpy():
    """`ex.pose_truth` equals θ = (rotvec R, t/‖t‖, n_i‖t‖/d_i) built in NumPy (the rotation
    vector from the axis–angle of R), and `ex.rotation_error` the angle of a known rotation
    (small, where `arccos` of the trace loses digits, and large)."""
    from hetero_h import synthetic as syn

    sc = syn.random_scene(jax.random.key(2), syn.SceneConfig.szpak(n_planes=3, points_per_plane=10))
    R, t = np.asarray(sc.R), np.asarray(sc.t)
    ang = np.arccos((np.trace(R) - 1) / 2)
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2 * np.sin(ang))
    N = np.asarray(sc.normals) * np.linalg.norm(t) / np.asarray(sc.distances)[:, None]
    want = np.concatenate([ang * axis, t / np.linalg.norm(t), N.ravel()])
    np.testing.assert_allclose(np.asarray(ex.pose_truth(sc)), want, rtol=0, atol=1e-12)
    for a in (1e-9, 0.3, 2.5):
        c, s_ = np.cos(a), np.sin(a)
        Rz = jnp.asarray([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
        assert float(ex.rotation_error(sc.R @ Rz, sc.R)) == pytest.approx(a, rel=1e-9)
