"""Joint maximum likelihood ([`hetero_h.joint`][], "ml"): consistent bundle adjustment with the
corrected points eliminated per match (the Schur complement of the per-point blocks), started
from the weighted fit.

Private to the joint family (`joint`, `_joint_frame`, `_joint_weighted`).
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array

from ._joint_frame import _Gauge, _joint_frame, _Prepared, _to_frame
from ._joint_weighted import _FitResult, _lm
from ._linalg import solve_small, spd_solve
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
    c, l, cp, lp = lv.c, lv.l, lv.cp, lv.lp
    y = H @ jnp.append(u, 1.0)
    r = jnp.concatenate([x - (c + l * u), xp - (cp + lp * y[:2] / y[2])])
    return Li @ r


def _ml_point_jacobian(H, u, Li, lv):
    """`∂r/∂u` (4, 2) of [`_ml_point_residual`][], closed form."""
    l, lp = lv.l, lv.lp
    y = H @ jnp.append(u, 1.0)
    Dpi = jnp.stack([jnp.stack([1 / y[2], 0.0 * y[2], -y[0] / y[2] ** 2]),
                     jnp.stack([0.0 * y[2], 1 / y[2], -y[1] / y[2] ** 2])])
    J = jnp.concatenate([-l * jnp.eye(2, dtype=u.dtype), -lp * (Dpi @ H[:, :2])], axis=0)
    return Li @ J


def _ml_correct(H, x, xp, Li, lv, iters):
    """Corrected point of one match: Gauss–Newton on 2 unknowns (closed-form 2×2 solves),
    `iters` steps not differentiated, then one differentiable step."""
    c, l = lv.c, lv.l

    def gn(H_, u):
        r = _ml_point_residual(H_, u, x, xp, Li, lv)
        J = _ml_point_jacobian(H_, u, Li, lv)
        return u - solve_small(J.T @ J, J.T @ r)

    Hs = jax.lax.stop_gradient(H)
    u = jax.lax.fori_loop(0, iters, lambda _, u: gn(Hs, u), (x - c) / l)
    return gn(H, jax.lax.stop_gradient(u))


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
        def point(a, ap, La):
            u = _ml_correct(H, a, ap, La, lv, iters)
            return _ml_point_residual(H, u, a, ap, La, lv)

        return jax.vmap(point)(xi, xpi, Lii)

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


