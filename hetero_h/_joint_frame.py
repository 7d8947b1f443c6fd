"""The input side of the joint fits ([`hetero_h.joint`][]): the noise model, the per-plane
estimates, the joint normalisation frame (§4.2) and the gauge reference of `(A, b)`.

Private to the joint family (`joint`, `_joint_weighted`, `_joint_ml`).
"""

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from . import _moments
from . import _validation as val
from ._linalg import (
    cholesky_factor,
    det3,
    eye,
    householder_basis,
    mm,
    mv,
    pinv_stack,
    solve_lower,
    sqrt_psd,
    trace,
)
from ._noise_jacobian import checked_points, eq16_columns, frame_moments
from .dlt import moments_info_of
from .estimators import JOINT_ROUTES
from .noise_level import _noise_level_in_frame
from .normalization import Frame

_HI = jax.lax.Precision.HIGHEST
#: the joint routes through the rank-4 pair matrix (they need distinct planes)
RANK4_ROUTES = ("svd", "translation", "wlra")


# --------------------------------------------------------------------------------------------
# input


class _Noise(NamedTuple):
    """The noise model of a call (`_noise_factors`)."""

    L: Array  # (m, n, 4, 4), L Lᵀ = Π_p
    Linv: Array  # (m, n, 4, 4), for whitening the ML residuals
    absolute: bool  # whether the level was given (else unit, σ̂² pooled later)


def _noise_factors(m, n, dtype, sigma, sigmas, point_cov, mask=None) -> _Noise:
    """Per-point factors `L` (m, n, 4, 4) with `L Lᵀ = Π_p`, their inverses (for whitening the
    ML residuals), and whether the level is absolute (given) rather than unit. Blocks at masked
    slots (`mask` (m, n)) are ignored (replaced by the identity; NaN padding included)."""
    given = [a is not None for a in (sigma, sigmas, point_cov)]
    if sum(given) > 1:
        raise ValueError("give at most one of sigma, sigmas, point_cov")
    if point_cov is not None:
        if not (hasattr(point_cov, "shape") and np.ndim(point_cov) == 4):
            point_cov = jnp.stack([jnp.concatenate(
                [jnp.asarray(c, dtype), jnp.broadcast_to(eye(4, dtype=dtype), (n - np.shape(c)[0], 4, 4))])
                for c in point_cov])
        P = val.covariance("point_cov", val.masked_blocks(point_cov, mask), (m, n, 4, 4))
        L = sqrt_psd(P.astype(dtype))
        if val.is_concrete(L):  # once per call, not inside a large vmap (SPEC §3)
            Li = jnp.asarray(np.linalg.pinv(np.asarray(L, np.float64)), dtype)
        else:
            Li = pinv_stack(L)
        return _Noise(L, Li, True)
    if sigmas is not None:
        s = val.positive("sigmas", jnp.asarray(sigmas, dtype), shape=(2,))
        d = jnp.stack([s[0], s[0], s[1], s[1]])
        absolute = True
    else:
        s = jnp.asarray(1.0, dtype) if sigma is None else val.positive("sigma", sigma).astype(dtype)
        d = jnp.full((4,), s, dtype)
        absolute = sigma is not None
    eye = lambda v: jnp.broadcast_to(jnp.diag(v), (m, n, 4, 4))  # noqa: E731
    return _Noise(eye(d), eye(1.0 / d), absolute)


# --------------------------------------------------------------------------------------------
# per-plane estimates (2-row normalised DLT), covariances and the noise level


class _PlaneEstimate(NamedTuple):
    """One plane's normalised DLT (`_plane_estimates`, (m, …)): what "independent" returns."""

    H: Array  # (3, 3) pixel representative (NaN when the DLT failed)
    G: Array  # (9, 4n) noise-weighted Jacobian Ξ Π^{1/2} (0 when the DLT failed)
    status: Array  # ()
    rss: Array  # () eq. 40's ‖ς‖²
    q2: Array  # () eq. 40's ‖Q‖_F²


class _PlaneAnalysis(NamedTuple):
    """`_plane_analysis`: the plane's `_PlaneEstimate` and the same estimate in the joint frame."""

    est: _PlaneEstimate
    ht: Array  # (9,) joint-frame representative h̃ (NaN when the DLT failed)
    Gt: Array  # (9, 4n) its noise-weighted Jacobian, C̃ = Gt Gtᵀ (NaN when the DLT failed)
    W: Array  # (9, 9) whitening, Wᵀ W = C̃⁺ (`_whitening`)
    V: Array  # (9, 9) V Vᵀ = C̃


def _tangent_map(K, g):
    """`R` (9, 9), the Jacobian of `rep(K h)` at `K h = g` (9,): eq. 25 and the sign of
    [`_representative`][] after `K` (`_noise_jacobian.pixel_map`)."""
    nrm = jnp.linalg.norm(g)
    gn = g / nrm
    return (_det_sign(g.reshape(3, 3)) / nrm) * (K - gn[:, None] * jnp.matmul(gn, K, precision=_HI)[None, :])


def _plane_analysis(x, xp, L, mask, joint: Frame) -> _PlaneAnalysis:
    """One plane (padded, `mask` (n,) its points) against the joint frame `joint`: the
    normalised DLT of the kept points in its own frame, its eq. 16 noise Jacobian (the T-terms
    vanish with two rows) mapped to the pixel frame and to the joint frame (each the (9, 9)
    Jacobian of the change of frame and representative, `_tangent_map`, times the
    pseudo-inverse `X` of the normal matrix, then `_noise_jacobian.eq16_columns`), times the noise
    factors `L` (n, 4, 4), and eq. 40's `‖ς‖²`, `‖Q‖_F²` from the normalised-frame Jacobian.

    What `normalized_dlt`, `normalized_dlt_noise_jacobian` and `estimate_noise_level` compute
    one by one (tested equal), and `rep(T_J' H T_J⁻¹)` with its Jacobian in the joint frame,
    without pixel-sized intermediates: the plane's normalised frame maps to the joint one as
    the frame `rel` of centroids `(c − c_J)/l_J` and scales `l/l_J`."""
    x, xp, _, mask = checked_points(x, xp, 2, mask)
    n = x.shape[0]
    w = mask.astype(x.dtype)
    mo = frame_moments(x, xp, mask)
    v9, lam9, lam8, steps, conv, X = _moments.eigen_jacobian_kernel(mo.N)
    aux = jnp.stack([lam9, lam8, steps.astype(x.dtype), conv.astype(x.dtype)])
    status = moments_info_of(x, xp, mo, aux, v9, mask).status
    ok = status == val.Status.OK
    frame, Ht = Frame(mo.c, mo.l, mo.cp, mo.lp), v9.reshape(3, 3)
    H = jnp.where(ok, _representative(frame.to_pixels(Ht)), jnp.nan)
    Kr = Frame((mo.c - joint.c) / joint.l, mo.l / joint.l, (mo.cp - joint.cp) / joint.lp, mo.lp / joint.lp).pixel_map()
    gr = jnp.matmul(Kr, v9, precision=_HI)
    ht = jnp.where(ok, _representative(gr.reshape(3, 3)).reshape(9), jnp.nan)
    # the weights and the noise level are held constant under differentiation (their data
    # dependence moves the fit only in proportion to the residuals, SPEC §3)
    xs, xps, frame, Ht, X, Kr, gr = jax.lax.stop_gradient((x, xp, frame, Ht, X, Kr, gr))
    cols = jnp.repeat(mask, 4)[None, :]

    def weighted(R):
        """`Ξ Π^{1/2}` (k, 4n) of the maps `R` (k, 9): Ξ_p L_p per point as four multiply-adds
        (a dot per point is slow), zero at padding whatever the padded factors hold (NaN too)."""
        k = R.shape[0]
        X3 = eq16_columns(xs, xps, frame, Ht, -jnp.matmul(R, X, precision=_HI), w).reshape(k, n, 4)
        return jnp.where(cols, sum(X3[:, :, a, None] * L[None, :, a, :] for a in range(4)).reshape(k, 4 * n), 0.0)

    G = weighted(_tangent_map(frame.pixel_map(), frame.to_pixels(Ht).reshape(9)))
    # the joint frame's Jacobian and the normalised one (for eq. 40) from one pass
    R = jnp.concatenate([_tangent_map(Kr, gr), eye(9, dtype=x.dtype)])
    Xi = eq16_columns(xs, xps, frame, Ht, -jnp.matmul(R, X, precision=_HI), w)
    X3 = Xi[:9].reshape(9, n, 4)
    Gt = jnp.where(cols, sum(X3[:, :, a, None] * L[None, :, a, :] for a in range(4)).reshape(9, 4 * n), 0.0)
    Gt = jnp.where(ok, Gt, jnp.nan)
    one = jnp.ones((), x.dtype)
    nl = _noise_level_in_frame(xs, xps, w, frame, Ht, Xi[9:], one, status, jnp.zeros((), x.dtype))
    est = _PlaneEstimate(H, jnp.where(ok, G, 0.0), status, nl.rss, nl.q_norm2)
    # per plane, so one instance takes LAPACK's Cholesky factorisation (written out under `vmap`)
    return _PlaneAnalysis(est, ht, Gt, *_whitening(Gt, ht))


@jax.jit
def _plane_analyses(x, xp, L, mask, joint: Frame) -> _PlaneAnalysis:
    """All planes (m, …), eager or under `jit`/`vmap` (one compilation per padded shape):
    `_plane_analysis` per plane on its masked points, in a `lax.map` loop over the planes, so
    each plane is one instance (one unbatched LAPACK `eigh`, faster than the written-out
    solver for a few planes) and a user's `vmap` over scenes batches the loop body, where the
    solvers take their written-out forms (no batched LAPACK: README, jax 0.10.2)."""
    return jax.lax.map(lambda a: _plane_analysis(*a, joint), (x, xp, L, mask))


def _plane_estimates(x, xp, L, mask) -> _PlaneEstimate:
    """The `_PlaneEstimate`s (m, …) of `_plane_analyses` (the joint frame of these matches)."""
    return _plane_analyses(x, xp, L, mask, _joint_frame(x, xp, mask)).est


def _joint_frame(x, xp, mask) -> Frame:
    """The joint normalisation (§4.2) of padded matches (m, n, 2): the
    [`hetero_h.normalization.Frame`][] of the kept points of all planes together."""
    return Frame.of(x.reshape(-1, 2), xp.reshape(-1, 2), mask.reshape(-1))


@jax.jit
def _det_sign(H):
    """`±1`, the sign of `det H` (3, 3) from the triple product of its rows (not differentiated)."""
    return jnp.where(det3(jax.lax.stop_gradient(H)) < 0, -1.0, 1.0).astype(H.dtype)


def _representative(H):
    """[`hetero_h.normalization.representative`][] of a (3, 3) array, the determinant's sign
    from the triple product of its rows (a few operations, not differentiated, where
    `jnp.linalg.det` is an LU factorisation of ~70 in every program and under every `jacfwd`,
    issue 24). The sign is the same wherever `det H` is not zero to rounding; the values are
    those of `representative`."""
    return _det_sign(H) * H / jnp.linalg.norm(H)


def _to_frame(H, Tl, Tr):
    """`rep(Tl H Tr)` as a vector (9,)."""
    return _representative(jnp.matmul(Tl, jnp.matmul(H, Tr, precision=_HI), precision=_HI)).reshape(9)


def _whitening(G, h):
    """`(W (9, 9), V (9, 9))` with `Wᵀ W = C⁺` and `V Vᵀ = C` for `C = G Gᵀ` of rank 8 whose
    null vector is `h` (9,) (the estimate: a representative's Jacobian `G` (9, k) is orthogonal
    to it). With `P = I − ĥĥᵀ` (`ĥ = h/‖h‖`) and the Cholesky factor `L` of the regular
    `C + s ĥĥᵀ` (`s = tr C / 8`): `W = L⁻¹ P`, `V = P L`. Both have rank 8 (`W h = 0`), so
    `‖W d‖² = dᵀ C⁺ d` for every `d`. A 9×9 Cholesky factorisation per plane: cheaper than
    the thin SVD of `Gᵀ` (k × 9) it replaces, and equal to it to ~1e-13 relative here (`C`
    squares the condition number of `G`, 40–130 in the jointly normalised frame)."""
    C = jnp.matmul(G, G.T, precision=_HI)
    u = h / jnp.linalg.norm(h)
    P = eye(9, dtype=G.dtype) - jnp.outer(u, u)
    L = cholesky_factor(C + (trace(C) / 8) * jnp.outer(u, u))
    return solve_lower(L, P), jnp.matmul(P, L, precision=_HI)


class _Prepared(NamedTuple):
    """What every route starts from (`_prepare`): the per-plane estimates in the pixel frame,
    the same in the joint frame with their whitening, the pooled noise level and the frame."""

    H: Array  # (m, 3, 3) per-plane pixel representatives
    G: Array  # (m, 9, 4n) their noise-weighted Jacobians
    status: Array  # (m,) per-plane DLT status
    ht: Array  # (m, 9) joint-frame estimates h̃_i
    W: Array  # (m, 9, 9) whitening, Wᵀ W = C̃⁺
    V: Array  # (m, 9, 9) V Vᵀ = C̃
    Gt: Array  # (m, 9, 4n) joint-frame Jacobians, C̃ = Gt Gtᵀ
    sig2: Array  # () pooled σ̂² of eq. 40
    T: Array
    Ti: Array
    Tp: Array
    Tpi: Array


def _prepare(x, xp, mask, L) -> _Prepared:
    """Per-plane estimates, the joint frame, the joint-frame estimates `h̃_i` and whitening `W_i`."""
    fr = _joint_frame(x, xp, mask)
    pa = _plane_analyses(x, xp, L, mask, fr)
    est = pa.est
    return _Prepared(est.H, est.G, est.status, **_to_joint_frame(pa, fr)._asdict())


class _InJointFrame(NamedTuple):
    """The joint-frame part of `_Prepared`."""

    ht: Array
    W: Array
    V: Array
    Gt: Array
    sig2: Array
    T: Array
    Ti: Array
    Tp: Array
    Tpi: Array


@jax.jit
def _to_joint_frame(pa: _PlaneAnalysis, fr: Frame) -> _InJointFrame:
    """The joint-frame part of `_Prepared`: the planes' estimates, their whitening, the pooled
    noise level of eq. 40 and the frame's matrices."""
    sig2 = jnp.sum(pa.est.rss) / jnp.sum(pa.est.q2)
    return _InJointFrame(pa.ht, pa.W, pa.V, pa.Gt, sig2, fr.T, fr.Ti, fr.Tp, fr.Tpi)


# --------------------------------------------------------------------------------------------
# gauge-fixed parameterisation of (A, b)


class _Gauge(eqx.Module):
    """Reference `(b₀, A₀)` of the gauge-fixed parameters of `(A, b)` (the module docstring of
    [`hetero_h.joint`][]): `ab(p)` maps the 7 gauge parameters to `(A, b)`."""

    b0: Array  # (3,)
    Nb: Array  # (3, 2)
    Y0: Array  # (6,) A₀ = N_b Y₀ (2×3), unit
    NY: Array  # (6, 5)

    @staticmethod
    @jax.jit
    def make(b, A):
        b0 = b / jnp.linalg.norm(b)
        Nb = householder_basis(b0)
        Y0 = mm(Nb.T, A).reshape(6)
        Y0 = Y0 / jnp.linalg.norm(Y0)
        return _Gauge(b0, Nb, Y0, householder_basis(Y0))

    def ab(self, p):
        """`(A (3, 3), b (3,))` for the 7 gauge parameters `p = (δ_b, δ_A)`."""
        b = self.b0 + mv(self.Nb, p[:2])
        b = b / jnp.linalg.norm(b)
        A = mm(self.Nb, (self.Y0 + mv(self.NY, p[2:7])).reshape(2, 3))
        A = A - jnp.outer(b, jnp.sum(b[:, None] * A, axis=0))
        return A, b


# --------------------------------------------------------------------------------------------
# eager checks of the planes (joint_homographies, joint_pose)


def check_plane_status(plane_status, method):
    """Eager: a plane whose own DLT failed is an input error."""
    if val.is_concrete(plane_status):
        bad = np.flatnonzero(np.asarray(plane_status) != val.Status.OK)
        if bad.size:
            raise ValueError(f"planes[{int(bad[0])}]: degenerate configuration (its own DLT failed; "
                             f"collinear or coincident points?); method={method!r}")


def check_distinct_planes(prep: _Prepared, method, sig2):
    """Eager checks on the per-plane estimates `h̃_i` (joint frame) with their covariances
    `C̃_i` scaled by `sig2`:

    - zero baseline: no pair of planes differs significantly, `d²_ij = Δhᵀ (C̃_i + C̃_j)⁺ Δh`
      below the 99.9 % point of χ²₉ (27.9) for all pairs, or all equal to rounding: the pair
      matrix is 0 and `b` (the translation) is not determined;
    - duplicate planes: two estimates equal to rounding (`‖h̃_i ∓ h̃_j‖ ≤ 1e-9`), fatal for the
      rank-4 routes (a zero block of the pair matrix, a repeated column) and for any route
      left with fewer distinct planes than it needs.

    Cost O(m log m) for distinct planes with a baseline (the pairs against plane 0 decide the
    zero-baseline test unless they are all "same"; duplicates are found among neighbours in the
    order of a fixed projection), so it stays cheap at m = 200.
    """
    ht, Gt = prep.ht, prep.Gt
    if not (val.is_concrete(ht) and val.is_concrete(sig2)):
        return
    h, Gn, s2 = np.asarray(ht, np.float64), np.asarray(Gt, np.float64), float(sig2)
    m = h.shape[0]
    if m < 2:
        return
    C = np.einsum("mik,mjk->mij", Gn, Gn) * s2

    def same(i, js):
        """Whether plane i and each plane of `js` are equal within noise (or to rounding)."""
        d = h[js] - np.sign(h[js] @ h[i] + 0.5 * (h[js] @ h[i] == 0))[:, None] * h[i]
        Cs = C[js] + C[i]
        d2 = np.einsum("ka,kab,kb->k", d, np.linalg.pinv(Cs, rcond=1e-12, hermitian=True), d)
        d2 = np.where(np.abs(Cs).max(axis=(1, 2)) > 0, d2, np.inf)
        return (np.linalg.norm(d, axis=1) <= 1e-9) | (d2 < 27.88)

    if same(0, np.arange(1, m)).all() and all(same(i, np.arange(i + 1, m)).all() for i in range(1, m - 1)):
        raise ValueError(
            f"zero baseline: all {m} homographies are equal up to scale (within noise), so the "
            f"pair matrix is 0 and the translation is not determined; method={method!r} needs two "
            "views with a baseline (use method='independent')"
        )
    r = np.random.default_rng(0).normal(size=9)
    r /= np.linalg.norm(r)
    hs = h * np.where(h @ r < 0, -1.0, 1.0)[:, None]  # a sign fixed by the projection
    order = np.argsort(hs @ r)
    proj = (hs @ r)[order]
    pairs = []
    for a in range(m):  # neighbours within 1e-9 in the projection (|Δ(h·r)| ≤ ‖Δh‖)
        for bb in range(a + 1, m):
            if proj[bb] - proj[a] > 1e-9:
                break
            i, j = sorted((int(order[a]), int(order[bb])))
            if min(np.linalg.norm(h[i] - h[j]), np.linalg.norm(h[i] + h[j])) <= 1e-9:
                pairs.append((i, j))
    pairs.sort()
    distinct = m - len({j for _, j in pairs})
    if pairs and (method in RANK4_ROUTES or distinct < JOINT_ROUTES[method]):
        i, j = pairs[0]
        raise ValueError(
            f"planes[{i}] and planes[{j}] are duplicates (the same homography); method={method!r} "
            "needs distinct planes (merge their points into one plane)"
        )
