"""Factorisations the rank-4 and WLRA routes need beyond [`hetero_h._linalg`][], in its second
style: **LAPACK for one instance, written out under `vmap`** ([`hetero_h._linalg.batched_by`][]).

A user's `jax.vmap` of [`hetero_h.rank4`][] or [`hetero_h.wlra`][] would otherwise batch the
LAPACK kernels (`svd`, `eigh`, `cholesky`, `triangular_solve`, LU), which on the jax 0.10.2 CPU
backend can deadlock (`hetero_h._linalg`, module docstring). One instance keeps exactly the
LAPACK call it made before (identical results); a batch runs the written-out one-sided Jacobi
SVD ([`hetero_h._linalg.jacobi_svd`][]) or the loops below, equal to rounding.

`custom_vmap` has no reverse-mode rule, so a helper whose output is differentiated carries its
own `custom_jvp` ([`svd_thin`][], [`sym_solve`][]: reverse mode then linearises the rule, which
calls the kernels on primal values only); the others are for values that are not
differentiated (their inputs are stopped: [`orth_complement`][], [`eigvalsh`][]). The Cholesky
pieces are `hetero_h._linalg`'s (`cholesky_factor`, `solve_lower`, `cho_solve`).
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._linalg import batched_by, eye, householder_basis, jacobi_svd, spd_solve

_HI = jax.lax.Precision.HIGHEST


# --------------------------------------------------------------------------------------------
# thin SVD with U, differentiable


def _svd_thin_written_out(A):
    m, k = A.shape
    if m >= k:
        U, s, V = jacobi_svd(A)
        return U, s, V.T
    U, s, V = jacobi_svd(A.T)  # Aᵀ = U s Vᵀ  ⇒  A = V s Uᵀ
    return V, s, U.T


@batched_by(_svd_thin_written_out)
def _svd_thin_kernel(A):
    return tuple(jnp.linalg.svd(A, full_matrices=False))


@jax.custom_jvp
def svd_thin(A: Float[Array, "m k"]):
    """`(U, s, Vt)` = `jnp.linalg.svd(A, full_matrices=False)` for one instance (the same LAPACK
    call), the written-out Jacobi SVD under `vmap` (singular vectors equal up to sign, which is
    arbitrary either way). Differentiable in forward and reverse mode with the tangent of the
    thin SVD (finite for distinct non-zero singular values)."""
    return _svd_thin_kernel(A)


@svd_thin.defjvp
def _svd_thin_jvp(primals, tangents):
    (A,), (dA,) = primals, tangents
    U, s, Vt = svd_thin(A)
    V = Vt.T
    dS = jnp.matmul(U.T, jnp.matmul(dA, V, precision=_HI), precision=_HI)
    r = s.shape[0]
    ident = eye(r, dtype=A.dtype)
    gap = (s[None, :] + s[:, None]) * (s[None, :] - s[:, None])
    F = 1.0 / (gap + ident) - ident
    zero = s == 0
    s_inv = 1.0 / (s + zero) - zero
    dSS, SdS = dS * s[None, :], s[:, None] * dS
    dU = jnp.matmul(U, F * (dSS + dSS.T) + 0.5 * (dS - dS.T) * (ident * s_inv[None, :]), precision=_HI)
    dV = jnp.matmul(V, F * (SdS + SdS.T), precision=_HI)
    m, k = A.shape
    if m > k:
        dAV = jnp.matmul(dA, V, precision=_HI)
        dU = dU + (dAV - jnp.matmul(U, jnp.matmul(U.T, dAV, precision=_HI), precision=_HI)) * s_inv[None, :]
    if k > m:
        dAU = jnp.matmul(dA.T, U, precision=_HI)
        dV = dV + (dAU - jnp.matmul(V, jnp.matmul(Vt, dAU, precision=_HI), precision=_HI)) * s_inv[None, :]
    return (U, s, Vt), (dU, jnp.diagonal(dS), dV.T)


# --------------------------------------------------------------------------------------------
# not differentiated: complements, eigenvalues, full singular bases


def _orth_complement_written_out(N):
    b, k = N.shape
    if k == 1:
        return householder_basis(N[:, 0] / jnp.linalg.norm(N[:, 0]))
    Q = jacobi_svd(N)[0]
    P = eye(b, dtype=N.dtype) - jnp.matmul(Q, Q.T, precision=_HI)
    return jacobi_svd(P)[0][:, : b - k]  # the eigenvalue-1 eigenvectors of the projector


@batched_by(_orth_complement_written_out)
def _orth_complement_kernel(N):
    U, _, _ = jnp.linalg.svd(N, full_matrices=True)
    return U[:, N.shape[1]:]


def orth_complement(N: Float[Array, "b k"]) -> Float[Array, "b b-k"]:
    """Orthonormal basis (b, b − k) of `span(N)⊥` for `N` (b, k) of full column rank: the
    trailing left singular vectors of the full SVD for one instance, a Householder basis (k = 1) or the complement from
    the projector's Jacobi SVD under `vmap` (another basis of the same span). Not
    differentiated (the input is stopped)."""
    return _orth_complement_kernel(jax.lax.stop_gradient(N))


def _eigvalsh_written_out(S):
    U, s, V = jacobi_svd(S)
    w = s * jnp.where(jnp.sum(U * V, axis=0) < 0, -1.0, 1.0)  # symmetric: V = U up to the signs
    return jnp.sort(w)


@batched_by(_eigvalsh_written_out)
def _eigvalsh_kernel(S):
    return jnp.linalg.eigvalsh(S)


def eigvalsh(S: Float[Array, "k k"]) -> Float[Array, " k"]:
    """Eigenvalues (ascending, signed) of a symmetric `S`: LAPACK `eigvalsh` for one instance,
    the Jacobi SVD with the signs `u_jᵀ v_j` under `vmap`. Not differentiated."""
    return _eigvalsh_kernel(jax.lax.stop_gradient(S))


def _eigh_written_out(S):
    U, s, V = jacobi_svd(S)
    w = s * jnp.where(jnp.sum(U * V, axis=0) < 0, -1.0, 1.0)
    order = jnp.argsort(w)
    return w[order], U[:, order]


@batched_by(_eigh_written_out)
def _eigh_kernel(S):
    return tuple(jnp.linalg.eigh(S))


def eigh(S: Float[Array, "k k"]):
    """`(w, V)` of a symmetric `S`, w ascending: LAPACK `eigh` for one instance, the Jacobi SVD
    under `vmap` (V equal up to column signs for distinct eigenvalues). Not differentiated."""
    return _eigh_kernel(jax.lax.stop_gradient(S))


@batched_by(lambda A: jacobi_svd(A.T)[2])  # Aᵀ = U s Vᵀ: V (m, m), rows padded when k < m
def _full_u_kernel(A):
    return jnp.linalg.svd(A, full_matrices=True)[0]


@batched_by(lambda A: jacobi_svd(A)[2].T)  # V (k, k), rows padded when m < k
def _full_vt_kernel(A):
    return jnp.linalg.svd(A, full_matrices=True)[2]


def svd_full_u(A: Float[Array, "m k"]) -> Float[Array, "m m"]:
    """The full left singular basis U (m, m) of `A` (columns by descending singular value, then
    a basis of the left null space): LAPACK for one instance, the Jacobi SVD under `vmap`. Not
    differentiated."""
    return _full_u_kernel(jax.lax.stop_gradient(A))


def svd_full_vt(A: Float[Array, "m k"]) -> Float[Array, "k k"]:
    """`Vᵀ` (k, k) of the full SVD of `A`, rows by descending singular value (the trailing rows
    span the null space): LAPACK for one instance, the Jacobi SVD under `vmap`. Not
    differentiated."""
    return _full_vt_kernel(jax.lax.stop_gradient(A))


# --------------------------------------------------------------------------------------------
# solves


def _sym_solve_written_out(S, y):
    return spd_solve(S, y[:, None])[:, 0]


def _lu_solve(S, y, trans):
    lu, piv, _ = jax.lax.linalg.lu(S)
    return jax.scipy.linalg.lu_solve((lu, piv), y, trans=trans)


@batched_by(_sym_solve_written_out)
def _lu_solve_kernel(S, y):
    return _lu_solve(S, y, 0)


@batched_by(_sym_solve_written_out)
def _lu_solve_t_kernel(S, y):
    return _lu_solve(S, y, 1)


def sym_solve(S: Float[Array, "k k"], y: Float[Array, " k"]) -> Float[Array, " k"]:
    """`S⁻¹ y` for a symmetric, positive-definite `S`: for one instance exactly
    `jnp.linalg.solve` (an LU factorisation of the stopped `S`, `lax.custom_linear_solve` with
    the LU solve and its transpose, so the derivative re-solves with the same factors), a
    written-out Cholesky solve ([`hetero_h._linalg.spd_solve`][]) under `vmap`. Differentiable
    in `S` and `y`, forward and reverse."""
    S0 = jax.lax.stop_gradient(S)
    return jax.lax.custom_linear_solve(
        lambda x: jnp.matmul(S, x, precision=_HI), y, solve=lambda _, b: _lu_solve_kernel(S0, b),
        transpose_solve=lambda _, b: _lu_solve_t_kernel(S0, b))
