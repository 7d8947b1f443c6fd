"""Joint maximum likelihood ([`hetero_h.joint`][], "ml"): consistent bundle adjustment with the
corrected points eliminated per match (the Schur complement of the per-point blocks), started
from the weighted fit.

Private to the joint family (`joint`, `_joint_frame`, `_joint_weighted`).
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.custom_derivatives import SymbolicZero
from jaxtyping import Array

from ._joint_frame import _Gauge, _joint_frame, _Prepared, _to_frame
from ._joint_weighted import _FitResult, _lm
from ._linalg import eye, solve_small, spd_solve
from .normalization import Frame


class _MLData(eqx.Module):
    """The fixed arguments of `_ml_residuals`: the gauge reference, the padded matches, the
    inverse noise factors, the centring and the number of undifferentiated Gauss–Newton steps
    per corrected point."""

    gauge: _Gauge
    x: Array
    xp: Array
    mask: Array
    Li: Array
    lv: Frame  # the joint normalisation: pixels `c + l u` ↔ normalised `u`, per view
    iters: int = eqx.field(static=True)


def _ml_point_residual(H, u, x, xp, Li, lv):
    """Whitened pixel residual (4,) of one match for the corrected normalised point `u` (2,)."""
    y = jnp.matmul(H[:, :2], u) + H[:, 2]
    r = jnp.concatenate([x - (lv.c + lv.l * u), xp - (lv.cp + lv.lp * y[:2] / y[2])])
    return Li @ r


def _ml_point_step(H, u, x, xp, Li, lv):
    """One Gauss–Newton step `u − (JᵀJ)⁻¹ Jᵀ r` on the corrected point `u` (2,), with
    `J = ∂r/∂u` (4, 2) of [`_ml_point_residual`][] in closed form from the same `y = H (u, 1)`:
    `∂π/∂u = (H₁:₂,₁:₂ − π H₃,₁:₂) / y₃` for the projection `π = y₁:₂ / y₃`."""
    return u - _ml_point_lsq(H, u, x, xp, Li, lv)


def _ml_point_lsq(H, u, x, xp, Li, lv, dr=None):
    """`J⁺ r` (2,) of one match at `u` ([`_ml_point_step`][]), or `(r, J J⁺ dr)` for given
    residual tangents `dr` (…, 4) (the variable projection of `_ml_point_jvp`)."""
    y = jnp.matmul(H[:, :2], u) + H[:, 2]
    p = y[:2] / y[2]
    r = Li @ jnp.concatenate([x - (lv.c + lv.l * u), xp - (lv.cp + lv.lp * p)])
    J = Li @ jnp.concatenate([-lv.l * eye(2, dtype=u.dtype), (-lv.lp / y[2]) * (H[:2, :2] - p[:, None] * H[2, :2])])
    JtJ = J.T @ J
    if dr is None:
        return solve_small(JtJ, J.T @ r)
    return r, J @ solve_small(JtJ, J.T @ dr)


def _ml_correct(H, x, xp, Li, lv, iters):
    """Corrected point of one match: Gauss–Newton on 2 unknowns (closed-form 2×2 solves),
    `iters` steps not differentiated, then one differentiable step."""
    Hs = jax.lax.stop_gradient(H)
    u = jax.lax.fori_loop(0, iters, lambda _, u: _ml_point_step(Hs, u, x, xp, Li, lv), (x - lv.c) / lv.l)
    return _ml_point_step(H, jax.lax.stop_gradient(u), x, xp, Li, lv)


@functools.partial(jax.custom_jvp, nondiff_argnums=(5,))
def _ml_point(H, x, xp, Li, lv, iters):
    """Whitened residual (4,) of one match with its corrected point eliminated
    ([`_ml_correct`][]), differentiated by variable projection (below)."""
    return _ml_point_residual(H, _ml_correct(H, x, xp, Li, lv, iters), x, xp, Li, lv)


def _ml_point_jvp(iters, primals, tangents):
    """Variable projection: with the corrected point `u` at its minimum (`J_uᵀ r = 0`) the
    residual moves as `ṙ = (I − J_u J_u⁺) ∂r/∂θ · θ̇` for every other argument `θ` — Kaufman's
    form, whose Gauss–Newton matrix is the Schur complement of the full bundle adjustment's
    (so the covariance is that of the bundle adjustment), and whose gradient `ṙᵀ r` is exact.
    One first-order trace of the residual at fixed `u` and the closed-form `J_u`: no second
    derivatives of the corrected point in the solver's program (issue 24). The tangents that
    are symbolic zeros (the matches, noise factors and frame in the solver) are not traced."""
    u = _ml_correct(*primals, iters)
    flat, tree = jax.tree.flatten(primals)
    tflat = jax.tree.leaves(tangents, is_leaf=lambda t: isinstance(t, SymbolicZero))
    moving = [i for i, t in enumerate(tflat) if not isinstance(t, SymbolicZero)]

    def residual(*leaves):
        a = list(flat)
        for i, v in zip(moving, leaves, strict=True):
            a[i] = v
        H, x, xp, Li, lv = jax.tree.unflatten(tree, a)
        return _ml_point_residual(H, u, x, xp, Li, lv)

    _, dr = jax.jvp(residual, [flat[i] for i in moving], [tflat[i] for i in moving])
    r, proj = _ml_point_lsq(*primals[:1], u, *primals[1:], dr=dr)
    return r, dr - proj


_ml_point.defjvp(_ml_point_jvp, symbolic_zeros=True)


@jax.jit
def _ml_residuals(q, d: _MLData):
    """Whitened residuals (4 per match, 0 at padding) of the parameters `q = (p (k), w (3m))`,
    every corrected point eliminated: `p` the `k = len(q) − 3m` parameters of `d.gauge.ab`
    (7 for `_joint_frame._Gauge`; 5 for the calibrated `_pose_joint._PoseGauge`). A `jit` function, so that its uses (the solver's steps,
    the Jacobian at the solution) share functions of the lowered program (issue 24)."""
    x, xp, lv, iters = d.x, d.xp, d.lv, d.iters
    m = x.shape[0]
    k = q.shape[0] - 3 * m
    A, b = d.gauge.ab(q[:k])
    Hs = A[None] + b[None, :, None] * q[k:].reshape(m, 1, 3)

    def plane(H, xi, xpi, Lii):
        return jax.vmap(lambda a, ap, La: _ml_point(H, a, ap, La, lv, iters))(xi, xpi, Lii)

    r = jax.vmap(plane)(Hs, x, xp, d.Li)
    return jnp.where(d.mask[..., None], r, 0.0).reshape(-1)


@functools.partial(jax.jit, static_argnames=("max_steps", "full"))
def _run_ml(x, xp, mask, Linv, prep: _Prepared, gauge: _Gauge, w, max_steps, rtol, atol, full) -> _FitResult:
    """Joint ML started from the weighted solution `(gauge, w)` (its `p = 0`); `starts` is 1."""
    m = x.shape[0]
    T, Tpi = prep.T, prep.Tpi
    args = _MLData(gauge, x, xp, mask, Linv, _joint_frame(x, xp, mask), 4)
    q0 = jnp.concatenate([jnp.zeros(7, x.dtype), w.reshape(-1)])
    sol = _lm(_ml_residuals, q0, args, max_steps, rtol, atol)
    q = sol.value

    def out(q):
        A, b = gauge.ab(q[:7])
        Hs = jax.vmap(lambda wi: _to_frame(A + jnp.outer(b, wi), Tpi, T))(q[7:].reshape(m, 3))
        return Hs, Hs

    # the reduced (Schur-complement) Jacobian and the residual at the solution: the solver's last
    # accepted evaluation (not differentiated further); `out` and its Jacobian from one trace
    J, r = sol.J, sol.r
    O, Hs = jax.jacfwd(out, has_aux=True)(q)
    Hs, O = Hs.reshape(m, 3, 3), O.reshape(9 * m, -1)
    cov = O @ spd_solve(J.T @ J, O.T)  # m ≲ 10: the (9m, 9m) matrix is small
    if not full:
        cov = jnp.einsum("iaib->iab", cov.reshape(m, 9, m, 9))
    return _FitResult(Hs, cov, sol.status, sol.steps, jnp.sum(r**2), jnp.ones((), jnp.int32))


