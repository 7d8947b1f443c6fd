"""The smallest right singular vector of a design matrix, with its exact derivative.

`jnp.linalg.svd`'s JVP needs `full_matrices=False`, which for fewer than 9 rows (four points,
two rows each) loses the null vector, and autodiff through the SVD divides by gaps between *all*
singular values (NaN at noise-free data, where several vanish together in padded rows). This
module gives one function with a `jax.custom_jvp` whose tangent is the exact derivative of the
smallest singular vector (SPEC §3):

$$\\Delta v_9 = -\\sum_{i<9} v_i\\,\\frac{s_i\\,u_i^\\top \\Delta A\\, v_9
  + s_9\\, u_9^\\top \\Delta A\\, v_i}{s_i^2 - s_9^2}
  = -V_{1:8}\\,\\mathrm{diag}\\big(\\tfrac{1}{s_i^2 - s_9^2}\\big)\\,V_{1:8}^\\top
    (\\Delta A^\\top A + A^\\top \\Delta A)\\,v_9 ,$$

finite whenever $s_8 > s_9$; at zero residual it is the report's eq. 16, $-A^+ \\Delta A v_9$.

Also the design matrix `A` of eq. 10–11 (masked) and the status of its null vector as a DLT
solution (`dlt_status`), shared by the estimators and their Jacobians.
"""

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import _validation as val
from ._linalg import _SVD_CHUNK, batched_by, jacobi_svd, singular_values

_HI = jax.lax.Precision.HIGHEST


_DIRECT_SVD_ROWS = 1024


def _tall_factor(A):
    """`(Q, R)` with `A = Q R`, Q (m, k) orthonormal columns, R (k, k), for a tall `A`.

    Row blocks of at most `_DIRECT_SVD_ROWS` rows are factored by their thin SVD,
    `A_b = U_b (S_b V_bᵀ)`, and the stacked k×k factors are reduced again, recursively (a
    tall-skinny factorisation like TSQR, as stable, but built from `svd` only: batched LAPACK
    QR calls inside `jit(vmap)` hung intermittently on jax 0.10.2 CPU, as `inv` does)."""
    m, k = A.shape
    if m <= _DIRECT_SVD_ROWS:
        u, s, vt = jnp.linalg.svd(A, full_matrices=False)
        return u, s[:, None] * vt
    nb = -(-m // _DIRECT_SVD_ROWS)
    Ap = jnp.concatenate([A, jnp.zeros((nb * _DIRECT_SVD_ROWS - m, k), A.dtype)], axis=0)
    ub, sb, vtb = jnp.linalg.svd(Ap.reshape(nb, _DIRECT_SVD_ROWS, k), full_matrices=False)
    Q2, R = _tall_factor((sb[:, :, None] * vtb).reshape(nb * k, k))
    Q = jnp.einsum("bij,bjl->bil", ub, Q2.reshape(nb, k, k), precision=_HI)
    return Q.reshape(nb * _DIRECT_SVD_ROWS, k)[:m], R


@batched_by(jacobi_svd, chunk=_SVD_CHUNK)
def _svd(A: Float[Array, "m k"]):
    """Thin SVD `(U, s, V)` of A, any m ≥ 1: U (m, k), s (k,), V (k, k).

    Under `vmap` the written-out one-sided Jacobi SVD ([`hetero_h._linalg.jacobi_svd`][]):
    no batched LAPACK kernel (they can deadlock on the jax 0.10.2 CPU pool).

    Rows are zero-padded up to k, which changes neither V nor the non-zero singular values
    (the padded rows of U are dropped). Up to `_DIRECT_SVD_ROWS` rows a direct thin SVD; above,
    a blocked factorisation ([`_tall_factor`][]) followed by the SVD of the k×k factor R,
    `U = Q U_R`, because XLA's CPU SVD has a cliff in run time for tall matrices (figures in
    `docs/design.md`). Same accuracy either way.
    """
    m, k = A.shape
    if m < k:
        A = jnp.concatenate([A, jnp.zeros((k - m, k), A.dtype)], axis=0)
    if A.shape[0] <= _DIRECT_SVD_ROWS:
        u, s, vt = jnp.linalg.svd(A, full_matrices=False)
        return u[:m], s, vt.T
    Q, R = _tall_factor(A)
    u, s, vt = jnp.linalg.svd(R)
    return jnp.matmul(Q, u, precision=_HI)[:m], s, vt.T


def _svd_right(A: Float[Array, "m k"]):
    """Singular values (k,) and right singular vectors V (k, k) of A, any m ≥ 1."""
    _, s, V = _svd(A)
    return s, V


@jax.custom_jvp
def null_vector_and_singular_values(A: Float[Array, "m k"]):
    """`(v, s)`: the unit null vector of `A` (sign arbitrary) and its k singular values.

    **Arguments:** `A` (m, k), any m ≥ 1 (fewer rows than columns is allowed).

    **Returns:** `v` (k,), ‖v‖ = 1, and `s` (k,) in descending order (zeros for padded rows).
    The tangent of `v` is the exact derivative (module docstring), finite whenever
    s_{k-1} > s_k; that of `s` is `ds_i = u_iᵀ dA v_i` (0 for padded rows).
    """
    s, V = _svd_right(A)
    return V[:, -1], s


def null_vector(A: Float[Array, "m k"]) -> Float[Array, " k"]:
    """Unit right singular vector of the smallest singular value of `A` (sign arbitrary)."""
    return null_vector_and_singular_values(A)[0]


def null_vector_tangent(dA, U, s, V):
    """Exact tangent of the null vector for a perturbation `dA` (same shape as `A`), from the
    thin SVD `A = U diag(s) Vᵀ` (no products AᵀA, so the condition number is not squared)."""
    v, u = V[:, -1], U[:, -1]
    Vr, Ur, sr = V[:, :-1], U[:, :-1], s[:-1]
    a = jnp.matmul(Ur.T, jnp.matmul(dA, v, precision=_HI), precision=_HI)  # u_iᵀ dA v9
    b = jnp.matmul(Vr.T, jnp.matmul(dA.T, u, precision=_HI), precision=_HI)  # u9ᵀ dA v_i
    coef = (sr * a + s[-1] * b) / (sr**2 - s[-1] ** 2)
    return -jnp.matmul(Vr, coef, precision=_HI)


@null_vector_and_singular_values.defjvp
def _null_vector_jvp(primals, tangents):
    (A,), (dA,) = primals, tangents
    U, s, V = _svd(A)
    # ds_i = u_iᵀ dA v_i for the singular values that have a left vector (padded rows: 0)
    k = min(A.shape)
    ds = jnp.sum(U[:, :k] * jnp.matmul(dA, V[:, :k], precision=_HI), axis=0)
    ds = jnp.concatenate([ds, jnp.zeros(s.shape[0] - k, s.dtype)])
    return (V[:, -1], s), (null_vector_tangent(dA, U, s, V), ds)


def masked_design_matrix(x, xp, rows, mask=None):
    """`A` of eq. 10–11; the rows of masked-out points are zero (they change neither the null
    vector nor the non-zero singular values)."""
    xh = jnp.concatenate([x, jnp.ones_like(x[:, :1])], axis=1)
    z = jnp.zeros_like(xh)
    u, v = xp[:, 0:1], xp[:, 1:2]
    r1 = jnp.concatenate([z, -xh, v * xh], axis=1)
    r2 = jnp.concatenate([xh, z, -u * xh], axis=1)
    blocks = [r1, r2] if rows == 2 else [r1, r2, jnp.concatenate([-v * xh, u * xh, z], axis=1)]
    A = jnp.stack(blocks, axis=1)
    if mask is not None:
        A = A * mask.astype(A.dtype)[:, None, None]
    return A.reshape(-1, 9)


def collinear(x, mask=None):
    """Under `jit`: the (kept) points coincide or lie on one line (the eager test of
    `_validation`), from the singular values of the centred point matrix."""
    w = jnp.ones(x.shape[0], x.dtype) if mask is None else mask.astype(x.dtype)
    k = jnp.maximum(jnp.sum(w), 1.0)
    xz = x * w[:, None]
    c = jnp.sum(xz, axis=0) / k
    sp = singular_values((x - c) * w[:, None])
    tol = val.degeneracy_tol(x.dtype)
    scale = jnp.maximum(1.0, jnp.max(jnp.abs(xz)))
    return ~(sp[0] > tol * scale * jnp.sqrt(k)) | ~(sp[1] > tol * sp[0])


def dlt_status(x, xp, s, Hn, mask=None):
    """`x`, `xp`: the caller's points (normalised ones are NaN when all coincide); `s`: singular
    values of the design matrix solved; `Hn`: the solution in normalised coordinates.

    DEGENERATE when the null direction is not determined (s8 ≈ 0), when the solution is a
    singular matrix to within its accuracy (`(s8/s1)·(σ3/σ1 of Hn) ≈ 0`: the data of 3 of 4, or
    all but one, collinear points with an unrelated partner), or when either view is collinear.
    With a `mask`, only the kept points count (fewer than 4 kept: DEGENERATE)."""
    x, xp = jax.lax.stop_gradient((x, xp))
    keep = jnp.ones(x.shape[0], bool) if mask is None else mask
    finite = jnp.all(jnp.isfinite(x) | ~keep[:, None]) & jnp.all(jnp.isfinite(xp) | ~keep[:, None])
    if mask is not None:
        x, xp = jnp.where(mask[:, None], x, 0.0), jnp.where(mask[:, None], xp, 0.0)
    m = 2 * x.shape[0]
    tol = 30.0 * np.sqrt(m) * float(jnp.finfo(s.dtype).eps)
    sh = singular_values(Hn)
    degenerate = (
        ~(s[7] * sh[2] > tol * s[0] * sh[0]) | collinear(x, mask) | collinear(xp, mask) | (jnp.sum(keep) < 4)
    )
    return jnp.where(
        ~finite, val.Status.NONFINITE_INPUT, jnp.where(degenerate, val.Status.DEGENERATE, val.Status.OK)
    ).astype(jnp.int32)
