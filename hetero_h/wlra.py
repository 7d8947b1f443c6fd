"""Weighted low-rank approximation with a full, possibly singular, covariance (report App. A).

Given `M` (a, b) and the covariance `C` of `vec(M)` (row-major, `M.reshape(-1)`, (ab, ab)), find
`X` of rank ≤ r minimising `vec(M − X)ᵀ C⁻ vec(M − X)`.

**Singular C (SPEC §6).** With a plain pseudo-inverse every `X` whose correction `M − X` lies in
the null space of `C` costs nothing, and the minimiser depends on the start. Here the correction
is kept in the range of `C`: `vec(M − X) = C w` for some `w` (equivalently `W z` for any factor
`C = W Wᵀ`), and the cost is `‖z‖²` with `z` of minimum norm. A rank-r `X` has a kernel:
`X N = 0` for an `N` (b, b − r) of full rank. For a fixed kernel the best range-constrained
correction is linear (variable projection): with `y = vec(M N)` (a(b − r),) and
`C_y = A_N C A_Nᵀ` its covariance (`A_N`: `vec(Y) ↦ vec(Y N)`),

$$f(N) = y^\\top C_y^{-1} y, \\qquad \\mathrm{vec}(M - X) = C A_N^\\top C_y^{-1} y ,$$

so `X N = 0` exactly and `M − X` lies in `range(C)`. `f` depends on `span(N)` only, so the
kernel lives on a Grassmann manifold (Manton, Mahony & Hua, IEEE TSP 51(2), 2003): the gauge is
fixed by the chart `N = N₀ + N₀⊥ K` with `K` (r, b − r) free (X = P B with P orthonormal and B
eliminated in closed form, on the kernel side), and `f` is minimised over `K` by BFGS
(optimistix; `C_y⁻¹ y` by an LU solve, whose derivative reuses the factors: a least-squares
form `L_y⁻¹ y` needs the derivative of the Cholesky factor itself, 20× slower here).
The problem is well posed when `C_y` is non-singular for the kernels visited, which needs
`rank C ≥ a(b − r)` for a generic kernel. A structured problem may restrict the kernel to a
family `N(θ)` (`kernel=(fn, θ₀)`), e.g. the kernels `span{L(l₁), L(l₂), L₁₂}` of the pair matrix
([`hetero_h.rank4.translation_direction`][]).

`method="alternating"` is the bilinear approach of Chen & Suter: it alternates between the best
`X` with a given row space and the best `X` with a given column space (each a linear,
range-constrained problem of the same kind), a monotone descent of the same cost.

Solvers: optimistix (BFGS, implicit differentiation through the solution,
`throw=False`, bounded `max_steps`, honest [`Status`][hetero_h.Status]); an optional jaxopt
backend (`backend="jaxopt"`, imported lazily; its implicit derivative is reverse-mode only).
"""

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float, Int

from . import _validation as val
from ._linalg import cho_solve, solve_lower
from ._linalg import cholesky_factor as cholesky
from ._linalg_extra import (
    eigvalsh,
    orth_complement,
    svd_full_u,
    svd_full_vt,
    svd_thin,
    sym_solve,
)

__all__ = ["WLRAResult", "weighted_low_rank", "DenseCovariance"]

_HI = jax.lax.Precision.HIGHEST


class DenseCovariance(eqx.Module):
    """A dense covariance `C` (ab, ab) of `vec(M)` (row-major) for an (a, b) matrix, with the two
    operations [`weighted_low_rank`][] needs. Any object with the same two methods can be passed
    instead (e.g. [`hetero_h.rank4.PairMatrixCovariance`][], which never forms C)."""

    C: Float[Array, "ab ab"]
    shape: tuple[int, int] = eqx.field(static=True)

    def mv(self, v):
        """`C v` for v (ab,)."""
        return jnp.matmul(self.C, v, precision=_HI)

    def kernel_covariance(self, N):
        """Covariance of `vec(M N)` for N (b, k): `A_N C A_Nᵀ` (ak, ak)."""
        return self._sandwich("ibjd,bk,dl->ikjl", N, self.shape[0] * N.shape[1])

    def left_kernel_covariance(self, Nl):
        """Covariance of `vec(Nlᵀ M)` for Nl (a, k): (kb, kb)."""
        return self._sandwich("ibjd,ik,jl->kbld", Nl, Nl.shape[1] * self.shape[1])

    def _sandwich(self, spec, N, size):
        C4 = self.C.reshape(*self.shape, *self.shape)
        return jnp.einsum(spec, C4, N, N, precision=_HI).reshape(size, size)


class WLRAResult(eqx.Module):
    """Result of [`weighted_low_rank`][] (a PyTree; under `vmap` every field gains a batch axis).

    - `X` (a, b): the weighted rank-r approximation (NaN when `status` is not OK or MAX_STEPS).
    - `kernel` (b, b − r): orthonormal basis of the kernel of X (`X @ kernel = 0`).
    - `theta`: the optimised chart coordinates (K (r, b − r) or the structured family's θ).
    - `cost`: `vec(M − X)ᵀ C⁻ vec(M − X)` with the correction in range(C) (a χ² value when C is
      the covariance of `vec(M)`).
    - `status`: [`Status`][hetero_h.Status]: OK, MAX_STEPS (the bound was hit: X is the last
      iterate, not a minimiser), DEGENERATE (C_y singular: C has too small a range for the
      kernels visited), NONFINITE_INPUT, NONFINITE_RESULT.
    - `steps`: iterations taken.
    """

    X: Float[Array, "a b"]
    kernel: Float[Array, "b k"]
    theta: Array
    cost: Float[Array, ""]
    status: Int[Array, ""]
    steps: Int[Array, ""]


class _Chart(eqx.Module):
    """The Grassmann chart `K ↦ N0 + N0⊥ K` about an orthonormal kernel N0 (b, k)."""

    N0: Array
    Np: Array

    def __call__(self, K):
        return self.N0 + jnp.matmul(self.Np, K, precision=_HI)


def _chart(N0):
    return _Chart(N0, jax.lax.stop_gradient(orth_complement(N0)))


def _orthonormal(N):
    U, _, Vt = svd_thin(N)
    return jnp.matmul(U, Vt, precision=_HI)


def _whitened(M, Cop, N):
    """`(r, y, Ly)`: the whitened kernel residual `L_y⁻¹ vec(M N)`, `y`, and the Cholesky factor."""
    y = jnp.matmul(M, N, precision=_HI).reshape(-1)
    Cy = Cop.kernel_covariance(N)
    Ly = cholesky(0.5 * (Cy + Cy.T))
    r = solve_lower(Ly, y[:, None])[:, 0]
    return r, y, Ly


def _correction(M, Cop, N, y, Ly):
    """`M − X = unvec(C A_Nᵀ C_y⁻¹ y)` (a, b)."""
    w = cho_solve(Ly, y[:, None]).reshape(M.shape[0], N.shape[1])
    return Cop.mv(jnp.matmul(w, N.T, precision=_HI).reshape(-1)).reshape(M.shape)


def _as_operator(C, shape):
    if hasattr(C, "kernel_covariance") and hasattr(C, "mv"):
        return C
    a, b = shape
    C = val.covariance("C", C, (a * b, a * b))
    return DenseCovariance(C, (a, b))


def _result_status(res, finite_in, finite_out):
    status = jnp.where(finite_out, val.solver_status(res), val.Status.DEGENERATE)
    return jnp.where(finite_in, status, val.Status.NONFINITE_INPUT).astype(jnp.int32)


def weighted_low_rank(
    M: Float[Array, "a b"],
    C,
    rank: int,
    *,
    method: str = "grassmann",
    kernel: tuple[Callable, Array] | None = None,
    N0: Float[Array, "b k"] | None = None,
    max_steps: int = 256,
    rtol: float = 1e-9,
    atol: float = 1e-12,
    backend: str = "optimistix",
) -> WLRAResult:
    """The weighted rank-`rank` approximation of App. A, the correction kept in range(C).

    **Arguments:**
    - `M` (a, b) float.
    - `C`: covariance of `vec(M)` (row-major `M.reshape(-1)`): a dense (ab, ab) symmetric PSD
      array (possibly singular), or an operator with `mv(v)` and `kernel_covariance(N)`
      (see [`DenseCovariance`][]; e.g. [`hetero_h.rank4.PairMatrixCovariance`][]).
    - `rank`: r, 1 ≤ r < b.
    - `method`: `"grassmann"` (default; variable projection on the kernel, module docstring) or
      `"alternating"` (Chen–Suter bilinear; dense C only, generic kernel only; its column-space
      step needs `rank C ≥ (a − r) b` as well, else status DEGENERATE).
    - `kernel`: `None` (generic kernel: any b × (b − r)), or `(fn, theta0)` restricting the
      kernel to a family: `fn(theta) -> N` (b, b − r), any basis, smooth in `theta`. Make `fn`
      an `equinox.Module` (arrays as fields) so that repeated calls reuse the compiled solver.
    - `N0`: start kernel (b, b − r) for the generic chart; default: the trailing right singular
      vectors of M (the truncated SVD, i.e. the answer for C = I).
    - `max_steps`, `rtol`, `atol`: iteration bound and tolerances (optimistix's BFGS; for
      `"alternating"`, relative cost change `rtol`).
    - `backend`: `"optimistix"` or `"jaxopt"` (Grassmann only; needs the `jaxopt` extra).

    **Returns:** a [`WLRAResult`][]. Differentiable with respect to `M` and C (forward and reverse
    mode, through the solution by the implicit function theorem, optimistix backend) wherever
    the minimiser is isolated.
    """
    M = val.float_array("M", M)
    if M.ndim != 2:
        raise ValueError(f"M must be a matrix (a, b), got shape {tuple(M.shape)}")
    a, b = M.shape
    if isinstance(rank, bool) or not isinstance(rank, (int, np.integer)) or not 1 <= rank < b:
        raise ValueError(f"rank must be an int with 1 <= rank < {b} (the number of columns of M), got {rank!r}")
    if method not in ("grassmann", "alternating"):
        raise ValueError(f"method must be 'grassmann' or 'alternating', got {method!r}")
    if backend not in ("optimistix", "jaxopt"):
        raise ValueError(f"backend must be 'optimistix' or 'jaxopt', got {backend!r}")
    if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
        raise ValueError(f"max_steps must be a positive int, got {max_steps!r}")
    val.check_finite("M", M)
    Cop = _as_operator(C, (a, b))
    k = b - rank
    if method == "alternating":
        if kernel is not None or not isinstance(Cop, DenseCovariance):
            raise ValueError("method='alternating' needs a dense C and a generic kernel (kernel=None)")
        if backend != "optimistix":
            raise ValueError("backend applies to method='grassmann' only")
        if val.is_concrete(Cop.C):
            w = np.linalg.eigvalsh(np.asarray(Cop.C, dtype=np.float64))
            if not w[0] > val.degeneracy_tol(Cop.C.dtype) * w[-1]:
                raise ValueError(
                    "C is singular: method='alternating' cannot move under the range constraint "
                    "(each conditional step is pinned); use method='grassmann'"
                )
        out = _alternating(M, Cop, rank, N0, max_steps, rtol)
    else:
        if kernel is None:
            if N0 is None:
                N0 = svd_full_vt(M)[rank:].T
            else:
                N0 = val.float_array("N0", N0)
                if N0.shape != (b, k):
                    raise ValueError(f"N0 must have shape {(b, k)}, got {tuple(N0.shape)}")
            # the chart N0 + N0⊥ K is re-centred once at the first solution when that is far from
            # the start (K large: the chart is distorted); the result keeps its implicit derivative
            N0 = jax.lax.stop_gradient(_orthonormal(N0))
            out = _grassmann(M, Cop, _chart(N0), jnp.zeros((rank, k), M.dtype), max_steps, rtol, atol, backend)
            steps = out.steps
            far = ~(jnp.max(jnp.abs(out.theta)) <= 0.5) & jnp.all(jnp.isfinite(out.kernel))
            if not val.is_concrete(far) or bool(far):
                N1 = jax.lax.stop_gradient(jnp.where(far, out.kernel, N0))
                out2 = _grassmann(M, Cop, _chart(N1), jnp.zeros((rank, k), M.dtype), max_steps, rtol, atol, backend)
                out = jax.tree_util.tree_map(lambda u, v: jnp.where(far, u, v), out2, out)
                steps = steps + jnp.where(far, out2.steps, 0)
            out = eqx.tree_at(lambda o: o.steps, out, steps)
        else:
            fn, theta0 = kernel
            out = _grassmann(M, Cop, fn, jnp.asarray(theta0, M.dtype), max_steps, rtol, atol, backend)
    _raise_if_degenerate(out, rank, a, b, structured=kernel is not None)
    return out


def _raise_if_degenerate(out, rank, a, b, structured=False):
    if val.is_concrete(out.status) and int(out.status) == val.Status.DEGENERATE and structured:
        raise ValueError(
            "C: the covariance of vec(M N) is singular (or too ill-conditioned to solve with) at the "
            "kernels visited, with the structured kernel given: C is rank-deficient in the "
            "directions that weight the kernel, or M and C are in badly scaled coordinates. Pass a "
            "covariance of higher rank, in normalised coordinates"
        )
    if val.is_concrete(out.status) and int(out.status) == val.Status.DEGENERATE:
        raise ValueError(
            f"C: the covariance of vec(M N) is singular for the kernels visited; a rank-{rank} X "
            f"with M − X in range(C) then exists only for special kernels (a generic kernel needs "
            f"rank C >= {a * (b - rank)}). Pass a covariance of higher rank or a structured kernel"
        )


def _cost(theta, args):
    """`f = yᵀ C_y⁻¹ y` at the kernel `fn(theta)`."""
    M, Cop, fn = args
    N = fn(theta)
    y = jnp.matmul(M, N, precision=_HI).reshape(-1)
    Cy = Cop.kernel_covariance(N)
    return jnp.dot(y, _solve_pd(Cy, y), precision=_HI)


def _solve_pd(Cy, y):
    """`C_y⁻¹ y` by an LU solve (a Cholesky solve under `vmap`), whose derivative re-solves
    with the same kernel (`hetero_h._linalg_extra.sym_solve`; a singular `C_y` gives Inf/NaN,
    reported as DEGENERATE; lineax's Cholesky raises there even with `throw=False`)."""
    return sym_solve(0.5 * (Cy + Cy.T), y)


@eqx.filter_jit
def _grassmann(M, Cop, fn, theta0, max_steps, rtol, atol, backend):
    finite_in = jnp.all(jnp.isfinite(jax.lax.stop_gradient(M)))
    if backend == "jaxopt":
        jaxopt = _import_jaxopt()
        solver = jaxopt.LBFGS(fun=lambda th, M_: _cost(th, (M_, Cop, fn)), maxiter=max_steps, tol=atol,
                              implicit_diff=True)
        sol = solver.run(theta0, M)
        theta, steps = sol.params, sol.state.iter_num
        res = optx.RESULTS.where(steps >= max_steps, optx.RESULTS.nonlinear_max_steps_reached, optx.RESULTS.successful)
    else:
        solver = optx.BFGS(rtol=rtol, atol=atol)
        sol = optx.minimise(_cost, solver, theta0, args=(M, Cop, fn), max_steps=max_steps, throw=False)
        theta, res, steps = sol.value, sol.result, sol.stats["num_steps"]
    N = fn(theta)
    y = jnp.matmul(M, N, precision=_HI).reshape(-1)
    Cy = Cop.kernel_covariance(N)
    Cy = 0.5 * (Cy + Cy.T)
    w = _solve_pd(Cy, y)
    D = Cop.mv(jnp.matmul(w.reshape(M.shape[0], N.shape[1]), N.T, precision=_HI).reshape(-1)).reshape(M.shape)
    X = M - D
    cost = jnp.dot(y, w, precision=_HI)
    # BFGS started at (or reaching) a stationary point to rounding cannot make an accepted step
    # and runs to max_steps: accept first-order optimality as convergence
    g = jax.lax.stop_gradient(jax.grad(_cost)(theta, (M, Cop, fn)))
    stationary = jnp.max(jnp.abs(g)) <= 1e3 * jnp.finfo(M.dtype).eps * (1.0 + jnp.abs(jax.lax.stop_gradient(cost)))
    res = optx.RESULTS.where(stationary, optx.RESULTS.successful, res)
    ev = eigvalsh(Cy)
    regular = ev[0] > val.degeneracy_tol(M.dtype) * ev[-1]
    status = _result_status(res, finite_in, regular & jnp.isfinite(cost) & jnp.all(jnp.isfinite(X)))
    ok = (status == val.Status.OK) | (status == val.Status.MAX_STEPS)
    return WLRAResult(jnp.where(ok, X, jnp.nan), _orthonormal(N), theta, jnp.where(ok, cost, jnp.nan),
                      status, jnp.asarray(steps, jnp.int32))


def _import_jaxopt():
    try:
        import jaxopt  # noqa: PLC0415 - optional extra, imported lazily
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError("backend='jaxopt' needs the optional jaxopt package (the 'jaxopt' extra)") from err
    return jaxopt


def _alternating(M, Cop, rank, N0, max_steps, rtol):
    """Chen–Suter bilinear iteration: best X with a given row space, then with a given column
    space, each by the same range-constrained linear step; stops on a relative cost change
    below `rtol`."""
    a, b = M.shape
    if N0 is None:
        N0 = svd_full_vt(M)[rank:].T
    N0 = _orthonormal(val.float_array("N0", N0))

    def right_step(N):
        r, y, Ly = _whitened(M, Cop, N)
        return M - _correction(M, Cop, N, y, Ly), jnp.sum(r**2)

    def left_step(Nl):
        # X with Nlᵀ X = 0: kernel problem of Mᵀ with the permuted covariance
        y = jnp.matmul(Nl.T, M, precision=_HI).reshape(-1)
        Cy = Cop.left_kernel_covariance(Nl)
        Ly = cholesky(0.5 * (Cy + Cy.T))
        w = cho_solve(Ly, y[:, None]).reshape(Nl.shape[1], b)
        D = Cop.mv(jnp.matmul(Nl, w, precision=_HI).reshape(-1)).reshape(a, b)
        r = solve_lower(Ly, y[:, None])[:, 0]
        return M - D, jnp.sum(r**2)

    def body(state):
        N, _, cost, it, _ = state
        X, _ = right_step(N)
        U = svd_full_u(X)
        X2, c2 = left_step(U[:, rank:])
        N2 = svd_full_vt(jnp.where(jnp.isfinite(X2), X2, 0.0))[rank:].T
        _, c3 = right_step(N2)
        good = jnp.isfinite(c2) & jnp.isfinite(c3)
        return jnp.where(good, N2, N), cost, jnp.where(good, c3, cost), it + 1, ~good

    def cond(state):
        _, prev, cost, it, bad = state
        return (it < max_steps) & ~(jnp.abs(prev - cost) <= rtol * jnp.abs(cost)) & ~bad

    _, c0 = right_step(N0)
    N, prev, cost, steps, bad = jax.lax.while_loop(
        cond, body, (N0, jnp.inf * c0, c0, jnp.zeros((), jnp.int32), ~jnp.isfinite(c0)))
    X, cost = right_step(N)
    finite_in = jnp.all(jnp.isfinite(jax.lax.stop_gradient(M)))
    converged = jnp.abs(prev - cost) <= rtol * jnp.abs(cost)
    res = optx.RESULTS.where(converged, optx.RESULTS.successful, optx.RESULTS.nonlinear_max_steps_reached)
    status = _result_status(res, finite_in, jnp.isfinite(cost) & jnp.all(jnp.isfinite(X)) & ~bad)
    ok = (status == val.Status.OK) | (status == val.Status.MAX_STEPS)
    return WLRAResult(jnp.where(ok, X, jnp.nan), N, jnp.zeros((0,), M.dtype), jnp.where(ok, cost, jnp.nan),
                      status, steps)
