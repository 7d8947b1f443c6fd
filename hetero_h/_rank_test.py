"""The rank of the homography matrix tested against the noise level (issue 25 item 5).

The columns `h_i` of the homography matrix (§3.1, unit representatives) are estimated
independently, plane by plane, with covariances `C_i` (9, 9; rank 8, null along `h_i`). The
statistic of "rank ≤ r" is the weighted distance of the data to the nearest matrix of rank r,

$$\\chi^2_r = \\min_{\\mathcal Q} \\sum_i y_i^\\top (Q^\\top C_i Q)^{-1} y_i, \\qquad y_i = Q^\\top h_i ,$$

over the (9 − r)-dimensional left kernels `Q` (9, 9 − r): for a fixed kernel, the least
correction `e_i ∈ range(C_i)` with `Qᵀ(h_i − e_i) = 0` costs exactly `y_iᵀ (QᵀC_iQ)⁻¹ y_i`
(the range constraint keeps the scale of each column out of the cost). The cost does not
depend on the basis of `Q`, so the chart `Q = Q₀ + U₀ K` (`U₀`, `Q₀` the leading r left
singular vectors of the homography matrix and their complement, K (r, 9 − r) free) needs no
orthonormalisation; it is minimised by Levenberg–Marquardt on the whitened residuals
`L_i⁻¹ y_i` (`L_i L_iᵀ = QᵀC_iQ`; normal equations by `SPDSolve`, so no batched LAPACK kernel
under `vmap`). Columns are independent, so to first order, when the true
rank is r and the `C_i` are right, `χ²_r ~ χ²` with `(9 − r)(m − r)` degrees of freedom: the
test is calibrated, unlike a bound on one singular value (measured in `tests/test_rank_noise.py`
and README "Status").
"""

import jax
import jax.flatten_util
import jax.numpy as jnp
import lineax as lx
import optimistix as optx
from jaxtyping import Array, Float, Int

from . import _validation as val
from ._linalg import cholesky_factor, solve_lower, spd_solve
from ._linalg_extra import orth_complement, svd_thin

_HI = jax.lax.Precision.HIGHEST

#: the level of the rank test: a matrix whose true rank is r passes as rank > r with
#: probability 1 − RANK_TEST_LEVEL (first order, right covariances)
RANK_TEST_LEVEL = 0.9999


def rank_dof(m: int, r: int) -> int:
    """Degrees of freedom of [`rank_chi2`][] for m columns and rank r: `(9 − r)(m − r)`."""
    return (9 - r) * (m - r)


def rank_threshold(m: int, r: int) -> float:
    """The χ² quantile at [`RANK_TEST_LEVEL`][] for `rank_dof(m, r)` degrees of freedom (a
    Python float: the threshold is static)."""
    from scipy.stats import chi2

    return float(chi2.ppf(RANK_TEST_LEVEL, rank_dof(m, r)))


class SPDSolve(lx.Cholesky):
    """A lineax solver for small symmetric positive-definite systems (here the LM normal
    equations, through `lx.Normal`): [`hetero_h._linalg.spd_solve`][], one
    LAPACK Cholesky factorisation for one fit and the written-out one under a user's `vmap`
    over scenes (`lx.Cholesky` would be a batched LAPACK kernel there, the jax 0.10.2 CPU
    deadlock of the README). NaN where the matrix is not positive definite. A subclass of
    `lx.Cholesky` only so that `lx.Normal` materialises the operator once before forming the
    normal matrix, as it does for Cholesky; every method is its own."""

    def init(self, operator, options):
        del options
        return operator.as_matrix()

    def compute(self, state, vector, options):
        del options
        flat, unflatten = jax.flatten_util.ravel_pytree(vector)
        return unflatten(spd_solve(state, flat[:, None])[:, 0]), lx.RESULTS.successful, {}

    def transpose(self, state, options):
        return state, options  # symmetric

    def conj(self, state, options):
        return state, options  # real

    def assume_full_rank(self):
        return True


def _residual(K, args):
    h, Cs, Q0, U0 = args
    Q = Q0 + jnp.matmul(U0, K, precision=_HI)
    y = jnp.matmul(h, Q, precision=_HI)  # (m, 9 − r)
    S = jnp.einsum("ak,mab,bl->mkl", Q, Cs, Q, precision=_HI)
    L = jax.vmap(cholesky_factor)(0.5 * (S + jnp.swapaxes(S, 1, 2)))
    return jax.vmap(solve_lower)(L, y[:, :, None])[..., 0].reshape(-1)


def rank_chi2(h: Float[Array, "m 9"], Cs: Float[Array, "m 9 9"], r: int, *, max_steps: int = 512,
              ) -> tuple[Float[Array, ""], Int[Array, ""]]:
    """`(χ²_r, status)`: the weighted distance of the homography matrix `[h_1 … h_m]` to rank r
    (module docstring), with the per-column covariances `Cs` in absolute units.

    **Arguments:** `h` (m, 9) unit representatives (SPEC §1), m > r; `Cs` (m, 9, 9) their
    covariances (same frame); `r` the rank tested, 1 ≤ r ≤ 8; `max_steps` the LM bound.

    **Returns:** χ²_r (a scalar; compare with [`rank_threshold`][]`(m, r)`) and a status: OK,
    MAX_STEPS (χ²_r then is an upper bound of the minimum), or NONFINITE_RESULT. Not
    differentiated (the inputs are stopped: the statistic only decides a status).
    """
    h, Cs = jax.lax.stop_gradient(h), jax.lax.stop_gradient(Cs)
    U = svd_thin(h.T)[0]
    U0 = U[:, :r]
    Q0 = orth_complement(U0)
    args = (h, Cs, Q0, U0)
    sol = optx.least_squares(_residual, optx.LevenbergMarquardt(rtol=1e-6, atol=1e-8, linear_solver=lx.Normal(SPDSolve())),
                             jnp.zeros((r, 9 - r), h.dtype), args=args, max_steps=max_steps, throw=False)
    chi2 = jnp.sum(_residual(sol.value, args) ** 2)
    ok = sol.result == optx.RESULTS.successful
    status = jnp.where(jnp.isfinite(chi2), jnp.where(ok, val.Status.OK, val.Status.MAX_STEPS),
                       val.Status.NONFINITE_RESULT).astype(jnp.int32)
    return chi2, status


def is_rank_deficient(h, Cs, r: int) -> tuple[Float[Array, ""], Array]:
    """`(χ²_r, deficient)`: `deficient` is True where the data are consistent with rank ≤ r at
    the noise level (`χ²_r ≤ rank_threshold(m, r)`), and where the fit did not converge or is
    not finite (a MAX_STEPS χ²_r is only an upper bound of the minimum: no evidence of rank)."""
    chi2, status = rank_chi2(h, Cs, r)
    return chi2, ~(chi2 > rank_threshold(h.shape[0], r)) | (status != val.Status.OK)


__all__ = ["RANK_TEST_LEVEL", "rank_chi2", "rank_dof", "rank_threshold", "is_rank_deficient"]
