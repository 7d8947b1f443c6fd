"""Isotropic normalisation (eq. 12 with the `l` of §5.2.1)."""

import jax
import numpy as np
import pytest
from _scenes import apply_h, near_collinear, points, similarity

from hetero_h import normalization_inverse, normalization_transform
from hetero_h.normalization import centroid_and_scale, normalize_points

CASES = {
    "image": lambda rng: points(rng, 10, "image"),
    "patch": lambda rng: points(rng, 10, "patch"),
    "collinear": lambda rng: near_collinear(rng, 10, 0.0),  # valid: T needs spread only
    "two points": lambda rng: rng.uniform(0, 640, (2, 2)),
    "far offset": lambda rng: 1e6 + rng.uniform(0, 1, (10, 2)),
}


@pytest.mark.parametrize("case", list(CASES))
def test_centroid_zero_and_rms_distance_sqrt2(case):
    for seed in range(3):
        x = CASES[case](np.random.default_rng([seed, len(case)]))
        T = np.asarray(normalization_transform(x))
        y = apply_h(T, x)
        scale = max(1.0, np.abs(x).max() / np.ptp(x))  # rounding relative to the offset
        np.testing.assert_allclose(y.mean(axis=0), 0.0, atol=1e-13 * scale)
        rms = np.sqrt(np.mean(np.sum(y**2, axis=1)))
        assert abs(rms - np.sqrt(2)) <= 1e-13 * scale
        # the RMS (SPEC §2), not the mean distance, is √2 (they differ for generic points)
        if case in ("image", "patch"):
            assert abs(np.mean(np.linalg.norm(y, axis=1)) - np.sqrt(2)) > 1e-3
        assert T[0, 0] == T[1, 1] and T[0, 1] == T[1, 0] == 0 and (T[2] == [0, 0, 1]).all()


@pytest.mark.parametrize("case", list(CASES))
def test_closed_form_inverse_is_exact(case):
    x = CASES[case](np.random.default_rng(1))
    T = np.asarray(normalization_transform(x))
    Ti = np.asarray(normalization_inverse(x))
    np.testing.assert_allclose(T @ Ti, np.eye(3), rtol=0, atol=1e-15 * max(1.0, np.abs(Ti).max()))
    np.testing.assert_allclose(Ti @ T, np.eye(3), rtol=0, atol=1e-15 * max(1.0, np.abs(Ti).max()))
    np.testing.assert_allclose(Ti, np.linalg.inv(T), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("case", list(CASES))
def test_normalize_points_equals_T_applied(case):
    x = CASES[case](np.random.default_rng(2))
    T = np.asarray(normalization_transform(x))
    # Applying T as a matrix cancels c/l against x/l: rounding grows with offset / spread.
    scale = max(1.0, np.abs(x).max() / np.ptp(x))
    np.testing.assert_allclose(normalize_points(x), apply_h(T, x), rtol=0, atol=1e-13 * scale)


def test_formula_of_l():
    rng = np.random.default_rng(3)
    x = rng.uniform(0, 640, (10, 2))
    c, l = centroid_and_scale(x)
    np.testing.assert_allclose(c, x.mean(axis=0), rtol=1e-15)
    np.testing.assert_allclose(l, np.sqrt(np.sum((x - x.mean(axis=0)) ** 2) / (2 * 10)), rtol=1e-15)


def test_similarity_invariance_up_to_rotation():
    """Normalising S x gives the normalised points of x rotated (and reflected) by S's linear
    part: the scale and translation of S disappear. This is why the normalised DLT is similarity
    covariant."""
    rng = np.random.default_rng(4)
    for reflect in (False, True):
        x = points(rng, 10, "image")
        S = similarity(rng, reflect=reflect)
        Q = S[:2, :2] / np.sqrt(abs(np.linalg.det(S[:2, :2])))
        np.testing.assert_allclose(normalize_points(apply_h(S, x)), np.asarray(normalize_points(x)) @ Q.T, atol=1e-12)


def test_jit_and_vmap():
    rng = np.random.default_rng(5)
    X = rng.uniform(0, 640, (4, 10, 2))
    Tb = jax.jit(jax.vmap(normalization_transform))(X)
    Tib = jax.jit(jax.vmap(normalization_inverse))(X)
    for x, T, Ti in zip(X, Tb, Tib, strict=True):
        np.testing.assert_allclose(T, normalization_transform(x), atol=1e-15)
        np.testing.assert_allclose(Ti, normalization_inverse(x), atol=1e-12)


def test_jaxpr_has_no_matrix_inverse():
    """SPEC §3: `jnp.linalg.inv` hung inside large jit(vmap); the inverse is closed-form."""
    x = np.random.default_rng(6).uniform(0, 640, (10, 2))
    for f in (normalization_transform, normalization_inverse):
        jaxpr = str(jax.make_jaxpr(f)(x))
        assert " lu" not in jaxpr and "triangular_solve" not in jaxpr


# --------------------------------------------------------------------------------------------
# normalization.Frame: the one home of a Hartley frame

def _frame_scene(seed=3, n=12, offset=0.0):
    rng = np.random.default_rng(seed)
    x = offset + rng.uniform(0, 640, (n, 2))
    xp = offset + rng.uniform(0, 480, (n, 2)) * 1.3
    return x, xp


@pytest.mark.parametrize("offset", [0.0, 1e4])
def test_frame_inverses_are_exact(offset):
    import jax.numpy as jnp

    from hetero_h.normalization import Frame

    x, xp = _frame_scene(offset=offset)
    f = Frame.of(jnp.asarray(x), jnp.asarray(xp))
    for A, B in ((f.T, f.Ti), (f.Tp, f.Tpi)):
        np.testing.assert_allclose(np.asarray(A) @ np.asarray(B), np.eye(3), atol=1e-12)
        np.testing.assert_allclose(np.asarray(B) @ np.asarray(A), np.eye(3), atol=1e-12 * max(1.0, offset))
    np.testing.assert_allclose(f.T, normalization_transform(x), atol=1e-15)
    np.testing.assert_allclose(f.Tpi, normalization_inverse(xp), atol=1e-15 * max(1.0, offset))
    (c, l), (cp, lp) = f  # unpacks as the two views
    np.testing.assert_array_equal(np.asarray(c), np.asarray(f.c))
    g = f.swapped()
    assert float(g.l) == float(f.lp) and float(g.lp) == float(f.l)


def test_frame_maps_H_and_Xi_both_ways():
    import jax.numpy as jnp

    from hetero_h.normalization import Frame

    x, xp = _frame_scene()
    f = Frame.of(jnp.asarray(x), jnp.asarray(xp))
    H = jnp.asarray([[1.1, 0.1, 20.0], [-0.05, 0.9, -7.0], [1e-4, -2e-4, 1.0]])
    Hn = f.to_normalized(H)
    np.testing.assert_allclose(Hn, np.asarray(f.Tp) @ np.asarray(H) @ np.asarray(f.Ti), rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(f.to_pixels(Hn), H, rtol=1e-12, atol=1e-12)
    Xi = jnp.asarray(np.random.default_rng(1).normal(size=(9, 20)))
    np.testing.assert_allclose(f.xi_to_pixels(f.xi_to_normalized(Xi)), Xi, atol=1e-10)
    np.testing.assert_allclose(f.xi_to_normalized(Xi), f.normalized_map() @ Xi, atol=1e-12)


def test_frame_covariance_map_is_the_jacobian_of_the_H_map():
    import jax
    import jax.numpy as jnp

    from hetero_h.normalization import Frame

    x, xp = _frame_scene(offset=100.0)
    f = Frame.of(jnp.asarray(x), jnp.asarray(xp))
    Hn = jnp.asarray(np.random.default_rng(2).normal(size=(3, 3)))
    K = jax.jacfwd(lambda h: f.to_pixels(h.reshape(3, 3)).reshape(9))(Hn.reshape(9))
    np.testing.assert_allclose(f.pixel_map(), K, rtol=1e-13, atol=1e-13 * float(jnp.abs(K).max()))
    Kn = jax.jacfwd(lambda h: f.to_normalized(h.reshape(3, 3)).reshape(9))(Hn.reshape(9))
    np.testing.assert_allclose(f.normalized_map(), Kn, rtol=1e-13, atol=1e-13 * float(jnp.abs(Kn).max()))
    A = np.random.default_rng(4).normal(size=(9, 9))
    C = jnp.asarray(A @ A.T)
    np.testing.assert_allclose(f.cov_to_pixels(C), K @ C @ K.T, rtol=1e-12, atol=1e-12 * float(jnp.abs(K @ C @ K.T).max()))
    np.testing.assert_allclose(f.cov_to_normalized(f.cov_to_pixels(C)), C, rtol=1e-9, atol=1e-9)


def test_frame_ignores_masked_points_and_batches():
    import jax
    import jax.numpy as jnp

    from hetero_h.normalization import Frame

    x, xp = _frame_scene(n=16)
    mask = np.arange(16) < 11
    xj, xpj = x.copy(), xp.copy()
    xj[~mask], xpj[~mask] = np.nan, 1e9  # padding: anything
    f = Frame.of(jnp.asarray(xj), jnp.asarray(xpj), jnp.asarray(mask))
    g = Frame.of(jnp.asarray(x[mask]), jnp.asarray(xp[mask]))
    for a, b in zip(jax.tree.leaves(f), jax.tree.leaves(g), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-14, atol=1e-12)
    Tb = jax.vmap(lambda a, b: Frame.of(a, b).T)(jnp.stack([x, x + 5.0]), jnp.stack([xp, xp]))
    np.testing.assert_allclose(Tb[1], normalization_transform(x + 5.0), atol=1e-15)
