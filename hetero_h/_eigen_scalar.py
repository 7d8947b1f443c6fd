"""The written-out eigen-solver of the 9×9 two-row DLT normal matrix: its algebra in scalar
operations (Cholesky factorisation, substitutions, 2×2 Rayleigh–Ritz) and block inverse iteration,
no LAPACK call (`docs/design.md`, "Moments kernel")."""

import functools

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

#: shift of the Cholesky factorisation, in units of eps · tr N
SHIFT = 16.0
#: residual tolerance of the eigenvector, in units of eps · tr N
RESIDUAL = 64.0
#: default bound on the inverse-iteration steps
MAX_STEPS = 256


# --------------------------------------------------------------------------- written-out 9×9 algebra


def entries(M):
    k = M.shape[0]
    return [[M[i, j] for j in range(k)] for i in range(k)]


def cholesky(a, floor):
    """Lower Cholesky factor of the symmetric matrix `a` (list of lists of scalars), as the rows
    of `L` and the reciprocal diagonal; pivots below `floor` are raised to it (no NaN)."""
    k = len(a)
    L = [[None] * k for _ in range(k)]
    inv = [None] * k
    for j in range(k):
        s = a[j][j]
        for m in range(j):
            s = s - L[j][m] * L[j][m]
        s = jnp.maximum(s, floor)
        # sqrt(1/s), not 1/sqrt(s): XLA rewrites the latter to rsqrt, 4× slower on CPU
        L[j][j], inv[j] = jnp.sqrt(s), jnp.sqrt(1.0 / s)
        for i in range(j + 1, k):
            t = a[i][j]
            for m in range(j):
                t = t - L[i][m] * L[j][m]
            L[i][j] = t * inv[j]
    return L, inv


def solve(L, inv, b):
    """`(L Lᵀ)⁻¹ b` for a list `b` of k scalars (or arrays of a common shape)."""
    return _back(L, inv, _forward(L, inv, b))


def _forward(L, inv, b):
    """`L⁻¹ b`."""
    k = len(b)
    y = [None] * k
    for i in range(k):
        t = b[i]
        for m in range(i):
            t = t - L[i][m] * y[m]
        y[i] = t * inv[i]
    return y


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


def _dot(p, q):
    return sum(a * b for a, b in zip(p, q, strict=True))


def _matvec(N, p):
    """`N p` for the entries `N` (lists) of the two-row structure (blocks (0, 1), (1, 0) zero)."""
    blocks = (range(0, 3), range(6, 9)), (range(3, 9),), (range(0, 9),)
    return [sum(N[i][j] * p[j] for r in blocks[i // 3] for j in r) for i in range(9)]


def scaled(p):
    """`p / max|p_i|` (one division; inverse iteration only needs the direction)."""
    m = jnp.abs(p[0])
    for t in p[1:]:
        m = jnp.maximum(m, jnp.abs(t))
    r = 1.0 / jnp.where(m > 0, m, 1.0)
    return [t * r for t in p]


def _orthogonalised(p, q):
    """The pair `(p, q)` rescaled, `q` made orthogonal to `p` (Gram–Schmidt, no square root)."""
    p = scaled(p)
    c = _dot(p, q) / _dot(p, p)
    return p, scaled([b - c * a for a, b in zip(p, q, strict=True)])


def _unit(p):
    r = jnp.sqrt(1.0 / _dot(p, p))
    return [t * r for t in p]


def ritz2(g11, g12, g22):
    """The 2×2 Rayleigh–Ritz problem `[[g11, g12], [g12, g22]]`, closed-form: `(θ9, θ8, a, b)`,
    θ9 ≤ θ8 and `(a, b)` the unit eigenvector of θ9."""
    h = 0.5 * (g11 - g22)
    th8 = 0.5 * (g11 + g22) + jnp.sqrt(h * h + g12 * g12)
    th9 = (g11 * g22 - g12 * g12) / jnp.where(th8 > 0, th8, 1.0)  # det/θ8: no cancellation
    # eigenvector of θ9: the better conditioned of two equivalent forms
    a1, b1, a2, b2 = g22 - th9, -g12, g12, th9 - g11
    first = jnp.abs(a1) + jnp.abs(b1) >= jnp.abs(a2) + jnp.abs(b2)
    a, b = jnp.where(first, a1, a2), jnp.where(first, b1, b2)
    a = jnp.where((a == 0) & (b == 0), 1.0, a)
    r = jnp.sqrt(1.0 / (a * a + b * b))
    return th9, th8, a * r, b * r


def _ritz(N, p, q):
    """2×2 Rayleigh–Ritz of `N` (entries) on span(p, q), closed-form:
    `(v9, v8, θ9, θ8, ‖N v9 − θ9 v9‖²)` with `v9`, `v8` unit, θ9 ≤ θ8."""
    p = _unit(p)
    c = _dot(p, q)
    q = _unit([b - c * a for a, b in zip(p, q, strict=True)])
    Np, Nq = _matvec(N, p), _matvec(N, q)
    th9, th8, a, b = ritz2(_dot(p, Np), _dot(p, Nq), _dot(q, Nq))
    v9 = [a * s + b * t for s, t in zip(p, q, strict=True)]
    v8 = [a * t - b * s for s, t in zip(p, q, strict=True)]
    res2 = sum((a * s + b * t - th9 * v) ** 2 for s, t, v in zip(Np, Nq, v9, strict=True))
    return v9, v8, th9, th8, res2


# --------------------------------------------------------------------------- the eigen-solver


def block_factor(a, shift):
    """Cholesky factor of `N + shift·I` for the two-row structure
    `[[A, 0, B1], [0, A, B2], [B1ᵀ, B2ᵀ, D]]` (3×3 blocks, entries as lists):
    `L = [[L_A, 0, 0], [0, L_A, 0], [M1ᵀ, M2ᵀ, L_C]]` with `M_i = L_A⁻¹ B_i` and `L_C` the
    factor of the Schur complement `C = D − M1ᵀM1 − M2ᵀM2` — the 9×9 Cholesky factorisation
    itself (backward stable: forming `A⁻¹ B_i` instead loses `cond(A)` when a view is nearly
    collinear), at a quarter of its cost. Returns `(L_A, M1, M2, L_C)`, `M_i` by columns."""
    r = range(3)
    LA = cholesky([[a[i][j] + (shift if i == j else 0.0) for j in r] for i in r], shift)
    M1 = [_forward(*LA, [a[i][6 + j] for i in r]) for j in r]  # M1[j] = column j of L_A⁻¹ B1
    M2 = [_forward(*LA, [a[3 + i][6 + j] for i in r]) for j in r]
    C = [[a[6 + i][6 + j] + (shift if i == j else 0.0) - _dot(M1[i], M1[j]) - _dot(M2[i], M2[j]) for j in r]
         for i in r]
    return LA, M1, M2, cholesky(C, shift)


def block_solve(F, b):
    """`(N + shift·I)⁻¹ b` with the factor `F` of [`block_factor`][]; `b` a list of 9."""
    LA, M1, M2, LC = F
    r = range(3)
    y1, y2 = _forward(*LA, b[0:3]), _forward(*LA, b[3:6])
    x3 = solve(*LC, [b[6 + j] - _dot(M1[j], y1) - _dot(M2[j], y2) for j in r])
    x1 = _back(*LA, [y1[i] - sum(M1[j][i] * x3[j] for j in r) for i in r])
    x2 = _back(*LA, [y2[i] - sum(M2[j][i] * x3[j] for j in r) for i in r])
    return x1 + x2 + x3


def barrier(tree):
    """Materialise `tree` here: without it XLA fuses chains of these written-out scalar
    programs into each consumer and duplicates them (compile time grew tenfold per solve)."""
    return jax.lax.optimization_barrier(tree)


#: inverse-iteration steps taken before the loop with its Ritz step and residual test; at
#: typical noise (λ9/λ8 ≈ 1e-4) the start solve and 3 steps pass the test
FIXED_STEPS = 2


def _step(F, p, q):
    """One step of subspace inverse iteration on the pair `(p, q)` (lists of 9)."""
    return _orthogonalised(block_solve(F, p), block_solve(F, q))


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

    Written out in scalar operations (under `vmap` every one is an elementwise operation on
    the batch, nothing batched goes through LAPACK or a small matrix product): the start solve
    on two sign patterns and `min(2, max_steps − 1)` steps of subspace iteration (rescaled by
    the largest entry, orthogonalised without square roots), then steps each followed by a
    Rayleigh–Ritz step and the residual test, until it passes or `steps = max_steps`.
    """
    dtype = N.dtype
    eps = jnp.finfo(dtype).eps
    a = entries(N)
    tr = sum(a[i][i] for i in range(9))
    scale = jnp.where(tr > 0, tr, 1.0)
    F = barrier(block_factor(a, SHIFT * eps * scale))
    one = jnp.ones_like(tr)
    # the start solve on two sign patterns and the fixed steps: one loop of a static trip count
    # (its counter stays unbatched under `vmap`), one copy of the solve in the program
    fixed = min(FIXED_STEPS, max_steps - 1)
    p, q = jax.lax.fori_loop(0, 1 + fixed, lambda _, pq: _step(F, *pq), ([one] * 9, [one, -one] * 4 + [one]))
    tol2 = (RESIDUAL * eps * scale) ** 2

    def cond(state):
        return (state[4] > tol2) & (state[5] < max_steps)

    def body(state):
        return (*_ritz(a, *_step(F, state[0], state[1])), state[5] + 1)

    inf = jnp.full_like(tr, jnp.inf)
    state = jax.lax.while_loop(cond, body, (p, q, inf, inf, inf, jnp.asarray(fixed, jnp.int32)))
    v9, _, th9, th8, res2, steps = state
    return jnp.stack(v9), jnp.maximum(th9, 0.0), th8, steps, res2 <= tol2
