"""The eigen-solver of [`_eigen_scalar`][hetero_h._eigen_scalar] for ONE instance on (9, 2) and
(3, m) arrays (a few dozen XLA kernels in place of several hundred scalar ones), and the eq. 16
pseudo-inverse from its factor."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._eigen_scalar import FIXED_STEPS, MAX_STEPS, RESIDUAL, SHIFT, barrier, ritz2
from ._linalg import eye, trace

_HI = jax.lax.Precision.HIGHEST


def _chol3(a, floor):
    """`(L, inv)`: Cholesky factor (3, 3) of the symmetric `a` (3, 3) and its reciprocal diagonal
    (3,), pivots raised to `floor`: [`cholesky`][] on arrays (same operations, same order)."""
    s0 = jnp.maximum(a[0, 0], floor)
    d0, i0 = jnp.sqrt(s0), jnp.sqrt(1.0 / s0)
    l10, l20 = a[1, 0] * i0, a[2, 0] * i0
    s1 = jnp.maximum(a[1, 1] - l10 * l10, floor)
    d1, i1 = jnp.sqrt(s1), jnp.sqrt(1.0 / s1)
    l21 = (a[2, 1] - l20 * l10) * i1
    s2 = jnp.maximum(a[2, 2] - l20 * l20 - l21 * l21, floor)
    d2, i2 = jnp.sqrt(s2), jnp.sqrt(1.0 / s2)
    z = jnp.zeros_like(d0)
    L = jnp.stack([jnp.stack([d0, z, z]), jnp.stack([l10, d1, z]), jnp.stack([l20, l21, d2])])
    return barrier((L, jnp.stack([i0, i1, i2])))


def _fwd3(F, y):
    """`L⁻¹ y` for `F = (L, inv)` of [`_chol3`][] and `y` (3, m) (`_eigen_scalar._forward` on rows)."""
    L, inv = F
    y0 = y[0] * inv[0]
    y1 = (y[1] - L[1, 0] * y0) * inv[1]
    return jnp.stack([y0, y1, (y[2] - L[2, 0] * y0 - L[2, 1] * y1) * inv[2]])


def _back3(F, y):
    """`L⁻ᵀ y` (`_eigen_scalar._back` on rows)."""
    L, inv = F
    x2 = y[2] * inv[2]
    x1 = (y[1] - L[2, 1] * x2) * inv[1]
    return jnp.stack([(y[0] - L[1, 0] * x1 - L[2, 0] * x2) * inv[0], x1, x2])


def _tmul(M, y):
    """`Mᵀ y` for `M` (3, 3), `y` (3, m), as the sums of `_eigen_scalar._dot`."""
    return M[0][:, None] * y[0] + M[1][:, None] * y[1] + M[2][:, None] * y[2]


def _mul(M, y):
    """`M y` for `M` (3, 3), `y` (3, m)."""
    return M[:, 0][:, None] * y[0] + M[:, 1][:, None] * y[1] + M[:, 2][:, None] * y[2]


def block_factor_arrays(N, shift):
    """[`block_factor`][] of `N + shift·I` on (3, 3) arrays: `(F_A, M1, M2, F_C)`."""
    ident = shift * eye(3, dtype=N.dtype)
    FA = _chol3(N[0:3, 0:3] + ident, shift)
    M1, M2 = _fwd3(FA, N[0:3, 6:9]), _fwd3(FA, N[3:6, 6:9])
    C = N[6:9, 6:9] + ident - jnp.matmul(M1.T, M1, precision=_HI) - jnp.matmul(M2.T, M2, precision=_HI)
    return FA, M1, M2, _chol3(C, shift)


def block_solve_arrays(F, b):
    """`(N + shift·I)⁻¹ b` for `b` (9, m) with `F` of [`block_factor_arrays`][] ([`block_solve`][]
    on arrays: both view blocks at once, a stage per 3×3 triangular solve)."""
    FA, M1, M2, FC = F
    m = b.shape[1]
    y = barrier(_fwd3(FA, jnp.concatenate([b[0:3], b[3:6]], axis=1)))
    y1, y2 = y[:, :m], y[:, m:]
    x3 = barrier(_back3(FC, _fwd3(FC, b[6:9] - _tmul(M1, y1) - _tmul(M2, y2))))
    x12 = _back3(FA, jnp.concatenate([y1 - _mul(M1, x3), y2 - _mul(M2, x3)], axis=1))
    return jnp.concatenate([x12[:, :m], x12[:, m:], x3])


def _scaled_cols(P):
    m = jnp.max(jnp.abs(P), axis=0)
    return P * (1.0 / jnp.where(m > 0, m, 1.0))


def _orthogonalised_cols(P):
    """`_eigen_scalar._orthogonalised` of the columns `P` (9, 2)."""
    p = _scaled_cols(P[:, :1])
    c = jnp.sum(p[:, 0] * P[:, 1]) / jnp.sum(p[:, 0] * p[:, 0])
    return jnp.concatenate([p, _scaled_cols(P[:, 1:] - c * p)], axis=1)


def _ritz_cols(N, P):
    """`_eigen_scalar._ritz` on the columns `P` (9, 2): `(V, θ9, θ8, res²)`, `V = [v9, v8]`."""
    p = P[:, 0] * jnp.sqrt(1.0 / jnp.sum(P[:, 0] * P[:, 0]))
    q = P[:, 1] - jnp.sum(p * P[:, 1]) * p
    q = q * jnp.sqrt(1.0 / jnp.sum(q * q))
    NQ = jnp.matmul(N, jnp.stack([p, q], axis=1), precision=_HI)
    th9, th8, a, b = ritz2(jnp.sum(p * NQ[:, 0]), jnp.sum(p * NQ[:, 1]), jnp.sum(q * NQ[:, 1]))
    V = jnp.stack([a * p + b * q, a * q - b * p], axis=1)
    res2 = jnp.sum((a * NQ[:, 0] + b * NQ[:, 1] - th9 * V[:, 0]) ** 2)
    return V, th9, th8, res2


@functools.partial(jax.jit, static_argnames="max_steps")  # eager calls: compiled once, not per call
def smallest_eigenpairs_single(N: Float[Array, "9 9"], max_steps: int = MAX_STEPS):
    """[`smallest_eigenpairs`][hetero_h._eigen_scalar.smallest_eigenpairs] for ONE instance, the same algorithm (shift, start vectors,
    steps, Ritz step, residual test) on (9, 2) and (3, m) arrays: a few dozen XLA kernels in
    place of several hundred scalar ones (each kernel launch costs about as much as the work of
    the scalar solver on one instance). Also returns the factor `F` of `N + shift·I`
    ([`block_factor_arrays`][]) and the shift, for [`pseudo_inverse_eq16`][]. Under `vmap` use
    [`smallest_eigenpairs`][hetero_h._eigen_scalar.smallest_eigenpairs] (elementwise over the batch, chunked): see `eigen_jacobian_kernel`."""
    dtype = N.dtype
    eps = jnp.finfo(dtype).eps
    tr = trace(N)
    scale = jnp.where(tr > 0, tr, 1.0)
    shift = SHIFT * eps * scale
    F = barrier(block_factor_arrays(N, shift))
    start = np.stack([np.ones(9), np.resize([1.0, -1.0], 9)], 1)
    P = _orthogonalised_cols(block_solve_arrays(F, jnp.asarray(start, dtype)))
    fixed = min(FIXED_STEPS, max_steps - 1)
    for _ in range(fixed):
        P = _orthogonalised_cols(block_solve_arrays(F, barrier(P)))
    tol2 = (RESIDUAL * eps * scale) ** 2

    def cond(state):
        return (state[3] > tol2) & (state[4] < max_steps)

    def body(state):
        return (*_ritz_cols(N, _orthogonalised_cols(block_solve_arrays(F, state[0]))), state[4] + 1)

    inf = jnp.full_like(tr, jnp.inf)
    V, th9, th8, res2, steps = jax.lax.while_loop(cond, body, (P, inf, inf, inf, jnp.asarray(fixed, jnp.int32)))
    return V[:, 0], jnp.maximum(th9, 0.0), th8, steps, res2 <= tol2, F, shift


def pseudo_inverse_eq16(F, shift, v9):
    """`Σ_{i<9} v_i v_iᵀ / λ_i` (9, 9), the inverse of `N` on the complement of `v9` (eq. 16),
    from the factor `F` of `N + shift·I`: with `P = I − v9 v9ᵀ`, `X = P (N + shift·I)⁻¹ P` has
    the denominators `λ_i + shift`, and `X + shift·X²` restores `λ_i` to O((shift/λ8)²)
    (shift = 16 eps tr N). `(N + shift I)⁻¹` is applied by substitution, never formed."""
    P = eye(9, dtype=v9.dtype) - v9[:, None] * v9[None, :]
    Y = block_solve_arrays(F, P)
    X = Y - v9[:, None] * jnp.matmul(v9, Y, precision=_HI)[None, :]  # P Y
    X = 0.5 * (X + X.T)
    return X + shift * jnp.matmul(X, X, precision=_HI)
