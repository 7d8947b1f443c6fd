"""The KCR bound of the consistent multi-plane model ([`hetero_h.kcr.kcr_bound_joint`][]).

**Model.** `m` planes seen by the same two views: `H_i ≃ A + b w_iᵀ` (3m + 7 degrees of
freedom, the module docstring of [`hetero_h.joint`][]), and, when the intrinsics are given,
the calibrated model `H_i ≃ K₂ (R + t N_iᵀ) K₁⁻¹` with `‖t‖ = 1` (3m + 5). The noise-free
points are nuisance parameters, each match observed with its own 4×4 covariance `Σ_ij`
(SPEC §1, eq. 22). For a parameter vector `θ` of full column rank, the points eliminated,

$$F = \\sum_{ij} \\Big(\\frac{\\partial e_{ij}}{\\partial\\theta}\\Big)^{\\!\\top}
      W_{ij} \\frac{\\partial e_{ij}}{\\partial\\theta}
    = \\sum_i D_i^\\top M_i D_i ,\\qquad
  V = D F^{-1} D^\\top ,$$

with `e_ij = A_ij h_i` the two DLT rows of eq. 10, `W_ij = (J_ij Σ_ij J_ijᵀ)⁻¹` (SPEC §4),
`M_i = Σ_j A_ijᵀ W_ij A_ij` the information of plane `i` in its `h_i` ([`hetero_h.kcr`][]),
`D_i = ∂h_i/∂θ` and `D = ∂(output)/∂θ`. Only first derivatives at the truth enter, so any
chart with the right tangent space gives the same `V`: for the homographies the gauge-fixed
`(δ_b, δ_A, w_1 … w_m)` of the joint fits (`_joint_frame._Gauge`; for m = 1 the 8-dimensional
tangent chart of `h`, which makes the result [`hetero_h.kcr.kcr_bound`][]); for the pose
`R = (I + [δ]_×) R₀` (3), `t = t₀ + N_t ε` (2, `N_t` a basis of `t₀⊥`), `N_i` (3 each).

**Frame.** Everything runs in the jointly normalised frame of §4.2 (one `T` for all view-1
points, one `T'` for all view-2 points, [`hetero_h.normalization.Frame`][]), where `F` is well
conditioned; `D` maps to the pixel representatives (SPEC §1) or to the pose vector.

**The true model from the `Hs`.** `b` is the translation direction of the `H̃_i`
([`hetero_h.rank4.translation_direction`][], exact at consistent data; for parallel planes,
where it is not defined, the planar homology of planes 0 and 1), `A` the rank-1 fit of
the `N_bᵀ H̃_i` (`_joint_weighted._start_from_b`), `w_i` and the scales in closed form. For the
pose (`m ≥ 2`): `t̂ ∝ K₂⁻¹ T'⁻¹ b`, and with `N_t` a basis of `t̂⊥` the rows `N_tᵀ R` are the
rank-1 fit of the `N_tᵀ K₂⁻¹ H_i K₁` up to sign, the third row `t̂ᵀ R` their cross product; of
the four `(±R-rows, ±t)` the one with `det(R + t N_iᵀ) > 0` (both cameras on one side of every
plane) and the points in front of camera 1 (`N_iᵀ K₁⁻¹ x̃ > 0`) is taken.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import _validation as val
from ._decomposition import intrinsics
from ._joint_frame import _Gauge, _joint_frame, _representative, _to_frame
from ._joint_weighted import _rank1_fit, _start_from_b
from ._linalg import adjugate, det3, eye, householder_basis, spd_solve
from ._noise_jacobian import noise_cov_blocks
from .kcr import blocks, moment_matrix, weights
from .normalization import Frame
from .pose import rotation_vector

_HI = jax.lax.Precision.HIGHEST
#: relative residual (unit vectors, joint frame) above which the `Hs` (or `K1`, `K2`) are
#: rejected as not consistent
_CONSISTENCY_TOL = 1e-6

__all__ = ["JointBound", "kcr_bound_joint"]


class JointBound(eqx.Module):
    """The KCR bound of the consistent multi-plane model ([`kcr_bound_joint`][]), a PyTree.

    - `H` (9m, 9m): the bound on `(vec H_1, …, vec H_m)`, each the pixel representative of
      SPEC §1 (`‖H_i‖_F = 1`, `det H_i > 0`): the parameterisation of
      `joint_homographies(..., return_cov="full")`. Rank 3m + 7 (m ≥ 2), 8 for m = 1; each
      diagonal block has rank 8 with `h_i` in its null space.
    - `per_plane` (m, 9, 9): the diagonal blocks of `H`.
    - `H_normalized` (9m, 9m): the same bound for the representatives of `T' H_i T⁻¹` in the
      jointly normalised `frame` (§4.2), where efficiency is measured (SPEC §3).
    - `frame`: that [`Frame`][hetero_h.normalization.Frame] (of all kept points).
    - `pose` (6 + 3m, 6 + 3m) or None: with `K1`, `K2`, the bound of the calibrated model on
      `(rotation vector of R, t, N_1, …, N_m)`, `H_i ∝ K₂ (R + t N_iᵀ) K₁⁻¹`, `‖t‖ = 1`
      ([`hetero_h.pose.rotation_vector`][]); rank 5 + 3m, `(0, t, 0)` in its null space.
    """

    H: Float[Array, "9*m 9*m"]
    per_plane: Float[Array, "m 9 9"]
    H_normalized: Float[Array, "9*m 9*m"]
    frame: Frame
    pose: Float[Array, "6+3*m 6+3*m"] | None


class _Pose(eqx.Module):
    """The true calibrated model and its checks (`_true_pose`)."""

    R: Array  # (3, 3)
    t: Array  # (3,) unit
    N: Array  # (m, 3)
    residual: Array  # () ‖Y Yᵀ − I‖/2: how far the rows N_tᵀ R are from orthonormal
    violations: Array  # () planes with det(R + t N_iᵀ) ≤ 0 plus kept points behind camera 1


class _Out(eqx.Module):
    bound: JointBound
    residual: Array  # () consistency misfit of the Hs
    pose: _Pose | None


def kcr_bound_joint(
    Hs: Float[Array, "m 3 3"],
    planes,
    *,
    sigma=None,
    sigmas=None,
    point_cov=None,
    K1: Float[Array, "3 3"] | None = None,
    K2: Float[Array, "3 3"] | None = None,
) -> JointBound:
    """The KCR lower bound of the consistent multi-plane model (SPEC §4, §5; module
    `hetero_h._kcr_joint`): the covariance no unbiased estimate of the homographies of `m`
    planes between two views can beat, the points being nuisance parameters; with the
    intrinsics, also that of the calibrated pose. For m = 1 it is [`kcr_bound`][].

    **Arguments:**
    - `Hs`: (m, 3, 3) the true homographies, consistent (`H_i ≃ A + b w_iᵀ`: one pair of
      views), each at any non-zero scale and sign.
    - `planes`: the noise-free matches, as for [`hetero_h.joint_homographies`][]: a sequence
      of `(x, xp)` pairs (n_i, 2), or the padded `(x, xp, mask)` (m, n_max, 2), (m, n_max, 2),
      (m, n_max) bool.
    - at most one of `sigma` (i.i.d.), `sigmas = (σ1, σ2)` per view, `point_cov` per plane
      (n_i, 4, 4) or padded (m, n_max, 4, 4) over `(x1, x2, x'1, x'2)`; none: unit noise.
    - `K1`, `K2`: (3, 3) intrinsics of views 1 and 2 (both or neither; m ≥ 2): also the pose
      bound.

    **Returns:** a [`JointBound`][]: `H` (9m, 9m), `per_plane` (m, 9, 9), `H_normalized`,
    `frame`, and `pose` (6 + 3m, 6 + 3m) or None.

    Eagerly, `ValueError` naming the argument for bad shapes, `Hs` not consistent with one
    pair of views (relative misfit above 1e-6) or not matching `planes` in number, `K1`, `K2`
    that do not calibrate the `Hs` (`K₂⁻¹ H_i K₁ ≄ R + t N_iᵀ`) or put points behind a camera.
    Under `jit` or `vmap` (the core is one compiled program per shape) those checks are skipped.
    """
    Hs = val.homographies("Hs", Hs)
    x, xp, mask = val.planes(planes, min_points=4)
    m, n = x.shape[:2]
    if Hs.shape[0] != m:
        raise ValueError(f"Hs must hold one homography per plane: {Hs.shape[0]} given for {m} planes")
    Pi = _point_blocks(m, n, x.dtype, sigma, sigmas, point_cov, mask)
    if (K1 is None) != (K2 is None):
        raise ValueError(f"{'K2' if K2 is None else 'K1'} must be given with {'K1' if K2 is None else 'K2'}")
    Ks = None
    if K1 is not None:
        if m < 2:
            raise ValueError("K1, K2: the pose bound needs m ≥ 2 planes (one homography leaves the "
                             "translation direction and a two-fold pose ambiguity open)")
        Ks = (intrinsics("K1", K1).astype(x.dtype), intrinsics("K2", K2).astype(x.dtype))
    out = _joint_bound(Hs.astype(x.dtype), x, xp, mask, Pi, Ks)
    if val.is_concrete(out.residual):
        if not np.isfinite(float(out.residual)):
            raise ValueError("Hs: the translation direction is not determined (planes 0 and 1 equal, or "
                             "no baseline: rank4.translation_direction); the bound needs it")
        if not float(out.residual) <= _CONSISTENCY_TOL:
            raise ValueError(f"Hs: not consistent with one pair of views (H_i ≃ A + b w_iᵀ): relative misfit "
                             f"{float(out.residual):.2g} > {_CONSISTENCY_TOL:g}; pass the true homographies")
        if Ks is not None and not float(out.pose.residual) <= _CONSISTENCY_TOL:
            raise ValueError(f"K1, K2: K2⁻¹ H_i K1 is not of the form R + t N_iᵀ (rows of N_tᵀ R off "
                             f"orthonormal by {float(out.pose.residual):.2g}): the intrinsics do not calibrate Hs")
        if Ks is not None and int(out.pose.violations):
            raise ValueError(f"K1, K2: no pose puts every plane in front of both cameras "
                             f"({int(out.pose.violations)} violations of det(R + t N_iᵀ) > 0, N_iᵀ K1⁻¹x > 0)")
    return out.bound


def _point_blocks(m, n, dtype, sigma, sigmas, point_cov, mask):
    """Per-point noise covariances (m, n, 4, 4), identity at masked slots."""
    if point_cov is None:
        return noise_cov_blocks(m * n, dtype, sigma, sigmas, None).reshape(m, n, 4, 4)
    if sigma is not None or sigmas is not None:
        raise ValueError("give at most one of sigma, sigmas, point_cov")
    if isinstance(point_cov, (list, tuple)):  # one (n_i, 4, 4) per plane
        if len(point_cov) != m:
            raise ValueError(f"point_cov must hold one (n_i, 4, 4) array per plane: {len(point_cov)} for {m} planes")
        k = np.asarray(mask).sum(axis=1)
        ident = eye(4, dtype=dtype)
        point_cov = jnp.stack([jnp.concatenate([
            val.covariance(f"point_cov[{i}]", c, (int(k[i]), 4, 4)).astype(dtype),
            jnp.broadcast_to(ident, (n - int(k[i]), 4, 4))]) for i, c in enumerate(point_cov)])
    return val.covariance("point_cov", val.masked_blocks(point_cov, mask), (m, n, 4, 4)).astype(dtype)


# --------------------------------------------------------------------------------------------
# the compiled core


def _plane_information(h, x, xp, Pi, w):
    """`M_i = Σ_j A_jᵀ W_j A_j` (9, 9) of one plane at `h` (normalised frame, padded)."""
    A, J = blocks(h, x, xp)
    return moment_matrix(A, weights(J, Pi, w))


def _homography_chart(ht):
    """`(model, q0, residual, b)`: `model(q)` (m, 3, 3) in the joint frame, `q0` the truth, the
    misfit of `model(q0)` to the unit `ht` (m, 9), and the translation direction `b` (joint
    frame; None for m = 1)."""
    m = ht.shape[0]
    if m == 1:  # no constraint: the tangent chart of h
        U = householder_basis(ht[0])
        return (lambda q: (ht[0] + U @ q).reshape(1, 3, 3)), jnp.zeros(8, ht.dtype), jnp.zeros((), ht.dtype), None
    from . import rank4  # imported on first use: it loads optimistix (hetero_h/__init__.py)

    Ht = ht.reshape(m, 3, 3)
    b = rank4.translation_direction(Ht)
    if m > 2:  # parallel planes: M has rank 2 (NaN), the homology of planes 0 and 1 still gives b
        b = jnp.where(jnp.all(jnp.isfinite(b)), b, rank4._two_plane_translation(ht[:2])[0])
    gauge = _Gauge.make(b, _start_from_b(b, ht)[0])
    A0, b0 = gauge.ab(jnp.zeros(7, ht.dtype))
    s = jnp.einsum("mij,ij->m", Ht, A0, precision=_HI)  # ⟨H̃_i, A₀⟩ = s_i (A₀ unit, b₀ᵀA₀ = 0)
    w = jnp.einsum("mji,j->mi", Ht, b0, precision=_HI) / s[:, None]

    def model(q):
        A, b = gauge.ab(q[:7])
        return A[None] + b[None, :, None] * q[7:].reshape(m, 1, 3)

    q0 = jnp.concatenate([jnp.zeros(7, ht.dtype), w.reshape(-1)])
    fit = jax.vmap(_representative)(model(q0)).reshape(m, 9)
    return model, q0, jnp.max(jnp.linalg.norm(fit - ht, axis=1)), b


def _true_pose(Hs, b, K1, K2, x, mask) -> _Pose:
    """`(R, t, N)` of the calibrated model from the pixel `Hs`, the pixel translation direction
    `b` and the intrinsics (module docstring)."""
    K1i, K2a = adjugate(K1) / det3(K1), adjugate(K2)
    G = jnp.einsum("ab,mbc,cd->mad", K2a, jax.vmap(_representative)(Hs), K1, precision=_HI)
    G = G / jnp.linalg.norm(G, axis=(1, 2), keepdims=True)
    t = K2a @ b
    t = t / jnp.linalg.norm(t)
    Nt = householder_basis(t)
    Y = jnp.sqrt(2.0) * _rank1_fit(jnp.einsum("ja,mjk->mak", Nt, G).reshape(-1, 6).T)[1].reshape(2, 3)
    r3 = det3(jnp.concatenate([Nt, t[:, None]], axis=1)) * jnp.cross(Y[0], Y[1])
    rays = jnp.concatenate([x, jnp.ones_like(x[..., :1])], axis=-1) @ K1i.T  # (m, n, 3)
    # the rows of Y are those of a rotation only when K1, K2 calibrate the Hs (then every G_i is
    # s_i (R + t N_iᵀ) exactly: the t-row is absorbed by N_i whatever R is)
    res = jnp.linalg.norm(Y @ Y.T - eye(2, dtype=Y.dtype)) / 2

    def candidate(sy, st):
        R = Nt @ (sy * Y) + jnp.outer(t, r3)
        s = jnp.einsum("ja,mjk,ak->m", Nt, G, sy * Y) / 2  # N_tᵀ G_i = s_i N_tᵀ R
        N = st * (jnp.einsum("mji,j->mi", G, t) / s[:, None] - R.T @ t)
        bad = jnp.sum(1.0 + N @ (R.T @ (st * t)) <= 0) + jnp.sum(mask & (jnp.einsum("mnk,mk->mn", rays, N) <= 0))
        return _Pose(R, st * t, N, res, bad)


    cands = [candidate(sy, st) for sy in (1.0, -1.0) for st in (1.0, -1.0)]
    best = jnp.argmin(jnp.stack([c.violations for c in cands]))
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a)[best], *cands)


def _pose_bound(pose: _Pose, K1, K2, fr: Frame, M):
    """The bound (6 + 3m, 6 + 3m) on `(rotation vector, t, N)` from the per-plane information `M`."""
    m = pose.N.shape[0]
    K1i = adjugate(K1)
    Nt = householder_basis(pose.t)

    def maps(psi):
        d = psi[:3]
        skew = jnp.array([[0.0, -d[2], d[1]], [d[2], 0.0, -d[0]], [-d[1], d[0], 0.0]])
        R = pose.R + skew @ pose.R  # first-order chart of SO(3): only the tangent enters
        t = pose.t + Nt @ psi[3:5]
        N = pose.N + psi[5:].reshape(m, 3)
        G = jnp.einsum("ab,mbc,cd->mad", K2, R[None] + t[None, :, None] * N[:, None, :], K1i, precision=_HI)
        ht = jax.vmap(lambda g: _to_frame(g, fr.Tp, fr.Ti))(G)
        return ht.reshape(-1), jnp.concatenate([rotation_vector(R), t, N.reshape(-1)])

    Dh, E = jax.jacfwd(maps)(jnp.zeros(5 + 3 * m, pose.R.dtype))
    Dh = Dh.reshape(m, 9, -1)
    F = jnp.einsum("mip,mij,mjq->pq", Dh, M, Dh, precision=_HI)
    V = E @ spd_solve(0.5 * (F + F.T), E.T)
    return 0.5 * (V + V.T)


@jax.jit
def _joint_bound(Hs, x, xp, mask, Pi, Ks) -> _Out:
    m = Hs.shape[0]
    fr = _joint_frame(x, xp, mask)
    w = mask.astype(x.dtype)
    xn, xpn = fr.normalize(jnp.where(mask[..., None], x, fr.c), jnp.where(mask[..., None], xp, fr.cp))
    d = fr.noise_scales()
    Pin = jnp.where(mask[..., None, None], Pi * d[:, None] * d[None, :], eye(4, dtype=x.dtype))
    ht = jax.vmap(lambda H: _to_frame(H, fr.Tp, fr.Ti))(Hs)  # (m, 9) unit representatives
    M = jax.vmap(_plane_information)(ht, xn, xpn, Pin, w)
    model, q0, residual, b = _homography_chart(ht)
    sign = jnp.sign(jnp.sum(jax.vmap(_representative)(model(q0)).reshape(m, 9) * ht, axis=1))

    def maps(q):
        G = model(q)
        unit = jax.vmap(_representative)(G).reshape(m, 9) * sign[:, None]
        return unit.reshape(-1), jax.vmap(lambda g: _to_frame(g, fr.Tpi, fr.T))(G).reshape(-1)

    Dn, Dp = jax.jacfwd(maps)(q0)
    Dm = Dn.reshape(m, 9, -1)
    F = jnp.einsum("mip,mij,mjq->pq", Dm, M, Dm, precision=_HI)
    F = 0.5 * (F + F.T)
    sym = lambda V: 0.5 * (V + V.T)  # noqa: E731
    V = sym(Dp @ spd_solve(F, Dp.T))
    Vn = sym(Dn @ spd_solve(F, Dn.T))
    per_plane = jnp.einsum("iaib->iab", V.reshape(m, 9, m, 9))
    pose, Vpose = None, None
    if Ks is not None:
        pose = _true_pose(Hs, fr.Tpi @ b, *Ks, x, mask)  # b in the pixel frame
        Vpose = _pose_bound(pose, *Ks, fr, M)
    return _Out(JointBound(V, per_plane, Vn, fr, Vpose), residual, pose)

