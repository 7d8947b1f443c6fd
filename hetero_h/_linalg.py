"""Small dense linear algebra: the one home of the factorisations, solves and products that the
estimators, the bound and the scene generator share.

Two kinds of helper live here, and which one a caller takes is a design choice:

- **Written out** ([`cholesky`][], [`lower_solve`][], [`upper_solve_t`][], [`inv2`][],
  [`adjugate`][], [`det3`][], [`diagonal`][], [`trace`][], [`solve_small`][],
  [`householder_basis`][], [`block_diag`][], [`mv`][], [`mm`][]): closed forms and
  elementwise arithmetic on the trailing matrix axes, no LAPACK call. Under `jax.vmap` they
  stay elementwise array operations over the batch. Batched LAPACK kernels (`cholesky`,
  `eigh`, `svd`, `inv`, dense solves) on the jax 0.10.2 CPU backend split their batch over the intra-op thread pool and can wait on each other forever (see
  `hetero_h._jaxcompat`), and a tiny factorisation per instance costs far more as a kernel call
  than as its arithmetic. Keep these in scalar form.
- **LAPACK for one instance, written out under `vmap`** ([`spd_solve`][], [`pinv_perp`][]):
  one instance (a 9×9 system per fit) takes one unbatched LAPACK call, which is safe and
  small to compile; a `vmap` batch takes the written-out form through a `custom_vmap` rule
  ([`batched_by`][]). [`jacobi_svd`][] is the written-out thin SVD those rules (and the null
  vector of `hetero_h._nullspace`) use; [`sqrt_psd`][] works on stacks and is written out.
- The SVD and eigen helpers the rank-4 and WLRA routes need beyond these (full `U`, signed
  eigenvalues, a complement basis) are in `hetero_h._linalg_extra`, in the same style.

All helpers are pure functions of arrays of any float dtype; none changes its arithmetic with
the dtype.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import custom_batching
from jax.custom_derivatives import SymbolicZero
from jaxtyping import Array, Float

_HI = jax.lax.Precision.HIGHEST
_SVD_CHUNK = 32  # instances per block of a batched Jacobi SVD (`batched_by`)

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


def eye(n: int, m: int | None = None, k: int = 0, dtype=None) -> Array:
    """`jnp.eye(n, m, k, dtype)` as a constant of the program where it is small (≤ 4096
    entries): one operation where `jnp.eye` lowers to six (iota, compare, convert) in every
    program and under every trace (issue 24)."""
    cols = n if m is None else m
    if n * cols > 4096:
        return jnp.eye(n, m, k, dtype=dtype)
    return jnp.asarray(np.eye(n, cols, k), dtype=jnp.result_type(float) if dtype is None else dtype)


def diagonal(S: Float[Array, "*batch k k"]) -> Float[Array, "*batch k"]:
    """The diagonal (..., k) of (a stack of) square matrices, as one strided slice of the
    flattened matrix (`jnp.diagonal` lowers to a gather of ~35 operations)."""
    k = S.shape[-1]
    return S.reshape(*S.shape[:-2], k * k)[..., :: k + 1]


def trace(S: Float[Array, "*batch k k"]) -> Float[Array, "*batch"]:
    """The trace of (a stack of) square matrices ([`diagonal`][] and a sum)."""
    return jnp.sum(diagonal(S), axis=-1)


def _cyclic(H):
    """`E` (5, 5) with `E[a, b] = H[a mod 3, b mod 3]`: the cross products of rows or columns
    of `H` (3, 3) as shifted slices, `(a × b)_k = a_{k+1} b_{k+2} − a_{k+2} b_{k+1}`."""
    E = jnp.concatenate([H, H[:2]], axis=0)
    return jnp.concatenate([E, E[:, :2]], axis=1)


def adjugate(H: Float[Array, "3 3"]) -> Float[Array, "3 3"]:
    """`adj(H) = det(H) H⁻¹` of a 3×3 matrix in closed form (its rows are the cross products
    `c₁ × c₂, c₂ × c₀, c₀ × c₁` of the columns of `H`, formed together from shifted slices:
    ~10 operations where three `jnp.cross` are ~60). For a homography it is `H⁻¹` up to scale,
    which is all a projective map needs, and it stays finite where `H` is singular (no `inv`,
    SPEC §3)."""
    E = _cyclic(H)
    return (E[1:4, 1:4] * E[2:5, 2:5] - E[2:5, 1:4] * E[1:4, 2:5]).T


def det3(H: Float[Array, "3 3"]) -> Float[Array, ""]:
    """`det H` of a 3×3 matrix as the triple product `r₀ · (r₁ × r₂)` of its rows (a few
    operations; `jnp.linalg.det` is an LU factorisation of ~50 in every program and under
    every `jacfwd`, issue 24)."""
    E = jnp.concatenate([H, H[:, :2]], axis=1)  # E[a, b] = H[a, b mod 3]
    return jnp.sum(H[0] * (E[1, 1:4] * E[2, 2:5] - E[1, 2:5] * E[2, 1:4]))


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


def _adjugate_det(S):
    """`(adj S, det S)` of a 2×2 or 3×3 matrix in closed form."""
    if S.shape[0] == 2:
        adj = jnp.stack([jnp.stack([S[1, 1], -S[0, 1]]), jnp.stack([-S[1, 0], S[0, 0]])])
    else:
        adj = adjugate(S)
    return adj, jnp.sum(S[0] * adj[:, 0])


@jax.custom_jvp
def solve_small(S: Float[Array, "k k"], v: Float[Array, " k"]) -> Float[Array, " k"]:
    """`S⁻¹ v` for a small nonsingular `S`, `k` = 2 or 3, by Cramer's rule (the adjugate over
    the determinant): used inside large `vmap`s, where a batched LAPACK solve is to be avoided.
    Differentiated as `Ṡ ↦ S⁻¹ (v̇ − Ṡ S⁻¹ v)` with the primal's adjugate (a custom JVP: the
    derivative of Cramer's rule written out is ~100 operations per trace, issue 24)."""
    adj, det = _adjugate_det(S)
    return mv(adj, v) / det


def _solve_small_jvp(primals, tangents):
    (S, v), (dS, dv) = primals, tangents
    adj, det = _adjugate_det(S)
    x = mv(adj, v) / det
    rhs = None if isinstance(dv, SymbolicZero) else dv  # v̇ − Ṡ x, without its symbolic zeros
    if not isinstance(dS, SymbolicZero):
        rhs = -mv(dS, x) if rhs is None else rhs - mv(dS, x)
    return x, jnp.zeros_like(x) if rhs is None else mv(adj, rhs) / det


solve_small.defjvp(_solve_small_jvp, symbolic_zeros=True)


@jax.custom_jvp
def householder_basis(u: Float[Array, " k"]) -> Float[Array, "k k-1"]:
    """Orthonormal basis (k, k−1) of `u⊥` for a unit vector `u` (k,): the last `k − 1` columns
    of the Householder reflection `I − 2 w wᵀ/‖w‖²`, `w = u ± e₁`, that maps `u` to `∓e₁` (the
    sign of `u₀` is taken so that nothing cancels). For a unit `u`, `‖w‖² = 2 (1 + |u₀|)` and
    `w_{1:} = u_{1:}`, so the columns are `e_j − w qᵀ`, `q = u_{1:}/(1 + |u₀|)`: a dozen
    operations, with the derivative of that formula written out (a custom JVP of a few more),
    since it is traced in every joint program and under every `jacfwd` (issue 24). Smooth in
    `u` away from the sign switch at `u₀ = 0`; `u` must be unit."""
    return _householder_parts(u)[0]


def _householder_parts(u):
    k = u.shape[0]
    s = jnp.where(u[0] >= 0, 1.0, -1.0).astype(u.dtype)
    w = jnp.concatenate([u[:1] + s, u[1:]])
    den = 1.0 + s * u[0]
    q = u[1:] / den
    return eye(k, k - 1, -1, dtype=u.dtype) - w[:, None] * q[None, :], (s, w, den, q)


@householder_basis.defjvp
def _householder_jvp(primals, tangents):
    (u,), (du,) = primals, tangents
    N, (s, w, den, q) = _householder_parts(u)
    dq = (du[1:] - q * (s * du[0])) / den
    return N, -(du[:, None] * q[None, :] + w[:, None] * dq[None, :])


def block_diag(B: Float[Array, "m k k"]) -> Float[Array, "m*k m*k"]:
    """The block-diagonal matrix (m·k, m·k) of `m` blocks (k, k), as one outer product with the
    identity (exact zeros off the blocks for finite `B`)."""
    m, k = B.shape[0], B.shape[1]
    return jnp.einsum("ij,iab->iajb", jnp.eye(m, dtype=B.dtype), B).reshape(m * k, m * k)


def _householder_rt(A):
    """`Rᵀ` (k, k) of the triangular factor of `A = Q R` (m, k), m > k, by k Householder
    reflections (a `lax.fori_loop`; Q is not formed; above the diagonal `Rᵀ` holds rounding).
    The reflections act on `Aᵀ` (k, m), whose rows are contiguous: each step is one reduction
    over the minor axis and one rank-one update (2.5× faster under `vmap` than on `A`)."""
    m, k = A.shape
    cols = jnp.arange(m)

    def reflect(j, At):
        x = jnp.where(cols >= j, jax.lax.dynamic_index_in_dim(At, j, axis=0, keepdims=False), 0.0)
        nx = jnp.sqrt(jnp.sum(x * x))
        alpha = jnp.where(jax.lax.dynamic_index_in_dim(x, j, keepdims=False) >= 0, -nx, nx)
        v = x - jnp.where(cols == j, alpha, 0.0)
        nv = jnp.sum(v * v)
        v = v * jnp.where(nv > 0, jax.lax.rsqrt(jnp.where(nv > 0, nv, 1.0)), 0.0)
        return At - (2.0 * jnp.sum(At * v, axis=1))[:, None] * v[None, :]

    return jax.lax.fori_loop(0, k, reflect, A.T)[:, :k]


def _jacobi_round(P, Q, k, eps):
    """One round of h disjoint rotations, row `i` of `P` with row `i` of `Q` (slots `i` and
    `2h−1−i` of the circle method), then the move of the slots (slot 0 fixed, the others one
    place on). A row is `[g | vᵀ]`: a column of `A V` (its first `k` entries) and the matching
    row of `Vᵀ`, turned together. 2h − 1 rounds pair every two slots once and bring every row
    back to its slot (a sweep)."""
    gp, gq = P[:, :k], Q[:, :k]
    a, b, c = jnp.sum(gp * gp, 1), jnp.sum(gq * gq, 1), jnp.sum(gp * gq, 1)
    turn = jnp.abs(c) > eps * jnp.sqrt(a * b)
    zeta = (b - a) / (2.0 * jnp.where(turn, c, 1.0))
    t = jnp.where(turn, jnp.where(zeta >= 0, 1.0, -1.0) / (jnp.abs(zeta) + jnp.sqrt(1.0 + zeta * zeta)), 0.0)
    cs = jax.lax.rsqrt(1.0 + t * t)
    sn = (cs * t)[:, None]
    cs = cs[:, None]
    Pn, Qn = cs * P - sn * Q, sn * P + cs * Q
    if P.shape[0] == 1:  # two slots: one pair, nothing moves
        return Pn, Qn
    return jnp.concatenate([Pn[:1], Qn[:1], Pn[1:-1]]), jnp.concatenate([Qn[1:], Pn[-1:]])


def _off_orthogonality(G):
    """`max_{i≠j} |g_i·g_j| / (‖g_i‖ ‖g_j‖)` over the rows of `G` (zero rows count as
    orthogonal to everything)."""
    Gm = jnp.matmul(G, G.T, precision=_HI)
    d = jnp.sqrt(diagonal(Gm))
    nrm = d[:, None] * d[None, :]
    r = jnp.where(nrm > 0, jnp.abs(Gm) / jnp.where(nrm > 0, nrm, 1.0), 0.0)
    return jnp.max(jnp.where(eye(G.shape[0], dtype=bool), 0.0, r))


def jacobi_svd(A: Float[Array, "m k"], max_sweeps: int = 30, return_converged: bool = False):
    """Thin SVD `(U, s, V)` of `A` (m, k) by one-sided (Hestenes) Jacobi, written out: `U` (m, k),
    `s` (k,) descending, `V` (k, k), `A = U diag(s) Vᵀ`; with `return_converged=True` also a
    bool: whether the columns of `A V` ended orthogonal to `k·eps` (`False` only when
    `max_sweeps` was hit; the factors are then those of the last sweep).

    A tall `A` is first reduced to its triangular factor `R` by Householder reflections (`A`
    and `R` have the same singular values and right vectors); then pairs of columns of `R V` are
    rotated until they are orthogonal: a sweep is k − 1 rounds of k/2 disjoint pairs (the
    circle method; one vectorised step per round, a `lax.fori_loop`), sweeps run in a
    `lax.while_loop` until the cosines of all pairs, measured after the sweep, are below
    `k·eps`, at most `max_sweeps`. The singular values are the column norms (one-sided Jacobi
    has high relative accuracy, so the null vector of a design matrix is as good as by
    `jnp.linalg.svd`); `U = A V / s` (zero columns for zero singular values). This is the
    batched form of the thin SVD (module docstring): under `vmap` it is elementwise arithmetic
    and static slices, no LAPACK kernel. Rows are padded to `k` when `m < k` (the padded rows of
    `U` are dropped).
    """
    m, k = A.shape
    A0 = A
    if m < k:
        A = jnp.concatenate([A, jnp.zeros((k - m, k), A.dtype)], axis=0)
    G = _householder_rt(A) if A.shape[0] > k else A.T
    X = jnp.concatenate([G, eye(k, dtype=A.dtype)], axis=1)  # rows [column of R V | row of Vᵀ]
    if k % 2:  # an even number of rows: a zero row joins when k is odd (never turned)
        X = jnp.concatenate([X, jnp.zeros((1, 2 * k), A.dtype)])
    h = X.shape[0] // 2
    eps = jnp.finfo(A.dtype).eps
    tol = k * eps

    def sweep(carry):
        P, Q, _, n = carry
        P, Q = jax.lax.fori_loop(0, 2 * h - 1, lambda _, c: _jacobi_round(*c, k, eps), (P, Q))
        return P, Q, _off_orthogonality(jnp.concatenate([P, Q])[:, :k]), n + 1

    def going(carry):
        return (carry[2] > tol) & (carry[3] < max_sweeps)

    P, Q = X[:h], X[h:][::-1]
    init = (P, Q, jnp.asarray(jnp.inf, A.dtype), jnp.zeros((), jnp.int32))
    P, Q, off, _ = jax.lax.while_loop(going, sweep, init)
    Y = jnp.concatenate([P, Q[::-1]])[:k]  # every row back in its slot
    G, Vt = Y[:, :k], Y[:, k:]
    s = jnp.sqrt(jnp.sum(G * G, axis=1))
    order = jnp.argsort(-s)
    s, V = s[order], Vt[order].T
    U = jnp.matmul(A0, V, precision=_HI) / jnp.where(s > 0, s, 1.0)
    return (U, s, V, off <= tol) if return_converged else (U, s, V)


def batched_by(written_out, chunk: int | None = None):
    """Decorator: the LAPACK-backed single-instance function `f` gets a `custom_vmap` rule that
    computes a batch with `written_out` (same signature and outputs, no LAPACK call) instead.

    One instance keeps its LAPACK call (small programs, exact factorisations); a `vmap` batch of
    it, whose batched LAPACK kernel could deadlock on the jax 0.10.2 CPU pool (module
    docstring), runs the written-out arithmetic elementwise over the batch. Arguments are
    arrays; unbatched ones are broadcast. Forward-mode autodiff goes through both (JAX
    differentiates the rule under `vmap`).

    `chunk`: a batch larger than this runs as a `lax.map` over blocks of `chunk` instances
    (padded with copies of the first), each a `vmap` of `written_out`: an iterative kernel's
    working set then stays in cache, and its loop stops when the block, not the whole batch,
    has converged (the Jacobi SVD at B = 250: 25–30 % faster with blocks of 32). Same values."""

    def run(axis_size, args):
        if chunk is None or axis_size <= chunk:
            return jax.vmap(written_out)(*args)
        nb = -(-axis_size // chunk)
        pad = nb * chunk - axis_size

        def blocks(a):
            a = jnp.concatenate([a, jnp.broadcast_to(a[:1], (pad,) + a.shape[1:])]) if pad else a
            return a.reshape((nb, chunk) + a.shape[1:])

        out = jax.lax.map(lambda xs: jax.vmap(written_out)(*xs), tuple(blocks(a) for a in args))
        return jax.tree.map(lambda o: o.reshape((nb * chunk,) + o.shape[2:])[:axis_size], out)

    def deco(f):
        kernel = custom_batching.custom_vmap(f)

        @kernel.def_vmap
        def _rule(axis_size, in_batched, *args):
            if not any(jax.tree.leaves(in_batched)):
                out = f(*args)
                return out, jax.tree.map(lambda _: False, out)
            args = [a if b else jnp.broadcast_to(a, (axis_size,) + jnp.shape(a)) for a, b in zip(args, in_batched, strict=True)]
            out = run(axis_size, args)
            return out, jax.tree.map(lambda _: True, out)

        return functools.wraps(f)(kernel)

    return deco


def _singular_values_written_out(A):
    return jacobi_svd(A)[1]


@batched_by(_singular_values_written_out)
def singular_values(A: Float[Array, "m k"]) -> Float[Array, " k"]:
    """The singular values of `A` (m, k), descending, padded with zeros to k when
    m < k: LAPACK for one instance, [`jacobi_svd`][] under `vmap`."""
    s = jnp.linalg.svd(A, compute_uv=False)
    return jnp.concatenate([s, jnp.zeros(A.shape[1] - s.shape[0], s.dtype)]) if s.shape[0] < A.shape[1] else s


def _cholesky_loop(S):
    """Lower Cholesky factor of `S` (k, k), a `lax.fori_loop` over its columns (k small ops a
    step, not the k³/6 unrolled ones of [`cholesky`][]: this is inlined into batched solver
    loops)."""
    k = S.shape[0]
    rows = jnp.arange(k)

    def column(j, L):
        c = jax.lax.dynamic_index_in_dim(S, j, axis=1, keepdims=False) - jnp.matmul(L, L[j], precision=_HI)
        d = jnp.sqrt(jax.lax.dynamic_index_in_dim(c, j, keepdims=False))
        return L.at[:, j].set(jnp.where(rows > j, c / d, jnp.where(rows == j, d, 0.0)))

    return jax.lax.fori_loop(0, k, column, jnp.zeros_like(S))


def _forward_loop(L, B):
    """`L⁻¹ B` by forward substitution, a `lax.fori_loop` over the rows."""

    def row(i, Y):
        return Y.at[i].set((B[i] - jnp.matmul(L[i], Y, precision=_HI)) / L[i, i])

    return jax.lax.fori_loop(0, L.shape[0], row, jnp.zeros_like(B))


def _back_loop(L, Y):
    """`L⁻ᵀ Y` by back substitution, a `lax.fori_loop` over the rows."""
    k = L.shape[0]

    def row(t, X):
        i = k - 1 - t
        return X.at[i].set((Y[i] - jnp.matmul(L[:, i], X, precision=_HI)) / L[i, i])

    return jax.lax.fori_loop(0, k, row, jnp.zeros_like(Y))


def _spd_solve_written_out(S, B):
    L = _cholesky_loop(S)
    return _back_loop(L, _forward_loop(L, B))


@batched_by(_cholesky_loop)
def cholesky_factor(S: Float[Array, "k k"]) -> Float[Array, "k k"]:
    """Lower Cholesky factor of one SPD `S` (k, k) of any size: LAPACK for one instance, a
    column loop under `vmap` (NaN where `S` is not positive definite). [`cholesky`][] is the
    unrolled form for small stacks."""
    return jnp.linalg.cholesky(S)


@batched_by(_forward_loop)
def solve_lower(L: Float[Array, "k k"], B: Float[Array, "k m"]) -> Float[Array, "k m"]:
    """`L⁻¹ B` for one lower-triangular `L` (k, k): LAPACK for one instance, a row loop under
    `vmap`. [`lower_solve`][] is the unrolled form for small stacks."""
    return jax.lax.linalg.triangular_solve(L, B, left_side=True, lower=True)


@batched_by(_back_loop)
def solve_lower_t(L: Float[Array, "k k"], Y: Float[Array, "k m"]) -> Float[Array, "k m"]:
    """`L⁻ᵀ Y` for one lower-triangular `L` (k, k): LAPACK for one instance, a row loop under
    `vmap` (with [`solve_lower`][] it solves `L Lᵀ X = B`)."""
    return jax.lax.linalg.triangular_solve(L, Y, left_side=True, lower=True, transpose_a=True, conjugate_a=True)


def cho_solve(L: Float[Array, "k k"], B: Float[Array, "k m"]) -> Float[Array, "k m"]:
    """`(L Lᵀ)⁻¹ B` from the lower Cholesky factor `L`: [`solve_lower`][] then
    [`solve_lower_t`][] (the two triangular solves of `jax.scipy.linalg.cho_solve` for one
    instance, row loops under `vmap`)."""
    return solve_lower_t(L, solve_lower(L, B))


def _pinv_written_out(A, rtol):
    U, s, V = jacobi_svd(A)
    cut = rtol * s[0]
    return jnp.matmul(V * jnp.where(s > cut, 1.0 / jnp.where(s > cut, s, 1.0), 0.0), U.T, precision=_HI)


def pinv_stack(A: Float[Array, "*batch k k"]) -> Float[Array, "*batch k k"]:
    """Moore–Penrose pseudo-inverses of a stack of small square matrices, from their SVDs
    ([`jacobi_svd`][], written out: no batched LAPACK kernel), singular values below
    `10·k·eps·s_max` dropped (`jnp.linalg.pinv`'s default)."""
    k = A.shape[-1]
    rtol = 10.0 * k * jnp.finfo(A.dtype).eps
    return jax.vmap(lambda a: _pinv_written_out(a, rtol))(A.reshape((-1, k, k))).reshape(A.shape)


def _sqrt_psd_written_out(C):
    L = cholesky(C)
    U, s, _ = jacobi_svd(C)  # C symmetric PSD: its SVD is its eigendecomposition
    S = jnp.matmul(U * jnp.sqrt(s), U.T, precision=_HI)
    return jnp.where(jnp.all(jnp.isfinite(L)), L, S)


# --------------------------------------------------------------------------------------------
# LAPACK-backed: one instance, or a fallback that needs a factorisation


@batched_by(_spd_solve_written_out)
def spd_solve(S: Float[Array, "k k"], B: Float[Array, "k m"]) -> Float[Array, "k m"]:
    """`S⁻¹ B` for a symmetric positive-definite `S`: a Cholesky factorisation, then two
    triangular solves (LAPACK for one instance, [`cholesky`][] and its substitutions under
    `vmap`; NaN where `S` is not positive definite)."""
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
    Q = eye(9, dtype=M.dtype) - jnp.outer(hn, hn)
    P = Q @ M @ Q
    P = 0.5 * (P + P.T) + jnp.outer(hn, hn) * trace(M) / 9.0
    return Q @ spd_solve(P, Q)


def sqrt_psd(C: Float[Array, "*batch k k"]) -> Float[Array, "*batch k k"]:
    """A factor `L` with `L Lᵀ = C` per matrix of a stack of symmetric positive semi-definite
    matrices: the Cholesky factor, or, where that fails (a singular PSD matrix), the symmetric
    square root `U diag(√s) Uᵀ` from its SVD (= its eigendecomposition). Both are written out
    ([`cholesky`][], [`jacobi_svd`][]), so a stack, or a `vmap` of it, calls no batched LAPACK
    kernel, and one is selected per matrix: a batch may mix regular and singular matrices."""
    k = C.shape[-1]
    flat = C.reshape((-1, k, k))
    return jax.vmap(_sqrt_psd_written_out)(flat).reshape(C.shape)


def transfer_points(H, x):
    """`π(H (x, 1))` (n, 2) for `H` (3, 3) and points `x` (n, 2): the homography applied to
    points and dehomogenised (eq. 36), unchecked."""
    xh = jnp.concatenate([x, jnp.ones_like(x[:, :1])], axis=1)
    y = jnp.matmul(xh, H.T, precision=jax.lax.Precision.HIGHEST)
    return y[:, :2] / y[:, 2:]
