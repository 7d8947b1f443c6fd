"""Eager calls run one compiled program per shape bucket (`hetero_h._eager`): the answer equals
the traced (unpadded) call, errors stay those of the eager route, and a session over many point
counts compiles a handful of programs."""

import logging
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _scenes import scene

import hetero_h as hh
from hetero_h import _eager
from hetero_h.compile_cache import cache_dir, enable_compilation_cache


def _outlier_pair(n, frac=0.3, seed=0):
    H0, x, xp = scene(np.random.default_rng(seed), n, sigma=1.0, perspective=True)
    k = int(frac * n)
    xp = np.array(xp)
    xp[:k] = np.random.default_rng(seed + 1).uniform(0, 640, (k, 2))
    return x, xp


def test_buckets():
    assert [_eager.bucket(n) for n in (1, 5, 63, 64, 65, 128, 129, 500, 1025)] == [64, 64, 64, 64, 128, 128, 256, 512, 2048]
    # 12 counts from 20 to 500 fall in 4 buckets (the compile budget of issue 24)
    assert len({_eager.bucket(n) for n in (20, 27, 35, 48, 64, 90, 120, 170, 230, 310, 400, 500)}) == 4


def test_fit_eager_equals_traced_unpadded():
    """The eager call pads n = 37 to 64 points (masked); jit(fit) runs unpadded: equal to 1e-12,
    with the degrees of freedom of the 37 real points."""
    _, x, xp = scene(np.random.default_rng(3), 37, sigma=1.0, perspective=True)
    fe = hh.fit(x, xp)
    ft = jax.jit(hh.fit)(jnp.asarray(x), jnp.asarray(xp))
    assert fe.Xi.shape == ft.Xi.shape == (9, 4 * 37) and fe.point_cov.shape == (37, 4, 4)
    scale = float(jnp.abs(ft.cov).max())
    np.testing.assert_allclose(fe.H, ft.H, rtol=0, atol=1e-12)
    np.testing.assert_allclose(fe.cov, ft.cov, rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(fe.Xi, ft.Xi, rtol=0, atol=1e-12 * float(jnp.abs(ft.Xi).max()))
    np.testing.assert_allclose(fe.noise_level.sigma, ft.noise_level.sigma, rtol=1e-12)
    assert int(fe.noise_level.dof) == int(ft.noise_level.dof) == 2 * 37 - 8
    # the transfer covariance (uses Xn and point_cov of the cut Fit)
    q = np.array([[100.0, 200.0], [500.0, 50.0]])
    np.testing.assert_allclose(fe.transfer_covariance(q), ft.transfer_covariance(q), rtol=1e-10)


def test_device_cut_equals_host_cut(monkeypatch):
    """After `JIT_CUT_AFTER` calls at one point count the cut runs as one jitted program: the
    same arrays (bit for bit), still `jax.Array`s, as the host copies of the first calls."""
    _, x, xp = scene(np.random.default_rng(3), 37, sigma=1.0, perspective=True)
    monkeypatch.setattr(_eager, "JIT_CUT_AFTER", 1)
    host, device = hh.fit(x, xp), hh.fit(x, xp)
    for name in ("Xi", "Xn", "point_cov"):
        a, b = getattr(host, name), getattr(device, name)
        assert isinstance(b, jax.Array) and b.shape == a.shape
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    plan = next(v for k, v in _eager._cut_index.items() if k[1] is sys.modules["hetero_h.fit"]._fit_point_leaves)
    assert plan[2]._cache_size() >= 1  # the jitted cut did run


def test_fit_eager_with_mask_and_point_cov_equals_traced():
    _, x, xp = scene(np.random.default_rng(4), 30, sigma=1.0, perspective=True)
    mask = np.ones(30, bool)
    mask[[3, 17]] = False
    x = np.array(x)
    x[3] = np.nan  # masked padding may hold anything
    Pi = np.broadcast_to(np.diag([1.0, 1.0, 4.0, 4.0]), (30, 4, 4)).copy()
    fe = hh.fit(x, xp, mask=mask, point_cov=Pi)
    ft = jax.jit(lambda a, b, m, P: hh.fit(a, b, mask=m, point_cov=P))(x, xp, mask, Pi)
    np.testing.assert_allclose(fe.cov, ft.cov, rtol=0, atol=1e-12 * float(jnp.abs(ft.cov).max()))
    np.testing.assert_allclose(fe.Xi, ft.Xi, rtol=0, atol=1e-12 * float(jnp.abs(ft.Xi).max()))


def test_eager_errors_are_the_eager_route_s():
    """A non-OK compiled result is recomputed eagerly: the same ValueError as before."""
    _, x, xp = scene(np.random.default_rng(5), 20, sigma=1.0)
    bad = np.array(x)
    bad[4] = np.nan
    with pytest.raises(ValueError, match=r"x contains NaN or Inf \(2 entries, first at index \[4, 0\]\)"):
        hh.fit(bad, xp)
    col = np.c_[np.linspace(0, 100, 20), np.linspace(0, 50, 20)]
    with pytest.raises(ValueError, match="collinear"):
        hh.normalized_dlt(col, xp)
    with pytest.raises(ValueError, match="view_ratio must be finite and > 0"):
        hh.fit(x, xp, view_ratio=-1.0)
    with pytest.raises(ValueError, match="sigma must be finite and > 0"):
        hh.fit(x, xp, sigma=jnp.asarray(-1.0))


def test_checks_of_a_known_signature_overlap_the_program_and_still_raise():
    """A signature that passed its checks dispatches the program before checking (`_eager`):
    bad values of that same signature still raise the checks' errors, and a later good call
    is unaffected. A new signature checks first: bad input raises before any compilation."""
    _, x, xp = scene(np.random.default_rng(8), 700, sigma=1.0, perspective=True)  # bucket 1024
    bad = np.array(x)
    bad[9] = np.inf
    hh.fit(x[:50], xp[:50])  # the default program exists (bucket 64), so its cache size is watched
    programs_before = dict(hh.fit.programs)
    sizes = {k: p._cache_size() for k, p in programs_before.items()}
    with pytest.raises(ValueError, match=r"x contains NaN or Inf \(2 entries, first at index \[9, 0\]\)"):
        hh.fit(bad, xp)  # the first call of this bucket: no program compiled for it
    x4, xp4 = (np.r_[a[:4], np.repeat(a[3:4], 696, 0)] for a in (np.asarray(x), np.asarray(xp)))
    with pytest.raises(ValueError, match=r"4 distinct matches \(700 given"):
        hh.fit(x4, xp4)  # fewer than 5 distinct: said by the host checks, not after an op-by-op fit
    assert {k: p._cache_size() for k, p in hh.fit.programs.items() if k in sizes} == sizes and sizes
    good = hh.fit(x, xp)
    for _ in range(2):  # now a known signature: the checks run after the dispatch
        with pytest.raises(ValueError, match=r"x contains NaN or Inf \(2 entries, first at index \[9, 0\]\)"):
            hh.fit(bad, xp)
        with pytest.warns(UserWarning, match="1 of the 700 matches are exact duplicates"):
            dup = np.array(x)
            dup[5], dup_p = dup[4], np.array(xp)
            dup_p[5] = dup_p[4]
            hh.fit(dup, dup_p)
    again = hh.fit(x, xp)
    np.testing.assert_array_equal(again.H, good.H)
    np.testing.assert_array_equal(again.cov, good.cov)


def test_one_program_per_bucket():
    """Point counts 20–60 share the bucket of 64: at most one more compiled fit (eager calls)."""
    _, x, xp = scene(np.random.default_rng(1), 50, sigma=1.0)
    hh.fit(x, xp)
    program = hh.fit.programs[()]  # the default settings' jitted program
    before = program._cache_size()
    for n in (20, 33, 47, 60):
        _, x, xp = scene(np.random.default_rng(n), n, sigma=1.0)
        f = hh.fit(x, xp)
        assert f.Xi.shape == (9, 4 * n) and int(f.noise_level.dof) == 2 * n - 8
    assert program._cache_size() == before


def test_every_throw_runs_one_program():
    """`throw=None`, `False` and `True` run the same compiled program (`_eager`): no program
    keyed on `throw`, no second compilation of the bucket, and each still means what
    `hetero_h.status` says (a non-OK result: NaN and the status with False, an error with
    True, through the eager route)."""
    _, x, xp = scene(np.random.default_rng(1), 50, sigma=1.0)
    ref = hh.fit(x, xp)
    program = hh.fit.programs[()]
    before = program._cache_size()
    for throw in (False, True):
        f = hh.fit(x, xp, throw=throw)
        np.testing.assert_array_equal(f.cov, ref.cov)
    assert program._cache_size() == before
    assert not any(isinstance(dict(k).get("throw"), bool) for k in hh.fit.programs)  # (0 is refused)
    bad = np.array(x)
    bad[4] = bad[3]  # 49 distinct: fine; now make 4 of 5 kept points distinct only
    mask = np.zeros(50, bool)
    mask[:6] = True
    bad[5], xp5 = bad[3], np.array(xp)
    xp5[4], xp5[5] = xp5[3], xp5[3]
    f = hh.fit(bad, xp5, mask=mask, throw=False)  # 4 distinct of 6 kept: DEGENERATE, no error
    assert int(f.info.status) == hh.Status.DEGENERATE and np.all(np.isnan(np.asarray(f.H)))
    with pytest.raises(ValueError, match="4 distinct matches"):
        hh.fit(bad, xp5, mask=mask, throw=True)
    assert program._cache_size() == before


class _Compiles(logging.Handler):
    """Counts the programs JAX compiles while attached (`jax_log_compiles`)."""

    def __init__(self):
        super().__init__()
        self.names = []

    def emit(self, record):
        if record.getMessage().startswith("Compiling "):
            self.names.append(record.getMessage().split()[1])

    def __enter__(self):
        self._was = jax.config.jax_log_compiles
        logging.getLogger("jax").addHandler(self)
        jax.config.update("jax_log_compiles", True)
        return self

    def __exit__(self, *exc):
        jax.config.update("jax_log_compiles", self._was)
        logging.getLogger("jax").removeHandler(self)


def test_a_new_point_count_of_a_seen_bucket_compiles_nothing():
    """Padding and the cut back to n compile no program per n: not the entry's (one per bucket),
    and not a staging copy of each cut leaf (`jnp.asarray` compiles one per new shape; 2–4 per
    call, 20–50 ms, before)."""
    x, xp = _outlier_pair(64, seed=11)
    hh.fit(x[15:], xp[15:])
    hh.robust_homography(x, xp, key=jax.random.key(0), return_info=True)
    with _Compiles() as c:
        for n in (41, 57):
            f = hh.fit(x[:n][15:], xp[:n][15:])
            H, inl, info = hh.robust_homography(x[:n], xp[:n], key=jax.random.key(0), return_info=True)
            assert f.Xi.shape == (9, 4 * (n - 15)) and inl.shape == (n,) and info.fit.Xi.shape == (9, 4 * n)
    assert c.names == []


@pytest.mark.parametrize("name", ["fit", "normalized_dlt", "dlt"])
def test_throw_false_and_none_trace_to_one_program(name):
    """What lets every `throw` share one eager program: traced, `throw=False` and the default
    lower to the same program (a traced body that depended on `throw=False` would need its own)."""
    import functools

    body = getattr(hh, name).__wrapped_eager__
    x = np.random.default_rng(0).uniform(0, 500, (20, 2))
    text = {t: jax.jit(functools.partial(body, throw=t)).lower(x, x + 3.0).as_text() for t in (None, False)}
    assert text[None] == text[False]


def test_robust_eager_equals_traced_unpadded():
    """robust_homography eagerly (padded to 64; with and without its info) equals the traced
    unpadded call: H to 1e-12, the same inliers."""
    x, xp = _outlier_pair(45)
    key = jax.random.key(2)
    He, inl_e, info_e = hh.robust_homography(x, xp, key=key, return_info=True)
    He2, inl_e2 = hh.robust_homography(x, xp, key=key)
    Ht, inl_t, info_t = jax.jit(lambda a, b: hh.robust_homography(a, b, key=key, return_info=True))(x, xp)
    assert int(info_e.status) == int(info_t.status) == hh.Status.OK
    np.testing.assert_allclose(He, Ht, rtol=0, atol=1e-12)
    np.testing.assert_allclose(He2, Ht, rtol=0, atol=1e-12)
    assert inl_e.shape == (45,) and np.array_equal(inl_e, inl_t) and np.array_equal(inl_e2, inl_t)
    assert int(info_e.n_inliers) == int(info_t.n_inliers)
    np.testing.assert_allclose(info_e.fit.cov, info_t.fit.cov, rtol=0, atol=1e-12 * float(jnp.abs(info_t.fit.cov).max()))


def test_robust_default_min_inliers_counts_kept_points():
    """Padding to 256 points (mask) no longer raises the consensus bound: 14 real matches with
    12 inliers are accepted as unpadded (before: max(10, ⌈0.05·256⌉) = 13 > 12)."""
    x, xp = _outlier_pair(14, frac=2 / 14, seed=7)
    key = jax.random.key(0)
    H0, inl0, info0 = hh.robust_homography(x, xp, key=key, return_info=True)  # bucket 64
    pad = 256 - 14
    xpad = np.r_[x, np.full((pad, 2), np.nan)]
    xppad = np.r_[xp, np.full((pad, 2), np.nan)]
    mask = np.r_[np.ones(14, bool), np.zeros(pad, bool)]
    H1, inl1, info1 = hh.robust_homography(xpad, xppad, key=key, mask=mask, return_info=True)  # bucket 256
    assert int(info0.status) == int(info1.status) == hh.Status.OK
    assert int(info1.n_inliers) == int(info0.n_inliers) >= 12
    assert np.array_equal(inl1[:14], inl0) and not inl1[14:].any()
    np.testing.assert_allclose(H1, H0, rtol=0, atol=1e-12)


def test_compilation_cache_folder(tmp_path, monkeypatch):
    monkeypatch.setenv("HETERO_H_CACHE", "off")
    assert cache_dir() is None and enable_compilation_cache() is None
    monkeypatch.setenv("HETERO_H_CACHE", str(tmp_path / "c"))
    assert cache_dir() == tmp_path / "c"
    monkeypatch.delenv("HETERO_H_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_dir() == tmp_path / "xdg" / "hetero_h" / "jax"
