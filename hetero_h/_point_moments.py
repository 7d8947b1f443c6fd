"""The DLT normal matrix of the normalised DLT from point moments, in one pass over the points
(`hetero_h._moments`; the formulas in `docs/design.md`, "Moments kernel"), and the closed-form
measures its status checks use."""

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._eigen_scalar import entries

_HI = jax.lax.Precision.HIGHEST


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


@jax.jit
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
    h = entries(H)
    det = (h[0][0] * (h[1][1] * h[2][2] - h[1][2] * h[2][1]) - h[0][1] * (h[1][0] * h[2][2] - h[1][2] * h[2][0])
           + h[0][2] * (h[1][0] * h[2][1] - h[1][1] * h[2][0]))
    nrm = jnp.sqrt(sum(t * t for row in h for t in row))
    return 3.0 * np.sqrt(3.0) * jnp.abs(det) / jnp.where(nrm > 0, nrm, 1.0) ** 3
