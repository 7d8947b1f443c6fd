"""The eigen-kernels of the moments route, each with a `custom_vmap` rule: one instance through
one unbatched LAPACK `eigh`, a batch through the written-out solver (chunked on CPU), so nothing
batched goes through LAPACK; the pseudo-inverses of the Jacobians, inverse iteration and λ8."""

import functools

import jax
import jax.numpy as jnp
from jax import custom_batching
from jaxtyping import Array, Float

from ._eigen_scalar import (
    SHIFT,
    barrier,
    block_factor,
    block_solve,
    cholesky,
    entries,
    scaled,
    smallest_eigenpairs,
    solve,
)
from ._linalg import diagonal, eye, trace

_HI = jax.lax.Precision.HIGHEST

#: instances per chunk when [`smallest_eigenpairs`][] is batched (see `_moments._batched_eigenpairs`)
CHUNK = 256


# --------------------------------------------------------------------------- one instance: LAPACK


@jax.jit
def eigh_system(N: Float[Array, "9 9"]):
    """`(w, V, finite)`: all eigenpairs of the symmetric PSD `N` (9, 9) by LAPACK (`w`
    ascending, `V` by columns), and whether they are finite. Used for ONE instance only (module
    docstring).

    The first column is then refined by one step of inverse iteration, `v9 ← (N + δI)⁻¹ v9`
    (δ = 16 eps tr N, an unbatched LAPACK Cholesky factorisation): `eigh` determines `v9` to
    `eps·λ1/λ8` in absolute terms, while inverse iteration from it is accurate to rounding
    relative to the smallest eigenvalues, as the written-out solver is (noise-free data with
    four points, strong perspective: 1.8e-10 from `eigh` alone, 2e-11 refined)."""
    w, V = jnp.linalg.eigh(N)
    tr = trace(N)
    shift = SHIFT * jnp.finfo(N.dtype).eps * jnp.where(tr > 0, tr, 1.0)
    L = jnp.linalg.cholesky(N + shift * eye(9, dtype=N.dtype))
    v = jax.scipy.linalg.cho_solve((L, True), V[:, 0])
    v = v * jax.lax.rsqrt(jnp.sum(v * v))
    V = V.at[:, 0].set(v)
    return w, V, jnp.all(jnp.isfinite(w)) & jnp.all(jnp.isfinite(V))


def eigh_pairs(N):
    """[`smallest_eigenpairs`][]' outputs from [`eigh_system`][]: `steps = 0` (a direct solver,
    as the SVD route), `converged` = the decomposition is finite."""
    w, V, ok = eigh_system(N)
    return V[:, 0], jnp.maximum(w[0], 0.0), w[1], jnp.zeros((), jnp.int32), ok


def _pinv_complement(w, V, shift_all: bool):
    """`Σ_{i<9} v_i v_iᵀ / (λ_i − [shift_all] λ9)` (9, 9) from the eigenpairs `(w, V)`."""
    d = 1.0 / (w[1:] - (jnp.maximum(w[0], 0.0) if shift_all else 0.0))
    return jnp.matmul(V[:, 1:] * d, V[:, 1:].T, precision=_HI)


def unbatched(f, N):
    """`(f(N), all-False batch flags)`: a custom_vmap rule's answer for an unbatched `N`."""
    out = f(N)
    return out, jax.tree.map(lambda _: False, out)


def chunked(f, axis_size, N):
    """`f` over a batch of `N` (B, 9, 9): chunks of [`CHUNK`][] on CPU (`lax.map`), the whole
    batch at once on an accelerator."""
    if jax.default_backend() != "cpu":  # accelerators want the whole batch at once
        return jax.vmap(f)(N)
    pad = -axis_size % CHUNK if axis_size > CHUNK else 0
    if pad:  # identity matrices (converged at once): one chunk program, no remainder program
        N = jnp.concatenate([N, jnp.broadcast_to(eye(9, dtype=N.dtype), (pad, 9, 9))])
    out = jax.lax.map(f, N, batch_size=min(CHUNK, axis_size))
    return jax.tree.map(lambda t: t[:axis_size], out)


@functools.partial(jax.jit, static_argnames="shift_all")
def pseudo_solve(N, v9, lam9, shift_all: bool, B):
    """`−(I − v9 v9ᵀ) K⁻¹ B` for `B` (9, …), `K = N − lam9·(I or v9 v9ᵀ) + μ v9 v9ᵀ`, μ = tr N / 9:
    the exact derivative (`shift_all=True`, denominators λ_i − λ9) or eq. 16 (`False`, λ_i)."""
    eps = jnp.finfo(N.dtype).eps
    mu = trace(N) / 9.0
    P = jnp.outer(v9, v9)
    K = N + (mu - (0.0 if shift_all else lam9)) * P - (lam9 * eye(9, dtype=N.dtype) if shift_all else 0.0)
    L, inv = barrier(cholesky(entries(K), SHIFT * eps * mu))
    x = jnp.stack(solve(L, inv, [B[i] for i in range(9)]))
    return -(x - jnp.tensordot(v9, jnp.tensordot(v9, x, axes=1), axes=0))



def _eigh_kernel(N, shift_all: bool):
    w, V, ok = eigh_system(N)
    X = _pinv_complement(w, V, shift_all)
    return V[:, 0], jnp.maximum(w[0], 0.0), w[1], jnp.zeros((), jnp.int32), ok, X


def _scalar_kernel(N, shift_all: bool):
    v9, lam9, lam8, steps, ok = smallest_eigenpairs(N)
    return v9, lam9, lam8, steps, ok, -pseudo_solve(N, v9, lam9, shift_all, eye(9, dtype=N.dtype))


def _pinv_kernel(shift_all: bool):
    """The kernel `N ↦ (v9, lam9, lam8, steps, converged, X)` with
    `X = Σ_{i<9} v_i v_iᵀ / (λ_i − [shift_all] λ9)` (9, 9): one LAPACK `eigh` for one instance,
    the written-out solver and [`pseudo_solve`][] on the identity under `vmap` (9 right-hand
    sides per instance, fewer than the 4n columns of a noise Jacobian or a forward-mode
    Jacobian that then multiply `X`)."""

    @custom_batching.custom_vmap
    def kernel(N):
        return _eigh_kernel(N, shift_all)

    @kernel.def_vmap
    def _batched(axis_size, in_batched, N):
        (batched,) = in_batched
        if not batched:
            return unbatched(functools.partial(_eigh_kernel, shift_all=shift_all), N)
        return chunked(functools.partial(_scalar_kernel, shift_all=shift_all), axis_size, N), (True,) * 6

    return kernel


#: `(v9, lam9, lam8, steps, converged, X)`, `X = Σ_{i<9} v_i v_iᵀ / λ_i`: what eq. 16 needs
#: (`Δv9 = −X ΔN v9`); see [`_pinv_kernel`][]
eigen_jacobian_kernel = _pinv_kernel(False)
#: the same with `X = Σ_{i<9} v_i v_iᵀ / (λ_i − λ9)`: the exact derivative of `v9`
exact_jacobian_kernel = _pinv_kernel(True)


def pinv_kernel(N: Float[Array, "9 9"], exact: bool):
    """[`eigen_jacobian_kernel`][] (`exact=False`, eq. 16) or [`exact_jacobian_kernel`][]."""
    return exact_jacobian_kernel(N) if exact else eigen_jacobian_kernel(N)


def _iterate_eigh(N, v, steps: int):
    w, V, _ = eigh_system(N)
    tr = trace(N)
    d = 1.0 / (w + SHIFT * jnp.finfo(N.dtype).eps * jnp.where(tr > 0, tr, 1.0))
    d = d.reshape((9,) + (1,) * (v.ndim - 1))  # v (9, …): columns iterated separately
    for _ in range(steps):
        v = jnp.matmul(V, d * jnp.matmul(V.T, v, precision=_HI), precision=_HI)
        v = v / jnp.max(jnp.abs(v), axis=0)
    return v


def _iterate_scalar(N, v, steps: int):
    a = entries(N)
    tr = sum(a[i][i] for i in range(9))
    F = barrier(block_factor(a, SHIFT * jnp.finfo(N.dtype).eps * jnp.where(tr > 0, tr, 1.0)))
    # a loop of a static trip count: one copy of the written-out solve in the program
    p = jax.lax.fori_loop(0, steps, lambda _, p: scaled(block_solve(F, p)), [v[i] for i in range(9)])
    return jnp.stack(p)


@functools.cache
def _iteration_kernel(steps: int):
    @custom_batching.custom_vmap
    def kernel(N, v):
        return _iterate_eigh(N, v, steps)

    @kernel.def_vmap
    def _batched(axis_size, in_batched, N, v):
        if not in_batched[0]:
            v = jnp.moveaxis(v, 0, -1) if in_batched[1] else v
            out = _iterate_eigh(N, v, steps)
            return (jnp.moveaxis(out, -1, 0) if in_batched[1] else out), in_batched[1]
        v = v if in_batched[1] else jnp.broadcast_to(v, (axis_size, 9))
        return jax.vmap(functools.partial(_iterate_scalar, steps=steps))(N, v), True

    return kernel


def inverse_iteration(N: Float[Array, "9 9"], v: Float[Array, " 9"], steps: int) -> Float[Array, " 9"]:
    """`steps` steps of inverse iteration `v ← (N + δI)⁻¹ v`, rescaled to `max|v_i| = 1` (δ the
    solver's shift, 16 eps tr N), from `v`: the direction of the smallest eigenvector when `v`
    is near it (a refit started from a good model). One instance: through one LAPACK `eigh`
    (`(N + δI)⁻¹ = V diag(1/(λ + δ)) Vᵀ`); under `vmap`: the written-out block Cholesky
    factorisation and substitutions, elementwise over the batch."""
    return _iteration_kernel(int(steps))(N, v)



@custom_batching.custom_vmap
def second_eigenvalue(N: Float[Array, "9 9"], v9: Float[Array, " 9"]):
    """λ8, the second-smallest eigenvalue of `N` (9, 9), given its smallest eigenvector `v9`.

    One instance: `w[1]` of one LAPACK `eigh` ([`eigh_system`][]; in a program that also
    solved for `v9` XLA computes the decomposition once). Under `vmap`:
    [`second_eigenvalue_iterative`][] (no LAPACK)."""
    return eigh_system(N)[0][1]


@second_eigenvalue.def_vmap
def _second_eigenvalue_batched(axis_size, in_batched, N, v9):
    if not in_batched[0]:
        return eigh_system(N)[0][1], False
    v9 = v9 if in_batched[1] else jnp.broadcast_to(v9, (axis_size, 9))
    return jax.vmap(second_eigenvalue_iterative)(N, v9), True


@functools.partial(jax.jit, static_argnames="squarings")
def second_eigenvalue_iterative(N: Float[Array, "9 9"], v9: Float[Array, " 9"], squarings: int = 7):
    """λ8, the second-smallest eigenvalue of `N`, given its smallest eigenvector `v9`, with no
    LAPACK call (the batched route of [`second_eigenvalue`][]).

    `P = (N + μ v9 v9ᵀ)⁻¹ − v9 v9ᵀ/μ` has the eigenvalues 1/λ_i (i < 9) and 0; `2^squarings`
    powers of it (by repeated squaring, rescaled) applied to its own largest column give a
    vector along v8 (and any eigenvector whose λ is within a factor (1 + 1/2^squarings)), whose
    Rayleigh quotient of `N` is returned: an upper bound of λ8, relative error ≤ ~1/(2e·2^s)
    when λ7 ≈ λ8 (0.07% for s = 7) and at rounding otherwise. Costs about as much as the
    eigenvector itself; jit drops it when the caller does not use it (no info requested).
    """
    eps = jnp.finfo(N.dtype).eps
    mu = trace(N) / 9.0
    P9 = jnp.outer(v9, v9)
    L, inv = barrier(cholesky(entries(N + mu * P9), SHIFT * eps * mu))
    P = jnp.stack(solve(L, inv, [eye(9, dtype=N.dtype)[i] for i in range(9)])) - P9 / mu
    P = 0.5 * (P + P.T)
    X = P
    for _ in range(squarings):
        X = jnp.matmul(X, X, precision=_HI)
        X = X / trace(X)
    z = jnp.matmul(P, jax.nn.one_hot(jnp.argmax(diagonal(P)), 9, dtype=N.dtype), precision=_HI)
    y = jnp.matmul(X, z, precision=_HI)
    y = y - v9 * jnp.dot(v9, y, precision=_HI)
    return jnp.dot(y, jnp.matmul(N, y, precision=_HI), precision=_HI) / jnp.dot(y, y, precision=_HI)
