"""Robust front end (issue 13): recall/precision, calibration of the final estimate, honest
status, determinism, jit/vmap with padding, and plane detection.

Compile time dominates here, so every test uses one of two compiled programs: the unbatched
`robust_homography` on n = 200 matches and its `jit(vmap)` over 24 padded scenes of the same
size (method and σ are traced settings, so all methods share them).
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hetero_h as hh
from hetero_h import _robust_kernels, robust
from hetero_h import planes as planes_mod
from hetero_h import synthetic as syn

N = 200  # matches per pair, every test
B = 24  # scenes in the batched tests
SIGMA = 1.0
IMAGE = 640.0


@functools.cache
def scenes():
    """B single-plane scenes with N noisy matches (σ = 1 px) and N uniform outliers."""
    cfg = syn.SceneConfig.single_plane(n=N)
    keys = jax.random.split(jax.random.key(13), B)
    sc = jax.vmap(lambda k: syn.random_scene(k, cfg))(keys)
    x0, xp0 = sc.x[:, 0], sc.xp[:, 0]
    z = jax.random.normal(jax.random.key(14), (B, N, 4))
    rng = np.random.default_rng(15)
    out = rng.uniform(0.0, IMAGE, size=(B, N, 4))
    return dict(H=np.asarray(sc.Hs[:, 0]), x0=np.asarray(x0), xp0=np.asarray(xp0),
                x=np.asarray(x0 + SIGMA * z[..., :2]), xp=np.asarray(xp0 + SIGMA * z[..., 2:]),
                ox=out[..., :2], oxp=out[..., 2:])


def contaminated(ratio):
    """(x, xp, is_inlier) (B, N, ·): the first N(1 − ratio) matches of each scene are inliers,
    the rest uniform outliers."""
    s = scenes()
    k = int(round(N * (1 - ratio)))
    inl = np.arange(N) < k
    x = np.where(inl[None, :, None], s["x"], s["ox"])
    xp = np.where(inl[None, :, None], s["xp"], s["oxp"])
    return x, xp, np.broadcast_to(inl, (B, N))


@functools.cache
def batched():
    def one(x, xp, key, mask, sigma, method):
        return robust.robust_homography(x, xp, key=key, sigma=sigma, method=method, mask=mask, return_info=True)

    # no outer jit: the compiled (batched) program of `robust_homography` takes the method and σ
    # as arguments, so every setting below shares one compilation
    def run(x, xp, keys, mask, method="msac", known=True):
        sig = SIGMA if known else None
        return jax.vmap(lambda a, b, k, m: one(a, b, k, m, sig, method))(x, xp, keys, mask)

    return run


KEYS = jax.random.split(jax.random.key(0), B)
ALL = np.ones((B, N), bool)


def recall_precision(inl, truth):
    inl, truth = np.asarray(inl), np.asarray(truth)
    tp = np.sum(inl & truth)
    return tp / truth.sum(), tp / max(inl.sum(), 1)


@pytest.mark.parametrize("ratio", [0.1, 0.5, 0.8])
def test_recall_precision(ratio):
    """σ = 1 px known, MSAC: pooled recall and precision ≥ 0.99 at 10–80 % outliers
    (threshold χ²₂(0.999): expected recall 0.999, s.e. ≤ 0.001 over ≥ 960 inliers)."""
    x, xp, truth = contaminated(ratio)
    H, inl, info = batched()(jnp.asarray(x), jnp.asarray(xp), KEYS, jnp.asarray(ALL))
    assert np.all(np.asarray(info.status) == hh.Status.OK)
    r, p = recall_precision(inl, truth)
    assert r >= 0.99 and p >= 0.99, (r, p)
    assert np.all(np.asarray(info.hypotheses) <= 20_000)


def test_inlier_threshold_is_the_chi2_0999_quantile():
    """Issue 25 item 10: the inlier rule is d² < χ²₂(0.999) σ² (scipy's quantile, 3.717 σ px),
    pinned by value: with σ known the reported threshold is that, and with σ unknown it is that
    at σ̂ (where σ̂ is below its cap). A 0.99 quantile (3.035 σ) fails both."""
    from scipy import stats

    q = float(np.sqrt(stats.chi2.ppf(0.999, 2)))
    assert robust.INLIER_QUANTILE == 0.999
    np.testing.assert_allclose(robust.chi2_2_quantile(0.999), stats.chi2.ppf(0.999, 2), rtol=1e-13)
    x, xp, _ = contaminated(0.5)
    _, _, info = batched()(jnp.asarray(x), jnp.asarray(xp), KEYS, jnp.asarray(ALL))
    np.testing.assert_allclose(np.asarray(info.threshold), q * SIGMA, rtol=1e-12)
    _, _, info = batched()(jnp.asarray(x), jnp.asarray(xp), KEYS, jnp.asarray(ALL), known=False)
    s = np.asarray(info.sigma)
    assert np.all(s < 3.0)  # below the default cap σ_max = 3 px
    np.testing.assert_allclose(np.asarray(info.threshold), q * s, rtol=1e-10)


@pytest.mark.parametrize("method", ["ransac", "sigma_consensus"])
def test_other_methods_and_unknown_sigma(method):
    """The other scores and σ unknown (σ̂ iterated on the inliers, truncation-corrected), 50 %
    outliers: recall/precision ≥ 0.98, and the pooled σ̂ within 3 s.e. of the true σ
    (per scene s.e. ≈ σ/√(2(2k − 8)) with k ≈ 100 inliers)."""
    x, xp, truth = contaminated(0.5)
    H, inl, info = batched()(jnp.asarray(x), jnp.asarray(xp), KEYS, jnp.asarray(ALL), method=method, known=False)
    assert np.all(np.asarray(info.status) == hh.Status.OK)
    r, p = recall_precision(inl, truth)
    assert r >= 0.98 and p >= 0.99, (r, p)
    s = np.asarray(info.sigma)
    k = np.asarray(info.n_inliers)
    se = np.sqrt(np.mean(SIGMA**2 / (2 * (2 * k - 8)))) / np.sqrt(B)
    assert abs(s.mean() - SIGMA) <= 3 * se + 0.005, (s.mean(), se)  # k = 3; 0.005: χ² truncation residual


def test_final_estimate_within_its_covariance():
    """NEES of the final H (σ known) in the fit's normalised frame, 9×9 covariance of rank 8:
    mean over B scenes within 3 s.e. of 8 (s.e. √(16/B))."""
    x, xp, truth = contaminated(0.5)
    H, inl, info = batched()(jnp.asarray(x), jnp.asarray(xp), KEYS, jnp.asarray(ALL))
    F = info.fit
    nees = []
    for b in range(B):
        (c, l), (cp, lp) = [(np.asarray(f[0][b]), float(f[1][b])) for f in F.frame]
        T = np.array([[1 / l, 0, -c[0] / l], [0, 1 / l, -c[1] / l], [0, 0, 1]])
        Tpi = np.array([[lp, 0, cp[0]], [0, lp, cp[1]], [0, 0, 1]])
        Tp = np.array([[1 / lp, 0, -cp[0] / lp], [0, 1 / lp, -cp[1] / lp], [0, 0, 1]])
        Ti = np.array([[l, 0, c[0]], [0, l, c[1]], [0, 0, 1]])
        Hn = np.asarray(F.Hn[b]).reshape(9)
        Xn = np.asarray(F.Xn[b])
        # the estimate's own pixel H maps to its Hn
        Hpix = Tpi @ Hn.reshape(3, 3) @ T
        Hb = np.asarray(H[b])
        assert np.allclose(Hpix / np.linalg.norm(Hpix) * np.sign(np.sum(Hpix * Hb)), Hb, atol=1e-10)
        Ht = (Tp @ scenes()["H"][b] @ Ti).reshape(9)
        Ht = Ht / np.linalg.norm(Ht) * np.linalg.norm(Hn)
        Ht = Ht * np.sign(Ht @ Hn)
        C = SIGMA**2 * Xn @ Xn.T
        w, V = np.linalg.eigh(C)
        d = V[:, 1:].T @ (Ht - Hn)
        nees.append(np.sum(d**2 / w[1:]))
    nees = np.array(nees)
    assert abs(nees.mean() - 8.0) <= 3 * np.sqrt(16.0 / B), nees.mean()


def test_all_outliers_say_so():
    s = scenes()
    x, xp = jnp.asarray(s["ox"][0]), jnp.asarray(s["oxp"][0])
    H, inl, info = robust.robust_homography(x, xp, key=jax.random.key(1), sigma=SIGMA, return_info=True)
    assert int(info.status) == hh.Status.NO_CONSENSUS
    assert np.all(np.isnan(np.asarray(H))) and not np.any(np.asarray(inl))
    assert int(info.hypotheses) == 20_000  # the bound was never met: all hypotheses drawn, no more
    with pytest.raises(ValueError, match="no consensus"):
        robust.robust_homography(x, xp, key=jax.random.key(1), sigma=SIGMA)


def test_refusal_is_reported_from_the_compiled_program():
    """An eager call that is refused raises from the compiled program's own outputs
    (`robust._robust_entry` returns what the messages need): another point count in the same
    bucket (200 and 190 → 256) compiles nothing and searches nothing op by op (the jitted
    search `_robust` gains no cached program; before, each refused n compiled it anew, ~6 s)."""
    s = scenes()
    x, xp = jnp.asarray(s["ox"][0]), jnp.asarray(s["oxp"][0])
    with pytest.raises(ValueError, match="no consensus"):
        robust.robust_homography(x, xp, key=jax.random.key(1), sigma=SIGMA)
    sizes = {k: p._cache_size() for k, p in robust._robust_entry.programs.items()}
    searched = robust._robust._cache_size()
    with pytest.raises(ValueError, match="no consensus: the best model has"):
        robust.robust_homography(x[:190], xp[:190], key=jax.random.key(1), sigma=SIGMA)
    assert robust._robust._cache_size() == searched
    assert {k: p._cache_size() for k, p in robust._robust_entry.programs.items()} == sizes


def test_bad_input():
    s = scenes()
    with pytest.raises(ValueError, match="at least 5"):
        robust.robust_homography(jnp.asarray(s["x"][0, :3]), jnp.asarray(s["xp"][0, :3]), key=jax.random.key(0))
    with pytest.raises(ValueError, match="at least 5"):
        robust.robust_homography(jnp.asarray(s["x"][0, :4]), jnp.asarray(s["xp"][0, :4]), key=jax.random.key(0))
    with pytest.raises(ValueError, match="method"):
        robust.robust_homography(jnp.asarray(s["x"][0]), jnp.asarray(s["xp"][0]), key=jax.random.key(0), method="lmeds")
    with pytest.raises(TypeError, match="key"):
        robust.robust_homography(jnp.asarray(s["x"][0]), jnp.asarray(s["xp"][0]), key=0)


def test_deterministic_translation_invariant_and_padding():
    """Same key → the same answer; translating both views changes nothing but H's frame;
    masked-out rows (NaN padding) are ignored; vmap equals the unbatched calls."""
    x, xp, truth = contaminated(0.5)
    x, xp = x[0], xp[0]
    key = jax.random.key(7)
    H1, i1 = robust.robust_homography(jnp.asarray(x), jnp.asarray(xp), key=key, sigma=SIGMA)
    H2, i2 = robust.robust_homography(jnp.asarray(x), jnp.asarray(xp), key=key, sigma=SIGMA)
    assert np.array_equal(np.asarray(H1), np.asarray(H2)) and np.array_equal(np.asarray(i1), np.asarray(i2))
    # translation of both views by (t, t'): H ↦ S' H S⁻¹
    t, tp = np.array([3000.0, -1500.0]), np.array([-800.0, 2500.0])
    H3, i3 = robust.robust_homography(jnp.asarray(x + t), jnp.asarray(xp + tp), key=key, sigma=SIGMA)
    assert np.array_equal(np.asarray(i1), np.asarray(i3))
    S = np.array([[1, 0, t[0]], [0, 1, t[1]], [0, 0, 1.0]])
    Spi = np.array([[1, 0, -tp[0]], [0, 1, -tp[1]], [0, 0, 1.0]])
    back = Spi @ np.asarray(H3) @ S
    back = back / np.linalg.norm(back) * np.sign(np.sum(back * np.asarray(H1)))
    assert np.max(np.abs(back - np.asarray(H1))) < 1e-8
    # padding: the last 50 rows masked out and filled with NaN
    m = np.arange(N) < N - 50
    xpad, xppad = x.copy(), xp.copy()
    xpad[~m], xppad[~m] = np.nan, np.nan
    H4, i4, info4 = robust.robust_homography(jnp.asarray(xpad), jnp.asarray(xppad), key=key, sigma=SIGMA,
                                             mask=jnp.asarray(m), return_info=True)
    xz, xpz = x.copy(), xp.copy()
    xz[~m], xpz[~m] = 0.0, 0.0
    H5, i5, _ = robust.robust_homography(jnp.asarray(xz), jnp.asarray(xpz), key=key, sigma=SIGMA,
                                         mask=jnp.asarray(m), return_info=True)
    assert np.all(np.isfinite(np.asarray(H4))) and not np.any(np.asarray(i4)[~m])
    assert np.array_equal(np.asarray(H4), np.asarray(H5)) and np.array_equal(np.asarray(i4), np.asarray(i5))
    # without info the final normalised DLT runs without its Fit (no Ξ, σ̂, covariance): same H
    H6, i6 = robust.robust_homography(jnp.asarray(xz), jnp.asarray(xpz), key=key, sigma=SIGMA, mask=jnp.asarray(m))
    assert np.array_equal(np.asarray(i6), np.asarray(i5))
    assert np.max(np.abs(np.asarray(H6) - np.asarray(H5))) < 1e-10 * np.max(np.abs(np.asarray(H5)))
    # vmap over padded pairs equals the unbatched call for each pair
    xs, xps, _ = contaminated(0.5)
    masks = np.broadcast_to(m, (B, N)).copy()
    xs = np.where(masks[..., None], xs, 0.0)
    xps = np.where(masks[..., None], xps, 0.0)
    Hb, ib, _ = batched()(jnp.asarray(xs), jnp.asarray(xps), KEYS, jnp.asarray(masks))
    for b in (0, 5):
        Hu, iu = robust.robust_homography(jnp.asarray(xs[b]), jnp.asarray(xps[b]), key=KEYS[b], sigma=SIGMA,
                                          mask=jnp.asarray(masks[b]))
        assert np.array_equal(np.asarray(ib[b]), np.asarray(iu))
        assert np.allclose(np.asarray(Hb[b]), np.asarray(Hu), atol=1e-12)


def _with_copies(x, xp, n_distinct, rng):
    """The first `n_distinct` matches of each pair with exact copies of some of them shuffled in
    (same n as `x`), and the same distinct matches without the copies (masked padding at the
    end): `(xd, xpd, xu, xpu, mask_u, first)`; `first[b, j]` is the row of `xu` that row `j`
    of `xd` copies (its first copy)."""
    B_, n = x.shape[:2]
    xd, xpd, xu, xpu = (np.zeros_like(x) for _ in range(4))
    first = np.zeros((B_, n), int)
    for b in range(B_):
        rows = np.r_[np.arange(n_distinct), rng.integers(0, n_distinct, n - n_distinct)]
        rows = rows[rng.permutation(n)]
        _, lead = np.unique(rows, return_index=True)  # the first position of each distinct row
        order = np.sort(lead)  # the distinct rows in the order they first appear
        xu[b, :n_distinct], xpu[b, :n_distinct] = x[b, rows[order]], xp[b, rows[order]]
        xd[b], xpd[b] = x[b, rows], xp[b, rows]
        pos = np.empty(n_distinct, int)
        pos[rows[order]] = np.arange(n_distinct)
        first[b] = pos[rows]
    return xd, xpd, xu, xpu, np.broadcast_to(np.arange(n) < n_distinct, (B_, n)), first


def test_exact_duplicates_count_once():
    """Exact copies of matches change nothing but the mask (robust module docstring): 150
    distinct matches (100 inliers) with 50 copies shuffled in give the same H, σ̂, inlier count
    and final-fit covariance as the 150 alone, and every copy of an inlier is an inlier. (Counted
    twice, a copy would raise `n_inliers` and shrink the covariance by up to the copies'
    share; the mask without the copies' inheritance would drop them.)"""
    x, xp, _ = contaminated(0.5)
    xd, xpd, xu, xpu, mu, first = _with_copies(x, xp, 150, np.random.default_rng(16))
    for known in (True, False):
        Hd, idn, infd = batched()(jnp.asarray(xd), jnp.asarray(xpd), KEYS, jnp.asarray(ALL), known=known)
        Hu, iu, infu = batched()(jnp.asarray(xu), jnp.asarray(xpu), KEYS, jnp.asarray(mu), known=known)
        ok = np.asarray(infu.status) == hh.Status.OK
        assert ok.sum() >= B - 1, np.asarray(infu.status)
        assert np.array_equal(np.asarray(infd.status), np.asarray(infu.status))
        assert np.array_equal(np.asarray(infd.n_inliers), np.asarray(infu.n_inliers))
        assert np.allclose(np.asarray(Hd)[ok], np.asarray(Hu)[ok], rtol=0, atol=1e-9)
        assert np.allclose(np.asarray(infd.sigma), np.asarray(infu.sigma), rtol=1e-9)
        cd, cu = np.asarray(infd.fit.cov)[ok], np.asarray(infu.fit.cov)[ok]
        assert np.max(np.abs(cd - cu)) <= 1e-7 * np.max(np.abs(cu))
        assert np.array_equal(np.asarray(idn), np.take_along_axis(np.asarray(iu), first, axis=1))
    # one pair alone (the unbatched program, not the batched lanes): the same answer
    H1, i1 = robust.robust_homography(jnp.asarray(xd[3]), jnp.asarray(xpd[3]), key=KEYS[3], sigma=SIGMA)
    Hk, ik, _ = batched()(jnp.asarray(xd), jnp.asarray(xpd), KEYS, jnp.asarray(ALL), known=True)
    assert np.array_equal(np.asarray(i1), np.asarray(ik)[3])
    assert np.allclose(np.asarray(H1), np.asarray(Hk)[3], atol=1e-12)


def test_misclassification_error():
    truth = np.array([0, 1, 1, 1, 2, 2, 2, 0, 3, 3])
    perm = {0: -1, 1: 2, 2: 0, 3: 1}
    labels = np.array([perm[t] for t in truth])
    assert robust.misclassification_error(labels, truth) == 0.0
    labels2 = labels.copy()
    labels2[[0, 4]] = [1, -1]  # an outlier called a plane, a plane point called an outlier
    assert robust.misclassification_error(labels2, truth) == pytest.approx(0.2)
    # merging two true planes into one detected plane costs the smaller one
    merged = np.where(truth == 3, 2, np.array([perm[t] for t in truth]))
    assert robust.misclassification_error(merged, truth) == pytest.approx(0.2)


def test_match_planes():
    truth = np.array([0, 1, 1, 1, 2, 2, 2, 0, 3, 3])
    perm = {0: -1, 1: 2, 2: 0, 3: 1}
    labels = np.array([perm[t] for t in truth])
    assert robust.match_planes(labels, truth).tolist() == [2, 0, 1]
    # plane 3's points merged into detected plane 2: detected plane 1 is empty, so the
    # matching's pair (1, 3) has no common point and plane 3 counts as unmatched
    merged = np.where(truth == 3, 2, labels)
    assert robust.match_planes(merged, truth).tolist() == [2, 0, -1]
    # fewer detected than labelled planes; no detected plane at all
    two = np.array([-1, 1, 1, 1, 0, 0, 0, -1, 0, -1])  # planes 2 and 3 merged, plane 2 larger
    assert robust.match_planes(two, truth).tolist() == [1, 0, -1]
    assert robust.match_planes(np.full(10, -1), truth).tolist() == [-1, -1, -1]
    with pytest.raises(ValueError, match="labels and truth"):
        robust.match_planes(labels[:5], truth)


def test_match_planes_against_brute_force():
    """The matching maximises the total overlap (every injective map enumerated), and the
    misclassification error is 1 − (outliers right + that overlap) / n."""
    import itertools

    rng = np.random.default_rng(7)
    for _ in range(30):
        n, K, m = 40, int(rng.integers(1, 5)), int(rng.integers(1, 5))
        truth = rng.integers(0, K + 1, n)
        labels = rng.integers(-1, m, n)
        got = robust.match_planes(labels, truth)
        K_, m_ = int(truth.max()), int(labels.max()) + 1
        def total(assign, labels=labels, truth=truth):
            return sum(np.sum((labels == d) & (truth == j + 1)) for j, d in enumerate(assign) if d >= 0)

        best = max(total(p[:K_]) for p in itertools.permutations(list(range(m_)) + [-1] * K_))
        assert total(got) == best
        assert len(set(got[got >= 0].tolist())) == np.sum(got >= 0)  # one-to-one
        assert all(np.sum((labels == d) & (truth == j + 1)) > 0 for j, d in enumerate(got) if d >= 0)
        right = np.sum((labels == -1) & (truth == 0)) + best
        assert robust.misclassification_error(labels, truth) == pytest.approx(1 - right / n, abs=1e-15)


def test_detect_planes_four_planes(monkeypatch):
    """A synthetic 4-plane scene (35 points per plane, σ = 1 px) with 30 % outliers (60 of
    200): 4 planes found, each within 1 px RMS of its true plane, misclassification ≤ 5 %.

    The SPEC §5 protocol's planes are often too alike for unlabelled detection at σ = 1 px
    (plane pairs 2–5 px apart in transfer: one compromise homography then explains more points
    than any true plane); this scene has a wider baseline and closer, more tilted planes, and
    the test checks that every pair of planes is ≥ 40 px apart (median transfer error)."""
    cfg = syn.SceneConfig.szpak(4, 35).replace(translation_range=(400.0, 600.0), distance_range=(500.0, 1000.0),
                                               tilt_range_deg=(0.0, 60.0))
    sc = syn.random_scene(jax.random.key(4), cfg)
    assert bool(np.all(sc.visible))
    apart = [float(jnp.median(hh.transfer_error(sc.Hs[i], sc.x[j], sc.xp[j]))) for i in range(4) for j in range(4)
             if i != j]
    assert min(apart) >= 40.0
    xs, xps = sc.noisy(jax.random.key(4), sigma=SIGMA)
    rng = np.random.default_rng(5)
    lo, hi = -250.0, 250.0
    x = np.concatenate([np.asarray(xs).reshape(-1, 2), rng.uniform(lo, hi, (60, 2))])
    xp = np.concatenate([np.asarray(xps).reshape(-1, 2), rng.uniform(lo, hi, (60, 2))])
    truth = np.concatenate([np.repeat(np.arange(1, 5), 35), np.zeros(60, int)])
    perm = rng.permutation(N)  # unlabelled and unordered
    x, xp, truth = x[perm], xp[perm], truth[perm]
    labels, Hs, info = robust.detect_planes(jnp.asarray(x), jnp.asarray(xp), key=jax.random.key(8), sigma=SIGMA,
                                            return_info=True)
    assert Hs.shape == (4, 3, 3), (Hs.shape, info.joint_note)
    assert info.joint == "weighted", info.joint_note
    err = robust.misclassification_error(labels, truth)
    assert err <= 0.05, err
    # each detected plane matches one true plane: RMS transfer error on its noise-free points < 1 px
    for k in range(4):
        j = np.bincount(truth[np.asarray(labels) == k], minlength=5)[1:].argmax()
        e = hh.symmetric_transfer_error(Hs[k], sc.x[j], sc.xp[j])
        assert float(jnp.sqrt(jnp.mean(e**2))) < 1.0
    # exact copies (30 of 200, shuffled in): each copy takes its first copy's label, and the
    # joint refinement counts it once (it is handed the distinct matches' labels only)
    xd, xpd, _, _, _, first = (a[0] for a in _with_copies(x[None], xp[None], 170, np.random.default_rng(17)))
    seen = []
    refine = planes_mod._refine
    monkeypatch.setattr(planes_mod, "_refine", lambda x_, xp_, lab, *a: seen.append(lab) or refine(x_, xp_, lab, *a))
    ld, Hd = robust.detect_planes(jnp.asarray(xd), jnp.asarray(xpd), key=jax.random.key(8), sigma=SIGMA)
    ld = np.asarray(ld)
    lead = np.unique(first, return_index=True)[1][first]  # each row's first copy in xd
    copy = lead != np.arange(N)
    assert np.array_equal(ld, ld[lead]) and Hd.shape == (4, 3, 3)
    src = np.array([np.flatnonzero(np.all(x == row, axis=1))[0] for row in xd])  # xd's rows in x
    assert robust.misclassification_error(ld, truth[src]) <= 0.05
    (lab,) = seen
    assert np.all(lab[copy] == -1) and np.sum(lab[~copy] >= 0) >= 100  # of ~119 distinct inliers


def test_detect_planes_keeps_a_plane_noisier_than_its_cap():
    """σ = 2 px above `detect_planes`' 1-px σ̂ cap (σ unknown): its search threshold stays at
    the cap and the plane is still found (`robust_homography` refuses a σ̂ at its cap; here
    the cap is the chosen search scale, docs/design.md; with the refusal, AdelaideRMF's
    `physics` found no plane on 4 of 5 keys)."""
    s = scenes()
    x = np.where((np.arange(N) < 100)[:, None], s["x0"][0] + 2.0 * (s["x"][0] - s["x0"][0]), s["ox"][0])
    xp = np.where((np.arange(N) < 100)[:, None], s["xp0"][0] + 2.0 * (s["xp"][0] - s["xp0"][0]), s["oxp"][0])
    labels, Hs, info = robust.detect_planes(jnp.asarray(x), jnp.asarray(xp), key=jax.random.key(3), return_info=True)
    assert Hs.shape[0] >= 1 and float(info.sigmas[0]) == pytest.approx(robust.PLANES_SIGMA_MAX)
    assert np.mean(np.asarray(labels)[:100] == 0) >= 0.8  # at the 1-px scale: ~90 % of σ = 2 px inliers


def test_kept_first_is_the_stable_argsort():
    """`_kept_first` (running count + scatter) = NumPy's stable argsort of `~valid`: the kept
    points in index order, then the others in index order (the samples draw from its head)."""
    r = np.random.default_rng(18)
    for n in (1, 7, 100):
        v = r.uniform(size=(30, n)) < r.uniform(size=(30, 1))  # every fraction, all and none included
        v[0], v[1] = True, False
        got = np.asarray(jax.vmap(robust._kept_first)(jnp.asarray(v)))
        assert np.array_equal(got, np.argsort(~v, axis=1, kind="stable")), n


def test_errors_match_independent_routes():
    """The frame-based scores equal `geometry.sampson_error` in pixels (Sampson), and the
    transfer residual whitened by `I + D Dᵀ` with `D = ∂π(Hx)/∂x` from `jax.jacfwd` (transfer)."""
    s = scenes()
    x, xp = jnp.asarray(s["x"][1]), jnp.asarray(s["xp"][1])
    H = jnp.asarray(s["H"][1]) + 1e-4 * jnp.asarray(np.random.default_rng(2).normal(size=(3, 3)))
    valid = jnp.ones(N, bool)
    xn, xpn, ((c, l), (cp, lp)) = robust._frame(x, xp, valid)
    Ti = jnp.array([[l, 0, c[0]], [0, l, c[1]], [0, 0, 1.0]])
    Tp = jnp.array([[1 / lp, 0, -cp[0] / lp], [0, 1 / lp, -cp[1] / lp], [0, 0, 1.0]])
    Hn = -3.0 * Tp @ H @ Ti  # any scale and sign
    d2 = robust._sq_errors(Hn, xn, xpn, (l, lp), "sampson")
    assert np.allclose(np.asarray(d2), np.asarray(hh.sampson_error(H, x, xp)) ** 2, rtol=1e-9)
    t2 = robust._sq_errors(Hn, xn, xpn, (l, lp), "transfer")
    D = jax.vmap(jax.jacfwd(lambda z: hh.transfer(H, z[None])[0]))(x)
    r = hh.transfer(H, x) - xp
    G = jnp.eye(2) + D @ jnp.swapaxes(D, 1, 2)
    ref = jnp.einsum("na,nab,nb->n", r, jnp.linalg.inv(G), r)
    assert np.allclose(np.asarray(t2), np.asarray(ref), rtol=1e-9)


def test_four_point_homography_exact():
    """The closed-form 4-point solve reproduces H through the four points (exact data), in any
    frame; compared with the 8×8 linear system of tests/_scenes.py."""
    from _scenes import exact_four_point, rep

    s = scenes()
    p, q = s["x0"][2, :4], s["xp0"][2, :4]
    H = np.asarray(robust.four_point_homography(jnp.asarray(p), jnp.asarray(q)))
    assert np.allclose(rep(H), rep(exact_four_point(p, q)), atol=1e-9)
    assert np.allclose(rep(H), rep(s["H"][2]), atol=1e-8)


def test_sampling_and_sample_tests_against_numpy_references():
    """The sort-free rank sampler equals the reference rule (the j-th rank incremented past the
    taken ones in ascending order), gives four distinct ranks in range; the division-free
    sample test equals the angle rule computed with numpy (smallest-angle sine < 1e-3 in either
    view → flat; orientation: the signs of the four triangle areas' products all equal)."""
    rng = np.random.default_rng(5)
    U = rng.uniform(size=(4000, 4))
    k = 9
    got = np.asarray(jax.jit(jax.vmap(lambda u: robust._distinct_ranks(u, float(k))))(jnp.asarray(U)))
    for u, g in zip(U, got, strict=True):
        taken = []
        for j in range(4):
            i = min(int(np.floor(u[j] * (k - j))), k - j - 1)
            for t in sorted(taken):
                i += i >= t
            taken.append(i)
        assert list(g) == taken
    assert np.all(np.sort(got, axis=1)[:, 1:] > np.sort(got, axis=1)[:, :-1]) and got.min() >= 0 and got.max() < k
    # every rank equally likely (χ² over 4 × 4000 draws, 8 dof: 26.1 is the 0.999 quantile)
    counts = np.bincount(got.ravel(), minlength=k)
    assert np.sum((counts - counts.mean()) ** 2 / counts.mean()) < 26.1

    def reference(p, q):
        def tri(P):
            out = []
            for a, b, c in _robust_kernels._TRIANGLES:
                u, v, w = P[b] - P[a], P[c] - P[a], P[c] - P[b]
                cr = u[0] * v[1] - u[1] * v[0]
                n = [np.linalg.norm(z) for z in (u, v, w)]
                longest = max(n[0] * n[1], n[0] * n[2], n[1] * n[2])
                out.append((cr, abs(cr) / longest if longest > 0 else 0.0))
            return out

        t1, t2 = tri(p), tri(q)
        flat = any(s < 1e-3 for _, s in t1 + t2)
        prod = [np.sign(a[0]) * np.sign(b[0]) for a, b in zip(t1, t2, strict=True)]
        return (not flat) and all(x == prod[0] for x in prod)

    P = rng.uniform(0, 10, size=(600, 2, 4, 2))
    P[:100, 0, 2] = P[:100, 0, 0] + rng.uniform(0.1, 1.0, (100, 1)) * (P[:100, 0, 1] - P[:100, 0, 0])  # collinear
    P[100:150, 1, 3] = P[100:150, 1, 1] + 1e-5  # a near-coincident pair in view 2
    ok = np.asarray(jax.jit(jax.vmap(robust._sample_ok))(jnp.asarray(P[:, 0]), jnp.asarray(P[:, 1])))
    ref = np.array([reference(a, b) for a, b in zip(P[:, 0], P[:, 1], strict=True)])
    assert np.array_equal(ok, ref) and 0 < ref.sum() < len(ref) and not ok[:150].any()


def test_warm_refit_and_pretest_pieces_against_independent_routes():
    """The search's LO refit (`_refit_from`: two inverse-iteration steps from a 4-point
    hypothesis, in the inliers' frame) equals `normalized_dlt` of the inliers (SVD route) to far
    below the noise; `_smallest` equals a stable argsort; the pre-test factor of the bound is
    the binomial tail `P(Binomial(16, w) ≥ 2)` (scipy), capped at 0.995."""
    from scipy.stats import binom

    x, xp, truth = contaminated(0.5)
    x, xp, truth = jnp.asarray(x[3]), jnp.asarray(xp[3]), jnp.asarray(truth[3])
    xn, xpn, ((c, l), (cp, lp)) = robust._frame(x, xp, jnp.ones(N, bool))
    H0 = robust.four_point_homography(xn[:4], xpn[:4])
    Hn, ok = jax.jit(robust._refit_from)(xn, xpn, truth, H0)
    Ti = jnp.array([[1 / l, 0, -c[0] / l], [0, 1 / l, -c[1] / l], [0, 0, 1.0]])
    Tpi = jnp.array([[lp, 0, cp[0]], [0, lp, cp[1]], [0, 0, 1.0]])
    H = np.asarray(Tpi @ Hn @ Ti)
    ref = np.asarray(hh.normalized_dlt(x[truth], xp[truth], solver="svd"))
    H = H / np.linalg.norm(H) * np.sign(np.sum(H * ref)) * np.linalg.norm(ref)
    assert bool(ok) and np.max(np.abs(H - ref)) < 1e-7 * np.max(np.abs(ref))
    s = jnp.asarray(np.random.default_rng(3).permutation(np.r_[np.arange(28.0), [np.inf] * 4, [3.0] * 4]))
    assert np.array_equal(np.asarray(robust._smallest(s, 8)), np.argsort(np.asarray(s), stable=True)[:8])
    cfg, st = robust._options(N, SIGMA, "msac", None, 0.999, 20_000, 32, True, "sampson", None, None, jnp.float64)
    ctx = robust._prepare(x, xp, jnp.ones(N, bool), st)
    _, _, required = robust._search_fns(ctx, st, cfg)
    for w in (0.2, 0.5, 0.9):
        p = w**4 * min(binom.sf(1, robust._PRETEST, w), robust._PRETEST_ALPHA)
        assert np.isclose(float(required(jnp.asarray(round(w * N)))), np.log(1e-3) / np.log1p(-p), rtol=1e-12)


def _zoomed_pair(seed, n=50, n_in=15, zoom=10.0, sigma=3.0):
    """Issue 25 item 1: a pair with a 10× scale change (view 2 sees the 640-px image shrunk,
    rotated, mild perspective), 15 inliers of 50 (30 %), σ on all four coordinates of the
    inliers, outliers uniform in both images. Returns x, xp and the noise-free inliers."""
    return _zoom_draw(np.random.default_rng(seed), n, n_in, zoom, sigma)


def _zoom_draw(r, n, n_in, zoom, sigma):
    """`_zoomed_pair` from the generator `r`."""
    a = r.uniform(-np.pi, np.pi)
    c, s = np.cos(a), np.sin(a)
    H = np.array([[c, -s, 0], [s, c, 0], [r.normal(scale=2e-4), r.normal(scale=2e-4), 1.0]]) @ np.diag([1 / zoom, 1 / zoom, 1])
    H = np.array([[1, 0, 320], [0, 1, 320], [0, 0, 1.0]]) @ H @ np.array([[1, 0, -320], [0, 1, -320], [0, 0, 1.0]])
    x = r.uniform(0, 640, (n, 2))
    y = np.c_[x, np.ones(n)] @ H.T
    xp = y[:, :2] / y[:, 2:]
    xt, xpt = x[:n_in].copy(), xp[:n_in].copy()
    x, xp = x + r.normal(scale=sigma, size=x.shape), xp + r.normal(scale=sigma, size=xp.shape)
    out = np.arange(n) >= n_in
    x[out], xp[out] = r.uniform(0, 640, (out.sum(), 2)), r.uniform(0, 640, (out.sum(), 2))
    return x, xp, xt, xpt


@functools.cache
def _zoom_fn():
    """`(H, info)` of `robust_homography` with defaults, one compiled program for the n = 50
    pairs of the zoomed-pair tests."""
    return jax.jit(lambda x, xp, k: hh.robust_homography(x, xp, key=k, return_info=True)[::2])


def test_zoomed_pairs_no_wrong_model_reported_ok():
    """Issue 25 item 1 (defaults: MSAC, σ unknown, sigma_max = 3): on 20 zoomed pairs × 3 keys at
    σ = 3 px, no result with status OK has σ̂ at a cap (3 px, or the second search's 6 px), and
    none is beyond 10 σ of the truth (RMS Sampson distance of the noise-free inliers to the
    estimate). Before issue 25: 60 of 60 OK, 31 of them with σ̂ = sigma_max; then those 31
    NO_CONSENSUS; with the second search (issue 26) some of them OK again with σ̂ in (3, 6) px,
    still within 10 σ. Eagerly a flagged result warns (return_info) or raises."""
    sigma = 3.0
    f = _zoom_fn()
    flagged = None
    n_ok = n_second = 0
    for seed in range(20):
        x, xp, xt, xpt = _zoomed_pair(seed, sigma=sigma)
        for kk in range(3):
            key = jax.random.key(1000 * seed + kk)
            H, info = f(jnp.asarray(x), jnp.asarray(xp), key)
            if int(info.status) == hh.Status.OK:
                n_ok += 1
                assert float(info.sigma) < 3.0 * hh.robust.RETRY_CAP_FACTOR, (seed, kk)
                n_second += float(info.sigma) >= 3.0
                e = np.sqrt(np.mean(np.asarray(hh.sampson_error(H, jnp.asarray(xt), jnp.asarray(xpt))) ** 2))
                assert e < 10 * sigma, (seed, kk, e)
            elif int(info.status) == hh.Status.NO_CONSENSUS and flagged is None:
                flagged = (x, xp, key)
    assert n_ok >= 20 and n_second >= 1 and flagged is not None, (n_ok, n_second)
    x, xp, key = flagged
    with pytest.warns(RuntimeWarning, match="cap sigma_max|does not keep its own inliers"):
        hh.robust_homography(x, xp, key=key, return_info=True)
    with pytest.raises(ValueError, match="no consistent model"):
        hh.robust_homography(x, xp, key=key)


def test_second_search_after_a_refusal_at_the_cap():
    """Issue 26: σ = 4 px, above the default cap of 3 px (a 2× zoom, 25 inliers of 50). The first
    search's σ̂ reaches the cap and refuses; the second, with the cap at 6 px, finds the plane:
    status OK, σ̂ within 25 % of σ, H within 1 σ of the truth (measured 0.36–0.70 σ), all 25
    inliers; the eager (padded) call gives the same. A cap the caller sets is not exceeded:
    `sigma_max=3` refuses (NO_CONSENSUS)."""
    sigma = 4.0
    f = _zoom_fn()
    for seed in range(4):
        x, xp, xt, xpt = _zoom_draw(np.random.default_rng([26, seed]), 50, 25, 2.0, sigma)
        H, info = f(jnp.asarray(x), jnp.asarray(xp), jax.random.key(seed))
        assert int(info.status) == hh.Status.OK and int(info.n_inliers) >= 25, (seed, info)
        assert 3.0 < float(info.sigma) < 1.25 * sigma, (seed, float(info.sigma))
        e = np.sqrt(np.mean(np.asarray(hh.sampson_error(H, jnp.asarray(xt), jnp.asarray(xpt))) ** 2))
        assert e < sigma, (seed, e)
        if seed == 0:  # the eager call (padded to 64 points) takes the same second search
            He, _, ie = hh.robust_homography(x, xp, key=jax.random.key(seed), return_info=True)
            assert int(ie.status) == hh.Status.OK and float(ie.sigma) == pytest.approx(float(info.sigma), rel=1e-9)
            np.testing.assert_allclose(He, H, rtol=0, atol=1e-9)
        with pytest.warns(RuntimeWarning, match="reached its cap sigma_max = 3"):
            *_, capped = hh.robust_homography(x, xp, key=jax.random.key(seed), return_info=True,
                                              sigma_max=jnp.asarray(3.0))
        assert int(capped.status) == hh.Status.NO_CONSENSUS


def test_only_a_sigma_estimated_at_its_cap_is_searched_again():
    """`_at_cap`, the one rule behind the refusal and the second search: σ̂² at the cap refuses
    when σ is estimated by the local optimisation in `robust_homography`; without local
    optimisation (σ̂ is then the cap itself, not an estimate), with σ given, or in
    `detect_planes` (no refusal) it refuses nothing, so no second search runs there."""
    from hetero_h import robust as R
    from hetero_h._robust_options import _options

    def settings(**kw):
        args = dict(sigma=None, threshold=None, local_optimization=True, cap_refuses=True)
        args.update(kw)
        return _options(50, args["sigma"], "msac", args["threshold"], 0.999, 1000, 32, args["local_optimization"],
                        "sampson", None, None, jnp.float64, cap_refuses=args["cap_refuses"])

    at, below = jnp.asarray(9.0), jnp.asarray(8.99)
    cfg, st = settings()
    assert bool(R._at_cap(st, cfg, at)) and not bool(R._at_cap(st, cfg, below))
    for kw in (dict(local_optimization=False), dict(sigma=1.0), dict(threshold=2.0), dict(cap_refuses=False)):
        cfg, st = settings(**kw)
        assert not bool(R._at_cap(st, cfg, at)), kw


def test_log10_nfa_bounds_the_binomial_tail():
    """`_log10_nfa` against its definition: with the chance rate `p` of the model measured by
    the same shifted pairings and errors (on the host, with NumPy's inverse in place of the
    adjugate), `log10(drawn) + Chernoff bound` is
    at least the exact binomial tail `log10 P(Bin(N − 4, p) ≥ k − 4)` (scipy), and within a
    log10 of 2.5 of it at these sizes; a true model with its 40 inliers of 60 at a 20-px
    threshold is far below the gate, the same count at thresholds that take in many mismatched
    pairs above it; padded with masked-out rows, the same value."""
    from scipy.stats import binom

    from hetero_h import robust as R
    from hetero_h._robust_options import _options

    x, xp, xt, xpt = _zoom_draw(np.random.default_rng([26, 11]), 60, 40, 1.5, 1.0)
    H0 = hh.normalized_dlt(xt, xpt)  # noise-free points: the true model
    valid = jnp.ones(60, bool)
    _, st = _options(60, None, "msac", None, 0.999, 1000, 32, True, "sampson", None, None, jnp.float64)
    cfg, _ = _options(60, None, "msac", None, 0.999, 1000, 32, True, "sampson", None, None, jnp.float64)
    ctx = R._prepare(jnp.asarray(x), jnp.asarray(xp), valid, st)
    Hn = R._reframe(jnp.asarray(H0), ctx.frame)
    for t2, k, low in ((400.0, 40, True), (4e4, 40, False), (1e6, 40, False)):
        got = float(R._log10_nfa(ctx, cfg, Hn, jnp.asarray(t2), jnp.asarray(k), jnp.asarray(500)))
        n = 60
        shifts = 1 + (np.arange(R._NFA_SHIFTS) * (n - 1)) // R._NFA_SHIFTS
        xn, xpn, (l, lp) = np.asarray(ctx.xn), np.asarray(ctx.xpn), map(float, ctx.scales)
        Hm = np.asarray(Hn)

        def proj(M, a):
            y = np.c_[a, np.ones(len(a))] @ M.T
            return y[:, :2] / y[:, 2:]

        fwd, bwd = proj(Hm, xn), proj(np.linalg.inv(Hm), xpn)
        hits = pairs = 0
        for sh in shifts:  # the smaller one-sided transfer error (px²) of each mismatched pair
            j = (np.arange(n) + sh) % n
            d2 = np.minimum(lp**2 * np.sum((xpn[j] - fwd) ** 2, 1), l**2 * np.sum((xn - bwd[j]) ** 2, 1))
            hits += int(np.sum(d2 < t2))
            pairs += n
        p = hits / pairs
        assert 0 < p <= 1, (t2, p)  # (a 20-px threshold already lets some mismatched pairs in)
        exact = np.log10(500) + binom.logsf(k - 5, n - 4, p) / np.log(10)
        assert got >= exact - 1e-9 and got <= exact + 2.5, (t2, got, exact, p)
        assert (got < 10 * R.NFA_LOG10_MAX) if low else (got > R.NFA_LOG10_MAX), (t2, got)
        # padding (an eager call's bucket) and masked-out rows change nothing: the pairs are
        # those of the distinct kept matches
        pad = np.r_[np.zeros(60, bool), np.ones(14, bool)]
        xq, xpq = np.r_[x, np.full((14, 2), 7.0)], np.r_[xp, np.full((14, 2), 9.0)]
        ctx_p = R._prepare(jnp.asarray(xq), jnp.asarray(xpq), jnp.asarray(~pad), st)
        padded = float(R._log10_nfa(ctx_p, cfg, R._reframe(jnp.asarray(H0), ctx_p.frame), jnp.asarray(t2),
                                    jnp.asarray(k), jnp.asarray(500)))
        assert abs(padded - got) <= 1e-9 * max(1.0, abs(got)), (t2, padded, got)


def _grouped_zoom_pair(seed, n=50, n_in=15, n_group=15, zoom=6.0, sigma=2.0, radius=2.0):
    """Issue 25 item 1, the case that remained: a 6× scale change (view 2 the small one, strong
    rotation), 15 inliers of 50 (30 %), σ on all four coordinates, uniform outliers of which
    `n_group` have their view-2 point within `radius` σ of one point (at an extreme scale change
    many features of the large view match the few blobs of the small one; as in
    `experiments/robust/zoom_ok.py`). Returns x, xp and the noise-free inliers."""
    r = np.random.default_rng([25, seed])
    x, xp, xt, xpt = _zoom_draw(r, n, n_in, zoom, sigma)
    _plant_group(r, xp, n_in, n_group, radius * sigma)
    return x, xp, xt, xpt


def _plant_group(r, xp, start, count, radius):
    """Rows `start … start + count − 1` of `xp` moved to uniform points of a disc of `radius`
    px about one random point (in place)."""
    ang, rad = r.uniform(0, 2 * np.pi, count), radius * np.sqrt(r.uniform(0, 1, count))
    xp[start:start + count] = r.uniform(100, 540, 2) + np.c_[np.cos(ang), np.sin(ang)] * rad[:, None]


def _transfer_rms(H, xt, xpt):
    H = np.asarray(H)
    y = np.c_[xt, np.ones(len(xt))] @ H.T
    return float(np.sqrt(np.mean(np.sum((y[:, :2] / y[:, 2:] - xpt) ** 2, axis=1))))


@functools.cache
def _one_search_fn():
    """`((H, inliers, info), group)` of one search (`robust._core`, no second one) with the
    defaults of [`_zoom_fn`][] at n = 50."""
    from hetero_h import robust as R
    from hetero_h._robust_options import _options

    cfg, st = _options(50, None, "msac", None, 0.999, 20_000, 32, True, "sampson", None, None, jnp.float64,
                       with_fit=True)
    return jax.jit(lambda x, xp, k: R._core(x, xp, jax.random.key_data(k), jnp.ones(50, bool), st, cfg))


def _two_groups_pair(seed, n=50, n_in=15, n_group=17, zoom=6.0, sigma=2.0, radius=1.0):
    """`_grouped_zoom_pair` with two groups of `n_group` outliers, each within `radius` σ of
    its own point in view 2 (15 inliers, 34 grouped outliers, 1 uniform)."""
    r = np.random.default_rng([2626, seed])
    x, xp, xt, xpt = _zoom_draw(r, n, n_in, zoom, sigma)
    for g0 in (n_in, n_in + n_group):
        _plant_group(r, xp, g0, n_group, radius * sigma)
    return x, xp, xt, xpt


def test_a_third_search_after_two_groups():
    """`_attempts` leaves out a group in each round but the last (`_ROUNDS` = 3): with two
    groups of 17 outliers, each within σ of its own point in the small view, and 15 inliers,
    one search finds a group's model and refuses it (measured: 0 of 24 OK with one round, 0
    with two), the second the other group's; the third, without both, finds the plane: OK and
    within 10 σ (measured 0.46–1.17 σ)."""
    f, one = _zoom_fn(), _one_search_fn()
    for seed in range(4):
        x, xp, xt, xpt = _two_groups_pair(seed)
        for kk in range(2):
            key = jax.random.key(10 * seed + kk)
            (_, _, info1), group = one(jnp.asarray(x), jnp.asarray(xp), key)
            g = np.nonzero(np.asarray(group))[0]
            assert int(info1.status) == hh.Status.NO_CONSENSUS and len(g) >= 8 and np.all((g >= 15) & (g < 49)), g
            H, info = f(jnp.asarray(x), jnp.asarray(xp), key)
            assert int(info.status) == hh.Status.OK, (seed, kk, info)
            assert _transfer_rms(H, xt, xpt) < 10 * 2.0, (seed, kk)


def test_grouped_zoomed_pairs_no_wrong_model_reported_ok():
    """Issue 25 item 1 / issue 26 (defaults: MSAC, σ unknown): 10 pairs × 4 keys of
    `_grouped_zoom_pair` (6×, 15 of 50 inliers, σ = 2 px, 15 outliers within 2 σ of one point
    in view 2). Before the check on the inliers' distinct points 5 of the 40 were OK at
    32–116 σ (4 true inliers and the group: any 4 points fit exactly, and the group is one
    point's worth, or none). One search (`_core`) refuses each of them (NO_CONSENSUS) and names
    the group it counted once: planted outliers. The second search (`_attempts`), with that
    group left out but its centre, finds the plane: every one of the 40 is OK, within 10 σ of
    the truth (RMS transfer error into the small view on the noise-free inliers). With no plane
    (its inliers made outliers) the group's model stays refused: eagerly a RuntimeWarning
    naming the reason (return_info) or a ValueError."""
    f, one = _zoom_fn(), _one_search_fn()
    flagged, n_ok = [], 0
    for seed in range(10):
        x, xp, xt, xpt = _grouped_zoom_pair(seed)
        for kk in range(4):
            key = jax.random.key(100 * seed + kk)
            H, info = f(jnp.asarray(x), jnp.asarray(xp), key)
            ok = int(info.status) == hh.Status.OK
            assert not ok or _transfer_rms(H, xt, xpt) < 10 * 2.0, (seed, kk)
            n_ok += ok
            if (seed, kk) in ((0, 2), (3, 1), (4, 3), (6, 1), (7, 1)):
                assert ok, (seed, kk)
                (_, _, info1), group = one(jnp.asarray(x), jnp.asarray(xp), key)
                g = np.nonzero(np.asarray(group))[0]
                assert int(info1.status) == hh.Status.NO_CONSENSUS and len(g) >= 8, (seed, kk, g)
                assert np.all((g >= 15) & (g < 30)), (seed, kk, g)  # the planted group
                flagged.append((seed, kk))
    assert len(flagged) == 5, flagged  # the five that were OK, 32–116 σ off
    assert n_ok >= 36, n_ok  # measured 39 of 40
    msgs = []
    for seed in range(3):  # no plane: the group and uniform outliers
        x, xp, _, _ = _grouped_zoom_pair(seed, n_in=0)
        key = jax.random.key(seed)
        _, info = f(jnp.asarray(x), jnp.asarray(xp), key)
        if int(info.status) == hh.Status.NO_CONSENSUS and int(info.n_inliers) >= 10:
            with pytest.warns(RuntimeWarning, match="no consistent model") as rec:
                H, inl, info = hh.robust_homography(x, xp, key=key, return_info=True)
            assert int(info.status) == hh.Status.NO_CONSENSUS and np.all(np.isnan(np.asarray(H)))
            msgs += [str(w.message) for w in rec]
            with pytest.raises(ValueError, match="no consistent model"):
                hh.robust_homography(x, xp, key=key)
        assert int(info.status) != hh.Status.OK, seed
    assert any("do not determine it" in m for m in msgs), msgs
    x, xp, _, _ = _grouped_zoom_pair(0, n_in=0)
    key = jax.random.key(0)
    # the same scene translated and its matches reordered: the same verdict
    perm = np.random.default_rng(1).permutation(len(x))
    _, info2 = f(jnp.asarray(x[perm] + 5000.0), jnp.asarray(xp[perm] - 700.0), key)
    assert int(info2.status) != hh.Status.OK


def test_easy_pairs_not_flagged():
    """The checks of a model's inliers flag no good result on easy pairs (defaults): 20 pairs ×
    5 keys (zoom 1–1.5, 30 of 50 inliers, σ = 1 px): at most 1 % not OK (bound; measured 0 of
    800 in `experiments/robust/zoom_ok.py`, and 0 of the 310 good results of its hard grid),
    every OK result within 10 σ."""
    f = _zoom_fn()
    bad = 0
    for seed in range(20):
        r = np.random.default_rng([26, seed])
        zoom = r.uniform(1.0, 1.5)
        a = r.uniform(-0.3, 0.3)
        c, s = np.cos(a), np.sin(a)
        H = np.array([[1, 0, 320], [0, 1, 320], [0, 0, 1.0]]) @ np.array(
            [[c, -s, 0], [s, c, 0], [r.normal(scale=2e-4), r.normal(scale=2e-4), 1.0]]) @ np.diag(
            [1 / zoom, 1 / zoom, 1]) @ np.array([[1, 0, -320], [0, 1, -320], [0, 0, 1.0]])
        x = r.uniform(0, 640, (50, 2))
        y = np.c_[x, np.ones(50)] @ H.T
        xt, xpt = x[:30].copy(), y[:30, :2] / y[:30, 2:]
        xp = y[:, :2] / y[:, 2:] + r.normal(size=(50, 2))
        x = x + r.normal(size=(50, 2))
        x[30:], xp[30:] = r.uniform(0, 640, (20, 2)), r.uniform(0, 640, (20, 2))
        for kk in range(5):
            Hk, info = f(jnp.asarray(x), jnp.asarray(xp), jax.random.key(10 * seed + kk))
            if int(info.status) != hh.Status.OK:
                bad += 1
            else:
                assert _transfer_rms(Hk, xt, xpt) < 10.0, (seed, kk)
    assert bad <= 1, bad


def test_inlier_determination_kernels_against_numpy():
    """`_within_noise_of_a_line` (smallest scatter eigenvalue against χ²_{k−2}(0.999)) and
    `_largest_cluster` (pairwise counts in blocks) against direct numpy/scipy references;
    both invariant to reordering and translation of the points."""
    from scipy import stats

    nu = np.arange(3.0, 200.0)
    approx = np.asarray(_robust_kernels._chi2_quantile(jnp.asarray(nu), _robust_kernels._COLLINEAR_Z))
    assert np.max(np.abs(approx / stats.chi2.ppf(0.999, nu) - 1)) < 0.02
    assert np.max(np.abs(approx[5:] / stats.chi2.ppf(0.999, nu[5:]) - 1)) < 0.008  # ν ≥ 8
    assert np.max(np.abs(approx[10:] / stats.chi2.ppf(0.999, nu[10:]) - 1)) < 0.005  # ν ≥ 13
    rng = np.random.default_rng(5)
    n = 150  # not a multiple of the block
    for trial in range(6):
        p = rng.uniform(-1, 1, (n, 2))
        if trial % 2:  # a line with noise, or a tight group
            t = rng.uniform(-1, 1, n)
            p = np.c_[t, 0.3 * t] + 0.01 * rng.normal(size=(n, 2))
        p[:40] = p[40] + 0.02 * rng.normal(size=(40, 2))
        inl = rng.uniform(size=n) < 0.7
        s2 = 1e-4
        q = p[inl] - p[inl].mean(0)
        lam = np.linalg.eigvalsh(q.T @ q)[0]
        ref = lam < s2 * stats.chi2.ppf(0.999, inl.sum() - 2)
        r2 = 0.05**2
        d2 = np.sum((p[inl][:, None] - p[inl][None]) ** 2, axis=-1)
        cnt = int(np.max(np.sum(d2 < r2, axis=1)))
        perm = rng.permutation(n)
        for pp, ii in ((p, inl), (p[perm] + 3.0, inl[perm])):
            got = bool(_robust_kernels._within_noise_of_a_line(jnp.asarray(pp), jnp.asarray(ii), s2))
            assert got == ref, trial
            c, others = _robust_kernels._largest_cluster(jnp.asarray(pp), jnp.asarray(ii), r2)
            assert int(c) == cnt, trial
            # the others: selected points within r2 of a selected centre that has `cnt` of them
            o = np.asarray(others)
            assert o.sum() == cnt - 1 and not np.any(o & ~ii), trial
            centres = [j for j in np.nonzero(ii)[0] if ~o[j] and np.all(np.sum((pp[o] - pp[j]) ** 2, 1) < r2)
                       and np.sum(ii & (np.sum((pp - pp[j]) ** 2, 1) < r2)) == cnt]
            assert centres, trial
