"""The small dense linear algebra of `hetero_h._linalg` against NumPy / SciPy (LAPACK), in
float64 (conftest enables x64), on seeded random inputs; each helper once as called and once
under `jax.vmap`, and the written-out helpers checked to trace without a LAPACK primitive.

Tolerances are relative to the size of the result: 1e-12 for well-conditioned inputs (the
random SPD matrices below have condition numbers below ~1e3), looser only where stated.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from hetero_h import _linalg as la
from hetero_h import _linalg_extra as lx
from hetero_h import _mc_devices
from hetero_h import montecarlo as mc

RTOL = 1e-12


def _spd(rng, k, *batch):
    """Well-conditioned SPD matrices (*batch, k, k): `A Aᵀ + k I`."""
    A = rng.standard_normal((*batch, k, k))
    return A @ np.swapaxes(A, -1, -2) + k * np.eye(k)


def _close(a, b, rtol=RTOL):
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape, (a.shape, b.shape)
    scale = max(np.abs(b).max(), 1.0)
    assert np.abs(a - b).max() <= rtol * scale, np.abs(a - b).max() / scale


def _lapack_free(f, *args):
    """No LAPACK-backed primitive in the jaxpr of `vmap(f)` (montecarlo.LAPACK_PRIMITIVES)."""
    jaxpr = jax.make_jaxpr(jax.vmap(f))(*args)
    found = _mc_devices.primitives(jaxpr.jaxpr, set()) & mc.LAPACK_PRIMITIVES
    assert not found, found


# --------------------------------------------------------------------------------------------
# written out


@pytest.mark.parametrize("k", [2, 3, 4, 9])
def test_cholesky_matches_lapack(k):
    rng = np.random.default_rng([1, k])
    S = _spd(rng, k, 5)
    L = la.cholesky(jnp.asarray(S))
    _close(L, np.linalg.cholesky(S))
    _close(L[0], la.cholesky(jnp.asarray(S[0])))  # unbatched call: the same
    _close(jax.vmap(la.cholesky)(jnp.asarray(S)), np.linalg.cholesky(S))
    _lapack_free(la.cholesky, jnp.asarray(S))


def test_cholesky_is_nan_where_not_positive_definite():
    S = jnp.array([[1.0, 2.0], [2.0, 1.0]])  # eigenvalues 3, −1
    assert np.isnan(np.asarray(la.cholesky(S))[1, 1])


@pytest.mark.parametrize("k", [2, 4, 9])
def test_triangular_solves_match_scipy(k):
    rng = np.random.default_rng([2, k])
    L = np.linalg.cholesky(_spd(rng, k, 6))
    B = rng.standard_normal((6, k, 3))
    ref_lo = np.stack([scipy.linalg.solve_triangular(L[i], B[i], lower=True) for i in range(6)])
    ref_up = np.stack([scipy.linalg.solve_triangular(L[i], B[i], lower=True, trans="T") for i in range(6)])
    # the strict upper triangle of L is not read
    Lj = jnp.asarray(L + np.triu(rng.standard_normal((k, k)), 1))
    _close(la.lower_solve(Lj, jnp.asarray(B)), ref_lo)
    _close(la.upper_solve_t(Lj, jnp.asarray(B)), ref_up)
    _close(jax.vmap(la.lower_solve)(Lj, jnp.asarray(B)), ref_lo)
    _close(jax.vmap(la.upper_solve_t)(Lj, jnp.asarray(B)), ref_up)
    _lapack_free(la.lower_solve, Lj, jnp.asarray(B))
    _lapack_free(la.upper_solve_t, Lj, jnp.asarray(B))


def test_cholesky_and_both_solves_solve_the_spd_system():
    rng = np.random.default_rng(3)
    S, B = _spd(rng, 4, 8), rng.standard_normal((8, 4, 2))
    L = la.cholesky(jnp.asarray(S))
    _close(la.upper_solve_t(L, la.lower_solve(L, jnp.asarray(B))), np.linalg.solve(S, B))


def test_inv2_matches_numpy():
    rng = np.random.default_rng(4)
    C = rng.standard_normal((7, 2, 2)) + 2 * np.eye(2)
    _close(la.inv2(jnp.asarray(C)), np.linalg.inv(C), rtol=1e-11)
    _close(jax.vmap(la.inv2)(jnp.asarray(C)), np.linalg.inv(C), rtol=1e-11)
    _lapack_free(la.inv2, jnp.asarray(C))


def test_adjugate_is_det_times_inverse():
    rng = np.random.default_rng(5)
    H = rng.standard_normal((6, 3, 3))
    ref = np.linalg.det(H)[:, None, None] * np.linalg.inv(H)
    _close(la.adjugate(jnp.asarray(H[0])), ref[0], rtol=1e-11)
    _close(jax.vmap(la.adjugate)(jnp.asarray(H)), ref, rtol=1e-11)
    _lapack_free(la.adjugate, jnp.asarray(H))
    # finite at a singular matrix (rank 2: the adjugate has rank 1 and H adj(H) = 0)
    Hs = H[0].copy()
    Hs[:, 2] = Hs[:, 0] + Hs[:, 1]
    A = np.asarray(la.adjugate(jnp.asarray(Hs)))
    assert np.all(np.isfinite(A)) and np.abs(Hs @ A).max() <= 1e-12 * np.abs(A).max()


def test_transfer_points_is_the_dehomogenised_product_and_scale_free():
    rng = np.random.default_rng(6)
    H = rng.standard_normal((3, 3)) + 3 * np.eye(3)
    x = rng.uniform(-2, 2, (7, 2))
    y = np.c_[x, np.ones(7)] @ H.T
    _close(la.transfer_points(jnp.asarray(H), jnp.asarray(x)), y[:, :2] / y[:, 2:])
    # λH maps the same points (a sign flip too); a translated x equals H composed with the shift
    _close(la.transfer_points(jnp.asarray(-2.5 * H), jnp.asarray(x)), y[:, :2] / y[:, 2:])
    S = np.array([[1.0, 0, 0.3], [0, 1, -0.2], [0, 0, 1]])
    _close(la.transfer_points(jnp.asarray(H @ np.linalg.inv(S)), jnp.asarray(x + [0.3, -0.2])), y[:, :2] / y[:, 2:])


@pytest.mark.parametrize("fused", [True, False])
def test_small_products_match_numpy(fused):
    rng = np.random.default_rng(6)
    M, N, v = rng.standard_normal((4, 3)), rng.standard_normal((3, 5)), rng.standard_normal(3)
    _close(la.mv(jnp.asarray(M), jnp.asarray(v), fused=fused), M @ v)
    _close(la.mm(jnp.asarray(M), jnp.asarray(N), fused=fused), M @ N)
    Ms, vs, Ns = rng.standard_normal((6, 4, 3)), rng.standard_normal((6, 3)), rng.standard_normal((6, 3, 5))
    _close(la.mv(jnp.asarray(Ms), jnp.asarray(v), fused=fused), Ms @ v)  # a stack of M, one v
    if fused:  # batched v too
        _close(la.mv(jnp.asarray(Ms), jnp.asarray(vs)), np.einsum("bij,bj->bi", Ms, vs))
    _close(jax.vmap(lambda a, b: la.mv(a, b, fused=fused))(jnp.asarray(Ms), jnp.asarray(vs)),
           np.einsum("bij,bj->bi", Ms, vs))
    _close(jax.vmap(lambda a, b: la.mm(a, b, fused=fused))(jnp.asarray(Ms), jnp.asarray(Ns)), Ms @ Ns)
    if fused:
        _lapack_free(la.mm, jnp.asarray(Ms), jnp.asarray(Ns))


@pytest.mark.parametrize("k", [2, 3])
def test_solve_small_matches_numpy(k):
    rng = np.random.default_rng([7, k])
    S, v = _spd(rng, k, 9), rng.standard_normal((9, k))
    ref = np.linalg.solve(S, v[..., None])[..., 0]
    _close(la.solve_small(jnp.asarray(S[0]), jnp.asarray(v[0])), ref[0])
    _close(jax.vmap(la.solve_small)(jnp.asarray(S), jnp.asarray(v)), ref)
    _lapack_free(la.solve_small, jnp.asarray(S), jnp.asarray(v))


@pytest.mark.parametrize("k", [3, 4, 6])
def test_householder_basis_is_an_orthonormal_basis_of_the_complement(k):
    rng = np.random.default_rng([8, k])
    U = rng.standard_normal((10, k))
    U[1, 0] = -abs(U[1, 0])  # both signs of u₀
    U[2, 0] = abs(U[2, 0])
    U /= np.linalg.norm(U, axis=1, keepdims=True)
    N = np.asarray(jax.vmap(la.householder_basis)(jnp.asarray(U)))
    assert N.shape == (10, k, k - 1)
    for u, Nb in zip(U, N, strict=True):
        _close(Nb.T @ Nb, np.eye(k - 1))
        assert np.abs(u @ Nb).max() <= 1e-14
        # the projector onto u⊥ is basis-independent: compare with scipy's null_space
        Z = scipy.linalg.null_space(u[None, :])
        _close(Nb @ Nb.T, Z @ Z.T)
    _close(la.householder_basis(jnp.asarray(U[0])), N[0])
    _lapack_free(la.householder_basis, jnp.asarray(U))


def test_block_diag_matches_scipy():
    rng = np.random.default_rng(9)
    B = rng.standard_normal((5, 4, 4))
    ref = scipy.linalg.block_diag(*B)
    D = np.asarray(la.block_diag(jnp.asarray(B)))
    assert np.array_equal(D, ref)  # exact: copies and zeros
    Bs = rng.standard_normal((3, 2, 3, 3))
    Ds = np.asarray(jax.vmap(la.block_diag)(jnp.asarray(Bs)))
    assert np.array_equal(Ds, np.stack([scipy.linalg.block_diag(*b) for b in Bs]))


# --------------------------------------------------------------------------------------------
# LAPACK-backed


def test_spd_solve_matches_numpy():
    rng = np.random.default_rng(10)
    S, B = _spd(rng, 9, 4), rng.standard_normal((4, 9, 3))
    ref = np.linalg.solve(S, B)
    _close(la.spd_solve(jnp.asarray(S[0]), jnp.asarray(B[0])), ref[0])
    _close(jax.vmap(la.spd_solve)(jnp.asarray(S), jnp.asarray(B)), ref)


def test_pinv_perp_is_the_rank8_pseudo_inverse_at_a_null_vector():
    """`M h = 0` (M PSD of rank 8): equals `np.linalg.pinv`; otherwise it is the inverse of
    `Q M Q` on `h⊥` (checked against pinv of `Q M Q`)."""
    rng = np.random.default_rng(11)
    hs, Ms, refs = [], [], []
    for _ in range(3):
        h = rng.standard_normal(9)
        A = rng.standard_normal((20, 9))
        A -= np.outer(A @ h, h) / (h @ h)  # rows orthogonal to h: M h = 0, rank 8
        M = A.T @ A
        hs.append(h), Ms.append(M), refs.append(np.linalg.pinv(M, rcond=1e-10, hermitian=True))
    hs, Ms, refs = np.stack(hs), np.stack(Ms), np.stack(refs)
    _close(la.pinv_perp(jnp.asarray(Ms[0]), jnp.asarray(hs[0])), refs[0], rtol=1e-10)
    _close(jax.vmap(la.pinv_perp)(jnp.asarray(Ms), jnp.asarray(hs)), refs, rtol=1e-10)
    # a regular M: the pseudo-inverse of its compression Q M Q to h⊥
    M = _spd(rng, 9)
    h = rng.standard_normal(9)
    Q = np.eye(9) - np.outer(h, h) / (h @ h)
    _close(la.pinv_perp(jnp.asarray(M), jnp.asarray(h)), np.linalg.pinv(Q @ M @ Q, rcond=1e-10, hermitian=True),
           rtol=1e-10)
    # independent of the scale and sign of h
    _close(la.pinv_perp(jnp.asarray(M), jnp.asarray(-3.0 * h)), la.pinv_perp(jnp.asarray(M), jnp.asarray(h)))


def test_sqrt_psd_is_cholesky_or_the_symmetric_root():
    rng = np.random.default_rng(12)
    C = _spd(rng, 4, 3)
    A = rng.standard_normal((4, 3))
    A[1] = 0.0
    C[1] = A @ A.T  # singular PSD with an exactly zero pivot: Cholesky fails (NaN)
    assert not np.all(np.isfinite(np.asarray(jnp.linalg.cholesky(jnp.asarray(C[1])))))
    L = np.asarray(la.sqrt_psd(jnp.asarray(C)))
    _close(L[[0, 2]], np.linalg.cholesky(C[[0, 2]]))
    w, V = scipy.linalg.eigh(C[1])
    _close(L[1], (V * np.sqrt(np.maximum(w, 0.0))) @ V.T, rtol=1e-7)  # the 0 eigenvalue rounds to ~eps, its root to ~√eps
    _close(L[1], L[1].T)  # the symmetric root
    for Li, Ci in zip(L, C, strict=True):
        _close(Li @ Li.T, Ci)
    _close(jax.vmap(la.sqrt_psd)(jnp.asarray(C)), L)


@pytest.mark.parametrize("shape", [(3, 1), (6, 2), (9, 4)])
def test_orth_complement_is_an_orthonormal_basis_of_the_complement(shape):
    rng = np.random.default_rng([13, *shape])
    N = rng.standard_normal((5, *shape))
    B = np.asarray(jax.vmap(lx.orth_complement)(jnp.asarray(N)))
    b, k = shape
    assert B.shape == (5, b, b - k)
    for Ni, Bi in zip(N, B, strict=True):
        _close(Bi.T @ Bi, np.eye(b - k))
        assert np.abs(Ni.T @ Bi).max() <= 1e-12 * np.abs(Ni).max()
        Z = scipy.linalg.null_space(Ni.T)
        _close(Bi @ Bi.T, Z @ Z.T)
    B0 = np.asarray(lx.orth_complement(jnp.asarray(N[0])))  # one instance: LAPACK, another basis
    _close(B0 @ B0.T, B[0] @ B[0].T)


# --------------------------------------------------------------------------------------------
# the written-out thin SVD and the batched forms of the LAPACK-backed helpers


@pytest.mark.parametrize("shape", [(60, 9), (9, 9), (8, 9), (3, 3), (200, 2), (1, 4)])
def test_jacobi_svd_matches_lapack(shape):
    """Singular values to 1e-14 of the largest (graded columns, condition ~1e6), `A = U S Vᵀ`,
    V orthogonal, U orthonormal where s > 0; under `vmap` the same values."""
    rng = np.random.default_rng([14, *shape])
    m, k = shape
    A = rng.standard_normal((3, m, k)) * np.logspace(0, -6, k)
    U, s, V = (np.asarray(t) for t in jax.jit(la.jacobi_svd)(jnp.asarray(A[0])))
    ref = np.linalg.svd(A[0], compute_uv=False)
    r = min(m, k)
    assert U.shape == (m, k) and s.shape == (k,) and V.shape == (k, k)
    assert np.abs(s[:r] - ref).max() <= 1e-14 * ref[0]
    assert np.all(s[r:] == 0.0) and np.all(np.diff(s) <= 0)
    _close((U * s) @ V.T, A[0], rtol=1e-14)
    _close(V.T @ V, np.eye(k), rtol=1e-14)
    _close(U[:, :r].T @ U[:, :r], np.eye(r), rtol=1e-9)  # the smallest s ~1e-6 s1: ~eps/1e-6
    Ub, sb, Vb = jax.vmap(la.jacobi_svd)(jnp.asarray(A))
    _close(sb[0], s, rtol=1e-15)
    for i in range(3):
        _close(np.asarray(sb[i])[:r], np.linalg.svd(A[i], compute_uv=False), rtol=1e-14)


def test_jacobi_svd_null_vector_of_a_rank_deficient_matrix():
    """Rank 8 of 9 columns: the last singular value is rounding (≤ 1e-15 of s1) and its right
    vector annihilates `A` to rounding, like LAPACK's."""
    rng = np.random.default_rng(15)
    A = rng.standard_normal((40, 8)) @ rng.standard_normal((8, 9))
    _, s, V = (np.asarray(t) for t in la.jacobi_svd(jnp.asarray(A)))
    ref = np.linalg.svd(A)[2][-1]
    assert s[-1] <= 1e-15 * s[0]
    assert np.abs(A @ V[:, -1]).max() <= 1e-14 * np.abs(A).max()
    assert min(np.abs(V[:, -1] - ref).max(), np.abs(V[:, -1] + ref).max()) <= 1e-13


def test_jacobi_svd_reports_convergence():
    """`return_converged=True`: True when the sweeps end with every pair of columns of `A V`
    orthogonal to k·eps, False when `max_sweeps` stops them first (a random 9×9 needs ~7)."""
    A = jnp.asarray(np.random.default_rng(17).standard_normal((60, 9)) * np.logspace(0, -6, 9))
    *_, ok = la.jacobi_svd(A, return_converged=True)
    *_, cut = la.jacobi_svd(A, max_sweeps=1, return_converged=True)
    assert bool(ok) and not bool(cut)
    _, okb = jax.vmap(lambda a: la.jacobi_svd(a, return_converged=True)[2:])(jnp.stack([A, 2.0 * A]))
    assert np.asarray(okb).all()


def test_chunked_batch_equals_one_instance():
    """`batched_by(chunk=32)`: a batch of 70 (three blocks, the last padded) gives each
    instance's values as the unchunked `vmap` does, and matches LAPACK one by one."""
    from hetero_h._nullspace import _svd

    rng = np.random.default_rng(18)
    A = rng.standard_normal((70, 20, 9)) * np.logspace(0, -4, 9)
    _, s, V = jax.jit(jax.vmap(_svd))(jnp.asarray(A))
    _, s1, V1 = jax.vmap(la.jacobi_svd)(jnp.asarray(A))
    _close(s, s1, rtol=1e-15)
    _close(np.abs(V), np.abs(V1), rtol=1e-15)
    ref = np.linalg.svd(A, compute_uv=False)
    assert np.abs(np.asarray(s) - ref).max() <= 1e-14 * ref.max()


def test_batched_helpers_are_lapack_free_and_match_one_instance():
    """`spd_solve`, `pinv_perp`, `singular_values` and `sqrt_psd` under `vmap` trace without
    LAPACK (their `custom_vmap` rules) and equal the single-instance LAPACK results."""
    rng = np.random.default_rng(16)
    S, B = jnp.asarray(_spd(rng, 9, 3)), jnp.asarray(rng.standard_normal((3, 9, 2)))
    h = jnp.asarray(rng.standard_normal((3, 9)))
    A = jnp.asarray(rng.standard_normal((3, 20, 9)))
    for f, args in ((la.spd_solve, (S, B)), (la.pinv_perp, (S, h)), (la.singular_values, (A,)),
                    (la.sqrt_psd, (S,))):
        _lapack_free(f, *args)
        got = np.asarray(jax.vmap(f)(*args))
        one = np.stack([np.asarray(f(*(a[i] for a in args))) for i in range(3)])
        _close(got, one, rtol=1e-12)


def test_loop_cholesky_solve_and_pinv_stack_match_lapack():
    """`cholesky_factor` and `solve_lower` (LAPACK for one instance, a row/column loop under
    `vmap`) and `pinv_stack` (Jacobi SVD) against NumPy, batched and not; a singular block's
    pseudo-inverse satisfies the Penrose conditions."""
    rng = np.random.default_rng(17)
    S = jnp.asarray(_spd(rng, 9, 3))
    L = np.linalg.cholesky(np.asarray(S))
    _close(la.cholesky_factor(S[0]), L[0])
    _close(jax.vmap(la.cholesky_factor)(S), L)
    B = jnp.asarray(rng.standard_normal((3, 9, 4)))
    ref = np.linalg.solve(L, np.asarray(B))
    _close(jax.vmap(la.solve_lower)(jnp.asarray(L), B), ref)
    _close(la.solve_lower(jnp.asarray(L[1]), B[1]), ref[1])
    _lapack_free(la.cholesky_factor, S)
    _lapack_free(la.solve_lower, jnp.asarray(L), B)
    A = rng.standard_normal((2, 5, 4, 4))
    A[1, 2, :, 3] = A[1, 2, :, 0]  # a rank-3 block
    P = np.asarray(la.pinv_stack(jnp.asarray(A)))
    _close(P, np.linalg.pinv(A), rtol=1e-10)
    a, p = A[1, 2], P[1, 2]
    _close(a @ p @ a, a, rtol=1e-12)
    _close(p @ a @ p, p, rtol=1e-12)
