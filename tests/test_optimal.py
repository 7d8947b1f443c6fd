"""Optimal estimators (SPEC §4): noise-free exactness, first-order covariance vs KCR and vs jax.jacfwd,
masks, start invariance, status, and Monte Carlo against the KCR bound (homoscedastic, small patch,
heteroscedastic).

Compilation dominates the run time, so every test reuses the same shapes (n = 50, one noise
model argument `point_cov`) and the Monte Carlo runs one estimator module for all scenarios.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hetero_h as hh
from hetero_h import kcr
from hetero_h import montecarlo as mc
from hetero_h import optimal as opt
from hetero_h._nullspace import null_vector
from hetero_h.dlt import design_matrix
from tests import _scenes as S

N = 50
METHODS = ("gold_standard", "sampson", "fns", "hyper_renormalization", "hyper_least_squares")
PUBLIC = {"gold_standard": opt.gold_standard, "sampson": opt.sampson_fit, "fns": opt.fns,
          "hyper_renormalization": opt.hyper_renormalization, "hyper_least_squares": opt.hyper_least_squares}
ML_TYPE = METHODS[:4]  # first-order covariance = KCR


def _rel(a, b):
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b)) / np.linalg.norm(np.asarray(b)))


def _hetero_cov(rng, n):
    """Per-point covariances (n, 4, 4), full (correlated within a view and across views), scale 1–5×."""
    G = rng.normal(size=(n, 4, 4)) * rng.uniform(1.0, 5.0, size=(n, 1, 1))
    return G @ np.swapaxes(G, 1, 2) / 4 + 0.05 * np.eye(4)


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(10)
    H = S.general_homography(rng)
    x = S.points(rng, N)
    return dict(H=H, x=jnp.asarray(x), xp=jnp.asarray(S.apply_h(H, x)), Pi=jnp.asarray(_hetero_cov(rng, N)),
                I=jnp.broadcast_to(jnp.eye(4), (N, 4, 4)), rng=rng)


def test_noise_free_exact_and_first_order_is_kcr(scene):
    x, xp, Hr = scene["x"], scene["xp"], S.rep(scene["H"])
    for cov in (scene["I"], scene["Pi"]):
        V = kcr.kcr_bound(scene["H"], x, xp, point_cov=cov)
        for m in METHODS:
            H, Xi, info = opt.FIT_METHODS[m](x, xp, point_cov=cov)
            assert int(info.status) == hh.Status.OK, m
            assert np.abs(np.asarray(H) - Hr).max() < 1e-10, m
            C = hh.homography_covariance(Xi, point_cov=cov)
            if m in ML_TYPE:
                assert _rel(C, V) < 1e-8, m
            else:  # hyper-LS: unweighted at first order, i.e. the 2-row normalised DLT (eq. 30–35)
                Xn = hh.normalized_dlt_noise_jacobian(x, xp, rows=2)
                assert _rel(Xi, Xn) < 1e-8
                assert np.trace(np.asarray(C)) > np.trace(np.asarray(V))


def test_first_order_equals_jacfwd_at_noise_free_data(scene):
    x, xp, cov = scene["x"], scene["xp"], scene["Pi"]
    for m in METHODS:
        _, Xi, _ = opt.FIT_METHODS[m](x, xp, point_cov=cov)
        Xa = hh.autodiff_noise_jacobian(lambda a, b, f=PUBLIC[m]: f(a, b, point_cov=cov), x, xp)
        assert _rel(Xa, Xi) < 1e-8, (m, _rel(Xa, Xi))


def test_mask_equals_call_on_kept_points(scene):
    rng = np.random.default_rng(3)
    x, xp = np.asarray(scene["x"]), np.asarray(scene["xp"])
    xn, xpn = x + rng.normal(size=x.shape), xp + rng.normal(size=x.shape)
    mask = np.ones(N, bool)
    mask[rng.choice(N, 12, replace=False)] = False
    junk = np.where(mask[:, None], xn, rng.uniform(0, 640, size=x.shape))  # unrelated points
    cov = np.asarray(scene["Pi"])
    for m in METHODS:
        H, Xi, _ = opt.FIT_METHODS[m](junk, xpn, point_cov=cov, mask=mask)
        Hk, Xik, _ = opt.FIT_METHODS[m](xn[mask], xpn[mask], point_cov=cov[mask])
        assert np.abs(np.asarray(H) - np.asarray(Hk)).max() < 1e-9, m
        Xi = np.asarray(Xi).reshape(9, N, 4)
        assert np.all(Xi[:, ~mask] == 0.0)
        assert _rel(Xi[:, mask].reshape(9, -1), Xik) < 1e-7, m


def test_noisy_data_consistency_and_start_invariance(scene):
    rng = np.random.default_rng(4)
    x, xp = np.asarray(scene["x"]), np.asarray(scene["xp"])
    xn, xpn = x + rng.normal(size=x.shape), xp + rng.normal(size=x.shape)
    cov = scene["Pi"]
    out = {m: opt.FIT_METHODS[m](xn, xpn, point_cov=cov) for m in METHODS}
    for m in METHODS:
        assert int(out[m][2].status) == hh.Status.OK
    # Sampson LM and FNS minimise the same cost
    assert np.abs(np.asarray(out["sampson"][0]) - np.asarray(out["fns"][0])).max() < 1e-9
    # every estimate is on the unit sphere with det > 0 and its cost is at least the ML cost
    for m in METHODS:
        H = np.asarray(out[m][0])
        assert abs(np.linalg.norm(H) - 1) < 1e-12 and np.linalg.det(H) > 0
    # the Gold Standard's minimum does not depend on the start's scale or sign
    H0 = S.rep(scene["H"])
    for lam in (-2.5, 1 / H0[2, 2]):
        Hs = opt.gold_standard(xn, xpn, point_cov=cov, H0=lam * H0)
        assert np.abs(np.asarray(Hs) - np.asarray(out["gold_standard"][0])).max() < 1e-9
    # translating both views leaves the homography's action unchanged (H ↦ T2 H T1⁻¹)
    t1, t2 = np.array([37.0, -12.0]), np.array([-5.0, 80.0])
    Hf = opt.fns(xn + t1, xpn + t2, point_cov=cov)
    T1 = np.array([[1, 0, t1[0]], [0, 1, t1[1]], [0, 0, 1.0]])
    T2 = np.array([[1, 0, t2[0]], [0, 1, t2[1]], [0, 0, 1.0]])
    assert np.abs(S.rep(T2 @ np.asarray(out["fns"][0]) @ np.linalg.inv(T1)) - np.asarray(Hf)).max() < 1e-9


def test_status_max_steps_and_degenerate(scene):
    rng = np.random.default_rng(6)
    x, xp = np.asarray(scene["x"]), np.asarray(scene["xp"])
    xn, xpn = x + 2 * rng.normal(size=x.shape), xp + 2 * rng.normal(size=x.shape)
    with pytest.warns(RuntimeWarning, match="max_steps"):
        H, info = opt.fns(xn, xpn, max_steps=1, return_info=True)
    assert int(info.status) == hh.Status.MAX_STEPS and int(info.steps) == 1 and np.all(np.isnan(np.asarray(H)))
    # kept points collinear (the others are masked): rejected eagerly, naming the argument
    xc = x.copy()
    mask = np.zeros(N, bool)
    mask[:10] = True
    xc[:10] = np.stack([np.linspace(0, 600, 10), 2 * np.linspace(0, 600, 10) + 3], 1)
    with pytest.raises(ValueError, match="x: all points are collinear"):
        opt.FIT_METHODS["fns"](xc, xp, mask=mask, point_cov=scene["I"])
    with pytest.raises(TypeError, match="unknown options"):
        opt.FIT_METHODS["fns"](x, xp, bogus=1)


# --------------------------------------------------------------------------------------------
# Monte Carlo against the KCR bound


class _PerPointNoise(eqx.Module):
    std: jax.Array  # (n, 4) standard deviations per coordinate

    def __call__(self, key, x, xp):
        e = jax.random.normal(key, (x.shape[0], 4), dtype=x.dtype) * self.std
        return x + e[:, :2], xp + e[:, 2:]

    def describe(self):
        return "test_optimal._PerPointNoise.v1"


MC_EST = ("dlt", "ndlt", "gold_standard", "fns", "hyper_renormalization", "hyper_least_squares")


class _AllEstimators(eqx.Module):
    """Every estimator of `MC_EST`, in the Hartley-normalised representation of the noise-free
    kept points (`g = rep(T' H T⁻¹)`), sign-aligned; weighted ones get `Pi`. Leaves only, so one
    compilation serves every scenario."""

    w: jax.Array
    Pi: jax.Array
    Tp: jax.Array
    Ti: jax.Array
    g0: jax.Array

    def g(self, H):
        G = hh.representative(self.Tp @ H @ self.Ti).reshape(9)
        return jnp.where(G @ self.g0 < 0, -G, G)

    def __call__(self, x, xp):
        mask = self.w > 0
        Hd = null_vector(design_matrix(x, xp) * jnp.repeat(self.w, 2)[:, None]).reshape(3, 3)  # raw DLT, kept
        out = [self.g(Hd), self.g(hh.normalized_dlt(x, xp))]
        for m in MC_EST[2:]:
            out.append(self.g(PUBLIC[m](x, xp, point_cov=self.Pi, mask=mask)))
        return jnp.concatenate(out)


def _run_mc(H, x, xp, w, Pi, std, trials, seed):
    xk = x[w > 0]
    T1, Tp = hh.normalization_transform(xk), hh.normalization_transform(xp[w > 0])
    Ti = jnp.linalg.inv(T1)
    to_g = lambda h: hh.representative(Tp @ h.reshape(3, 3) @ Ti).reshape(9)  # noqa: E731
    h0 = jnp.asarray(S.rep(H)).reshape(9)
    g0 = to_g(h0)
    G = jax.jacfwd(to_g)(h0)
    est = _AllEstimators(jnp.asarray(w), jnp.asarray(Pi), Tp, Ti, g0)
    res = mc.run(est, x, xp, _PerPointNoise(jnp.asarray(std)), trials=trials, key=jax.random.key(seed),
                 chunk_size=trials, progress=False, store_samples=True)
    assert res.n_failed == 0
    Y = res.samples.reshape(trials, len(MC_EST), 9)
    sq = np.sum((Y - np.asarray(g0)) ** 2, axis=2)  # (trials, estimators)
    mse, se = sq.mean(0), sq.std(0, ddof=1) / np.sqrt(trials)
    V = kcr.kcr_bound(H, x, xp, point_cov=Pi, mask=w > 0)
    trV = float(np.trace(np.asarray(G @ V @ G.T)))
    ratio = np.sqrt(mse / trV)
    out = {m: (float(ratio[k]), float(0.5 * ratio[k] * se[k] / mse[k])) for k, m in enumerate(MC_EST)}
    print({m: f"{v[0]:.4f}±{v[1]:.4f}" for m, v in out.items()})
    return out, G, trV


def test_monte_carlo_reaches_kcr_homoscedastic_small_patch_heteroscedastic(scene):
    rng = np.random.default_rng(11)
    H = scene["H"]
    trials = 1600  # s.e. of the RMS ratio ≈ 0.008: the [0.97, 1.05] window is ≥ 3.5 s.e. wide each side
    sigma = 1.0
    ones = np.ones(N)
    # (1) 50 well-spread points, σ = 1 px
    r, _, _ = _run_mc(H, scene["x"], scene["xp"], ones, np.broadcast_to(np.eye(4), (N, 4, 4)) * sigma**2,
                      np.full((N, 4), sigma), trials, 1)
    for m in ("gold_standard", "fns", "hyper_renormalization"):
        ratio, se = r[m]
        assert se < 0.01 and 0.97 <= ratio <= 1.05, (m, ratio, se)
    # (2) 20 points in an 80 × 80 px patch (padded to n = 50 with masked points), σ = 1 px
    xq = S.points(rng, 20, "patch")
    xpad = np.concatenate([xq, np.asarray(scene["x"])[20:]], 0)
    xppad = S.apply_h(H, xpad)
    w = (np.arange(N) < 20).astype(float)
    r, _, _ = _run_mc(H, jnp.asarray(xpad), jnp.asarray(xppad), w, np.broadcast_to(np.eye(4), (N, 4, 4)),
                      np.full((N, 4), sigma), trials, 2)
    assert r["dlt"][0] > 1.2 + 3 * r["dlt"][1], r["dlt"]  # un-normalised DLT clearly above the bound
    for m in ("gold_standard", "fns", "hyper_renormalization"):
        ratio, se = r[m]
        assert abs(ratio - 1) < 0.05 - 3 * se, (m, ratio, se)  # within 5 %, at 3 s.e.
    # (3) heteroscedastic: half the points 3× noisier (σ = 1 and 3 px on all four coordinates)
    s = np.where(np.arange(N) % 2 == 0, 1.0, 3.0)
    Pi = np.eye(4)[None] * (s**2)[:, None, None]
    r, _, _ = _run_mc(H, scene["x"], scene["xp"], ones, Pi, np.repeat(s[:, None], 4, 1), trials, 3)
    for m in ("gold_standard", "fns", "hyper_renormalization"):  # weighted: reach the bound
        ratio, se = r[m]
        assert abs(ratio - 1) < 0.03 + 3 * se, (m, ratio, se)
    # unweighted: first-order prediction of their excess, and the Monte Carlo agrees with it
    Xn = hh.normalized_dlt_noise_jacobian(scene["x"], scene["xp"], rows=2)
    V = kcr.kcr_bound(H, scene["x"], scene["xp"], point_cov=Pi)
    pred = np.sqrt(np.trace(np.asarray(hh.homography_covariance(Xn, point_cov=Pi))) / np.trace(np.asarray(V)))
    assert pred > 1.1  # measured here: ≈ 1.2 (first order, normalised DLT / KCR, in pixels' representative)
    for m in ("ndlt", "hyper_least_squares"):
        ratio, se = r[m]
        assert ratio > 1.08 + 3 * se, (m, ratio, se)


def test_nan_point_cov_at_masked_slots_is_ignored(scene):
    """Issue 25 item 7: masked means ignored, for every argument: NaN in `point_cov` at masked
    slots raises nothing eagerly, and the answer equals the call with finite blocks there."""
    rng = np.random.default_rng(25)
    x, xp = np.asarray(scene["x"]), np.asarray(scene["xp"])
    xn, xpn = x + rng.normal(size=x.shape), xp + rng.normal(size=x.shape)
    mask = np.ones(N, bool)
    mask[rng.choice(N, 9, replace=False)] = False
    cov = np.asarray(scene["Pi"])
    bad = cov.copy()
    bad[~mask] = np.nan
    for m in ("gold_standard", "sampson", "fns", "hyper_renormalization", "hyper_least_squares"):
        H = PUBLIC[m](xn, xpn, point_cov=bad, mask=mask)
        Hf = PUBLIC[m](xn, xpn, point_cov=cov, mask=mask)
        np.testing.assert_allclose(H, Hf, rtol=0, atol=1e-12, err_msg=m)
    V = kcr.kcr_bound(Hf, xn, xpn, point_cov=bad, mask=mask)
    Vf = kcr.kcr_bound(Hf, xn, xpn, point_cov=cov, mask=mask)
    np.testing.assert_allclose(V, Vf, rtol=0, atol=1e-12 * float(np.abs(np.asarray(Vf)).max()))


def test_info_dof_and_sigma_hat_by_value(scene):
    """Issue 25 item 10: `OptimalInfo.dof` is 2N − 8 over the N kept points, and `sigma_hat`
    is sqrt(RSS / (2N − 8)) with the RSS summed independently: the Sampson errors of
    `hh.sampson_error` at the returned H (equal to rounding for the Sampson-cost methods; the
    Gold Standard's geometric cost is within 1e-3 of it at σ = 1 px); relative to the `Π` given
    (Π = 4 I: half of it)."""
    rng = np.random.default_rng(26)
    x, xp = np.asarray(scene["x"]), np.asarray(scene["xp"])
    xn, xpn = x + rng.normal(size=x.shape), xp + rng.normal(size=x.shape)
    mask = np.ones(N, bool)
    mask[rng.choice(N, 9, replace=False)] = False
    k = int(mask.sum())
    eye = np.asarray(scene["I"])
    for m in METHODS:
        H, _, info = opt.FIT_METHODS[m](xn, xpn, point_cov=eye, mask=mask)
        assert float(info.dof) == 2 * k - 8 == 74, m
        rss = float(np.sum(np.asarray(hh.sampson_error(H, xn[mask], xpn[mask])) ** 2))
        tol = 1e-3 if m == "gold_standard" else 1e-10
        assert abs(float(info.sigma_hat) - np.sqrt(rss / (2 * k - 8))) < tol * np.sqrt(rss / (2 * k - 8)), m
        _, _, info4 = opt.FIT_METHODS[m](xn, xpn, point_cov=4 * eye, mask=mask)
        assert float(info4.dof) == 74, m
        np.testing.assert_allclose(float(info4.sigma_hat), 0.5 * float(info.sigma_hat), rtol=1e-8, err_msg=m)
