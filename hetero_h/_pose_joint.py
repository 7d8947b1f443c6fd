"""The calibrated joint fit behind [`hetero_h.pose.joint_pose`][]: the starting motion from the
decompositions of the joint homographies (cheirality over every plane), the calibrated
parameterisation of `(A, b)` that the weighted and ML fits of the joint family take in place of
their 7-parameter gauge, and the first-order covariance of `(rotvec R, t, N_1 … N_m)`.

**Calibrated model in the joint frame.** With `P = T′K₂` and `Q = K₁⁻¹T⁻¹` (`T`, `T′` the joint
normalisation, §4.2) every plane's joint-frame homography is
`H̃_i ∝ P (R + t N_iᵀ) Q = a Â + β b̂ (QᵀN_i)ᵀ` with `Â = P R Q / a`, `b̂ = P t / β` (unit
Frobenius / Euclidean norm). So `(Â, b̂)` is an `(A, b)` of the consistent model
`H̃_i ≃ A + b w_iᵀ` of [`hetero_h.joint`][] with `w_i = (β/a) Qᵀ N_i`: the per-plane
unknowns (`w_i`, or the `(μ_i, ω_i)` the weighted fit eliminates) are the same, and only
`(A, b)` changes from 7 gauge parameters to the 5 of the motion (`_PoseGauge`): the weighted
residual `_joint_weighted._weighted_residuals` and the ML residual `_joint_ml._ml_residuals`
are used unchanged.

Private to `hetero_h.pose`.
"""

import functools
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array

from . import _validation as val
from ._decomposition import rays, solutions
from ._joint_frame import _HI, _joint_frame, _Prepared, _representative
from ._joint_ml import _ml_residuals, _MLData
from ._joint_weighted import (
    GN_STEPS,
    _FitResult,
    _gauss_newton_or_lm,
    _lm,
    _plane_fit,
    _run_weighted,
    _weighted_residuals,
)
from ._linalg import adjugate, det3, eye, householder_basis, mm, mv, spd_solve
from .pose import rotation_vector


def _so3_exp(w):
    """`exp([w]×)` (Rodrigues), with the Taylor series near 0 (exact value and derivative at 0)."""
    th2 = jnp.sum(w * w)
    small = th2 < jnp.finfo(w.dtype).eps
    th = jnp.sqrt(jnp.where(small, 1.0, th2))
    a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
    b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / jnp.where(small, 1.0, th2))
    z = jnp.zeros((), w.dtype)
    W = jnp.stack([jnp.stack([z, -w[2], w[1]]), jnp.stack([w[2], z, -w[0]]), jnp.stack([-w[1], w[0], z])])
    return eye(3, dtype=w.dtype) + a * W + b * mm(W, W)


class _PoseGauge(eqx.Module):
    """The calibrated `(A, b)` about a reference motion `(R₀, t₀)`, `‖t₀‖ = 1`: 5 parameters
    `p = (δ_R (3), δ_t (2))`, `R = exp([δ_R]×) R₀`, `t = unit(t₀ + N_t δ_t)`; `ab(p)` is the
    `(Â, b̂)` of the module docstring, the duck type of `_joint_frame._Gauge`."""

    R0: Array  # (3, 3)
    t0: Array  # (3,)
    Nt: Array  # (3, 2)
    P: Array  # (3, 3) T′K₂
    Q: Array  # (3, 3) K₁⁻¹T⁻¹
    Qi: Array  # (3, 3) T K₁

    @staticmethod
    def make(R0, t0, K1, K1inv, K2, T, Ti, Tp):
        t0 = t0 / jnp.linalg.norm(t0)
        return _PoseGauge(R0, t0, householder_basis(t0), mm(Tp, K2), mm(K1inv, Ti), mm(T, K1))

    def motion(self, p):
        """`(R (3, 3), t (3,))` for the 5 parameters `p`."""
        R = mm(_so3_exp(p[:3]), self.R0)
        t = self.t0 + mv(self.Nt, p[3:5])
        return R, t / jnp.linalg.norm(t)

    def ab(self, p):
        A, b, _ = self._abs(p)
        return A, b

    def _abs(self, p):
        R, t = self.motion(p)
        A = mm(self.P, mm(R, self.Q))
        b = mv(self.P, t)
        a, beta = jnp.linalg.norm(A), jnp.linalg.norm(b)
        return A / a, b / beta, a / beta

    def normal(self, p, w):
        """`N_i = (a/β) Q⁻ᵀ w_i` for the joint-frame `w_i` of `H̃_i ≃ Â + b̂ w_iᵀ`."""
        _, _, ratio = self._abs(p)
        return ratio * mv(self.Qi.T, w)

    def theta(self, p, ws):
        """The pose vector (6 + 3m,): `(rotvec R, t, N_1 … N_m)` for `p` and the `w_i` (m, 3)."""
        R, t = self.motion(p)
        N = jax.vmap(lambda w: self.normal(p, w))(ws)
        return jnp.concatenate([rotation_vector(R), t, N.reshape(-1)])


# --------------------------------------------------------------------------------------------
# the start: one motion from the decompositions of all planes


class _Start(NamedTuple):
    """`N_STARTS` starting motions (`_start`), the best candidate first."""

    R: Array  # (N_STARTS, 3, 3)
    t: Array  # (N_STARTS, 3) unit
    ok: Array  # (N_STARTS,) a finite start (such a candidate exists)


#: Starts of the calibrated fit (`_start`): the two best candidates and the two best distinct
#: from the first (for two planes: each plane's copy of the truth, each twin). All four run in
#: one batched loop (`_run_pose`); their cost is in `experiments/pose/README.md`.
N_STARTS = 4


#: Candidates nearer than this to the best (`‖ΔR‖_F² + ‖Δt̂‖²`: about 20° of rotation or 29° of
#: translation direction) are the same motion seen by another plane, not an alternative.
_DISTINCT = 0.25


def _front_counts(Rs, ts, ns, x, xp, mask, K1inv, K2inv):
    """(4,): per solution of one plane, its kept points in front of both cameras
    (`nᵀm₁ > 0` and `m₂ᵀĤm₁ > 0`, `hetero_h.pose` module docstring)."""
    m1 = rays(x, K1inv)
    Hn = Rs[0] + jnp.outer(ts[0], jnp.nan_to_num(ns[0]))
    z2 = jnp.sum(rays(xp, K2inv) * jnp.matmul(m1, Hn.T, precision=_HI), axis=1)
    front = (jnp.matmul(m1, ns.T, precision=_HI) > 0) & (z2 > 0)[:, None] & mask[:, None]
    return jnp.sum(front, axis=0)


def _start(Hs, x, xp, mask, K1, K1inv, K2inv) -> _Start:
    """The motion shared by the planes: each plane's four decompositions
    ([`hetero_h.pose.decompose_homography`][]'s `solutions`) are filtered by cheirality (the
    solutions with the most kept points in front, usually two: the true one and its twin);
    every kept `(R, t/‖t‖)` of every plane is a candidate, scored by the sum over planes of
    the squared distance `‖R − R_ik‖_F² + ‖t̂ − t̂_ik‖²` to the nearest kept solution `k` of
    plane `i`. The true motion is kept by every plane, the twins differ from plane to plane
    (they depend on the normal), so the least score wins. But with few planes of similar
    normals a twin can score as well under noise, and with few points a calibrated fit from
    one plane's copy of the truth can end in another minimum than from another's; so the
    starts are the two best candidates and the two best farther than `_DISTINCT` from the
    first, and the fits decide (`_run_pose`). O(m²) pairs of 4 × 4 solutions."""
    m = Hs.shape[0]
    h = jax.vmap(lambda H: _representative(H).reshape(9))(Hs)
    Rs, ts, ns, _, _ = jax.vmap(lambda hh: solutions(hh, K1, K2inv))(h)  # (m, 4, ...)
    cnt = jax.vmap(lambda a, b, c, xi, xpi, mk: _front_counts(a, b, c, xi, xpi, mk, K1inv, K2inv))(
        Rs, ts, ns, x, xp, mask)
    keep = (cnt == jnp.max(cnt, axis=1, keepdims=True)) & jnp.all(jnp.isfinite(ns), axis=2)
    th = ts / jnp.linalg.norm(ts, axis=2, keepdims=True)
    Rf, tf, kf = Rs.reshape(4 * m, 9), th.reshape(4 * m, 3), keep.reshape(4 * m)
    d = (jnp.sum((Rf[:, None] - Rf[None]) ** 2, -1) + jnp.sum((tf[:, None] - tf[None]) ** 2, -1))
    score = jnp.sum(jnp.min(jnp.where(kf[None, :], d, jnp.inf).reshape(4 * m, m, 4), axis=2), axis=1)
    score = jnp.where(kf & jnp.isfinite(score), score, jnp.inf)
    idx = jnp.arange(4 * m)
    near, far = jax.lax.top_k(-score, 2)[1], d[jnp.argmin(score)] > _DISTINCT
    s_far = jnp.where(far, score, jnp.inf)
    c3 = jnp.argmin(s_far)
    c4 = jnp.argmin(jnp.where(idx == c3, jnp.inf, s_far))
    # in the order best, best distinct, next best, next best distinct
    pick = jnp.stack([near[0], c3, near[1], c4])
    ok = jnp.isfinite(jnp.stack([score[near[0]], s_far[c3], score[near[1]], s_far[c4]])) & (
        jnp.stack([True, True, True, c4 != c3]))
    return _Start(Rf[pick].reshape(N_STARTS, 3, 3), tf[pick], ok)



# --------------------------------------------------------------------------------------------
# the fits


class _PoseFit(NamedTuple):
    """A calibrated fit: the pose vector (6 + 3m,), its covariance in units of the noise
    factors ((6 + 3m)²), the solver's diagnostics and the solution's parameters."""

    theta: Array
    cov: Array
    status: Array
    steps: Array
    cost: Array
    p: Array  # (5,) the solution's motion parameters
    ws: Array  # (m, 3) the joint-frame w_i of H̃_i ≃ Â + b̂ w_iᵀ


def _weighted_pose(gauge: _PoseGauge, ht, W, V, max_steps, rtol, atol) -> _PoseFit:
    """Minimise SPEC §5's `Σ_i (h̃_i − g_i)ᵀ C̃_i⁺ (h̃_i − g_i)` over the 5 motion parameters
    (the per-plane `(μ_i, ω_i)` eliminated in closed form by `_plane_fit`, as the weighted
    joint fit does) and the covariance of the pose vector by the Gauss–Newton implicit
    derivative (`_joint_weighted._weighted_cov` with 5 parameters and the normals as output):
    with `J_i = ∂r_i/∂p`, `D_i = ∂r_i/∂h̃_i`, `S = Σ J_iᵀJ_i`, `P_k = S⁻¹ J_kᵀ D_k V_k`,
    `Δp = −Σ_k P_k ζ_k` and `ΔN_i = (∂N_i/∂p) Δp + (∂N_i/∂h̃_i) V_i ζ_i` (`ζ` white)."""
    m = ht.shape[0]

    sol = _gauss_newton_or_lm(_weighted_residuals, jnp.zeros(5, ht.dtype), (gauge, ht, W), max_steps, rtol, atol)
    p = sol.value

    def plane(p_, h, Wi):
        A, b = gauge.ab(p_)
        r, u = _plane_fit(A, b, h, Wi)
        w = u[1:] / u[0]
        return r, gauge.normal(p_, w), w

    def blocks(h, Wi, Vi):
        (Jp, Jh), (Np, Nh), _ = jax.jacfwd(plane, argnums=(0, 1))(p, h, Wi)
        return Jp, jnp.matmul(Jh, Vi, precision=_HI), Np, jnp.matmul(Nh, Vi, precision=_HI)

    _, N, ws = jax.vmap(lambda h, Wi: plane(p, h, Wi))(ht, W)
    J, DV, Np, NV = jax.vmap(blocks)(ht, W, V)
    S = jnp.einsum("mra,mrb->ab", J, J, precision=_HI)
    Pk = jnp.einsum("ab,mrb,mrk->amk", spd_solve(S, eye(5, dtype=S.dtype)), J, DV, precision=_HI)
    Pk = Pk.reshape(5, 9 * m)  # Δp = −Pk ζ
    R, t = gauge.motion(p)
    Em = jax.jacfwd(lambda q: jnp.concatenate([rotation_vector(gauge.motion(q)[0]), gauge.motion(q)[1]]))(p)
    rows_N = -jnp.einsum("mia,ak->mik", Np, Pk, precision=_HI)  # (m, 3, 9m)
    ident = eye(m, dtype=ht.dtype)
    rows_N = rows_N + jnp.einsum("mn,mik->mink", ident, NV).reshape(m, 3, 9 * m)
    Jt = jnp.concatenate([-jnp.matmul(Em, Pk, precision=_HI), rows_N.reshape(3 * m, 9 * m)])
    cov = jnp.matmul(Jt, Jt.T, precision=_HI)
    theta = jnp.concatenate([rotation_vector(R), t, N.reshape(-1)])
    return _PoseFit(theta, cov, sol.status, jnp.asarray(sol.steps, jnp.int32), sol.cost, p, ws)


def _ml_pose(gauge: _PoseGauge, ws, x, xp, mask, Linv, max_steps, rtol, atol) -> _PoseFit:
    """Calibrated bundle adjustment: `_joint_ml._ml_residuals` (corrected points eliminated
    per match) over `q = (p (5), w_1 … w_m)`, Levenberg–Marquardt from the weighted pose
    (`p = 0`, `ws` its joint-frame `w_i`); covariance `O (J_redᵀ J_red)⁻¹ Oᵀ` with `J_red` the
    reduced (Schur-complement) Jacobian at the solution and `O = ∂θ/∂q`."""
    args = _MLData(gauge, x, xp, mask, Linv, _joint_frame(x, xp, mask), 4)
    q0 = jnp.concatenate([jnp.zeros(5, x.dtype), ws.reshape(-1)])
    sol = _lm(_ml_residuals, q0, args, max_steps, rtol, atol)
    q, J = sol.value, sol.J
    m = x.shape[0]
    th = lambda z: gauge.theta(z[:5], z[5:].reshape(m, 3))  # noqa: E731
    O = jax.jacfwd(th)(q)
    cov = jnp.matmul(O, spd_solve(jnp.matmul(J.T, J, precision=_HI), O.T), precision=_HI)
    return _PoseFit(th(q), cov, sol.status, jnp.asarray(sol.steps, jnp.int32), jnp.sum(sol.r**2), q[:5],
                    q[5:].reshape(m, 3))


class _PoseRun(NamedTuple):
    """`_run_pose`: the pose vector, its covariance (units of the noise factors), status
    (the start's failure, else the fit's), steps of all solver runs, the cost, and the
    weighted cost of the best alternative motion less the kept one's (`inf` without one)."""

    theta: Array
    cov: Array
    status: Array
    steps: Array
    cost: Array
    alt_cost: Array


def _run_pose(method, wr: _FitResult, x, xp, mask, Linv, prep: _Prepared, K1, K1inv, K2, K2inv,
              max_steps, rtol, atol) -> _PoseRun:
    """From the joint weighted fit `wr` of [`hetero_h.joint`][] (uncalibrated,
    `_run_weighted`): its homographies decomposed into `N_STARTS` starts (`_start`), the
    calibrated weighted fit from each (one `vmap`), each with the sign of `(t, N_i)` that
    puts more points in front; of the fits with (within 2 % of the kept matches, at least 1)
    the most points in front of both cameras, the one of least cost is kept (converged runs
    first); for "ml" the calibrated bundle adjustment from there."""
    st = _start(wr.Hs, x, xp, mask, K1, K1inv, K2inv)
    # the reference of the parameters only: the solution does not depend on it, so it is not
    # differentiated (the implicit derivative of the fit carries everything)
    R0, t0 = jax.lax.stop_gradient((jnp.where(st.ok[:, None, None], st.R, st.R[:1]),
                                    jnp.where(st.ok[:, None], st.t, st.t[:1])))

    def fit_from(R, t, steps):
        gauge = _PoseGauge.make(R, t, K1, K1inv, K2, prep.T, prep.Ti, prep.Tp)
        f = _weighted_pose(gauge, prep.ht, prep.W, prep.V, steps, rtol, atol)
        Rf, tf = gauge.motion(f.p)
        N = f.theta[6:].reshape(-1, 3)
        # (t, N_i) and (−t, −N_i) give the same homographies (a start from a twin can reach
        # either): the sign with more points in front of both cameras
        plus = jnp.sum(_in_front(Rf, tf, N, x, xp, mask, K1inv, K2inv))
        minus = jnp.sum(_in_front(Rf, -tf, -N, x, xp, mask, K1inv, K2inv))
        sg = jnp.where(minus > plus, -1.0, 1.0).astype(tf.dtype)
        sv = jnp.concatenate([jnp.ones(3, tf.dtype), jnp.full(f.theta.shape[0] - 3, sg)])
        fit = f._replace(theta=f.theta * sv, cov=f.cov * sv[:, None] * sv[None, :], ws=f.ws * sg)
        return fit, Rf, tf * sg, jnp.maximum(plus, minus)

    # the extra starts get Gauss–Newton's budget only: under `vmap` every lane runs as long as
    # the slowest, and a start that needs Levenberg–Marquardt's 100 steps is not a competitor
    # (it ends MAX_STEPS and competes only when no run converged)
    caps = jnp.asarray([max_steps] + [min(max_steps, GN_STEPS)] * (N_STARTS - 1), jnp.int32)
    fits, Rm, tm, front = jax.vmap(fit_from)(R0, t0, caps)
    cost = jnp.where(st.ok & jnp.isfinite(fits.cost), fits.cost, jnp.inf)
    # runs that converged (status OK) compete, the others only when none did: a run stopped at
    # max_steps near the same minimum must not win on rounding
    conv = fits.status == val.Status.OK
    cost = jnp.where(conv | ~jnp.any(conv & jnp.isfinite(cost)), cost, jnp.inf)
    # a motion with clearly more points behind a camera is not physical, whatever its cost
    # (two planes of similar normals: the twin can fit as well); within the slack (noise near
    # a plane's horizon), the cost decides
    slack = jnp.maximum(1, jnp.sum(mask) // 50)
    best_front = jnp.max(jnp.where(jnp.isfinite(cost), front, -1))
    alike = front >= best_front - slack
    k = jnp.argmin(jnp.where(alike, cost, jnp.inf))
    fit, R, t = jax.tree.map(lambda a: a[k], (fits, Rm, tm))
    # the alternative: the cheapest other motion as physical as the kept one (not the same
    # motion reached from another start)
    apart = jnp.sum((Rm - R) ** 2, axis=(1, 2)) + jnp.sum((tm - t) ** 2, axis=1) > _DISTINCT
    alt_cost = jnp.where(jnp.isfinite(cost[k]), jnp.min(jnp.where(alike & apart, cost, jnp.inf)) - cost[k], jnp.inf)
    steps = wr.steps + jnp.sum(fits.steps)
    if method == "ml":
        # about the weighted pose: its (Â, b̂), its w_i
        gauge = _PoseGauge.make(R, t, K1, K1inv, K2, prep.T, prep.Ti, prep.Tp)
        ml = _ml_pose(gauge, fit.ws, x, xp, mask, Linv, max_steps, rtol, atol)
        fit, steps = ml, steps + ml.steps
    bad = (wr.status != val.Status.OK) & (wr.status != val.Status.MAX_STEPS)
    status = jnp.where(bad, wr.status, jnp.where(st.ok[0], fit.status, val.Status.DEGENERATE)).astype(jnp.int32)
    return _PoseRun(fit.theta, fit.cov, status, steps, fit.cost, alt_cost)


class _PoseOut(NamedTuple):
    """`_joint_pose_core`: what [`hetero_h.pose.joint_pose`][] returns, NaN where failed."""

    R: Array  # (3, 3)
    t: Array  # (3,)
    N: Array  # (m, 3)
    status: Array
    cov: Array  # (6 + 3m, 6 + 3m), absolute units
    Hs: Array  # (m, 3, 3)
    steps: Array
    cost: Array
    n_in_front: Array  # (m,)
    alt_cost: Array  # () the best alternative's weighted cost less the kept one's (inf: none)
    unphysical: Array  # () bool: DEGENERATE because the fit puts a plane's points behind a camera


def _implied(R, t, N, K1inv, K2):
    """The pixel-frame representatives (m, 3, 3) of `K₂ (R + t N_iᵀ) K₁⁻¹`."""
    return jax.vmap(lambda n: _representative(mm(K2, mm(R + jnp.outer(t, n), K1inv))))(N)


def _in_front(R, t, N, x, xp, mask, K1inv, K2inv):
    """(m,): per plane, the kept points in front of both cameras for the shared `(R, t)` and
    that plane's `N_i` (`N_iᵀm₁ > 0`, `m₂ᵀ(R + tN_iᵀ)m₁ > 0`)."""
    def plane(n, a, ap, mk):
        m1, m2 = rays(a, K1inv), rays(ap, K2inv)
        z2 = jnp.sum(m2 * jnp.matmul(m1, (R + jnp.outer(t, n)).T, precision=_HI), axis=1)
        return jnp.sum((jnp.matmul(m1, n, precision=_HI) > 0) & (z2 > 0) & mk)

    return jax.vmap(plane)(N, x, xp, mask).astype(jnp.int32)


def _joint_pose_core(method, x, xp, mask, Linv, prep: _Prepared, sig2, K1, K2, max_steps, rtol, atol,
                     n_starts) -> _PoseOut:
    """The whole calibrated fit of padded planes and its outputs: the joint weighted fit
    (`_run_weighted`, its own compiled program for eager calls, shared with
    `joint_homographies`), then `_calibrated`."""
    wr = _run_weighted(prep, sig2, max_steps, rtol, atol, n_starts, False)
    return _calibrated(method, wr.fit, x, xp, mask, Linv, prep, sig2, K1, K2, max_steps, rtol, atol)


@functools.partial(jax.jit, static_argnames=("method", "max_steps"))
def _calibrated(method, wr: _FitResult, x, xp, mask, Linv, prep: _Prepared, sig2, K1, K2, max_steps, rtol,
                atol) -> _PoseOut:
    """`_run_pose` from the joint fit `wr` and the outputs of [`hetero_h.pose.joint_pose`][]."""
    m = x.shape[0]
    K1inv = adjugate(K1) / det3(K1)
    K2inv = adjugate(K2) / det3(K2)
    run = _run_pose(method, wr, x, xp, mask, Linv, prep, K1, K1inv, K2, K2inv, max_steps, rtol, atol)
    th = run.theta
    R, t, N = _so3_exp(th[:3]), th[3:6], th[6:].reshape(m, 3)
    Hs = _implied(R, t, N, K1inv, K2)
    finite = jnp.all(jnp.isfinite(th)) & jnp.all(jnp.isfinite(run.cov))
    status = jnp.where(finite | (run.status != val.Status.OK), run.status,
                       val.Status.NONFINITE_RESULT).astype(jnp.int32)
    # no start reached a physical motion (a plane with most of its points behind a camera:
    # weak planes whose decompositions are all far from the truth): not a wrong OK
    front = _in_front(R, t, N, x, xp, mask, K1inv, K2inv)
    behind = jnp.any(2 * front < jnp.sum(mask, axis=1))
    found = (status == val.Status.OK) | (status == val.Status.MAX_STEPS)
    status = jnp.where(found & behind, val.Status.DEGENERATE, status).astype(jnp.int32)
    keep = found & ~behind
    R, t, N, Hs = (jnp.where(keep, a, jnp.nan) for a in (R, t, N, Hs))
    cov = jnp.where(keep, 0.5 * (run.cov + run.cov.T) * sig2, jnp.nan)
    return _PoseOut(R, t, N, status, cov, Hs, run.steps, run.cost, front, run.alt_cost, found & behind)
