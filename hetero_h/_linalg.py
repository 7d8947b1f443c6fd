"""Small dense linear algebra: the one home of the factorisations, solves and products that the
estimators, the bound and the scene generator share.

Two kinds of helper live here, and which one a caller takes is a design choice:

- **Written out** ([`cholesky`][], [`lower_solve`][], [`upper_solve_t`][], [`inv2`][],
  [`adjugate`][], [`solve_small`][], [`householder_basis`][], [`block_diag`][], [`mv`][],
  [`mm`][]): closed forms and elementwise arithmetic on the trailing matrix axes, no LAPACK
  call. Under `jax.vmap` they stay elementwise array operations over the batch. Batched LAPACK
  kernels (`cholesky`, `eigh`, `svd`, `inv`, dense solves) on the jax 0.10.2 CPU backend split
  their batch over the intra-op thread pool and can wait on each other forever (see
  `hetero_h._jaxcompat`), and a tiny factorisation per instance costs far more as a kernel call
  than as its arithmetic. Keep these in scalar form.
- **LAPACK-backed** ([`spd_solve`][], [`pinv_perp`][], [`sqrt_psd`][], [`orth_complement`][]):
  for one instance (a 9×9 system per fit, a factor per point set) where an unbatched LAPACK
  call is safe and accurate, or where a robust fallback (eigh of a singular PSD matrix) is
  needed.

All helpers are pure functions of arrays of any float dtype; none changes its arithmetic with
the dtype.
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

_HI = jax.lax.Precision.HIGHEST

# --------------------------------------------------------------------------------------------
# written out: no LAPACK call


def cholesky(S: Float[Array, "*batch k k"]) -> Float[Array, "*batch k k"]:
    """Lower Cholesky factor `L` (`L Lᵀ = S`) of a (stack of) small symmetric positive-definite
    matrices, written out column by column.

    **Arguments:**
    - `S`: (..., k, k), symmetric positive definite; only the lower triangle is read.

    **Returns:** `L` (..., k, k), lower triangular with a positive diagonal (NaN where `S` is
    not positive definite).
    """
    k = S.shape[-1]
    L = [[None] * k for _ in range(k)]
    for j in range(k):
        d = S[..., j, j] - sum((L[j][p] ** 2 for p in range(j)), jnp.zeros_like(S[..., 0, 0]))
        L[j][j] = jnp.sqrt(d)
        for i in range(j + 1, k):
            s = S[..., i, j] - sum((L[i][p] * L[j][p] for p in range(j)), jnp.zeros_like(S[..., 0, 0]))
            L[i][j] = s / L[j][j]
    z = jnp.zeros_like(S[..., 0, 0])
    return jnp.stack([jnp.stack([L[i][j] if j <= i else z for j in range(k)], -1) for i in range(k)], -2)


def lower_solve(L: Float[Array, "*batch k k"], B: Float[Array, "*batch k m"]) -> Float[Array, "*batch k m"]:
    """`L⁻¹ B` for a lower-triangular `L` (..., k, k) and `B` (..., k, m), by forward
    substitution (the strict upper triangle of `L` is not read)."""
    k = L.shape[-1]
    rows = []
    for i in range(k):
        r = B[..., i, :]
        for p in range(i):
            r = r - L[..., i, p, None] * rows[p]
        rows.append(r / L[..., i, i, None])
    return jnp.stack(rows, -2)


def upper_solve_t(L: Float[Array, "*batch k k"], B: Float[Array, "*batch k m"]) -> Float[Array, "*batch k m"]:
    """`L⁻ᵀ B` for a lower-triangular `L` (..., k, k) and `B` (..., k, m), by back substitution
    on `Lᵀ` (with [`lower_solve`][] it solves `L Lᵀ X = B`)."""
    k = L.shape[-1]
    rows = [None] * k
    for i in reversed(range(k)):
        r = B[..., i, :]
        for p in range(i + 1, k):
            r = r - L[..., p, i, None] * rows[p]
        rows[i] = r / L[..., i, i, None]
    return jnp.stack(rows, -2)


def inv2(C: Float[Array, "*batch 2 2"]) -> Float[Array, "*batch 2 2"]:
    """Inverse of (a stack of) 2×2 matrices in closed form, `adj(C) / det(C)` (Inf/NaN where
    `C` is singular)."""
    a, b, c, d = C[..., 0, 0], C[..., 0, 1], C[..., 1, 0], C[..., 1, 1]
    det = a * d - b * c
    return jnp.stack([jnp.stack([d, -b], -1), jnp.stack([-c, a], -1)], -2) / det[..., None, None]


def adjugate(H: Float[Array, "3 3"]) -> Float[Array, "3 3"]:
    """`adj(H) = det(H) H⁻¹` of a 3×3 matrix in closed form (its rows are cross products of the
    columns of `H`). For a homography it is `H⁻¹` up to scale, which is all a projective map
    needs, and it stays finite where `H` is singular (no `inv`, SPEC §3)."""
    c0, c1, c2 = H[:, 0], H[:, 1], H[:, 2]
    return jnp.stack([jnp.cross(c1, c2), jnp.cross(c2, c0), jnp.cross(c0, c1)])


def mv(M: Float[Array, "*batch k l"], v: Float[Array, "*batch l"], fused: bool = True) -> Float[Array, "*batch k"]:
    """`M v` for `M` (..., k, l) and `v` (l,) (with `fused=True` also `v` (..., l), batched
    like `M`). With `fused=True` a broadcast multiply and a sum, which XLA fuses with the
    neighbouring elementwise work of a small problem; with `fused=False` a `matmul` at the
    highest precision, which scales better when the batch of products is large. Both give the
    same values to rounding."""
    return jnp.sum(M * v[..., None, :], axis=-1) if fused else jnp.matmul(M, v, precision=_HI)


def mm(M: Float[Array, "k l"], N: Float[Array, "l j"], fused: bool = True) -> Float[Array, "k j"]:
    """`M N` for two small matrices; `fused` as in [`mv`][]."""
    return jnp.sum(M[:, :, None] * N[None, :, :], axis=1) if fused else jnp.matmul(M, N, precision=_HI)


def solve_small(S: Float[Array, "k k"], v: Float[Array, " k"]) -> Float[Array, " k"]:
    """`S⁻¹ v` for a small symmetric positive-definite `S`, `k` = 2 or 3, by Cramer's rule
    (the adjugate over the determinant): used inside large `vmap`s, where a batched LAPACK
    solve is to be avoided. For `k = 3` the adjugate is built from the rows of `S`, which equals
    the one from its columns because `S` is symmetric."""
    if S.shape[0] == 2:
        det = S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0]
        return jnp.stack([S[1, 1] * v[0] - S[0, 1] * v[1], S[0, 0] * v[1] - S[1, 0] * v[0]]) / det
    adj = adjugate(S.T).T
    return mv(adj, v) / jnp.sum(S[0] * adj[:, 0])


def householder_basis(u: Float[Array, " k"]) -> Float[Array, "k k-1"]:
    """Orthonormal basis (k, k−1) of `u⊥` for a unit vector `u` (k,): the last `k − 1` columns
    of the Householder reflection that maps `u` to `∓e₁` (the sign of `u₀` is taken so that
    nothing cancels). Closed form and smooth in `u` away from the sign switch at `u₀ = 0`."""
    k = u.shape[0]
    e1 = jnp.zeros_like(u).at[0].set(1.0)
    s = jnp.where(u[0] >= 0, 1.0, -1.0).astype(u.dtype)
    w = u + s * e1
    Hh = jnp.eye(k, dtype=u.dtype) - 2.0 * jnp.outer(w, w) / jnp.sum(w * w)
    return Hh[:, 1:]


def block_diag(B: Float[Array, "m k k"]) -> Float[Array, "m*k m*k"]:
    """The block-diagonal matrix (m·k, m·k) of `m` blocks (k, k), as one outer product with the
    identity (exact zeros off the blocks for finite `B`)."""
    m, k = B.shape[0], B.shape[1]
    return jnp.einsum("ij,iab->iajb", jnp.eye(m, dtype=B.dtype), B).reshape(m * k, m * k)


# --------------------------------------------------------------------------------------------
# LAPACK-backed: one instance, or a fallback that needs a factorisation


def spd_solve(S: Float[Array, "k k"], B: Float[Array, "k m"]) -> Float[Array, "k m"]:
    """`S⁻¹ B` for a symmetric positive-definite `S`: a Cholesky factorisation, then two
    triangular solves (LAPACK; NaN where `S` is not positive definite)."""
    L = jnp.linalg.cholesky(S)
    Y = jax.lax.linalg.triangular_solve(L, B, left_side=True, lower=True)
    return jax.lax.linalg.triangular_solve(L, Y, left_side=True, lower=True, transpose_a=True)


def pinv_perp(M: Float[Array, "9 9"], h: Float[Array, " 9"]) -> Float[Array, "9 9"]:
    """Pseudo-inverse of a symmetric `M` restricted to the complement of `h`:
    `Q (Q M Q + ĥĥᵀ tr(M)/9)⁻¹ Q` with `Q = I − ĥĥᵀ`, `ĥ = h/‖h‖`.

    It equals the rank-8 pseudo-inverse `M⁺₈` when `M h = 0` (the true `h` and noise-free
    points); at an estimate it is the covariance of the 8 directions the estimate can move in.
    The added `ĥĥᵀ tr(M)/9` makes the system regular at the scale of `M`, and `Q` removes it
    again, so the result does not depend on its size.
    """
    hn = h / jnp.linalg.norm(h)
    Q = jnp.eye(9, dtype=M.dtype) - jnp.outer(hn, hn)
    P = Q @ M @ Q
    P = 0.5 * (P + P.T) + jnp.outer(hn, hn) * jnp.trace(M) / 9.0
    return Q @ spd_solve(P, Q)


def sqrt_psd(C: Float[Array, "*batch k k"]) -> Float[Array, "*batch k k"]:
    """A factor `L` with `L Lᵀ = C` per matrix of a stack of symmetric positive semi-definite
    matrices: the Cholesky factor, or, where that fails (a singular PSD matrix), the symmetric
    square root from `eigh` with the eigenvalues clipped at 0. Both are computed (LAPACK) and one
    is selected per matrix, so a batch may mix regular and singular matrices."""
    L = jnp.linalg.cholesky(C)
    w, V = jnp.linalg.eigh(C)
    S = (V * jnp.sqrt(jnp.maximum(w, 0.0))[..., None, :]) @ jnp.swapaxes(V, -1, -2)
    bad = ~jnp.all(jnp.isfinite(L), axis=(-2, -1), keepdims=True)
    return jnp.where(bad, S, L)


def orth_complement(N: Float[Array, "b k"]) -> Float[Array, "b b-k"]:
    """Orthonormal basis (b, b − k) of `span(N)⊥` for `N` (b, k) of full column rank: the
    trailing left singular vectors of the full SVD (LAPACK)."""
    U, _, _ = jnp.linalg.svd(N, full_matrices=True)
    return U[:, N.shape[1]:]
