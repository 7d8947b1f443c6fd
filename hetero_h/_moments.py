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
from typing import NamedTuple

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
    the scatters are about the origin (the centroid for normalised points). (The batched
    estimator builds the same `N` in one pass over the points: [`normalized_moments`][].)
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


@jax.custom_jvp
def point_sums(terms, maxima=()):
    """`(sums, maxima)`: `Σ_p t[p]` of each (n,) array of `terms` and `max_p m[p]` of each of
    `maxima`, in ONE pass over the points (a variadic `lax.reduce`).

    Under `vmap` XLA lowers separate `jnp.sum`s (or an einsum of the stacked terms) of a few
    dozen (n,) arrays to one pass per term or to a batched small matrix product, several times
    slower than this one loop (`docs/design.md`). A maximum is NaN when any of its terms is. The tangent of the sums is
    the sum of the tangents (written with `jnp.sum`, so reverse mode works); the maxima have a
    zero tangent (use them for status checks only)."""
    terms, maxima = tuple(terms), tuple(maxima)
    dt = jnp.result_type(*terms, *maxima)  # one precision: XLA's variadic reduce rejects mixed ones
    out = _sums_and_maxima(tuple(jnp.asarray(o, dt) for o in terms + maxima), len(terms))
    return out[:len(terms)], out[len(terms):]


def _combine(k, a, b):
    return tuple(x + y if i < k else jnp.maximum(x, y) for i, (x, y) in enumerate(zip(a, b, strict=True)))


@functools.partial(jax.jit, static_argnums=1)
def _sums_and_maxima(ops, k):
    # jitted with a module-level combine: an eager call reuses the compiled reduce (a closure
    # made per call recompiled it every time, ~0.1 s)
    init = tuple(jnp.zeros((), t.dtype) for t in ops)
    return jax.lax.reduce(ops, init, functools.partial(_combine, k), (0,))


@point_sums.defjvp
def _point_sums_jvp(primals, tangents):
    terms, maxima = primals
    dterms, _ = tangents
    out = point_sums(terms, maxima)
    d = jnp.sum(jnp.stack(dterms, axis=-1), axis=0)
    return out, (tuple(d[i] for i in range(len(dterms))), tuple(jnp.zeros_like(m) for m in out[1]))


class Moments(NamedTuple):
    """What one pass over the points gives the two-row normalised DLT (SPEC §3): the frames of
    eq. 12 (`c`, `l`, `cp`, `lp`), the normal matrix `N` (9, 9) of the normalised points, the
    scatters about the centroid of the normalised points `(Σx², Σxy, Σy²)` of each view
    (`sc1`, `sc2`), the count `k` of kept points, and `amax1`, `amax2`: the largest |coordinate|
    of the kept points of each view (NaN when one is NaN)."""

    c: Array
    l: Array
    cp: Array
    lp: Array
    N: Array
    sc1: Array
    sc2: Array
    k: Array
    amax1: Array
    amax2: Array


def normalized_moments(x: Float[Array, "n 2"], xp: Float[Array, "n 2"], mask=None) -> Moments:
    """The normalised DLT's normal matrix from the pixel points in two passes: the centroids
    (and the largest |coordinate|), then the 24 moments of [`normal_matrix`][] (and the
    scatters) of the centred points, rescaled by powers of the scales `l`, `l'` (each moment
    is homogeneous in the coordinates of each view). Equal to
    `normal_matrix(normalize_points(x, mask), normalize_points(xp, mask), mask)` to rounding.

    **Arguments:** `x`, `xp` (n, 2) pixels; `mask` (n,) bool or None (masked rows may hold
    anything, NaN included). **Returns:** a [`Moments`][]. Differentiable (the sums carry
    their tangents; the maxima do not).
    """
    n = x.shape[0]
    if mask is None:
        k = jnp.asarray(n, x.dtype)
        ext = [jnp.maximum(jnp.abs(x[:, 0]), jnp.abs(x[:, 1])), jnp.maximum(jnp.abs(xp[:, 0]), jnp.abs(xp[:, 1]))]
        s, (amax1, amax2) = point_sums([x[:, 0], x[:, 1], xp[:, 0], xp[:, 1]], ext)
    else:
        w = mask.astype(x.dtype)
        x, xp = jnp.where(mask[:, None], x, 0.0), jnp.where(mask[:, None], xp, 0.0)
        ext = [jnp.maximum(jnp.abs(x[:, 0]), jnp.abs(x[:, 1])), jnp.maximum(jnp.abs(xp[:, 0]), jnp.abs(xp[:, 1]))]
        s, (amax1, amax2) = point_sums([x[:, 0], x[:, 1], xp[:, 0], xp[:, 1], w], ext)
        k = jax.lax.stop_gradient(s[4])
    kk = jnp.where(k > 0, k, 1.0)
    c = jnp.stack([s[0], s[1]]) / kk
    cp = jnp.stack([s[2], s[3]]) / kk
    d, dp = x - c, xp - cp
    if mask is not None:
        d, dp = jnp.where(mask[:, None], d, 0.0), jnp.where(mask[:, None], dp, 0.0)
    a, b, u, v = d[:, 0], d[:, 1], dp[:, 0], dp[:, 1]
    g = [a, b, a * a, a * b, b * b]  # the non-constant monomials of view 1
    uu, uv, r = u * u, u * v, u * u + v * v
    terms = g + [u * t for t in g] + [u] + [v * t for t in g] + [v] + [r * t for t in g] + [r, uu, uv]
    m, _ = point_sums(terms)
    l = jnp.sqrt((m[2] + m[4]) / (2 * kk))
    lp = jnp.sqrt(m[22] / (2 * kk))
    i1, i2 = 1 / l, 1 / lp
    sc = (1.0, i1, i1, i1 * i1, i1 * i1, i1 * i1)  # scale of (1, a, b, a², ab, b²)

    def block(ms, m0, f):  # Σ f S of the normalised points, from (Σ f·g, Σ f) and f's scale
        e = [m0 * f] + [ms[j] * sc[j + 1] * f for j in range(5)]
        return [[e[3], e[4], e[1]], [e[4], e[5], e[2]], [e[1], e[2], e[0]]]

    S0, Su, Sv, Sr = block(m[0:5], k, 1.0), block(m[5:10], m[10], i2), block(m[11:16], m[16], i2), block(m[17:22], m[22], i2 * i2)
    z = jnp.zeros_like(k)
    N = [[z] * 9 for _ in range(9)]
    for i in range(3):
        for j in range(3):
            N[i][j] = N[3 + i][3 + j] = S0[i][j]
            N[i][6 + j] = N[6 + j][i] = -Su[i][j]
            N[3 + i][6 + j] = N[6 + j][3 + i] = -Sv[i][j]
            N[6 + i][6 + j] = Sr[i][j]
    N = jnp.stack([jnp.stack(row) for row in N])
    sc1 = jnp.stack([S0[0][0], S0[0][1], S0[1][1]])
    sc2 = jnp.stack([m[23], m[24], m[22] - m[23]]) * (i2 * i2)
    stop = jax.lax.stop_gradient
    return Moments(c, l, cp, lp, N, stop(sc1), stop(sc2), k, amax1, amax2)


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
    h = _entries(H)
    det = (h[0][0] * (h[1][1] * h[2][2] - h[1][2] * h[2][1]) - h[0][1] * (h[1][0] * h[2][2] - h[1][2] * h[2][0])
           + h[0][2] * (h[1][0] * h[2][1] - h[1][1] * h[2][0]))
    nrm = jnp.sqrt(sum(t * t for row in h for t in row))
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
        s = jnp.maximum(s, floor)
        # sqrt(1/s), not 1/sqrt(s): XLA rewrites the latter to rsqrt, 4× slower on CPU
        L[j][j], inv[j] = jnp.sqrt(s), jnp.sqrt(1.0 / s)
        for i in range(j + 1, k):
            t = a[i][j]
            for m in range(j):
                t = t - L[i][m] * L[j][m]
            L[i][j] = t * inv[j]
    return L, inv


def _solve(L, inv, b):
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


def _scaled(p):
    """`p / max|p_i|` (one division; inverse iteration only needs the direction)."""
    m = jnp.abs(p[0])
    for t in p[1:]:
        m = jnp.maximum(m, jnp.abs(t))
    r = 1.0 / jnp.where(m > 0, m, 1.0)
    return [t * r for t in p]


def _orthogonalised(p, q):
    """The pair `(p, q)` rescaled, `q` made orthogonal to `p` (Gram–Schmidt, no square root)."""
    p = _scaled(p)
    c = _dot(p, q) / _dot(p, p)
    return p, _scaled([b - c * a for a, b in zip(p, q, strict=True)])


def _unit(p):
    r = jnp.sqrt(1.0 / _dot(p, p))
    return [t * r for t in p]


def _ritz2(g11, g12, g22):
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
    th9, th8, a, b = _ritz2(_dot(p, Np), _dot(p, Nq), _dot(q, Nq))
    v9 = [a * s + b * t for s, t in zip(p, q, strict=True)]
    v8 = [a * t - b * s for s, t in zip(p, q, strict=True)]
    res2 = sum((a * s + b * t - th9 * v) ** 2 for s, t, v in zip(Np, Nq, v9, strict=True))
    return v9, v8, th9, th8, res2


# --------------------------------------------------------------------------- the eigen-solver


def _block_factor(a, shift):
    """Cholesky factor of `N + shift·I` for the two-row structure
    `[[A, 0, B1], [0, A, B2], [B1ᵀ, B2ᵀ, D]]` (3×3 blocks, entries as lists):
    `L = [[L_A, 0, 0], [0, L_A, 0], [M1ᵀ, M2ᵀ, L_C]]` with `M_i = L_A⁻¹ B_i` and `L_C` the
    factor of the Schur complement `C = D − M1ᵀM1 − M2ᵀM2` — the 9×9 Cholesky factorisation
    itself (backward stable: forming `A⁻¹ B_i` instead loses `cond(A)` when a view is nearly
    collinear), at a quarter of its cost. Returns `(L_A, M1, M2, L_C)`, `M_i` by columns."""
    r = range(3)
    LA = _cholesky([[a[i][j] + (shift if i == j else 0.0) for j in r] for i in r], shift)
    M1 = [_forward(*LA, [a[i][6 + j] for i in r]) for j in r]  # M1[j] = column j of L_A⁻¹ B1
    M2 = [_forward(*LA, [a[3 + i][6 + j] for i in r]) for j in r]
    C = [[a[6 + i][6 + j] + (shift if i == j else 0.0) - _dot(M1[i], M1[j]) - _dot(M2[i], M2[j]) for j in r]
         for i in r]
    return LA, M1, M2, _cholesky(C, shift)


def _block_solve(F, b):
    """`(N + shift·I)⁻¹ b` with the factor `F` of [`_block_factor`][]; `b` a list of 9."""
    LA, M1, M2, LC = F
    r = range(3)
    y1, y2 = _forward(*LA, b[0:3]), _forward(*LA, b[3:6])
    x3 = _solve(*LC, [b[6 + j] - _dot(M1[j], y1) - _dot(M2[j], y2) for j in r])
    x1 = _back(*LA, [y1[i] - sum(M1[j][i] * x3[j] for j in r) for i in r])
    x2 = _back(*LA, [y2[i] - sum(M2[j][i] * x3[j] for j in r) for i in r])
    return x1 + x2 + x3


def _barrier(tree):
    """Materialise `tree` here: without it XLA fuses chains of these written-out scalar
    programs into each consumer and duplicates them (compile time grew tenfold per solve)."""
    return jax.lax.optimization_barrier(tree)


#: inverse-iteration steps taken (unrolled) before the loop with its Ritz step and residual
#: test; at typical noise (λ9/λ8 ≈ 1e-4) the start solve and 3 steps pass the test
_FIXED_STEPS = 2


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
    a = _entries(N)
    tr = sum(a[i][i] for i in range(9))
    scale = jnp.where(tr > 0, tr, 1.0)
    F = _barrier(_block_factor(a, _SHIFT * eps * scale))
    one = jnp.ones_like(tr)
    p, q = _orthogonalised(_block_solve(F, [one] * 9), _block_solve(F, [one, -one] * 4 + [one]))
    fixed = min(_FIXED_STEPS, max_steps - 1)
    for _ in range(fixed):
        p, q = _barrier((p, q))
        p, q = _orthogonalised(_block_solve(F, p), _block_solve(F, q))
    tol2 = (_RESIDUAL * eps * scale) ** 2

    def cond(state):
        return (state[4] > tol2) & (state[5] < max_steps)

    def body(state):
        p, q = _orthogonalised(_block_solve(F, state[0]), _block_solve(F, state[1]))
        return (*_ritz(a, p, q), state[5] + 1)

    inf = jnp.full_like(tr, jnp.inf)
    state = jax.lax.while_loop(cond, body, (p, q, inf, inf, inf, jnp.asarray(fixed, jnp.int32)))
    v9, _, th9, th8, res2, steps = state
    return jnp.stack(v9), jnp.maximum(th9, 0.0), th8, steps, res2 <= tol2


#: instances per chunk when [`smallest_eigenpairs`][] is batched (see `_batched_eigenpairs`)
CHUNK = 256


# --------------------------------------------------------------------------- one instance: LAPACK
#
# Every kernel below that a single-instance program inlines has a `custom_vmap` rule: one
# instance (no batch axis on `N`) takes ONE unbatched LAPACK `eigh` (≈ 30 StableHLO ops in place
# of the ≈ 2500 of the written-out solver, and exact eigenvalues); a batch takes the written-out
# solver (elementwise over the batch, chunked on CPU), so nothing batched goes through LAPACK
# (the jax 0.10.2 deadlock of `hetero_h._jaxcompat` needs a batched LAPACK kernel waiting on
# the pool; an unbatched one runs inline). One module-level jitted program per kernel, so a
# process compiles each once.


@jax.jit
def eigh_system(N: Float[Array, "9 9"]):
    """`(w, V, finite)`: all eigenpairs of the symmetric PSD `N` (9, 9) by LAPACK (`w`
    ascending, `V` by columns), and whether they are finite. Used for ONE instance only (see
    above).

    The first column is then refined by one step of inverse iteration, `v9 ← (N + δI)⁻¹ v9`
    (δ = 16 eps tr N, an unbatched LAPACK Cholesky factorisation): `eigh` determines `v9` to
    `eps·λ1/λ8` in absolute terms, while inverse iteration from it is accurate to rounding
    relative to the smallest eigenvalues, as the written-out solver is (noise-free data with
    four points, strong perspective: 1.8e-10 from `eigh` alone, 2e-11 refined)."""
    w, V = jnp.linalg.eigh(N)
    tr = jnp.trace(N)
    shift = _SHIFT * jnp.finfo(N.dtype).eps * jnp.where(tr > 0, tr, 1.0)
    L = jnp.linalg.cholesky(N + shift * jnp.eye(9, dtype=N.dtype))
    v = jax.scipy.linalg.cho_solve((L, True), V[:, 0])
    v = v * jax.lax.rsqrt(jnp.sum(v * v))
    V = V.at[:, 0].set(v)
    return w, V, jnp.all(jnp.isfinite(w)) & jnp.all(jnp.isfinite(V))


def _eigh_pairs(N):
    """[`smallest_eigenpairs`][]' outputs from [`eigh_system`][]: `steps = 0` (a direct solver,
    as the SVD route), `converged` = the decomposition is finite."""
    w, V, ok = eigh_system(N)
    return V[:, 0], jnp.maximum(w[0], 0.0), w[1], jnp.zeros((), jnp.int32), ok


def _pinv_complement(w, V, shift_all: bool):
    """`Σ_{i<9} v_i v_iᵀ / (λ_i − [shift_all] λ9)` (9, 9) from the eigenpairs `(w, V)`."""
    d = 1.0 / (w[1:] - (jnp.maximum(w[0], 0.0) if shift_all else 0.0))
    return jnp.matmul(V[:, 1:] * d, V[:, 1:].T, precision=_HI)


def _unbatched(f, N):
    """`(f(N), all-False batch flags)`: a custom_vmap rule's answer for an unbatched `N`."""
    out = f(N)
    return out, jax.tree.map(lambda _: False, out)


def _chunked(f, axis_size, N):
    """`f` over a batch of `N` (B, 9, 9): chunks of [`CHUNK`][] on CPU (`lax.map`), the whole
    batch at once on an accelerator."""
    if jax.default_backend() != "cpu":  # accelerators want the whole batch at once
        return jax.vmap(f)(N)
    pad = -axis_size % CHUNK if axis_size > CHUNK else 0
    if pad:  # identity matrices (converged at once): one chunk program, no remainder program
        N = jnp.concatenate([N, jnp.broadcast_to(jnp.eye(9, dtype=N.dtype), (pad, 9, 9))])
    out = jax.lax.map(f, N, batch_size=min(CHUNK, axis_size))
    return jax.tree.map(lambda t: t[:axis_size], out)


@custom_batching.custom_vmap
def _eigenpairs(N):
    return _eigh_pairs(N)


@_eigenpairs.def_vmap
def _batched_eigenpairs(axis_size, in_batched, N):
    """Under `vmap`, the written-out solver ([`smallest_eigenpairs`][]) on chunks of `CHUNK`
    instances on CPU (`lax.map`): XLA then keeps each chunk's intermediates in cache, and a
    slowly converging instance only prolongs the loop of its own chunk."""
    (batched,) = in_batched
    if not batched:
        return _unbatched(_eigh_pairs, N)
    out = _chunked(smallest_eigenpairs, axis_size, N)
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


# --------------------------------------------------------------------------- one instance, few kernels


def _chol3(a, floor):
    """`(L, inv)`: Cholesky factor (3, 3) of the symmetric `a` (3, 3) and its reciprocal diagonal
    (3,), pivots raised to `floor`: [`_cholesky`][] on arrays (same operations, same order)."""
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
    return _barrier((L, jnp.stack([i0, i1, i2])))


def _fwd3(F, y):
    """`L⁻¹ y` for `F = (L, inv)` of [`_chol3`][] and `y` (3, m) ([`_forward`][] on rows)."""
    L, inv = F
    y0 = y[0] * inv[0]
    y1 = (y[1] - L[1, 0] * y0) * inv[1]
    return jnp.stack([y0, y1, (y[2] - L[2, 0] * y0 - L[2, 1] * y1) * inv[2]])


def _back3(F, y):
    """`L⁻ᵀ y` ([`_back`][] on rows)."""
    L, inv = F
    x2 = y[2] * inv[2]
    x1 = (y[1] - L[2, 1] * x2) * inv[1]
    return jnp.stack([(y[0] - L[1, 0] * x1 - L[2, 0] * x2) * inv[0], x1, x2])


def _tmul(M, y):
    """`Mᵀ y` for `M` (3, 3), `y` (3, m), as the sums of [`_dot`][]."""
    return M[0][:, None] * y[0] + M[1][:, None] * y[1] + M[2][:, None] * y[2]


def _mul(M, y):
    """`M y` for `M` (3, 3), `y` (3, m)."""
    return M[:, 0][:, None] * y[0] + M[:, 1][:, None] * y[1] + M[:, 2][:, None] * y[2]


def block_factor_arrays(N, shift):
    """[`_block_factor`][] of `N + shift·I` on (3, 3) arrays: `(F_A, M1, M2, F_C)`."""
    eye = shift * jnp.eye(3, dtype=N.dtype)
    FA = _chol3(N[0:3, 0:3] + eye, shift)
    M1, M2 = _fwd3(FA, N[0:3, 6:9]), _fwd3(FA, N[3:6, 6:9])
    C = N[6:9, 6:9] + eye - jnp.matmul(M1.T, M1, precision=_HI) - jnp.matmul(M2.T, M2, precision=_HI)
    return FA, M1, M2, _chol3(C, shift)


def block_solve_arrays(F, b):
    """`(N + shift·I)⁻¹ b` for `b` (9, m) with `F` of [`block_factor_arrays`][] ([`_block_solve`][]
    on arrays: both view blocks at once, a stage per 3×3 triangular solve)."""
    FA, M1, M2, FC = F
    m = b.shape[1]
    y = _barrier(_fwd3(FA, jnp.concatenate([b[0:3], b[3:6]], axis=1)))
    y1, y2 = y[:, :m], y[:, m:]
    x3 = _barrier(_back3(FC, _fwd3(FC, b[6:9] - _tmul(M1, y1) - _tmul(M2, y2))))
    x12 = _back3(FA, jnp.concatenate([y1 - _mul(M1, x3), y2 - _mul(M2, x3)], axis=1))
    return jnp.concatenate([x12[:, :m], x12[:, m:], x3])


def _scaled_cols(P):
    m = jnp.max(jnp.abs(P), axis=0)
    return P * (1.0 / jnp.where(m > 0, m, 1.0))


def _orthogonalised_cols(P):
    """[`_orthogonalised`][] of the columns `P` (9, 2)."""
    p = _scaled_cols(P[:, :1])
    c = jnp.sum(p[:, 0] * P[:, 1]) / jnp.sum(p[:, 0] * p[:, 0])
    return jnp.concatenate([p, _scaled_cols(P[:, 1:] - c * p)], axis=1)


def _ritz_cols(N, P):
    """[`_ritz`][] on the columns `P` (9, 2): `(V, θ9, θ8, res²)`, `V = [v9, v8]`."""
    p = P[:, 0] * jnp.sqrt(1.0 / jnp.sum(P[:, 0] * P[:, 0]))
    q = P[:, 1] - jnp.sum(p * P[:, 1]) * p
    q = q * jnp.sqrt(1.0 / jnp.sum(q * q))
    NQ = jnp.matmul(N, jnp.stack([p, q], axis=1), precision=_HI)
    th9, th8, a, b = _ritz2(jnp.sum(p * NQ[:, 0]), jnp.sum(p * NQ[:, 1]), jnp.sum(q * NQ[:, 1]))
    V = jnp.stack([a * p + b * q, a * q - b * p], axis=1)
    res2 = jnp.sum((a * NQ[:, 0] + b * NQ[:, 1] - th9 * V[:, 0]) ** 2)
    return V, th9, th8, res2


@functools.partial(jax.jit, static_argnames="max_steps")  # eager calls: compiled once, not per call
def smallest_eigenpairs_single(N: Float[Array, "9 9"], max_steps: int = MAX_STEPS):
    """[`smallest_eigenpairs`][] for ONE instance, the same algorithm (shift, start vectors,
    steps, Ritz step, residual test) on (9, 2) and (3, m) arrays: a few dozen XLA kernels in
    place of several hundred scalar ones (each kernel launch costs about as much as the work of
    the scalar solver on one instance). Also returns the factor `F` of `N + shift·I`
    ([`block_factor_arrays`][]) and the shift, for [`pseudo_inverse_eq16`][]. Under `vmap` use
    [`smallest_eigenpairs`][] (elementwise over the batch, chunked): see `eigen_jacobian_kernel`."""
    dtype = N.dtype
    eps = jnp.finfo(dtype).eps
    tr = jnp.trace(N)
    scale = jnp.where(tr > 0, tr, 1.0)
    shift = _SHIFT * eps * scale
    F = _barrier(block_factor_arrays(N, shift))
    start = np.stack([np.ones(9), np.resize([1.0, -1.0], 9)], 1)
    P = _orthogonalised_cols(block_solve_arrays(F, jnp.asarray(start, dtype)))
    fixed = min(_FIXED_STEPS, max_steps - 1)
    for _ in range(fixed):
        P = _orthogonalised_cols(block_solve_arrays(F, _barrier(P)))
    tol2 = (_RESIDUAL * eps * scale) ** 2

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
    P = jnp.eye(9, dtype=v9.dtype) - v9[:, None] * v9[None, :]
    Y = block_solve_arrays(F, P)
    X = Y - v9[:, None] * jnp.matmul(v9, Y, precision=_HI)[None, :]  # P Y
    X = 0.5 * (X + X.T)
    return X + shift * jnp.matmul(X, X, precision=_HI)


def _eigh_kernel(N, shift_all: bool):
    w, V, ok = eigh_system(N)
    X = _pinv_complement(w, V, shift_all)
    return V[:, 0], jnp.maximum(w[0], 0.0), w[1], jnp.zeros((), jnp.int32), ok, X


def _scalar_kernel(N, shift_all: bool):
    v9, lam9, lam8, steps, ok = smallest_eigenpairs(N)
    return v9, lam9, lam8, steps, ok, -_pseudo_solve(N, v9, lam9, shift_all, jnp.eye(9, dtype=N.dtype))


def _pinv_kernel(shift_all: bool):
    """The kernel `N ↦ (v9, lam9, lam8, steps, converged, X)` with
    `X = Σ_{i<9} v_i v_iᵀ / (λ_i − [shift_all] λ9)` (9, 9): one LAPACK `eigh` for one instance,
    the written-out solver and [`_pseudo_solve`][] on the identity under `vmap` (9 right-hand
    sides per instance, fewer than the 4n columns of a noise Jacobian or a forward-mode
    Jacobian that then multiply `X`)."""

    @custom_batching.custom_vmap
    def kernel(N):
        return _eigh_kernel(N, shift_all)

    @kernel.def_vmap
    def _batched(axis_size, in_batched, N):
        (batched,) = in_batched
        if not batched:
            return _unbatched(functools.partial(_eigh_kernel, shift_all=shift_all), N)
        return _chunked(functools.partial(_scalar_kernel, shift_all=shift_all), axis_size, N), (True,) * 6

    return kernel


#: `(v9, lam9, lam8, steps, converged, X)`, `X = Σ_{i<9} v_i v_iᵀ / λ_i`: what eq. 16 needs
#: (`Δv9 = −X ΔN v9`); see [`_pinv_kernel`][]
eigen_jacobian_kernel = _pinv_kernel(False)
#: the same with `X = Σ_{i<9} v_i v_iᵀ / (λ_i − λ9)`: the exact derivative of `v9`
exact_jacobian_kernel = _pinv_kernel(True)


def pinv_kernel(N: Float[Array, "9 9"], exact: bool):
    """[`eigen_jacobian_kernel`][] (`exact=False`, eq. 16) or [`exact_jacobian_kernel`][]."""
    return exact_jacobian_kernel(N) if exact else eigen_jacobian_kernel(N)


def _iterate_eigh(N, v, steps: int):
    w, V, _ = eigh_system(N)
    tr = jnp.trace(N)
    d = 1.0 / (w + _SHIFT * jnp.finfo(N.dtype).eps * jnp.where(tr > 0, tr, 1.0))
    d = d.reshape((9,) + (1,) * (v.ndim - 1))  # v (9, …): columns iterated separately
    for _ in range(steps):
        v = jnp.matmul(V, d * jnp.matmul(V.T, v, precision=_HI), precision=_HI)
        v = v / jnp.max(jnp.abs(v), axis=0)
    return v


def _iterate_scalar(N, v, steps: int):
    a = _entries(N)
    tr = sum(a[i][i] for i in range(9))
    F = _barrier(_block_factor(a, _SHIFT * jnp.finfo(N.dtype).eps * jnp.where(tr > 0, tr, 1.0)))
    p = [v[i] for i in range(9)]
    for _ in range(steps):
        p = _scaled(_block_solve(F, p))
    return jnp.stack(p)


@functools.cache
def _iteration_kernel(steps: int):
    @custom_batching.custom_vmap
    def kernel(N, v):
        return _iterate_eigh(N, v, steps)

    @kernel.def_vmap
    def _batched(axis_size, in_batched, N, v):
        if not in_batched[0]:
            v = jnp.moveaxis(v, 0, -1) if in_batched[1] else v
            out = _iterate_eigh(N, v, steps)
            return (jnp.moveaxis(out, -1, 0) if in_batched[1] else out), in_batched[1]
        v = v if in_batched[1] else jnp.broadcast_to(v, (axis_size, 9))
        return jax.vmap(functools.partial(_iterate_scalar, steps=steps))(N, v), True

    return kernel


def inverse_iteration(N: Float[Array, "9 9"], v: Float[Array, " 9"], steps: int) -> Float[Array, " 9"]:
    """`steps` steps of inverse iteration `v ← (N + δI)⁻¹ v`, rescaled to `max|v_i| = 1` (δ the
    solver's shift, 16 eps tr N), from `v`: the direction of the smallest eigenvector when `v`
    is near it (a refit started from a good model). One instance: through one LAPACK `eigh`
    (`(N + δI)⁻¹ = V diag(1/(λ + δ)) Vᵀ`); under `vmap`: the written-out block Cholesky
    factorisation and substitutions, elementwise over the batch."""
    return _iteration_kernel(int(steps))(N, v)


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
    if max_steps == MAX_STEPS:
        v9, lam9, lam8, steps, ok, X = exact_jacobian_kernel(N)
        aux = jnp.stack([lam9, lam8, steps.astype(N.dtype), ok.astype(N.dtype)])
        dv = -jnp.matmul(X, jnp.matmul(dN, v9, precision=_HI), precision=_HI)  # linear in dN
    else:
        v9, aux = smallest_eigenvector.fun(N, max_steps)
        dv = _pseudo_solve(N, v9, aux[0], True, jnp.matmul(dN, v9, precision=_HI))
    return (v9, aux), (dv, jnp.zeros_like(aux))


@custom_batching.custom_vmap
def second_eigenvalue(N: Float[Array, "9 9"], v9: Float[Array, " 9"]):
    """λ8, the second-smallest eigenvalue of `N` (9, 9), given its smallest eigenvector `v9`.

    One instance: `w[1]` of one LAPACK `eigh` ([`eigh_system`][]; in a program that also
    solved for `v9` XLA computes the decomposition once). Under `vmap`:
    [`second_eigenvalue_iterative`][] (no LAPACK)."""
    return eigh_system(N)[0][1]


@second_eigenvalue.def_vmap
def _second_eigenvalue_batched(axis_size, in_batched, N, v9):
    if not in_batched[0]:
        return eigh_system(N)[0][1], False
    v9 = v9 if in_batched[1] else jnp.broadcast_to(v9, (axis_size, 9))
    return jax.vmap(second_eigenvalue_iterative)(N, v9), True


@functools.partial(jax.jit, static_argnames="squarings")
def second_eigenvalue_iterative(N: Float[Array, "9 9"], v9: Float[Array, " 9"], squarings: int = 7):
    """λ8, the second-smallest eigenvalue of `N`, given its smallest eigenvector `v9`, with no
    LAPACK call (the batched route of [`second_eigenvalue`][]).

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
