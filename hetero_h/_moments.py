"""A LAPACK-free kernel for the normalised DLT: the 9×9 normal matrix from point moments and its
smallest eigenvector, with the exact derivative (SPEC §3).

In *normalised* coordinates the DLT design matrix `A` is well conditioned (s1/s8 ≈ 3), so the
smallest eigenvector of the normal matrix $N = A^\\top A$ equals the SVD null vector of `A` to
rounding: squaring the condition number costs nothing there (it does in pixels, where `dlt`
keeps the SVD). With $\\tilde x = (x_1, x_2, 1)$ of view 1, $(u, v)$ the point of view 2,
$S = \\tilde x \\tilde x^\\top$ and per-point weights $w$ (0/1 for a mask), the two-row DLT has

$$N = \\sum_i w_i \\begin{bmatrix} S & 0 & -uS \\\\ 0 & S & -vS \\\\ -uS & -vS & (u^2+v^2)S
  \\end{bmatrix}_i ,$$

i.e. 24 point moments; the three-row DLT of eq. 10 adds the third row's products,
`[[ (1+v²)S, −uvS, −uS ], [−uvS, (1+u²)S, −vS], [−uS, −vS, (u²+v²)S]]` (36 moments).

The eigen-solver is written out in scalar operations (no LAPACK call, nothing batched inside
XLA's LAPACK wrappers, so nothing that can deadlock; under `vmap` XLA fuses it into a few
elementwise loops): a Cholesky factorisation of $N + \\delta I$ ($\\delta$ = a few ulps of
$\\mathrm{tr}\\,N$), then block inverse iteration on two vectors with a 2×2 Rayleigh–Ritz step,
stopped when the residual $\\lVert N v - \\theta v\\rVert \\le \\tau\\, \\mathrm{tr}\\,N$ (the
vector is then an exact eigenvector of a matrix within $\\tau\\,\\mathrm{tr}\\,N$ of `N`, as
good as LAPACK's), bounded by `max_steps`. The convergence rate per step is
$\\lambda_9/\\lambda_7$, so a few steps suffice unless the null direction is nearly undetermined.

The tangent is the exact derivative of the smallest eigenvector,

$$\\Delta v_9 = -\\sum_{i<9} v_i \\frac{v_i^\\top \\Delta N\\, v_9}{\\lambda_i - \\lambda_9}
  = -(I - v_9 v_9^\\top)\\, K^{-1} \\Delta N\\, v_9 ,\\qquad
  K = N - \\lambda_9 I + \\mu\\, v_9 v_9^\\top ,$$

(any μ > 0; `K` is positive definite whenever λ8 > λ9), which with $\\Delta N = \\Delta A^\\top A
+ A^\\top \\Delta A$ is the SVD formula of `_nullspace` ($\\lambda_i = s_i^2$).
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import custom_batching
from jaxtyping import Array, Float

_HI = jax.lax.Precision.HIGHEST

#: shift of the Cholesky factorisation, in units of eps · tr N
_SHIFT = 16.0
#: residual tolerance of the eigenvector, in units of eps · tr N
_RESIDUAL = 64.0
#: default bound on the inverse-iteration steps
MAX_STEPS = 256


# --------------------------------------------------------------------------- moments


def _monomials(xn):
    """`(1, x, y, x², xy, y²)` per point: (n, 6)."""
    a, b = xn[:, 0], xn[:, 1]
    return jnp.stack([jnp.ones_like(a), a, b, a * a, a * b, b * b], axis=1)


def _s_block(m):
    """`Σ f S` (3, 3) from the six weighted monomial sums `m` (…, 6) = Σ f (1, x, y, x², xy, y²)."""
    return jnp.stack(
        [
            jnp.stack([m[..., 3], m[..., 4], m[..., 1]], -1),
            jnp.stack([m[..., 4], m[..., 5], m[..., 2]], -1),
            jnp.stack([m[..., 1], m[..., 2], m[..., 0]], -1),
        ],
        -2,
    )


def normal_matrix(
    xn: Float[Array, "n 2"], xpn: Float[Array, "n 2"], w: Float[Array, " n"] | None = None, rows: int = 2
):
    """`(N, scatter1, scatter2)`: the DLT normal matrix `AᵀA` (9, 9) of the (normalised) points,
    and the weighted second moments `(Σx², Σxy, Σy²)` (3,) of each view.

    **Arguments:** `xn`, `xpn` (n, 2) points (already normalised by the caller), `w` (n,)
    per-point weights (0/1 for a mask; None: all 1), `rows` 2 or 3 (eq. 10).

    **Returns:** `N` equal to `design_matrix(xn, xpn, rows).T @ diag(w) @ design_matrix(...)`;
    the scatters are about the origin (the centroid for normalised points).
    """
    g = _monomials(xn)
    if w is not None:
        g = g * w[:, None]
    u, v = xpn[:, 0], xpn[:, 1]
    one = jnp.ones_like(u)
    if rows == 2:
        f = jnp.stack([one, u, v, u * u + v * v, u * u, u * v], axis=1)
    else:
        f = jnp.stack([one, u, v, u * u, u * v, v * v], axis=1)
    m = jnp.einsum("pa,pb->ab", f, g, precision=_HI)  # (k, 6) weighted moments
    S0, Su, Sv = _s_block(m[0]), _s_block(m[1]), _s_block(m[2])
    z = jnp.zeros_like(S0)
    if rows == 2:
        Sr = _s_block(m[3])
        N = jnp.block([[S0, z, -Su], [z, S0, -Sv], [-Su, -Sv, Sr]])
        s2 = jnp.stack([m[4, 0], m[5, 0], m[3, 0] - m[4, 0]])
    else:
        Suu, Suv, Svv = _s_block(m[3]), _s_block(m[4]), _s_block(m[5])
        N = jnp.block([[S0 + Svv, -Suv, -Su], [-Suv, S0 + Suu, -Sv], [-Su, -Sv, Suu + Svv]])
        s2 = jnp.stack([m[3, 0], m[4, 0], m[5, 0]])
    s1 = jnp.stack([m[0, 3], m[0, 4], m[0, 5]])
    return N, s1, s2


def scatter_eigenvalues(s: Float[Array, " 3"]):
    """Eigenvalues `(λ+, λ−)` of the 2×2 scatter `[[a, b], [b, c]]`, `s = (a, b, c)`, closed-form
    (λ− as det/λ+, without cancellation in the subtraction)."""
    a, b, c = s[0], s[1], s[2]
    lp = 0.5 * (a + c) + jnp.sqrt(0.25 * (a - c) ** 2 + b * b)
    lm = (a * c - b * b) / jnp.where(lp > 0, lp, 1.0)
    return lp, lm


def singularity_measure(H: Float[Array, "3 3"]) -> Float[Array, ""]:
    """`3√3 |det H| / ‖H‖_F³` ∈ [0, 1], closed-form: 1 for a multiple of an orthogonal matrix,
    `≤ 3√3 (σ2/σ1)(σ3/σ1)` and 0 for a singular H. (`|det|/(‖H‖‖adj H‖)`, closer to σ3/σ1,
    cannot resolve nearly rank-1 matrices: det and adj are then both rounding.)"""
    c0, c1, c2 = H[:, 0], H[:, 1], H[:, 2]
    det = jnp.dot(c0, jnp.cross(c1, c2), precision=_HI)
    nrm = jnp.sqrt(jnp.sum(H * H))
    return 3.0 * np.sqrt(3.0) * jnp.abs(det) / jnp.where(nrm > 0, nrm, 1.0) ** 3


# --------------------------------------------------------------------------- written-out 9×9 algebra


def _entries(M):
    k = M.shape[0]
    return [[M[i, j] for j in range(k)] for i in range(k)]


def _cholesky(a, floor):
    """Lower Cholesky factor of the symmetric matrix `a` (list of lists of scalars), as the rows
    of `L` and the reciprocal diagonal; pivots below `floor` are raised to it (no NaN)."""
    k = len(a)
    L = [[None] * k for _ in range(k)]
    inv = [None] * k
    for j in range(k):
        s = a[j][j]
        for m in range(j):
            s = s - L[j][m] * L[j][m]
        d = jnp.sqrt(jnp.maximum(s, floor))
        L[j][j], inv[j] = d, 1.0 / d
        for i in range(j + 1, k):
            t = a[i][j]
            for m in range(j):
                t = t - L[i][m] * L[j][m]
            L[i][j] = t * inv[j]
    return L, inv


def _solve(L, inv, b):
    """`(L Lᵀ)⁻¹ b` for a list `b` of k scalars (or arrays of a common shape)."""
    k = len(b)
    y = [None] * k
    for i in range(k):
        t = b[i]
        for m in range(i):
            t = t - L[i][m] * y[m]
        y[i] = t * inv[i]
    return _back(L, inv, y)


def _back(L, inv, y):
    """`L⁻ᵀ y`."""
    k = len(y)
    x = [None] * k
    for i in reversed(range(k)):
        t = y[i]
        for m in range(i + 1, k):
            t = t - L[m][i] * x[m]
        x[i] = t * inv[i]
    return x


def _ritz(N, Z):
    """2×2 Rayleigh–Ritz of `N` on the orthonormal columns of `Z` (9, 2):
    `(v9, v8, θ9, θ8, ‖N v9 − θ9 v9‖)`."""
    NZ = jnp.matmul(N, Z, precision=_HI)
    g11, g12, g22 = jnp.dot(Z[:, 0], NZ[:, 0]), jnp.dot(Z[:, 0], NZ[:, 1]), jnp.dot(Z[:, 1], NZ[:, 1])
    # rotation (c, s) diagonalising [[g11, g12], [g12, g22]] (the classical Jacobi angle)
    tau = (g22 - g11) / (2.0 * jnp.where(g12 == 0, 1.0, g12))
    t = jnp.where(g12 == 0, 0.0, jnp.sign(tau + (tau == 0)) / (jnp.abs(tau) + jnp.sqrt(1.0 + tau * tau)))
    c = 1.0 / jnp.sqrt(1.0 + t * t)
    s = t * c
    l1, l2 = g11 - t * g12, g22 + t * g12  # eigenvalues for (c z1 − s z2), (s z1 + c z2)
    R = jnp.stack([jnp.stack([c, s]), jnp.stack([-s, c])])
    first = l1 <= l2
    R = jnp.where(first, R, R[:, ::-1])
    W, NW = jnp.matmul(Z, R, precision=_HI), jnp.matmul(NZ, R, precision=_HI)
    th9, th8 = jnp.minimum(l1, l2), jnp.maximum(l1, l2)
    res = jnp.linalg.norm(NW[:, 0] - th9 * W[:, 0])
    return W[:, 0], W[:, 1], th9, th8, res


# --------------------------------------------------------------------------- the eigen-solver


def _sub(a, rows, cols, shift=None):
    return [[a[i][j] + (shift if (shift is not None and i == j) else 0.0) for j in cols] for i in rows]


def _block_factor(a, shift):
    """Cholesky of `N + shift·I` for the two-row structure `[[A, 0, B1], [0, A, B2], [B1ᵀ, B2ᵀ, D]]`
    (3×3 blocks): the factor of `A`, `W = A⁻¹ [B1, B2]` and the factor of the Schur complement
    `C = D − B1ᵀ W1 − B2ᵀ W2` (the block form of the same Cholesky factorisation). Each entry of
    `W` is a (2, 3) array (`W1`, `W2` side by side), so the graph stays small."""
    r0, r2 = range(3), range(6, 9)
    LA = _cholesky(_sub(a, r0, r0, shift), shift)
    B = [jnp.stack([jnp.stack([a[i][6 + j] for j in r0]), jnp.stack([a[3 + i][6 + j] for j in r0])]) for i in r0]
    W = _solve(*LA, B)  # W[k] (2, 3): rows k of A⁻¹B1 and A⁻¹B2
    D = _sub(a, r2, r2, shift)
    BW = sum(B[k][:, :, None] * W[k][:, None, :] for k in r0)  # (2, 3, 3): B_kᵀ W_k summed
    G = BW[0] + BW[1]
    C = [[D[i][j] - G[i, j] for j in r0] for i in r0]
    return _barrier((LA, B, W, _cholesky(C, shift)))


def _block_solve(F, b):
    """`(N + shift·I)⁻¹ b` with the factors of [`_block_factor`][]; `b`: 9 arrays of one shape."""
    LA, B, W, LC = F
    y = _solve(*LA, [jnp.stack([b[i], b[3 + i]]) for i in range(3)])  # y[k] (2, …)
    r3 = [b[6 + i] - sum(B[k][0, i] * y[k][0] + B[k][1, i] * y[k][1] for k in range(3)) for i in range(3)]
    x3 = _solve(*LC, r3)
    x12 = [y[i] - sum(_bcast(W[i][:, j], x3[j]) * x3[j] for j in range(3)) for i in range(3)]
    return _barrier([x12[i][0] for i in range(3)] + [x12[i][1] for i in range(3)] + x3)


def _barrier(tree):
    """Materialise `tree` here: without it XLA fuses chains of these written-out scalar
    programs into each consumer and duplicates them (compile time grew tenfold per solve)."""
    return jax.lax.optimization_barrier(tree)


def _bcast(w, x):
    """`w` (2,) shaped to multiply a stacked pair of arrays like `x`."""
    return w.reshape((2,) + (1,) * jnp.ndim(x))


def _start_vectors(F, dtype):
    """Two start vectors (as one stacked pair per entry): the inverse applied to two sign
    patterns (the small pivots of the factor point to the near-null directions, Wilkinson's
    start for inverse iteration)."""
    signs = jnp.asarray([1.0, -1.0], dtype)
    return _block_solve(F, [jnp.ones(2, dtype) if k % 2 == 0 else signs for k in range(9)])


def _orthonormal_columns(z):
    """Gram–Schmidt on a stacked pair (9 arrays of shape (2,)): `Z` (9, 2)."""
    Z = jnp.stack(z)
    p = Z[:, 0] / jnp.linalg.norm(Z[:, 0])
    q = Z[:, 1] - p * jnp.dot(p, Z[:, 1])
    return jnp.stack([p, q / jnp.linalg.norm(q)], axis=1)


@functools.partial(jax.jit, static_argnames="max_steps")
def smallest_eigenpairs(N: Float[Array, "9 9"], max_steps: int = MAX_STEPS):
    """The two smallest eigenpairs of the two-row DLT normal matrix `N` by block inverse iteration.

    **Arguments:** `N` (9, 9) from [`normal_matrix`][] with `rows=2` (symmetric PSD, with the
    block structure `[[A, 0, B1], [0, A, B2], [B1ᵀ, B2ᵀ, D]]` that the factorisation uses);
    `max_steps` ≥ 1 bounds the inverse-iteration steps.

    **Returns:** `(v9, lam9, lam8, steps, converged)`: `v9` (9,) unit (sign arbitrary), the
    smallest eigenvalue `lam9`, a Ritz estimate `lam8` ≥ λ8 of the second smallest (rough: see
    [`second_eigenvalue`][] for an accurate one), the steps taken and whether the residual
    test `‖N v9 − lam9 v9‖ ≤ 64 eps tr N` passed. Not differentiable (see
    [`smallest_eigenvector`][]).
    """
    dtype = N.dtype
    eps = jnp.finfo(dtype).eps
    tr = jnp.trace(N)
    scale = jnp.where(tr > 0, tr, 1.0)
    a = _entries(N)
    F = _block_factor(a, _SHIFT * eps * scale)
    Z = _orthonormal_columns(_start_vectors(F, dtype))
    tol = _RESIDUAL * eps * scale

    def step(p, q):
        Z = _orthonormal_columns(_block_solve(F, list(jnp.stack([p, q], axis=1))))
        return _ritz(N, Z)

    def cond(state):
        return (state[4] > tol) & (state[5] < max_steps)

    def body(state):
        return (*step(state[0], state[1]), state[5] + 1)

    inf = jnp.asarray(jnp.inf, dtype)
    init = (Z[:, 0], Z[:, 1], inf, inf, inf, jnp.asarray(0, jnp.int32))
    v9, v8, th9, th8, res, steps = jax.lax.while_loop(cond, body, init)
    return v9, jnp.maximum(th9, 0.0), th8, steps, res <= tol


#: instances per chunk when [`smallest_eigenpairs`][] is batched (see `_batched_eigenpairs`)
CHUNK = 256


@functools.partial(custom_batching.custom_vmap)
def _eigenpairs(N):
    return smallest_eigenpairs(N)


@_eigenpairs.def_vmap
def _batched_eigenpairs(axis_size, in_batched, N):
    """Under `vmap`, run the written-out solver on chunks of `CHUNK` instances (`lax.map`):
    XLA then keeps each chunk's intermediates in cache (measured 5× faster than one vmap over
    8192 instances, which streams every scalar intermediate through memory), and a slowly
    converging instance only prolongs the loop of its own chunk."""
    (batched,) = in_batched
    if not batched:
        out = smallest_eigenpairs(N)
        return out, (False,) * len(out)
    if jax.default_backend() != "cpu":  # accelerators want the whole batch at once
        return jax.vmap(smallest_eigenpairs)(N), (True,) * 5
    out = jax.lax.map(smallest_eigenpairs, N, batch_size=min(CHUNK, axis_size))
    return out, (True,) * len(out)


@functools.partial(jax.jit, static_argnames="shift_all")
def _pseudo_solve(N, v9, lam9, shift_all: bool, B):
    """`−(I − v9 v9ᵀ) K⁻¹ B` for `B` (9, …), `K = N − lam9·(I or v9 v9ᵀ) + μ v9 v9ᵀ`, μ = tr N / 9:
    the exact derivative (`shift_all=True`, denominators λ_i − λ9) or eq. 16 (`False`, λ_i)."""
    eps = jnp.finfo(N.dtype).eps
    mu = jnp.trace(N) / 9.0
    P = jnp.outer(v9, v9)
    K = N + (mu - (0.0 if shift_all else lam9)) * P - (lam9 * jnp.eye(9, dtype=N.dtype) if shift_all else 0.0)
    L, inv = _barrier(_cholesky(_entries(K), _SHIFT * eps * mu))
    x = jnp.stack(_solve(L, inv, [B[i] for i in range(9)]))
    return -(x - jnp.tensordot(v9, jnp.tensordot(v9, x, axes=1), axes=0))


# --------------------------------------------------------------------------- differentiable map


@functools.partial(jax.custom_jvp, nondiff_argnums=(1,))
def smallest_eigenvector(N: Float[Array, "9 9"], max_steps: int = MAX_STEPS):
    """`(v9, aux)`: the unit smallest eigenvector of the symmetric PSD `N` (sign arbitrary) and
    `aux = (lam9, lam8, steps, converged)` as floats (read them under `stop_gradient`).

    The tangent of `v9` is the exact derivative (module docstring), finite whenever λ8 > λ9;
    `aux` has a zero tangent.
    """
    v9, lam9, lam8, steps, ok = _eigenpairs(N) if max_steps == MAX_STEPS else smallest_eigenpairs(N, max_steps)
    return v9, jnp.stack([lam9, lam8, steps.astype(N.dtype), ok.astype(N.dtype)])


@smallest_eigenvector.defjvp
def _smallest_eigenvector_jvp(max_steps, primals, tangents):
    (N,), (dN,) = primals, tangents
    v9, aux = smallest_eigenvector.fun(N, max_steps)
    g = jnp.matmul(dN, v9, precision=_HI)
    dv = _pseudo_solve(N, v9, aux[0], True, g)
    return (v9, aux), (dv, jnp.zeros_like(aux))


@functools.partial(jax.jit, static_argnames="squarings")
def second_eigenvalue(N: Float[Array, "9 9"], v9: Float[Array, " 9"], squarings: int = 7):
    """λ8, the second-smallest eigenvalue of `N`, given its smallest eigenvector `v9`.

    `P = (N + μ v9 v9ᵀ)⁻¹ − v9 v9ᵀ/μ` has the eigenvalues 1/λ_i (i < 9) and 0; `2^squarings`
    powers of it (by repeated squaring, rescaled) applied to its own largest column give a
    vector along v8 (and any eigenvector whose λ is within a factor (1 + 1/2^squarings)), whose
    Rayleigh quotient of `N` is returned: an upper bound of λ8, relative error ≤ ~1/(2e·2^s)
    when λ7 ≈ λ8 (0.07% for s = 7) and at rounding otherwise. Costs about as much as the
    eigenvector itself; jit drops it when the caller does not use it (no info requested).
    """
    eps = jnp.finfo(N.dtype).eps
    mu = jnp.trace(N) / 9.0
    P9 = jnp.outer(v9, v9)
    L, inv = _barrier(_cholesky(_entries(N + mu * P9), _SHIFT * eps * mu))
    P = jnp.stack(_solve(L, inv, [jnp.eye(9, dtype=N.dtype)[i] for i in range(9)])) - P9 / mu
    P = 0.5 * (P + P.T)
    X = P
    for _ in range(squarings):
        X = jnp.matmul(X, X, precision=_HI)
        X = X / jnp.trace(X)
    z = jnp.matmul(P, jax.nn.one_hot(jnp.argmax(jnp.diagonal(P)), 9, dtype=N.dtype), precision=_HI)
    y = jnp.matmul(X, z, precision=_HI)
    y = y - v9 * jnp.dot(v9, y, precision=_HI)
    return jnp.dot(y, jnp.matmul(N, y, precision=_HI), precision=_HI) / jnp.dot(y, y, precision=_HI)
