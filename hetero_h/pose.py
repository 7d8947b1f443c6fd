"""Motion and plane from one calibrated homography: [`decompose_homography`][]; one motion
shared by several planes, estimated jointly from their matches: [`joint_pose`][].

**Convention.** Camera 1 is `K₁ [I | 0]`, camera 2 is `K₂ [R | t]`: a point with camera-1
coordinates `X₁` has camera-2 coordinates `X₂ = R X₁ + t`. The plane is `nᵀ X₁ = d` in camera 1,
with unit `n` and `d > 0` (the plane does not pass through camera 1's centre). Then for points of
the plane `X₂ = (R + t nᵀ/d) X₁`, and the pixel homography (view 1 → view 2, SPEC §1) is

$$H \\propto K_2 \\left(R + \\frac{t}{d} n^\\top\\right) K_1^{-1}.$$

This is `hetero_h.synthetic`'s scene and the convention of `cv2.decomposeHomographyMat` (which
takes one `K` for both views: pass `K1 = K2 = K`; its `translations` are `t/d` and its `normals`
`n`, in camera 1). OpenCV returns its solutions in another order and with each sign pair in
either order; compare them as sets.

**Method.** The SVD route of Faugeras–Lustman / Zhang in the form of Ma, Soatto, Košecká &
Sastry (*An Invitation to 3-D Vision*, 2004, §5.3.3, Alg. 5.2), not the analytic formulas of
Malis & Vargas (2007) that OpenCV uses. Why: one thin SVD of a 3×3 matrix through
[`hetero_h._linalg_extra.svd_thin`][] (LAPACK for one instance, a written-out Jacobi SVD under
`vmap`, and a `custom_jvp` with the exact SVD tangent), and then only products, cross products
and two square roots. Malis–Vargas branches on which entry of `HᵀH − I` is largest and on the
signs of minors, which makes the solution *order* jump inside the domain; here the order is
fixed by sign conventions that are locally constant, so `jax.jacfwd` of solution `k` is the
derivative of one smooth branch.

With `G = K₂⁻¹ H K₁ = U diag(σ₁, σ₂, σ₃) Vᵀ`, `Ĥ = sign(det G) G / σ₂` is `R + t nᵀ/d` exactly
(its middle singular value is 1, and `det Ĥ = 1 + nᵀRᵀt/d > 0` when both cameras are on the
same side of the plane). With `s₁ = σ₁/σ₂ ≥ 1 ≥ s₃ = σ₃/σ₂` and `v₁, v₂, v₃` the columns of `V`:

$$u_\\pm = \\frac{\\sqrt{1 - s_3^2}\\, v_1 \\pm \\sqrt{s_1^2 - 1}\\, v_3}{\\sqrt{s_1^2 - s_3^2}},\\quad
n_\\pm = v_2 \\times u_\\pm,\\quad
R_\\pm = [\\hat H v_2,\\ \\hat H u_\\pm,\\ \\hat H v_2 \\times \\hat H u_\\pm]\\,
         [v_2,\\ u_\\pm,\\ n_\\pm]^\\top,\\quad
\\frac{t_\\pm}{d} = (\\hat H - R_\\pm)\\, n_\\pm .$$

The four solutions are `(R₊, t₊/d, n₊)`, `(R₋, t₋/d, n₋)` with the sign of each pair chosen so
that `n₃ > 0` (the plane faces camera 1's optical axis), then `(R₊, −t₊/d, −n₊)`,
`(R₋, −t₋/d, −n₋)`. The signs of `v₁`, `v₃` are fixed (largest-magnitude entry positive) so the
order does not depend on the SVD's arbitrary signs (LAPACK or Jacobi).

**Cheirality** (points given). Every solution has the same `Ĥ`, so the depth in camera 2 of a
point of the plane, `z₂ = z₁ e₃ᵀ Ĥ m₁`, is the same for all four; what separates them is the
depth in camera 1, `z₁ = d/(nᵀ m₁) > 0`, i.e. the visibility constraint `nᵀ m₁ > 0` for the
rays `m₁ = K₁⁻¹ (x, 1)` (with `xp`, also `m₂ᵀ Ĥ m₁ > 0`, `m₂ = K₂⁻¹ (x', 1)`: `z₂ > 0`). This
keeps one of each `±n` pair, i.e. two solutions in general. Both can pass: the ambiguity is
intrinsic (both explain `H` exactly with all depths positive), common when the points fill a
narrow cone and the false normal is also roughly towards camera 1 (e.g. near fronto-parallel
planes). `info.ambiguous` then says so, and extra knowledge (a second plane, the direction of
gravity, a rough normal) must decide.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from . import _validation as val
from ._decomposition import intrinsics, matmul, rays, solutions
from ._eager import compiled_when_eager
from ._linalg import adjugate, det3
from .status import Status

__all__ = ["JointPoseInfo", "PoseInfo", "decompose_homography", "joint_pose", "rotation_vector"]

_HI = jax.lax.Precision.HIGHEST


class PoseInfo(eqx.Module):
    """Diagnostics of [`decompose_homography`][] (a PyTree).

    - `status`: `OK`; `DEGENERATE` for a pure rotation (`s₁ − s₃` below `sqrt(eps)`: `t ≈ 0`,
      the plane is not observable; every `R` is the rotation nearest to `Ĥ`, `t/d = 0`, `n`
      NaN) or a singular `H` or `K` (under `jit`; NaN solutions); `NONFINITE_INPUT` (under
      `jit`: NaN or Inf in `H`, `K1`, `K2`, `x`, `xp` or `cov`; NaN solutions);
      `NONFINITE_RESULT` (NaN solutions).
    - `singular_values` (3,): `s = σ/σ₂` of `K₂⁻¹ H K₁` (descending, `s₂ = 1`). `s₁ = s₂` or
      `s₂ = s₃` happens when `Rᵀt ∥ n` (motion along the normal): the two solution pairs
      coincide (`n = ±v₁` or `±v₃`), the solutions are accurate to about `sqrt(eps)` only (a
      square root of a rounding-size gap) and the derivative is infinite, so `cov` is NaN
      where a gap `s₁ − 1` or `1 − s₃` is below `sqrt(eps)`; near it `cov` is large and first
      order is poor. `s₁ = s₃` is the pure rotation.
    - `selected` (): the index of the solution kept by cheirality (the most points in front;
      the lowest index on a tie); `-1` without points or with NaN solutions; `0` for a pure
      rotation (all four `R` are equal, `n` is undefined, so no solution `passes`).
    - `n_in_front` (4,): per solution, how many points pass (`None` without points).
    - `passes` (4,): `n_in_front == n` (`None` without points).
    - `ambiguous` (): more than one solution has the largest `n_in_front` (`None` without
      points; `False` for a pure rotation, `True` with NaN solutions). Not a status code:
      `hetero_h.status` has none for it.
    - `cov` (4, 9, 9): per solution, the first-order covariance of
      `(rotation vector of R, t/d, n)` (`None` without `cov=`); `cov_selected` picks
      `selected`'s. Rank 8 at most: `n` is a unit vector (gauge `n` itself), and `H` has 8
      degrees of freedom.
    """

    status: Int[Array, ""]
    singular_values: Float[Array, " 3"]
    selected: Int[Array, ""]
    n_in_front: Int[Array, " 4"] | None
    passes: Bool[Array, " 4"] | None
    ambiguous: Bool[Array, ""] | None
    cov: Float[Array, "4 9 9"] | None

    @property
    def cov_selected(self):
        """The (9, 9) covariance of the selected solution (`cov[selected]`)."""
        if self.cov is None:
            return None
        return self.cov[jnp.maximum(self.selected, 0)]

    def __repr__(self):
        amb = {} if self.ambiguous is None else {"ambiguous": jnp.asarray(self.ambiguous, jnp.int32)}
        return val.repr_fields("PoseInfo", status=self.status, selected=self.selected, **amb)


def rotation_vector(R: Float[Array, "3 3"]) -> Float[Array, " 3"]:
    """The rotation vector `θ a` of a rotation matrix (`R = exp([θa]×)`, θ ∈ [0, π)):
    `θ = atan2(‖w‖, (tr R − 1)/2)` with `w = vee(R − Rᵀ)/2 = sin θ · a`; differentiable at
    `θ = 0` (where it is `w`), not at `θ = π`."""
    w = 0.5 * jnp.stack([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s2 = jnp.dot(w, w)
    small = s2 < jnp.finfo(R.dtype).eps
    s = jnp.sqrt(jnp.where(small, 1.0, s2))
    c = 0.5 * (jnp.trace(R) - 1.0)
    k = jnp.where(small, 1.0 + s2 / 6.0, jnp.arctan2(s, c) / s)
    return k * w


def _pose_vector(h, K1, K2inv):
    """(4, 9): per solution `(rotation vector, t/d, n)`."""
    Rs, ts, ns, _, _ = solutions(h, K1, K2inv)
    return jnp.concatenate([jax.vmap(rotation_vector)(Rs), ts, ns], axis=1)


def _host_checks(H, K1, K2, *, x=None, xp=None, cov=None):
    H = val.homography("H", H)
    Hn = np.asarray(H, np.float64)
    if not np.any(Hn):
        raise ValueError("H is the zero matrix, not a homography")
    sv = np.linalg.svd(Hn, compute_uv=False)
    if sv[2] <= val.degeneracy_tol(H.dtype) * sv[0]:
        raise ValueError(f"H is singular (singular values {sv.tolist()}): the plane passes through a "
                         "camera centre, or H is not a homography")
    intrinsics("K1", K1)
    intrinsics("K2", K2)
    _points(x, xp)
    if cov is not None:
        C = val.covariance("cov", cov, (9, 9))
        h = Hn / np.linalg.norm(Hn) * (1.0 if np.linalg.det(Hn) > 0 else -1.0)
        val.check_cov_of("cov", C, h)


def _points(x, xp):
    if x is None:
        if xp is not None:
            raise ValueError("xp needs x (the visibility test uses the rays of view 1)")
        return None, None
    if xp is None:
        return val.points("x", x, min_points=1), None
    return val.point_pair(x, xp, min_points=1, general_position=False)


@compiled_when_eager(checks=_host_checks)
def decompose_homography(
    H: Float[Array, "3 3"],
    K1: Float[Array, "3 3"],
    K2: Float[Array, "3 3"],
    *,
    x: Float[Array, "n 2"] | None = None,
    xp: Float[Array, "n 2"] | None = None,
    cov: Float[Array, "9 9"] | None = None,
):
    """The four solutions `(R, t/d, n)` of `H ∝ K₂ (R + t nᵀ/d) K₁⁻¹` (module docstring: the
    convention `X₂ = R X₁ + t`, plane `nᵀX₁ = d`, and the method), with cheirality and
    first-order covariances.

    Pure: no Python control flow on values, so it runs under `jit` and `vmap` (the SVD takes the
    written-out Jacobi route under `vmap`, no batched LAPACK). Invariant to the scale and sign
    of `H` (`λH`, `λ ≠ 0`, gives the same answer), and of `K1`, `K2`.

    **Arguments:**
    - `H` (3, 3): view 1 → view 2 in pixels, any non-zero scale and sign.
    - `K1`, `K2` (3, 3): the intrinsics of views 1 and 2 (invertible).
    - `x` (n, 2), optional: pixels in view 1 of points of the plane, for cheirality
      (visibility `nᵀ K₁⁻¹(x, 1) > 0`). `xp` (n, 2), optional, with `x`: their matches in
      view 2 (adds `z₂ > 0`).
    - `cov` (9, 9), optional: the covariance of the row-major `vec` of `H`'s representative
      (SPEC §1: `‖H‖_F = 1`, `det > 0`) in pixels, e.g. [`Fit.cov`][hetero_h.Fit].

    **Returns:** `(R, t, n, info)`:
    - `R` (4, 3, 3) rotations, `t` (4, 3) translations `t/d` (in units of the plane distance),
      `n` (4, 3) unit normals in camera 1; order in the module docstring (`n[0, 2]`,
      `n[1, 2] > 0`; `n[2] = −n[0]`, `n[3] = −n[1]`).
    - `info`: a [`PoseInfo`][] (status, `selected`, `passes`, `ambiguous`, `cov`).

    **Covariance.** `info.cov[k] = J_k C J_kᵀ` with `J_k` (9, 9) = `jax.jacfwd` of
    `h ↦ (rotvec(R_k), t_k/d, n_k)` at the representative. The map is invariant to the scale
    of `h`, so `J_k h = 0` and only `C`'s part ⟂ `h` counts. The derivative divides by the
    gaps `s₁² − s₂²`, `s₂² − s₃²` (SVD tangent) and by `√(1 − s₃²)`, `√(s₁² − 1)`: it is
    infinite at repeated singular values (motion along the normal, pure rotation) and large
    near them; `info.singular_values` tells how close. `cov` is NaN where a gap is below
    `sqrt(eps)` (and for a pure rotation, `DEGENERATE`).

    **Errors:** eagerly, `ValueError` naming the argument for a wrong shape, NaN/Inf, a zero or
    singular `H`, a singular `K`, or a `cov` that is not a symmetric PSD covariance of `H`'s
    representative; `TypeError` for a non-float input. Under `jit` the value errors are
    `info.status` instead (structure errors still raise).
    """
    H = val.homography("H", H)
    K1 = intrinsics("K1", K1)
    K2 = intrinsics("K2", K2)
    x, xp = _points(x, xp)
    if cov is not None:
        cov = val.covariance("cov", cov, (9, 9))
    dtype = jnp.result_type(H, K1, K2)
    H, K1, K2 = H.astype(dtype), K1.astype(dtype), K2.astype(dtype)
    inputs = [a for a in (H, K1, K2, x, xp, cov) if a is not None]
    finite_in = jnp.all(jnp.stack([jnp.all(jnp.isfinite(a)) for a in inputs]))
    d1, d2 = det3(K1), det3(K2)
    K1inv, K2inv = adjugate(K1) / d1, adjugate(K2) / d2
    h = H.reshape(9)
    nrm = jnp.linalg.norm(h)
    singular_in = (nrm == 0) | (d1 == 0) | (d2 == 0)
    h = jnp.where(det3(H) < 0, -1.0, 1.0).astype(dtype) * h / jnp.where(nrm == 0, 1.0, nrm)
    Rs, ts, ns, sn, rot = solutions(h, K1, K2inv)
    singular = singular_in | ~(sn[2] > val.degeneracy_tol(dtype))
    finite_out = jnp.all(jnp.isfinite(Rs)) & jnp.all(jnp.isfinite(ts)) & (rot | jnp.all(jnp.isfinite(ns)))
    status = jnp.where(
        ~finite_in, Status.NONFINITE_INPUT,
        jnp.where(singular, Status.DEGENERATE,
                  jnp.where(~finite_out, Status.NONFINITE_RESULT,
                            jnp.where(rot, Status.DEGENERATE, Status.OK)))).astype(jnp.int32)
    bad = (status != Status.OK) & ~(rot & (status == Status.DEGENERATE) & ~singular)
    Rs, ts, ns = (jnp.where(bad, jnp.nan, a) for a in (Rs, ts, ns))

    selected = jnp.asarray(-1, jnp.int32)
    n_front = passes = ambiguous = None
    if x is not None:
        x = x.astype(dtype)
        m1 = rays(x, K1inv)
        Hn = Rs[0] + jnp.outer(ts[0], jnp.nan_to_num(ns[0]))  # Ĥ, the same for all four
        Hm1 = matmul(m1, Hn.T)
        z2 = Hm1[:, 2] if xp is None else jnp.sum(rays(xp.astype(dtype), K2inv) * Hm1, axis=1)
        front = (matmul(m1, ns.T) > 0) & (z2 > 0)[:, None]  # (n, 4)
        n_front = jnp.sum(front, axis=0).astype(jnp.int32)
        passes = n_front == x.shape[0]
        best = jnp.max(n_front)
        ambiguous = ((jnp.sum(n_front == best) > 1) & ~rot) | bad
        selected = jnp.where(bad, -1, jnp.where(rot, 0, jnp.argmax(n_front))).astype(jnp.int32)

    C_pose = None
    if cov is not None:
        J = jax.jacfwd(_pose_vector)(h, K1, K2inv)  # (4, 9, 9)
        C_pose = jnp.einsum("kij,jl,kml->kim", J, cov.astype(dtype), J, precision=_HI)
        repeated = jnp.minimum(sn[0] - 1.0, 1.0 - sn[2]) < jnp.sqrt(jnp.finfo(dtype).eps)
        C_pose = jnp.where(bad | repeated, jnp.nan, 0.5 * (C_pose + jnp.swapaxes(C_pose, -1, -2)))
    info = PoseInfo(status, sn, selected, n_front, passes, ambiguous, C_pose)
    return Rs, ts, ns, info


# --------------------------------------------------------------------------------------------
# one motion from several planes


class JointPoseInfo(eqx.Module):
    """Diagnostics of [`joint_pose`][] (a PyTree; under `vmap` every field gains a batch axis).

    - `status`: a [`Status`][hetero_h.Status]: `OK`; `MAX_STEPS` (a solver hit `max_steps`:
      the last iterate is returned); `DEGENERATE` (no decomposition of the joint homographies
      was finite, e.g. a pure rotation, or no start reached a physical motion: the best fit
      puts more than half of some plane's kept points behind a camera, `n_in_front` says
      which; weak planes whose decompositions are all far from the truth); `NONFINITE_RESULT`;
      or the failure of the joint homography fit it starts from
      ([`hetero_h.joint.JointInfo`][]'s statuses).
    - `cov` ((6 + 3m), (6 + 3m)): the first-order covariance of
      `θ = (rotation_vector(R), t, N_1 … N_m)` in absolute units (`sigma` given, or the pooled
      σ̂² of eq. 40); rank `5 + 3m` (`t` is a unit vector: no variance along `t`). `None`
      with `return_cov=False`; NaN where the fit failed.
    - `Hs` (m, 3, 3): the homographies the pose implies, the SPEC §1 representatives of
      `K₂ (R + t N_iᵀ) K₁⁻¹` in pixels (a consistent family with 3m + 5 degrees of freedom).
    - `steps`: solver steps over all runs (the joint weighted fit that gives the start, the
      calibrated weighted fit and, for "ml", the bundle adjustment).
    - `cost`: the final cost in units of the noise factors (the weighted route's Mahalanobis
      cost of SPEC §5; for "ml" the bundle-adjustment cost).
    - `sigma`: the noise level of `cov` (given, pooled σ̂, or 1 for `sigmas`/`point_cov`).
    - `chi2_per_dof`: `cost / sigma² / dof`, about 1 when the planes are consistent with one
      calibrated motion and the noise level.
    - `dof`: `5m − 5` for "weighted" (8 per plane estimate less the 3m + 5 parameters),
      `2N − 3m − 5` for "ml" (N kept matches).
    - `n_in_front` (m,): per plane, its kept points in front of both cameras for `(R, t, N_i)`
      (`N_iᵀm₁ > 0`, `m₂ᵀ(R + tN_iᵀ)m₁ > 0`), for the fitted motion also where the status
      is `DEGENERATE` for it; every point for a correct solution.
    - `alt_chi2`: how much worse the best *other* motion fits, in χ² units. The calibrated
      weighted fit is run from 4 starts (the two candidates the planes agree on best and the
      two best distinct from the first, usually twins of the decompositions); of the runs with
      the most points in front of both cameras (within 2 % of the matches) the one of least
      cost is kept (runs that stopped at their step bound only when none converged). This is
      the least weighted cost of the other such runs that reached another motion, less the
      kept one's, over `sigma²`; `inf` when there is none (every other run reached the same
      motion or has clearly more points behind a camera).
    - `ambiguous`: `alt_chi2 < 9` (the data prefer the kept motion by less than a likelihood
      ratio of e^4.5 ≈ 90): with two planes of similar normals the twin motion can fit almost
      as well; more planes, or planes further apart in orientation, resolve it. The status
      stays `OK`: the kept motion is still the better fit.
    """

    status: Int[Array, ""]
    cov: Float[Array, "p p"] | None
    Hs: Float[Array, "m 3 3"]
    steps: Int[Array, ""]
    cost: Float[Array, ""]
    sigma: Float[Array, ""]
    chi2_per_dof: Float[Array, ""]
    dof: Int[Array, ""]
    n_in_front: Int[Array, " m"]
    alt_chi2: Float[Array, ""]
    ambiguous: Bool[Array, ""]

    def __repr__(self):
        return val.repr_fields("JointPoseInfo", status=self.status, steps=self.steps,
                               chi2_per_dof=self.chi2_per_dof, ambiguous=jnp.asarray(self.ambiguous, jnp.int32))


_POSE_METHODS = ("weighted", "ml")
_AMBIGUOUS_CHI2 = 9.0  # JointPoseInfo.ambiguous


def joint_pose(
    planes,
    K1: Float[Array, "3 3"],
    K2: Float[Array, "3 3"],
    *,
    method: str = "weighted",
    sigma=None,
    sigmas=None,
    point_cov=None,
    return_cov: bool = True,
    max_steps: int = 100,
    rtol: float = 1e-8,
    atol: float = 1e-8,
    n_starts: int = 3,
    throw: bool | None = None,
):
    """One camera motion `(R, t)` (`‖t‖ = 1`) shared by `m ≥ 2` planes and each plane's `N_i`,
    `H_i ∝ K₂ (R + t N_iᵀ) K₁⁻¹`, estimated jointly from their matches between two calibrated
    views, with the first-order covariance of `(rotation_vector(R), t, N_1 … N_m)`.

    $$H_i \\propto K_2 \\left(R + t N_i^\\top\\right) K_1^{-1},\\qquad \\lVert t\\rVert = 1,$$

    so `N_i = n_i ‖t_true‖ / d_i` for the plane `n_iᵀX₁ = d_i` (the module docstring's
    convention: `X₂ = R X₁ + t`, unit `n_i`, `d_i > 0`). The calibrated consistent model has
    3m + 5 degrees of freedom (the uncalibrated `H_i ≃ A + b w_iᵀ` of [`hetero_h.joint`][]
    has 3m + 7: `A` is now a rotation up to scale).

    **Method.** (1) [`hetero_h.joint.joint_homographies`][]'s "weighted" fit (SPEC §5) gives
    consistent homographies; (2) each is decomposed ([`decompose_homography`][]'s SVD route),
    cheirality keeps each plane's solutions with its points in front of both cameras, and the
    motion kept by *every* plane is the start (the twin solutions depend on the normal, so
    they disagree between non-parallel planes), with three more starts (the next best
    candidate, the two best distinct ones); (3) the calibrated weighted fit from each, the one
    of least cost among those with the most points in front kept (`info.alt_chi2`,
    `info.ambiguous`: how clearly), and:

    - `"weighted"`: SPEC §5's cost `Σ_i (h̃_i − g_i(θ))ᵀ C̃_i⁺ (h̃_i − g_i(θ))` against the
      per-plane normalised DLT estimates and their first-order covariances (eq. 23) in the
      joint frame, over the motion (5 parameters) with each plane's 4 unknowns eliminated in
      closed form: the weighted joint fit's residual with `(A, b)` restricted to
      `(T′K₂RK₁⁻¹T⁻¹, T′K₂t)`. Against the raw per-plane estimates rather than the joint
      ones: one fit of the calibrated model to the data the joint fit sees, no (9m, 9m)
      covariance of rank 3m + 7 to invert.
    - `"ml"`: the calibrated bundle adjustment: the joint "ml" cost (corrected points as
      nuisance parameters, eliminated per match) over the motion and the `N_i` (3m + 5
      unknowns), Levenberg–Marquardt from the weighted pose.

    Solvers: Gauss–Newton then Levenberg–Marquardt (the joint family's, bounded by
    `max_steps` per run), differentiable through the solution (implicit function theorem).

    **Arguments:**
    - `planes`: as for [`hetero_h.joint.joint_homographies`][]: `(x_i, xp_i)` pairs
      ((n_i, 2) pixels, n_i ≥ 4) or the padded `(x, xp, mask)`; at least 2 planes.
    - `K1`, `K2` (3, 3): intrinsics of views 1 and 2 (any scale).
    - `method`: `"weighted"` (default) or `"ml"`.
    - at most one of `sigma`, `sigmas = (σ1, σ2)`, `point_cov`: the noise model, as for
      `joint_homographies` (weights and covariance units; none: the pooled σ̂² of eq. 40).
    - `return_cov`: compute `info.cov` (the fit is the same either way).
    - `max_steps`, `rtol`, `atol`, `n_starts`: the solvers' bounds and tolerances, as for
      `joint_homographies` (which gives the start).
    - `throw`: as for `joint_homographies`: `None` raises `RuntimeError` eagerly when the
      status is not OK, `True` also under `jit` (`equinox.error_if`), `False` never.

    **Returns:** `(R, t, N, info)`: `R` (3, 3) a rotation, `t` (3,) unit, `N` (m, 3) in the
    order of `planes`, `info` a [`JointPoseInfo`][]. NaN (and `info.status`) where the fit
    failed, under `jit`/`vmap`.

    **Covariance** (`info.cov`). First order, of `θ = (rotation_vector(R), t, N_1 … N_m)`
    ((6 + 3m,), rank 5 + 3m). "weighted": the Gauss–Newton implicit derivative of the fit
    with respect to the per-plane estimates (weights held fixed, as for the joint weighted
    route) propagated from their covariances `C̃_i`; at noise-free data it equals
    `jax.jacfwd` of the pose through the whole call with respect to the points. "ml": the
    Schur complement `O (J_redᵀJ_red)⁻¹ Oᵀ` of the bundle adjustment, `O = ∂θ/∂(p, w)`.

    **Errors:** eagerly, `ValueError` naming the argument for a bad `method`, `return_cov`,
    `K1`/`K2` (shape, NaN, singular), planes (as `joint_homographies`: fewer than 2, a
    degenerate plane, duplicates, zero baseline), noise arguments; `TypeError` for `throw`.
    """
    if method not in _POSE_METHODS:
        raise ValueError(f"method must be one of {list(_POSE_METHODS)}, got {method!r}")
    if return_cov not in (True, False):
        raise ValueError(f"return_cov must be True or False, got {return_cov!r}")
    val.throw_arg(throw)
    max_steps = val.max_steps_arg(max_steps)
    from . import _pose_joint
    from ._joint_frame import _noise_factors, _prepare, check_distinct_planes, check_plane_status
    from .rank4 import as_padded

    K1 = intrinsics("K1", K1)
    K2 = intrinsics("K2", K2)
    x, xp, mask = as_padded(planes, min_points=4, min_planes=2, route=f"joint_pose({method!r})")
    m, n = mask.shape
    dtype = x.dtype
    noise = _noise_factors(m, n, dtype, sigma, sigmas, point_cov, mask)
    prep = _prepare(x, xp, mask, noise.L)
    check_plane_status(prep.status, method)
    sig2 = jnp.ones((), dtype) if noise.absolute else prep.sig2
    check_distinct_planes(prep, method, sig2)
    out = _pose_joint._joint_pose_core(method, x, xp, mask, noise.Linv, prep, sig2, K1.astype(dtype),
                                       K2.astype(dtype), max_steps, rtol, atol, n_starts)
    status = out.status
    if throw is not False and val.is_concrete(status) and int(status) != val.Status.OK:
        if bool(out.unphysical):
            nf, nk = np.asarray(out.n_in_front), np.asarray(jnp.sum(mask, axis=1))
            i = int(np.argmax(2 * nf < nk))
            raise RuntimeError(
                f"joint_pose(method={method!r}): DEGENERATE: no start reached a physical motion; the "
                f"best fit puts plane {i}'s points behind a camera ({int(nf[i])} of {int(nk[i])} in "
                "front of both); pass throw=False to get NaN and the status")
        raise RuntimeError(
            f"joint_pose(method={method!r}): {val.Status(int(status)).name} after {int(out.steps)} solver "
            f"steps in all (max_steps={max_steps} per solver run, rtol={rtol}, atol={atol}); pass "
            "throw=False to get the last iterate and the status")
    bad = jnp.where(prep.status != val.Status.OK, prep.status, 0)
    status = jnp.where(jnp.any(bad != 0), jnp.max(bad), status).astype(jnp.int32)
    R = val.error_if_not_ok(out.R, status, throw, "joint_pose")
    dof = (5 * m - 5) if method == "weighted" else (2 * jnp.sum(mask) - 3 * m - 5)
    dof = jnp.asarray(dof, jnp.int32)
    info = JointPoseInfo(status, out.cov if return_cov else None, out.Hs, out.steps, out.cost,
                         jnp.sqrt(sig2), out.cost / sig2 / jnp.maximum(dof, 1), dof, out.n_in_front,
                         out.alt_cost / sig2, out.alt_cost / sig2 < _AMBIGUOUS_CHI2)
    return R, out.t, out.N, info
