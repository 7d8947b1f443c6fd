"""`_nullspace.null_vector`: the smallest right singular vector and its exact custom JVP."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hetero_h._nullspace import null_vector, null_vector_and_singular_values


def aligned(v, ref):
    """`v` with the sign that makes it point like `ref` (the null vector's sign is arbitrary)."""
    v = np.asarray(v)
    return v if v @ np.asarray(ref) >= 0 else -v


def fd_tangent(A, dA, h):
    v0 = np.asarray(null_vector(A))
    vp = aligned(null_vector(A + h * dA), v0)
    vm = aligned(null_vector(A - h * dA), v0)
    return (vp - vm) / (2 * h)


def with_null_vector(rng, m, k):
    """A random (m, k) matrix with an exact null vector (zero residual) and s_{k-1} > 0."""
    B = rng.normal(size=(m, k))
    v = rng.normal(size=k)
    v /= np.linalg.norm(v)
    return B - np.outer(B @ v, v), v


_jvp_both = jax.jit(lambda A, dA: jax.jvp(null_vector_and_singular_values, (A,), (dA,)))


def jvp(A, dA):
    (v, _), (t, _) = _jvp_both(A, dA)
    return v, t


jacfwd = jax.jit(jax.jacfwd(null_vector))
jacrev = jax.jit(jax.jacrev(null_vector))


@pytest.mark.parametrize(("m", "k"), [(20, 9), (9, 9), (8, 9), (3, 4)])
def test_tangent_matches_finite_differences_at_nonzero_residual(m, k):
    rng = np.random.default_rng([m, k])
    for _ in range(5):
        A = rng.normal(size=(m, k))  # m = k − 1: an exact, unique null vector
        dA = rng.normal(size=(m, k))
        v, t = jvp(A, dA)
        t = np.asarray(t)
        assert abs(np.linalg.norm(v) - 1) <= 1e-14
        assert abs(np.asarray(v) @ t) <= 1e-12 * np.linalg.norm(t)  # tangent ⟂ v
        np.testing.assert_allclose(t, fd_tangent(A, dA, 1e-6), rtol=0, atol=1e-7 * np.linalg.norm(t))


@pytest.mark.parametrize(("m", "k"), [(20, 9), (8, 9), (3, 4)])
def test_tangent_equals_eq16_at_zero_residual(m, k):
    """At zero residual the exact tangent is the report's eq. 16, −A⁺ ΔA v."""
    rng = np.random.default_rng([m, k, 1])
    for _ in range(5):
        A, v_true = with_null_vector(rng, m, k)
        dA = rng.normal(size=(m, k))
        v, t = jvp(A, dA)
        assert abs(abs(np.asarray(v) @ v_true) - 1) <= 1e-12
        eq16 = -np.linalg.pinv(A) @ dA @ np.asarray(v)
        np.testing.assert_allclose(t, eq16, rtol=0, atol=1e-10 * np.linalg.norm(eq16))
        np.testing.assert_allclose(t, fd_tangent(A, dA, 1e-6), rtol=0, atol=1e-7 * np.linalg.norm(t))


def test_fewer_rows_than_columns():
    """The 8×9 matrix of four points: the thin SVD would lose the null vector; here it is found,
    the singular values are padded with a zero, and the tangent is finite."""
    rng = np.random.default_rng(3)
    A = rng.normal(size=(8, 9))
    v, s = null_vector_and_singular_values(A)
    assert s.shape == (9,) and float(s[-1]) <= 1e-14 * float(s[0])
    assert np.abs(A @ np.asarray(v)).max() <= 1e-13
    np.testing.assert_allclose(np.asarray(s[:8]), np.linalg.svd(A, compute_uv=False), rtol=1e-13)
    J = jacfwd(A)
    assert J.shape == (9, 8, 9) and np.isfinite(J).all()


def test_jacrev_equals_jacfwd():
    """The custom JVP is linear in ΔA, so reverse mode (its transpose) works and agrees."""
    rng = np.random.default_rng(4)
    for A in (rng.normal(size=(12, 9)), rng.normal(size=(8, 9)), with_null_vector(rng, 12, 9)[0]):
        Jf = jacfwd(A)
        Jr = jacrev(A)
        np.testing.assert_allclose(Jr, Jf, rtol=0, atol=1e-12 * np.abs(Jf).max())


def test_singular_value_tangent():
    """ds_i = u_iᵀ ΔA v_i (and 0 for the padded zero of fewer rows than columns)."""
    rng = np.random.default_rng(5)
    for m in (20, 8):
        A, dA = rng.normal(size=(m, 9)), rng.normal(size=(m, 9))
        _, (_, ds) = _jvp_both(A, dA)
        h = 1e-6
        sp = np.linalg.svd(np.vstack([A + h * dA, np.zeros((max(0, 9 - m), 9))]), compute_uv=False)
        sm = np.linalg.svd(np.vstack([A - h * dA, np.zeros((max(0, 9 - m), 9))]), compute_uv=False)
        np.testing.assert_allclose(ds, (sp - sm) / (2 * h), rtol=0, atol=1e-7)


def test_vmap_and_jit():
    rng = np.random.default_rng(6)
    As = rng.normal(size=(7, 10, 9))
    Vb = jax.jit(jax.vmap(null_vector))(As)
    for A, v in zip(As, Vb, strict=True):
        np.testing.assert_allclose(aligned(v, null_vector(A)), null_vector(A), atol=1e-14)
    assert jnp.asarray(Vb).shape == (7, 9)
