"""The rank-4 constraint among the homographies of several planes (report §2–3, App. B, D).

The pair matrix M and its covariance live in `_pair_matrix` and are re-exported here.

All functions work in the coordinates of the `Hs` they are given (pixels or jointly normalised
ones, §4.2): `Hs` (m, 3, 3), any non-zero scale and sign per plane (SPEC §1). Single instance;
batch with `jax.vmap`.
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from . import _validation as val
from . import wlra
from ._linalg import adjugate, diagonal, eye, singular_values, trace
from ._linalg_extra import orth_complement, svd_thin
from ._nullspace import null_vector, null_vector_and_singular_values
from ._pair_matrix import (
    PairJacobian,
    PairMatrixCovariance,
    checked_pair_hs,
    pair_blocks,
    pair_matrix,
    pair_matrix_covariance,
    pair_matrix_jacobian,
    pairs,
    representatives,
    second_order_blocks,
)
from ._rank_test import RANK_TEST_LEVEL, is_rank_deficient, rank_dof, rank_threshold

__all__ = [
    "PairJacobian", "PairMatrixCovariance", "Rank4Info", "TranslationInfo", "as_padded", "homography_matrix",
    "pair_matrix", "pair_matrix_covariance", "pair_matrix_jacobian", "pairs", "subspace_from_fundamental",
    "subspace_from_translation", "subspace_svd", "translation_direction", "translation_kernel",
]

_HI = jax.lax.Precision.HIGHEST


def as_padded(planes, *, min_points: int = 4, min_planes: int = 1, route: str | None = None) -> tuple[
    Float[Array, "m n 2"], Float[Array, "m n 2"], Bool[Array, "m n"]
]:
    """The padded form `(x, xp, mask)` of a set of planes, validated.

    **Arguments:**
    - `planes`: a sequence of `(x_i, xp_i)` pairs, each `(n_i, 2)` pixels (n_i may differ), or the
      padded form `(x, xp, mask)` with `x`, `xp` (m, n_max, 2) and `mask` (m, n_max) bool (what
      `jit` / `vmap` over scenes need). Both give the same answer in every joint function.
    - `min_points`: points needed per plane (4); `min_planes`: planes needed (1);
      `route`: a name put into error messages.

    **Returns:** `x`, `xp` (m, n_max, 2) with masked-out entries set to 0, `mask` (m, n_max) bool.

    Eagerly, a plane with fewer than `min_points` points, non-finite, collinear or coincident
    points raises `ValueError` naming the plane (`planes[i]`); under `jit` only the structure is
    checked (SPEC §1, README "Errors and status").
    """
    return val.planes(planes, min_points=min_points, min_planes=min_planes, route=route)


# --------------------------------------------------------------------------------------------
# the homography matrix (§2, §3.1)


class Rank4Info(eqx.Module):
    """Diagnostics of a rank-4 computation (a PyTree; under `vmap` every field gains a batch axis).

    - `status`: a [`Status`][hetero_h.Status] code: `OK`, `NONFINITE_INPUT`, `DEGENERATE`
      (too few independent planes, parallel or duplicate planes, zero baseline), `MAX_STEPS`
      (weighted routes only).
    - `singular_values`: those of the matrix whose null space or range was taken (the homography
      matrix (9, m) for [`subspace_svd`][], M for [`translation_direction`][]), descending.
    - `rank_chi2`: the statistic of the rank test against noise ([`subspace_svd`][] with
      `noise_cov`; NaN without it): χ² of the weighted rank-3 approximation of the homography
      matrix (`hetero_h._rank_test`), `(9 − 3)(m − 3)` degrees of freedom.
    """

    status: Int[Array, ""]
    singular_values: Float[Array, " k"]
    rank_chi2: Float[Array, ""]


def homography_matrix(Hs: Float[Array, "m 3 3"]) -> Float[Array, "9 m"]:
    """The homography matrix of §3.1: columns `h_i = vec(H_i)` (row-major, SPEC §1).

    **Scale (§2).** The report's rank argument needs the canonical form `H_i = R − t v_iᵀ`
    (eq. 2; `K'(R − t v_iᵀ)K⁻¹` in pixels), but estimates come at unknown scales `λ_i`, so the
    columns span a 4-dimensional subspace rather than the 3-dimensional affine one of eq. 3. Each
    column here is the representative of SPEC §1: `‖H_i‖_F = 1` and `det H_i > 0`. The sign rule
    makes the unknown `λ_i` of all planes positive (sign-consistent columns): `det(R − t vᵀ) =
    1 − nᵀC'/d > 0` for a plane `nᵀX = d` with both camera centres on the same side of it (which
    visibility requires), and `det K' / det K > 0`.

    **Arguments:** `Hs` (m, 3, 3), m ≥ 1, each at any non-zero scale and sign.

    **Returns:** (9, m).
    """
    Hs = val.homographies("Hs", Hs)
    return representatives(Hs).reshape(-1, 9).T


def subspace_svd(Hs: Float[Array, "m 3 3"], *, noise_cov: Float[Array, "m 9 9"] | None = None,
                 return_info: bool = False):
    """Orthonormal basis of the rank-4 subspace by plain SVD (§3.1): the left singular vectors of
    the four largest singular values of [`homography_matrix`][]. Needs m ≥ 4 planes; with exactly
    four the subspace is their span (no denoising, §1).

    **Arguments:** `Hs` (m, 3, 3), m ≥ 4, any scale and sign; `noise_cov` (m, 9, 9) or None:
    the covariances of the representatives `h_i` (SPEC §1, same coordinates, absolute units), for
    the rank test against noise below; `return_info`: also return a [`Rank4Info`][].

    **Rank test.** Always: `s_4 > tol·s_1` (rounding). With `noise_cov`, also against the
    noise: the weighted distance χ²₃ of the homography matrix to rank 3 (its columns are
    independent, with covariances `noise_cov`; `hetero_h._rank_test`) must exceed the χ²
    quantile at `RANK_TEST_LEVEL = 0.9999` for `6(m − 3)` degrees of freedom, else `DEGENERATE`
    (parallel planes: rank 2; planes through one point: 3). Calibrated: at truly rank-3 data
    χ²₃ follows that χ² law to first order, so such data pass as rank 4 at most 0.01 % of the
    time. A subspace not identified within the noise does not bias the projection (the true
    homographies lie in any 4-dimensional span containing their 3-dimensional one), which is why
    `joint_homographies(method="svd")` does not run this test. The rank-3 fit has local minima
    (seen: 121 or 180 on one σ = 0.3 px scene, from two rounding paths; both far above the
    threshold), so `info.rank_chi2` is an upper bound of the minimum there.

    **Returns:** `U` (9, 4) with orthonormal columns (basis signs arbitrary). Eagerly, a
    homography matrix of rank < 4 (parallel planes: rank 2), to rounding or within the noise,
    raises `ValueError`; under `jit`, NaN and status `DEGENERATE`.
    """
    Hs = val.homographies("Hs", Hs, min_planes=4, route="svd")
    Hm = representatives(Hs).reshape(-1, 9).T
    U, s, Vt = svd_thin(Hm)
    tol = val.degeneracy_tol(Hm.dtype)
    chi2 = jnp.full((), jnp.nan, Hm.dtype)
    degenerate = ~(s[3] > tol * s[0])
    if noise_cov is not None:
        noise_cov = val.covariance("noise_cov", noise_cov, (Hs.shape[0], 9, 9))
        chi2, deficient = is_rank_deficient(Hm.T, noise_cov, 3)
        degenerate = degenerate | deficient
    status = _status(Hs, degenerate)
    if val.is_concrete(status) and int(status) == val.Status.DEGENERATE:
        raise ValueError(
            f"Hs: the homography matrix has rank < 4{_noise_words(s, 3, chi2, Hs.shape[0])}; parallel planes "
            "(rank 2), planes through one point (rank 3) or dependent planes do not determine the "
            "rank-4 subspace (route 'svd')"
        )
    U = jnp.where(status == val.Status.OK, U[:, :4], jnp.nan)
    return (U, Rank4Info(status, jax.lax.stop_gradient(s), chi2)) if return_info else U


def _noise_words(s, r, chi2, m):
    """The part of a rank error message that states the singular values and the test."""
    s = np.asarray(s)
    if np.isfinite(np.asarray(chi2)) and s[r] > val.degeneracy_tol(s.dtype) * s[0]:
        return (f" within the noise: the weighted distance to rank {r}, chi2 = {float(chi2):.3g}, is not "
                f"above {rank_threshold(m, r):.3g} (the {RANK_TEST_LEVEL:g} quantile for {rank_dof(m, r)} "
                f"degrees of freedom; singular values {s.tolist()})")
    return f" (singular values {s.tolist()})"


def _status(Hs, degenerate):
    finite = jnp.all(jnp.isfinite(jax.lax.stop_gradient(Hs)))
    return jnp.where(
        ~finite, val.Status.NONFINITE_INPUT, jnp.where(degenerate, val.Status.DEGENERATE, val.Status.OK)
    ).astype(jnp.int32)


# --------------------------------------------------------------------------------------------
# the translation direction (eq. 9, §3.2.1) and the subspace from it (eq. 4)


def _sym(n):
    """The symmetric 3×3 matrix of a 6-vector in the order of L(l) (§3.2.1): `lᵀ N l = n·L(l)`
    up to the factor 2 on the off-diagonal entries, which the report's N_i omits (it does not
    change the null vector: `tᵀ N_i = 0` for both)."""
    return jnp.stack([
        jnp.stack([n[0], n[3], n[4]]), jnp.stack([n[3], n[1], n[5]]), jnp.stack([n[4], n[5], n[2]])])


def _L(l):
    return jnp.stack([l[0] ** 2, l[1] ** 2, l[2] ** 2, l[0] * l[1], l[0] * l[2], l[1] * l[2]])


def _L12(l1, l2):
    return jnp.stack([2 * l1[0] * l2[0], 2 * l1[1] * l2[1], 2 * l1[2] * l2[2],
                      l1[0] * l2[1] + l2[0] * l1[1], l1[0] * l2[2] + l2[0] * l1[2], l1[1] * l2[2] + l2[1] * l1[2]])


def translation_kernel(t: Float[Array, " 3"]) -> Float[Array, "6 3"]:
    """`[L(l₁), L(l₂), L₁₂]` (6, 3) for `l₁, l₂` spanning `t^⊥` (§3.2.1): a basis of the null
    space of M for consistent homographies with translation direction `t`. Smooth in `t`
    (`l_k` are the projections of a fixed orthonormal pair onto `t^⊥`, valid away from it)."""
    t = t / jnp.linalg.norm(t)
    B = orth_complement(jax.lax.stop_gradient(t)[:, None])
    l1, l2 = (B[:, k] - t * jnp.dot(t, B[:, k]) for k in range(2))
    return jnp.stack([_L(l1), _L(l2), _L12(l1, l2)], axis=1)


def _projector_parts(A, k):
    b = A.shape[1]
    if A.shape[0] < b:
        A = jnp.concatenate([A, jnp.zeros((b - A.shape[0], b), A.dtype)])
    U, s, Vt = svd_thin(A)
    V = Vt.T
    Vb = V[:, b - k:]
    return jnp.matmul(Vb, Vb.T, precision=_HI), U, s, V


@functools.partial(jax.custom_jvp, nondiff_argnums=(1,))
def _trailing_projector(A, k: int):
    """Orthogonal projector (b, b) onto the span of the `k` trailing right singular vectors of
    `A` (n, b); rows are zero-padded to b. Its tangent is that of the subspace,
    `dΠ = −Σ_{a∉, b∈} ω_ab (v_a v_bᵀ + v_b v_aᵀ)`, `ω_ab = (s_a u_aᵀ dA v_b + s_b u_bᵀ dA v_a) /
    (s_a² − s_b²)` (the null-vector tangent of SPEC §3 per trailing vector): finite when
    s_{b−k} > s_{b−k+1}, with no division by gaps inside the subspace (zero at noise-free data)."""
    return _projector_parts(A, k)[0]


@_trailing_projector.defjvp
def _trailing_projector_jvp(k, primals, tangents):
    (A,), (dA,) = primals, tangents
    Pi, U, s, V = _projector_parts(A, k)
    b = V.shape[0]
    if dA.shape[0] < b:
        dA = jnp.concatenate([dA, jnp.zeros((b - dA.shape[0], b), dA.dtype)])
    Va, Vb, Ua, Ub, sa, sb = V[:, : b - k], V[:, b - k:], U[:, : b - k], U[:, b - k:], s[: b - k], s[b - k:]
    X1 = jnp.matmul(Ua.T, jnp.matmul(dA, Vb, precision=_HI), precision=_HI)  # u_aᵀ dA v_b  (a, b)
    X2 = jnp.matmul(Ub.T, jnp.matmul(dA, Va, precision=_HI), precision=_HI).T  # u_bᵀ dA v_a  (a, b)
    W = (sa[:, None] * X1 + sb[None, :] * X2) / (sa[:, None] ** 2 - sb[None, :] ** 2)
    D = jnp.matmul(Va, jnp.matmul(W, Vb.T, precision=_HI), precision=_HI)
    return Pi, -(D + D.T)


class TranslationInfo(eqx.Module):
    """Diagnostics of [`translation_direction`][] (a PyTree).

    - `status`: [`Status`][hetero_h.Status]: OK, NONFINITE_INPUT, DEGENERATE (rank M < 3:
      parallel planes; or t not determined), MAX_STEPS (weighted only).
    - `singular_values`: of M, descending (noise-free: three non-zero, the rest 0).
    - `cost`: the weighted cost at the solution (a χ² value with 9·C(m,2) − 2 degrees of freedom
      when the `Cs` are right), NaN for the plain route.
    - `steps`: solver steps (0 for the plain route).
    - `rank_chi2`: the statistic of the rank test against noise (with `noise_cov`, m ≥ 3; else
      NaN): χ² of the weighted rank-2 approximation of the homography matrix, `7(m − 2)` degrees
      of freedom; `DEGENERATE` when it is not above the 0.9999 quantile
      ([`translation_direction`][]).
    """

    status: Int[Array, ""]
    singular_values: Float[Array, " k"]
    cost: Float[Array, ""]
    steps: Int[Array, ""]
    rank_chi2: Float[Array, ""]


def _sign_fixed(t):
    """Unit norm, the entry of largest magnitude positive (the convention of this module)."""
    t = t / jnp.linalg.norm(t)
    return t * jnp.where(t[jnp.argmax(jnp.abs(t))] < 0, -1.0, 1.0).astype(t.dtype)


def translation_direction(
    Hs: Float[Array, "m 3 3"], *, Cs: Float[Array, "m 9 9"] | None = None, return_info: bool = False,
    max_steps: int = 256, noise_cov: Float[Array, "m 9 9"] | None = None,
):
    """The direction of the translation from the homographies of m ≥ 2 planes (§3.2.1, eq. 9).

    **In pixel coordinates this is the epipole direction `K′t` of view 2**, not the camera
    translation `t`: for `H_i = K′(R − t v_iᵀ)K⁻¹` the common direction is `K′t`. In general it is
    the direction `b` in `H_i ∝ A + b w_iᵀ` in the coordinates of the `Hs` given (jointly
    normalised ones: `T′K′t`).

    **Plain** (`Cs=None`): the null space N (6, 3) of M ([`pair_matrix`][]) from its SVD, the
    matrices `N_k` of §3.2.1 juxtaposed as `S = [N_1 N_2 N_3]` (eq. 9), and `t` the left singular
    vector of S of the least singular value (computed from the projector onto the null space,
    so it does not depend on the basis chosen; differentiable). With m = 2 planes M is 3 × 6 and
    M has rank 2 (not 3) even at noise-free data: `c(l) = (t·l)(H_1ᵀl × w)` is always ⟂ w), so
    M does not give t; the two-plane route of §1 and §3 used instead is the planar homology
    `G = H_2 H_1⁻¹ ∝ I + t aᵀ` (from `H_i ∝ A − t v_iᵀ`: `H_2 = H_1 − t(v_2 − v_1)ᵀ`): its double
    eigenvalue μ solves `3μ² − 2 tr(G) μ + c_2(G) = 0` (`c_2` the sum of principal 2×2 minors; the
    root making `G − μI` closest to rank 1), and t spans the column space of `G − μI` (leading
    left singular vector). Exact at noise-free data; `adj(H_1)` replaces the inverse.

    **Weighted** (`Cs` given, the per-plane covariances of the representatives in the same
    coordinates): the weighted rank-3 approximation of M (§3.2.1, App. A) whose kernel has the
    structure `span{L(l₁), L(l₂), L₁₂}`, `l_k ⊥ t` ([`translation_kernel`][]), minimising
    `vec(M N)ᵀ C_y⁻¹ vec(M N)` over the direction t (2 unknowns; [`hetero_h.wlra.weighted_low_rank`][]
    with `kernel=`), started from the plain t; when the cost there is implausible as a χ² value
    with 9·C(m,2) − 2 degrees of freedom (> dof + 6·√(2 dof): a local minimum), 6 more starts over
    the hemisphere and the lowest cost. Cost per evaluation ∝ (9·C(m,2))³: about 0.1 s for m = 4,
    2 s for m = 6, 40 s for m = 10 (7 starts, loaded 2-core CPU); meant for m ≲ 8 — beyond, use the
    η-space fit (`joint_homographies(method="weighted")`). The covariance of vec(M) is eq. 43 **plus its exact
    second-order term** ([`pair_matrix_covariance`][] with `second_order=True`). Eq. 43 alone has
    rank ≤ 8m < 18·C(m, 2) and cannot weight M: the linearised correction `Φ δη` of a rank-3 `X`
    exists for no generic kernel when m ≥ 4 (9(C(m,2) − 1) conditions, 8m unknowns), and for a
    structured kernel the only one is `δη_i ∝ h_i/2` restricted to `t^⊥` — M is quadratic in h, so
    `M − Φ(h/2) = 0` — whose cost says nothing about t (measured: 68° median error at σ = 0.3 px,
    worse than plain). The O(σ⁴) term weights the components of `M N` that vanish to first order.

    **Rank test against the noise** (`noise_cov`, m ≥ 3). M has rank 3 exactly when the
    homography matrix [`homography_matrix`][] has rank ≥ 3; parallel planes (all normals equal)
    and planes of one pencil give both rank 2, and with noise `s_3` of M is then noise, not
    signal, and t is arbitrary (measured: 2.07 px RMS transfer error at σ = 0.01 px, status OK
    without this test). With `noise_cov` (the covariances of the representatives `h_i`, SPEC
    §1, the coordinates of the `Hs`, absolute units) the homography matrix is tested for rank 2
    against the noise: `DEGENERATE` unless the weighted distance χ²₂ of its columns to the
    nearest rank-2 matrix (`hetero_h._rank_test`: the columns are independent estimates) is
    above the χ² quantile at `RANK_TEST_LEVEL = 0.9999` for `7(m − 2)` degrees of freedom, or
    when that fit does not converge. Calibrated: at rank-2 data χ²₂ follows that law to first
    order, so parallel planes pass at most 0.01 % of the time (measured on the SPEC §5 protocol,
    exactly parallel planes, m = 3, 4, 6, σ = 0.01–2 px: mean χ²₂/dof 0.93–1.00, all flagged).
    Scenes whose planes are not parallel but whose third direction is within the noise are
    flagged too, as they should be: t is not determined there (README "Status" has the rates).
    `info.rank_chi2` holds χ²₂. Invariant to the scale and sign of each `H_i` and to the order
    of the planes. [`hetero_h.joint_homographies`][] runs it on its "translation" and "wlra"
    routes.

    **Sign convention:** `‖t‖ = 1`, its entry of largest magnitude positive.

    **Arguments:**
    - `Hs` (m, 3, 3), m ≥ 2, any scale and sign, no two equal up to scale, not all parallel.
    - `Cs` (m, 9, 9) or None.
    - `noise_cov` (m, 9, 9) or None: absolute covariances of the representatives for the rank
      test above (for the weighted route typically `Cs` itself, when the `Cs` are absolute).
    - `return_info`: also return a [`TranslationInfo`][]; `max_steps`: solver bound (weighted).

    **Frame (weighted route).** The weighted solution does not depend on the frame of the `Hs`
    (M transforms linearly under `H_i ↦ T′ H_i T⁻¹`, and so does its exact covariance), but its
    numerics do: in pixels the covariance of `vec(M N)` spans ~11 decades and the fit is
    ill-conditioned. So the weighted route solves in a balanced frame `x/s`, `x′/s′` (powers of 2,
    chosen from the `Cs` so that the blocks of `h_i` have comparable variances; `s = s′ = 1` when
    the `Hs` are already balanced within a factor 8), with the `Hs` and `Cs` mapped into it
    exactly, and maps t back (`t = diag(s′, s′, 1) t_frame`). `info.singular_values` and
    `info.cost` are those of the balanced frame (the cost does not depend on the frame).

    **Returns:** `t` (3,). Eagerly, parallel planes (rank M = 2), duplicate planes, a zero
    baseline (M = 0) or fewer than 2 planes raise `ValueError`; under `jit`, NaN and the status.
    """
    if Cs is not None:
        Hs = val.homographies("Hs", Hs, min_planes=3, route="wlra")
        Cs = val.covariance("Cs", Cs, (Hs.shape[0], 9, 9))
        nc = None if noise_cov is None else val.covariance("noise_cov", noise_cov, (Hs.shape[0], 9, 9))
        if nc is not None:  # the test runs in the balanced frame: map noise_cov there too
            _, nc, _ = _balanced_frame(Hs, nc, scale_from=Cs)
        Hs, Cs, back = _balanced_frame(Hs, Cs)
        t, info = _translation_direction(Hs, Cs, max_steps, nc)
        t = _sign_fixed(back * t)
        return (t, info) if return_info else t
    t, info = _translation_direction(Hs, Cs, max_steps, noise_cov)
    return (t, info) if return_info else t


# unknowns (log s, log s′, r) of the log mean variances (A, b, c, d blocks of h, row-major) in
# the frame x/s, x′/s′: A·(s/s′)², b/s′², c·s², d, all equal to e^r (least squares)
_BALANCE = np.linalg.pinv(np.array([[2.0, -2.0, -1.0], [0.0, -2.0, -1.0], [2.0, 0.0, -1.0], [0.0, 0.0, -1.0]]))
_BLOCKS = ((0, 1, 3, 4), (2, 5), (6, 7), (8,))


def _balanced_frame(Hs, Cs, scale_from=None):
    """`(Hs_f, Cs_f, back)`: the homographies and covariances of their representatives in the
    frame `x/s`, `x′/s′` of [`translation_direction`][] (exact: `Cs_f = J C Jᵀ`, J the
    Jacobian of `h ↦ rep(D h)`), and `back = (s′, s′, 1)`; the frame is chosen from
    `scale_from` (default `Cs`)."""
    d = jnp.sum(diagonal(jax.lax.stop_gradient(Cs if scale_from is None else scale_from)), axis=0)
    logv = jnp.log(jnp.stack([jnp.mean(d[np.array(b)]) for b in _BLOCKS]))
    u = jnp.asarray(_BALANCE, d.dtype) @ (-logv)
    e = jnp.round(u[:2] / np.log(2.0))
    e = jnp.where(jnp.all(jnp.isfinite(e)) & (jnp.max(jnp.abs(e)) > 3), e, 0.0)
    s, sp = jnp.exp2(e[0]), jnp.exp2(e[1])
    one = jnp.ones((), d.dtype)
    Ti, Tp = jnp.stack([s, s, one]), jnp.stack([1 / sp, 1 / sp, one])
    k = (Tp[:, None] * Ti[None, :]).reshape(9)  # vec(T′ H T⁻¹) = k ⊙ vec(H), T, T′ diagonal
    h = representatives(Hs).reshape(-1, 9) * k
    nrm = jnp.linalg.norm(h, axis=1, keepdims=True)
    hn = h / nrm
    J = (eye(9, dtype=d.dtype) - hn[:, :, None] * hn[:, None, :]) * (k / nrm)[:, None, :]
    Cf = jnp.einsum("kab,kbc,kdc->kad", J, Cs, J, precision=_HI)
    return hn.reshape(-1, 3, 3), 0.5 * (Cf + jnp.swapaxes(Cf, 1, 2)), jnp.stack([sp, sp, one])


def _translation_direction(Hs, Cs, max_steps, noise_cov=None):
    route = "translation" if Cs is None else "wlra"
    Hs, h = checked_pair_hs(Hs, route=route, min_planes=2 if Cs is None else 3)
    m = h.shape[0]
    vecM, J = pair_blocks(h)
    M = vecM.reshape(-1, 6)
    sM = singular_values(jax.lax.stop_gradient(M))
    tol = val.degeneracy_tol(M.dtype)
    chi2 = jnp.full((), jnp.nan, M.dtype)
    if m == 2:
        t, gap = _two_plane_translation(h)
        degenerate = ~(gap > tol)
    else:
        Pi = _trailing_projector(M, 3)
        S = jnp.concatenate([_sym(Pi[:, g]) for g in range(6)], axis=1)  # (3, 18), S Sᵀ = Σ N_k N_kᵀ
        t, sq = null_vector_and_singular_values(S.T)
        sq = jax.lax.stop_gradient(sq)
        degenerate = ~(sM[2] > tol * sM[0]) | ~(sq[1] > tol * sq[0])
        if noise_cov is not None:
            noise_cov = val.covariance("noise_cov", noise_cov, (m, 9, 9))
            chi2, deficient = is_rank_deficient(h, noise_cov, 2)
            degenerate = degenerate | deficient
    status = _status(Hs, degenerate)
    if val.is_concrete(status) and int(status) == val.Status.DEGENERATE:
        raise ValueError(
            f"Hs: rank(M) < 3{_noise_words(singular_values(h.T), 2, chi2, m)}: the planes are parallel (or of one "
            f"pencil, or all but one coincide); the translation direction is not determined "
            f"from M (route {route!r})" if m > 2 else
            f"Hs: the two homographies do not form a planar homology with a distinct eigenvalue "
            f"(an elation, or numerically equal homographies); the translation direction is not "
            f"determined (route {route!r})"
        )
    cost, steps = jnp.full((), jnp.nan, M.dtype), jnp.zeros((), jnp.int32)
    if Cs is not None:
        Cs = val.covariance("Cs", Cs, (m, 9, 9))
        cov = PairMatrixCovariance(PairJacobian(J, m), Cs, second_order_blocks(Cs))
        t0 = jax.lax.stop_gradient(jnp.where(status == val.Status.OK, t, jnp.array([1.0, 0.0, 0.0], t.dtype)))

        def fit(start):
            chart = _TranslationChart(start, orth_complement(start[:, None]))
            res = wlra.weighted_low_rank(M, cov, 3, kernel=(chart, jnp.zeros(2, M.dtype)), max_steps=max_steps)
            return chart(res.theta, kernel=False), res

        def restarts(best):
            for start in _starts(t0)[1:]:
                cand = fit(start)
                better = _finite_cost(cand[1]) < _finite_cost(best[1])
                best = jax.tree_util.tree_map(lambda u, v, b=better: jnp.where(b, u, v), cand, best)
            return best

        # restarts only when the fit from the plain t is implausible as a χ² value (a local
        # minimum: seen with the plain t 58° off at σ = 1 px); dof = 9·C(m,2) − 2
        best = fit(t0)
        dof = 9 * M.shape[0] // 3 - 2
        plausible = _finite_cost(best[1]) <= dof + 6.0 * np.sqrt(2.0 * dof)
        if val.is_concrete(plausible):
            best = best if bool(plausible) else restarts(best)
        else:
            best = jax.lax.cond(plausible, lambda b: b, restarts, best)
        t, res = best
        cost, steps = res.cost, res.steps
        status = jnp.where(status == val.Status.OK, res.status, status).astype(jnp.int32)
    good = (status == val.Status.OK) | (status == val.Status.MAX_STEPS)
    t = jnp.where(good, _sign_fixed(t), jnp.nan)
    return t, TranslationInfo(status, sM, cost, steps, chi2)


class _TranslationChart(eqx.Module):
    """`u ↦ N(t0 + B0 u)` (2 unknowns), B0 an orthonormal basis of t0^⊥."""

    t0: Array
    B0: Array

    def __call__(self, u, kernel: bool = True):
        t = self.t0 + jnp.matmul(self.B0, u, precision=_HI)
        return translation_kernel(t) if kernel else t


def _starts(t0):
    """Starts of the weighted fit: the plain t0 and 6 fixed directions spread over the
    hemisphere around it (the cost has local minima when t0 is far off, e.g. σ = 1 px, 4 planes)."""
    B = orth_complement(t0[:, None])
    out = [t0]
    for k in range(6):
        a = 2 * np.pi * k / 6
        out.append(0.5 * t0 + np.sqrt(0.75) * (np.cos(a) * B[:, 0] + np.sin(a) * B[:, 1]))
    return out


def _finite_cost(res):
    ok = (res.status == val.Status.OK) | (res.status == val.Status.MAX_STEPS)
    return jnp.where(ok & jnp.isfinite(res.cost), res.cost, jnp.inf)


def _two_plane_translation(h):
    """`(t, gap)`: the two-plane route (see [`translation_direction`][]) for h (2, 9); `gap` is the
    relative distance of the distinct eigenvalue from the double one (0: not determined)."""
    H1, H2 = h[0].reshape(3, 3), h[1].reshape(3, 3)
    G = jnp.matmul(H2, adjugate(H1), precision=_HI)
    G = G / jnp.linalg.norm(G)
    tr = trace(G)
    c2 = G[0, 0] * G[1, 1] - G[0, 1] * G[1, 0] + G[0, 0] * G[2, 2] - G[0, 2] * G[2, 0] + G[1, 1] * G[2, 2] - G[1, 2] * G[2, 1]
    disc = jnp.maximum(tr**2 - 3.0 * c2, 0.0)
    roots = (tr + jnp.array([1.0, -1.0], G.dtype) * jnp.sqrt(disc)) / 3.0
    ident = eye(3, dtype=G.dtype)
    G0, r0 = jax.lax.stop_gradient(G), jax.lax.stop_gradient(roots)
    s = jnp.stack([singular_values(G0 - r0[k] * ident) for k in range(2)])
    mu = jnp.where(s[0, 1] / s[0, 0] <= s[1, 1] / s[1, 0], roots[0], roots[1])
    U = svd_thin(G - mu * ident)[0]
    return U[:, 0], jax.lax.stop_gradient(jnp.sqrt(disc))


def subspace_from_translation(
    Hs: Float[Array, "m 3 3"], t: Float[Array, " 3"], *, return_info: bool = False
):
    """The rank-4 subspace from the translation direction (§3.2): `U_t` of eq. 4 plus the
    remaining direction.

    For consistent homographies `h_i = λ_i(vec A + U_t w_i)` (eq. 3, `U_t = [t_1 I; t_2 I; t_3 I]`,
    the row-major `vec(t e_kᵀ)`), so the components of the `h_i` orthogonal to `span U_t` are all
    parallel to that of `vec A`: the 4th direction is the leading left singular vector of
    `(I − U_t U_tᵀ) H` (H the [`homography_matrix`][]), which needs only one plane (the
    fundamental-matrix-plus-one-plane route, [`subspace_from_fundamental`][]). Unweighted.

    **Arguments:** `Hs` (m, 3, 3), m ≥ 1, any scale and sign; `t` (3,) any non-zero scale, in the
    coordinates of the `Hs` (for pixel-frame `Hs`, the epipole `K′t`); `return_info`: also return
    a [`Rank4Info`][] whose singular values are those of `(I − U_t U_tᵀ) H` (noise-free: one
    non-zero).

    **Returns:** `U` (9, 4), orthonormal: columns 1–3 `U_t/‖t‖`, column 4 the remaining direction
    (sign: positive mean projection of the `h_i`).
    """
    Hs = val.homographies("Hs", Hs)
    t = val.float_array("t", t)
    if t.shape != (3,):
        raise ValueError(f"t must have shape (3,), got {tuple(t.shape)}")
    val.check_finite("t", t)
    if val.is_concrete(t) and not np.linalg.norm(np.asarray(t)) > 0:
        raise ValueError("t must be non-zero")
    Hm = representatives(Hs).reshape(-1, 9).T
    t = t / jnp.linalg.norm(t)
    Ut = jnp.kron(t[:, None], eye(3, dtype=t.dtype))
    R = Hm - jnp.matmul(Ut, jnp.matmul(Ut.T, Hm, precision=_HI), precision=_HI)
    Ur, s, _ = svd_thin(R)
    d = Ur[:, 0]
    d = d * jnp.where(jnp.sum(jnp.matmul(d, Hm, precision=_HI)) < 0, -1.0, 1.0).astype(d.dtype)
    status = _status(Hs, ~(s[0] > val.degeneracy_tol(Hm.dtype)) | ~jnp.all(jnp.isfinite(t)))
    U = jnp.where(status == val.Status.OK, jnp.concatenate([Ut, d[:, None]], axis=1), jnp.nan)
    return (U, Rank4Info(status, jax.lax.stop_gradient(s), jnp.full((), jnp.nan, s.dtype))) if return_info else U


def subspace_from_fundamental(F: Float[Array, "3 3"], H: Float[Array, "3 3"]) -> Float[Array, "9 4"]:
    """The rank-4 subspace from the fundamental matrix and one plane (§1, §3).

    Derivation: every plane homography between the two views is `H_π ∝ H + e′ wᵀ` for a fixed
    one `H` and some `w` (HZ Result 13.1), with `e′` the epipole of view 2; `F = [e′]_× H`, so
    `e′` is the left null vector of F (`e′ᵀ F = 0`). Hence all `vec(H_π)` lie in
    `span{vec H, vec(e′ e_kᵀ)}` = `span{h, U_{e′}}` (eq. 4 with t = e′), which is
    [`subspace_from_translation`][] of the one plane with `t = e′`.

    **Arguments:** `F` (3, 3) with `x′ᵀ F x = 0` (any scale; the smallest left singular vector is
    used, so a noisy rank-3 F is accepted); `H` (3, 3) a homography of one plane, same pixel frames.

    **Returns:** `U` (9, 4) as in [`subspace_from_translation`][].
    """
    F = val.homography("F", F)
    H = val.homography("H", H)
    e = null_vector(F.T)
    return subspace_from_translation(H[None], e)
