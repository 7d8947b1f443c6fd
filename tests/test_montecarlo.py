"""Tests of the Monte Carlo engine `hetero_h.montecarlo` (float64 via conftest)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hetero_h
from hetero_h import _mc_chunk
from hetero_h import montecarlo as mc
from hetero_h._mc_result import StreamingMoments

SIGMA = 1.0


def _scene(n=12, seed=0, size=640.0):
    """A random homography and n noise-free matches uniform over a size-px image."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(0, size, (n, 2))
    H = np.array([[1.0, 0.05, 12.0], [-0.03, 0.97, -7.0], [1.5e-4, -8e-5, 1.0]])
    H = H + rng.normal(scale=1e-3, size=(3, 3)) * np.abs(H)
    y = np.c_[x, np.ones(n)] @ H.T
    H = H / np.linalg.norm(H)
    return H * np.sign(np.linalg.det(H)), x, y[:, :2] / y[:, 2:]


H_TRUE, X, XP = _scene()
H_VEC = H_TRUE.reshape(9)


def est_ndlt(x, xp):
    return hetero_h.normalized_dlt(x, xp).reshape(9)


def est_cheap(x, xp):
    """A cheap nonlinear estimator (fast to compile): a few point statistics."""
    return jnp.concatenate([jnp.mean(x, 0), jnp.std(xp, 0), jnp.mean(x * xp, 0) / 1e3])


def _check_moments(r, S, ref=None):
    scale = np.abs(S).max()
    np.testing.assert_allclose(r.mean, S.mean(0), rtol=0, atol=1e-10 * scale)
    C = np.cov(S.T)
    np.testing.assert_allclose(r.cov, C, rtol=1e-10, atol=1e-10 * np.abs(C).max())
    D = S - S.mean(0)
    m3 = (D**2).T @ D / len(S)
    m4 = (D**2).T @ D**2 / len(S)
    np.testing.assert_allclose(r.m3, m3, rtol=1e-8, atol=1e-10 * np.abs(m3).max())
    np.testing.assert_allclose(r.m4, m4, rtol=1e-8, atol=1e-10 * np.abs(m4).max())
    q = np.sum(D**2, axis=1)
    assert r.se_trace() == pytest.approx(np.sqrt(q.var() / len(S)), rel=1e-8)
    se_c = np.sqrt((D[:, :, None] ** 2 * D[:, None, :] ** 2).mean(0) - (D.T @ D / len(S)) ** 2)
    np.testing.assert_allclose(r.se_cov(), se_c / np.sqrt(len(S)), rtol=1e-7)
    if ref is not None:
        E = S - ref
        mse = E.T @ E / len(S)
        np.testing.assert_allclose(r.mse, mse, rtol=1e-10, atol=1e-10 * np.abs(mse).max())
        qe = np.sum(E**2, axis=1)
        assert r.mse_trace == pytest.approx(qe.mean(), rel=1e-10)
        assert r.se_mse_trace() == pytest.approx(np.sqrt(qe.var() / len(S)), rel=1e-7)


def test_moments_equal_numpy_on_stored_samples():
    r = mc.run(est_ndlt, X, XP, mc.iid(SIGMA), trials=500, key=jax.random.key(1), chunk_size=64,
               store_samples=True, reference=H_VEC, progress=False)
    assert (r.n, r.n_failed, r.trials, r.complete) == (500, 0, 500, True)
    assert r.samples.shape == (500, 9)
    _check_moments(r, r.samples, H_VEC)
    np.testing.assert_allclose(r.se_mean(), np.sqrt(np.diag(np.cov(r.samples.T)) / 500), rtol=1e-10)
    np.testing.assert_allclose(r.bias, r.samples.mean(0) - H_VEC, atol=1e-12)
    assert r.unravel(jnp.asarray(r.mean)).shape == (9,)
    # a chunk of at most MAP_MAX_TRIALS trials runs the one-instance estimator trial by trial
    # (LAPACK), a larger one its vmap (the written-out batched solvers): the same trials to rounding
    small = mc.run(est_ndlt, X, XP, mc.iid(SIGMA), trials=20, key=jax.random.key(1),
                   chunk_size=_mc_chunk.MAP_MAX_TRIALS, store_samples=True, progress=False)
    np.testing.assert_allclose(small.samples, r.samples[:20], rtol=0, atol=1e-12)


def test_streaming_merge_is_exact_with_large_offsets():
    rng = np.random.default_rng(3)
    Y = rng.normal(size=(997, 3)) * [1.0, 1e-3, 10.0] + [1e4, -5.0, 3.0]
    Y[500:] += 0.5  # a shift between batches
    acc = StreamingMoments.empty(3)
    for i in range(0, len(Y), 100):
        B = Y[i : i + 100]
        D = B - B.mean(0)
        acc = acc.merge(StreamingMoments(len(B), B.mean(0), D.T @ D, (D**2).T @ D, (D**2).T @ D**2))
    D = Y - Y.mean(0)
    np.testing.assert_allclose(acc.mean, Y.mean(0), rtol=1e-14)
    np.testing.assert_allclose(acc.M2, D.T @ D, rtol=1e-11)
    np.testing.assert_allclose(acc.S3, (D**2).T @ D, rtol=1e-9, atol=1e-9 * np.abs((D**2).T @ D).max())
    np.testing.assert_allclose(acc.S4, (D**2).T @ D**2, rtol=1e-10)


def test_chunk_size_does_not_change_results():
    # est_cheap (nonlinear, fast to compile): one compilation per chunk shape is the point here,
    # and the engine's chunking, padding and merging do not depend on the estimator
    kw = dict(trials=150, key=jax.random.key(7), store_samples=True,
              reference=np.asarray(est_cheap(X, XP)), progress=False)
    rs = [mc.run(est_cheap, X, XP, mc.iid(SIGMA), chunk_size=c, **kw) for c in (7, 64, None)]
    for r in rs[1:]:
        # the noise is bit-identical; the estimator's own arithmetic may differ in the last bits
        # with the batch shape XLA compiles for
        np.testing.assert_allclose(r.samples, rs[0].samples, rtol=0, atol=1e-12)
        np.testing.assert_allclose(r.mean, rs[0].mean, rtol=0, atol=1e-12)
        np.testing.assert_allclose(r.cov, rs[0].cov, rtol=1e-9, atol=1e-14)
        np.testing.assert_allclose(r.mse, rs[0].mse, rtol=1e-9, atol=1e-14)
    noise_out = lambda x, xp: jnp.concatenate([x.reshape(-1), xp.reshape(-1)])  # noqa: E731
    ns = [mc.run(noise_out, X, XP, mc.iid(SIGMA), chunk_size=c, trials=40, key=jax.random.key(7),
                 store_samples=True, progress=False).samples for c in (7, 64, None)]
    assert np.array_equal(ns[0], ns[1]) and np.array_equal(ns[0], ns[2])


def test_same_key_same_result_and_trial_keys():
    kw = dict(trials=50, chunk_size=16, store_samples=True, progress=False)
    a = mc.run(est_cheap, X, XP, mc.iid(SIGMA), key=jax.random.key(5), **kw)
    b = mc.run(est_cheap, X, XP, mc.iid(SIGMA), key=jax.random.key(5), **kw)
    c = mc.run(est_cheap, X, XP, mc.iid(SIGMA), key=jax.random.key(6), **kw)
    assert np.array_equal(a.samples, b.samples) and np.array_equal(a.cov, b.cov)
    assert not np.allclose(a.samples, c.samples)
    # trial t uses fold_in(key, t); raw uint32 keys and int seeds work too
    t = 17
    xn, xpn = mc.iid(SIGMA)(jax.random.fold_in(jax.random.key(5), t), jnp.asarray(X), jnp.asarray(XP))
    np.testing.assert_allclose(a.samples[t], np.asarray(est_cheap(xn, xpn)), rtol=1e-13)
    d = mc.run(est_cheap, X, XP, mc.iid(SIGMA), key=5, **kw)
    assert np.array_equal(a.samples, d.samples)
    e = mc.run(est_cheap, X, XP, mc.iid(SIGMA), key=jax.random.PRNGKey(5), **kw)
    assert np.isfinite(e.samples).all()


def test_failures_are_counted_and_excluded():
    x0 = jnp.asarray(X)

    def flaky(x, xp):  # fails when the first noise coordinate is above 0.5 sigma
        y = est_cheap(x, xp)
        return jnp.where(x[0, 0] - x0[0, 0] > 0.5 * SIGMA, jnp.nan, y)

    key = jax.random.key(11)
    with pytest.warns(RuntimeWarning, match="non-finite"):
        r = mc.run(flaky, X, XP, mc.iid(SIGMA), trials=300, key=key, chunk_size=64,
                   store_samples=True, progress=False)
    e0 = np.array([float(mc.iid(SIGMA)(jax.random.fold_in(key, t), x0, jnp.asarray(XP))[0][0, 0]
                         - X[0, 0]) for t in range(300)])
    expected = np.flatnonzero(e0 > 0.5 * SIGMA)
    assert 0 < len(expected) < 300
    assert r.n_failed == len(expected) and r.n == 300 - len(expected) and r.trials == 300
    np.testing.assert_array_equal(r.failed, expected)
    good = np.isfinite(r.samples).all(axis=1)
    np.testing.assert_array_equal(np.flatnonzero(~good), expected)
    _check_moments(r, r.samples[good])


def test_all_failed_gives_nan_moments():
    with pytest.warns(RuntimeWarning):
        r = mc.run(lambda x, xp: jnp.full(3, jnp.nan), X, XP, mc.iid(SIGMA), trials=10,
                   key=jax.random.key(0), reference=np.zeros(3), progress=False)
    assert r.n == 0 and r.n_failed == 10 and np.isnan(r.mean).all() and np.isnan(r.cov).all()
    # every standard error agrees: NaN, never ZeroDivisionError
    assert np.isnan(r.se_mean()).all() and np.isnan(r.se_cov()).all()
    assert np.isnan(r.se_trace()) and np.isnan(r.se_mse_trace())
    assert r.summary() == "MCResult: 10 trials, 0 valid, 10 failed; 0 valid trials, no moments"
    assert repr(r).startswith("MCResult(n=0, n_failed=10, trials=10, d=3, trace=nan")


def test_repr_and_summary_print_the_values():
    r = mc.run(est_cheap, X, XP, mc.iid(SIGMA), trials=40, key=0, reference=np.zeros(6),
               progress=False)
    text = repr(r)
    assert text.startswith(f"MCResult(n=40, n_failed=0, trials=40, d=6, trace={r.trace:.6g}, "
                           f"se_trace={r.se_trace():.2g}, mse_trace={r.mse_trace:.6g}, ")
    assert "array" not in text and len(text) < 200
    assert r.summary() == (f"MCResult: 40 trials, 40 valid, 0 failed; tr(cov) = {r.trace:.6g} "
                           f"± {r.se_trace():.2g}; tr(MSE) = {r.mse_trace:.6g} "
                           f"± {r.se_mse_trace():.2g}")


def test_checkpoint_resume_equals_uninterrupted(tmp_path):
    kw = dict(trials=200, key=jax.random.key(3), chunk_size=64, store_samples=True,
              reference=H_VEC, progress=False)
    full = mc.run(est_ndlt, X, XP, mc.iid(SIGMA), **kw)
    ck = tmp_path / "mc.npz"
    part = mc.run(est_ndlt, X, XP, mc.iid(SIGMA), checkpoint=ck, max_chunks=2, **kw)
    assert not part.complete and part.trials == 128 and ck.exists()
    resumed = mc.run(est_ndlt, X, XP, mc.iid(SIGMA), checkpoint=ck, **kw)
    assert resumed.complete and resumed.trials == 200
    np.testing.assert_array_equal(resumed.samples, full.samples)
    for f in ("mean", "cov", "mse", "m3", "m4"):
        np.testing.assert_allclose(getattr(resumed, f), getattr(full, f), rtol=1e-12, atol=1e-16)
    # finished: returns from the file; a larger `trials` extends the same run
    again = mc.run(est_ndlt, X, XP, mc.iid(SIGMA), checkpoint=ck, **kw)
    np.testing.assert_array_equal(again.cov, resumed.cov)
    kw150 = {**kw, "trials": 300}
    ext = mc.run(est_ndlt, X, XP, mc.iid(SIGMA), checkpoint=ck, **kw150)
    full150 = mc.run(est_ndlt, X, XP, mc.iid(SIGMA), **kw150)
    np.testing.assert_array_equal(ext.samples, full150.samples)
    np.testing.assert_allclose(ext.cov, full150.cov, rtol=1e-12, atol=1e-16)
    # another configuration is refused, not overwritten
    with pytest.raises(ValueError, match="different Monte Carlo configuration"):
        mc.run(est_ndlt, X, XP, mc.iid(SIGMA), checkpoint=ck, **{**kw, "key": jax.random.key(4)})
    with pytest.raises(ValueError, match="more than trials"):
        mc.run(est_ndlt, X, XP, mc.iid(SIGMA), checkpoint=ck, **{**kw, "trials": 20})


def test_sign_alignment():
    def signless(x, xp):  # a homography vector near H_VEC with a random sign
        h = jnp.asarray(H_VEC) + 1e-4 * (x - X).reshape(-1)[:9]
        return jnp.where(x[1, 0] > X[1, 0], -h, h)

    r0 = mc.run(signless, X, XP, mc.iid(SIGMA), trials=64, key=jax.random.key(2),
                store_samples=True, reference=H_VEC, progress=False)
    r1 = mc.run(signless, X, XP, mc.iid(SIGMA), trials=64, key=jax.random.key(2),
                store_samples=True, reference=H_VEC, align_sign=True, progress=False)
    flipped = r0.samples @ H_VEC < 0
    assert flipped.any() and (r1.samples @ H_VEC > 0).all()
    np.testing.assert_allclose(np.abs(r1.samples), np.abs(r0.samples), rtol=0, atol=1e-15)
    # aligned: y − h = 1e-4 e[:9], so E‖y − h‖² = 9e-8 σ²; 4 standard errors (k = 4)
    assert abs(r1.mse_trace - 9e-8 * SIGMA**2) < 4 * r1.se_mse_trace()
    # not aligned: a flipped sample is 2h + δ away, ‖2h + δ‖² = 4 (1 + ⟨h, δ⟩) + ‖δ‖² with
    # |⟨h, δ⟩| ≤ ‖δ‖ ≤ 1e-4 ‖e[:9]‖ < 1e-3 (e < 3σ per coordinate)
    assert r0.mse_trace == pytest.approx(4 * flipped.mean(), rel=1e-3)
    with pytest.raises(ValueError, match="reference"):
        mc.run(signless, X, XP, mc.iid(SIGMA), trials=4, key=0, align_sign=True, progress=False)


def test_noise_models():
    out = lambda x, xp: jnp.concatenate([(x - X).reshape(-1), (xp - XP).reshape(-1)])  # noqa: E731
    r = mc.run(out, X, XP, mc.per_view(0.5, 2.0), trials=400, key=jax.random.key(9),
               store_samples=True, progress=False)
    _check_noise_samples(r, [0.5] * X.size + [2.0] * XP.size)
    with pytest.raises(ValueError, match="sigma must be finite and >= 0"):
        mc.iid(-1.0)


def _check_noise_samples(r, sigmas, k=5.0):
    """The samples are the noise: mean 0, covariance diag(σ²), each entry within k standard
    errors (k = 5: two-sided 6e-7 per entry, < 2e-3 over the ≤ 2304 entries tested here)."""
    s2 = np.asarray(sigmas) ** 2
    assert np.all(np.abs(r.mean) < k * r.se_mean())
    assert np.all(np.abs(r.cov - np.diag(s2)) < k * r.se_cov())
    # the pooled variance per view level, to k standard errors of its mean (zero-mean noise)
    for level in np.unique(s2):
        e2 = r.samples[:, s2 == level] ** 2
        assert abs(e2.mean() - level) < k * e2.std() / np.sqrt(e2.size)


def test_noise_on_a_pytree_of_point_sets():
    """Several planes: each leaf gets its own independent noise of the model's σ."""
    xs, xps = [X, X[:5] + 3.0], [XP, XP[:5]]
    noise = mc.per_view(0.5, 2.0)
    out = lambda x, xp: jnp.concatenate(  # noqa: E731
        [(a - b).reshape(-1) for a, b in zip([*x, *xp], [*xs, *xps], strict=True)])
    r = mc.run(out, xs, xps, noise, trials=400, key=jax.random.key(9), store_samples=True,
               progress=False)
    _check_noise_samples(r, [0.5] * (X.size + 10) + [2.0] * (XP.size + 10))
    # leaf k draws with fold_in(key, k): one trial by hand
    key = jax.random.fold_in(jax.random.key(9), 3)
    a = noise(jax.random.fold_in(key, 1), jnp.asarray(xs[1]), jnp.asarray(xps[1]))
    np.testing.assert_array_equal(r.samples[3, X.size : X.size + 10], np.asarray(a[0] - xs[1]).reshape(-1))


def test_noise_on_a_stack_of_point_sets():
    """A stack (S, n, 2) of scenes: every coordinate of every scene gets its own draw of the
    model's σ (a draw of shape (n, 4) broadcast over the stack would repeat it per scene, or fail)."""
    xs = np.stack([X[:4], X[:4] + 100.0, X[:4] - 50.0])  # 48 coordinates: 2304 covariance entries
    xps = np.stack([XP[:4], XP[:4], XP[:4] + 7.0])
    noise = mc.per_view(0.5, 2.0)
    r = mc.run(lambda a, b: jnp.concatenate([(a - xs).reshape(-1), (b - xps).reshape(-1)]), xs, xps, noise,
               trials=400, key=jax.random.key(4), store_samples=True, progress=False)
    _check_noise_samples(r, [0.5] * xs.size + [2.0] * xps.size)
    d = r.samples[:, : xs.size].reshape(400, 3, -1)
    assert np.abs(np.corrcoef(d[:, 0, 0], d[:, 1, 0])[0, 1]) < 4 / np.sqrt(400)  # scenes independent, k = 4


def _noise32(key, x, xp):
    """A plain-function noise model drawing in float32 whatever the dtype of the points."""
    e = jax.random.normal(key, (x.shape[0], 4), jnp.float32).astype(x.dtype)
    return x + SIGMA * e[:, :2], xp + SIGMA * e[:, 2:]


def test_float32():
    kw = dict(trials=64, key=jax.random.key(1), chunk_size=64, store_samples=True,
              reference=H_VEC, progress=False)
    r32 = mc.run(est_ndlt, X.astype(np.float32), XP.astype(np.float32), _noise32, **kw)
    r64 = mc.run(est_ndlt, X, XP, _noise32, **kw)
    assert r32.samples.dtype == np.float32 and r32.mean.dtype == np.float64
    # same noise draws; float32 rounding in the normalised solve (measured max 1.5e-5)
    np.testing.assert_allclose(r32.samples, r64.samples, rtol=0, atol=1e-4)
    # a chunk's sums are float32 (64 terms: error ≤ 64 eps32 of the largest), merged in float64
    S = r32.samples.astype(np.float64)
    eps = 64 * float(np.finfo(np.float32).eps)
    np.testing.assert_allclose(r32.mean, S.mean(0), rtol=0, atol=eps * np.abs(S).max())
    # |‖a‖² − ‖b‖²| ≤ ‖a − b‖ (‖a‖ + ‖b‖) per trial bounds the difference of the two MSEs
    a, b = S - H_VEC, r64.samples - H_VEC
    bound = np.mean(np.linalg.norm(a - b, axis=1) * (np.linalg.norm(a, axis=1) + np.linalg.norm(b, axis=1)))
    assert abs(r32.mse_trace - r64.mse_trace) <= bound + eps * r64.mse_trace


def test_pytree_output():
    """A dict-valued estimator gives the moments of its flat equivalent (same key, same draws),
    in the leaf order that `unravel` undoes, and they match the closed form: under i.i.d. noise
    σ the centroid of x is N(mean X, σ²/n I₂), the mean of all 2n coordinates of x' is
    N(mean X', σ²/(2n)), and the two are independent. Bounds: K = 4 standard errors of the MC
    estimate itself (`se_mean`, `se_cov`)."""
    K = 4.0
    n, trials = len(X), 512
    est_tree = lambda x, xp: {"c": jnp.mean(x, 0), "m": jnp.mean(xp)}  # noqa: E731
    est_flat = lambda x, xp: jnp.concatenate([jnp.mean(x, 0), jnp.mean(xp)[None]])  # noqa: E731
    r = mc.run(est_tree, X, XP, mc.iid(SIGMA), trials=trials, key=0, progress=False)
    f = mc.run(est_flat, X, XP, mc.iid(SIGMA), trials=trials, key=0, progress=False)
    assert r.n == f.n == trials and r.mean.shape == (3,) and r.cov.shape == (3, 3)
    np.testing.assert_allclose(r.mean, f.mean, rtol=0, atol=1e-12 * np.abs(f.mean).max())
    np.testing.assert_allclose(r.cov, f.cov, rtol=1e-10, atol=1e-15)
    out = r.unravel(jnp.asarray(r.mean))
    assert out["c"].shape == (2,) and out["m"].shape == ()
    se = r.unravel(jnp.asarray(r.se_mean()))
    truth = {"c": X.mean(0), "m": XP.mean()}
    for k in ("c", "m"):
        assert np.all(np.abs(np.asarray(out[k]) - truth[k]) < K * np.asarray(se[k])), k
    # the leaves differ in variance by a factor 2, so a swapped unravel order would fail here
    var = np.array([SIGMA**2 / n, SIGMA**2 / n, SIGMA**2 / (2 * n)])
    np.testing.assert_array_less(np.abs(r.cov - np.diag(var)), K * r.se_cov())
    np.testing.assert_allclose(np.asarray(r.unravel(jnp.asarray(np.diag(r.cov)))["m"]), var[2],
                               rtol=K * np.sqrt(2 / (trials - 1)))


def test_point_and_noise_errors_are_explained():
    run = lambda x, xp, noise: mc.run(est_cheap, x, xp, noise, trials=2, key=0, progress=False)  # noqa: E731
    with pytest.raises(ValueError, match=r"^x must have shape \(n, 2\), got \(2, 12\)"):
        run(X.T, XP, mc.iid(1.0))
    with pytest.raises(ValueError, match=r"^xp must have shape \(n, 2\), got \(12, 3\)"):
        run(X, np.c_[XP, np.ones(12)], mc.iid(1.0))
    with pytest.raises(ValueError, match="^x and xp must hold the same number of points, got 12 and 5"):
        run(X, XP[:5], mc.iid(1.0))
    with pytest.raises(TypeError, match="^x must have a floating-point dtype, got int64"):
        run(X.astype(np.int64), XP, mc.iid(1.0))
    with pytest.raises(ValueError, match=r"^xp contains NaN or Inf \(1 entries, first at index \[2, 1\]\)"):
        run(X, np.where(np.arange(24).reshape(12, 2) == 5, np.nan, XP), mc.iid(1.0))
    with pytest.raises(TypeError, match=r"got the number 0.5; for i.i.d. Gaussian noise of 0.5 px "
                                        r"use montecarlo.iid\(0.5\)"):
        run(X, XP, 0.5)
    with pytest.raises(TypeError, match="^noise must be a noise model .* got str"):
        run(X, XP, "iid")
    with pytest.raises(TypeError, match="^estimator must be a function"):
        mc.run(None, X, XP, mc.iid(1.0), trials=2, key=0, progress=False)
    # several planes: each leaf is validated and named by its path
    with pytest.raises(ValueError, match=r"^x\[1\] must have shape \(n, 2\), got \(2, 12\)"):
        run([X, X.T], [XP, XP], mc.iid(1.0))
    with pytest.raises(ValueError, match=r"^x\['b'\] and xp\['b'\] must hold the same number of points"):
        run({"a": X, "b": X}, {"a": XP, "b": XP[:4]}, mc.iid(1.0))
    with pytest.raises(ValueError, match="^x and xp must be two .* with the same structure"):
        run([X, X], [XP], mc.iid(1.0))


def test_argument_errors():
    with pytest.raises(ValueError, match="trials"):
        mc.run(est_cheap, X, XP, mc.iid(1.0), trials=0, key=0, progress=False)
    with pytest.raises(ValueError, match="chunk_size"):
        mc.run(est_cheap, X, XP, mc.iid(1.0), trials=5, key=0, chunk_size=0, progress=False)
    with pytest.raises(ValueError, match="output size"):
        mc.run(est_cheap, X, XP, mc.iid(1.0), trials=5, key=0, reference=np.zeros(9),
               progress=False)
    with pytest.raises(TypeError, match="floating"):
        mc.run(lambda x, xp: jnp.zeros(2, jnp.int32), X, XP, mc.iid(1.0), trials=5, key=0,
               progress=False)
