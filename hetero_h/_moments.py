"""A LAPACK-free kernel for the normalised DLT: the 9×9 normal matrix from point moments and its
smallest eigenvector, with the exact derivative (SPEC §3).

The names the estimators call, gathered from the modules that hold them: `_point_moments` (the
normal matrix from point moments, the status measures), `_eigen_scalar` (the written-out
eigen-solver), `_eigen_arrays` (its one-instance form on arrays), `_eigen_kernels` (the kernels
with a `custom_vmap` rule: LAPACK for one instance, the written-out solver for a batch); here the
differentiable map [`smallest_eigenvector`][]. The normal matrix, the solver and the tangent are
written down in `docs/design.md` ("Moments kernel").
"""

import functools

import jax
import jax.numpy as jnp
from jax import custom_batching
from jaxtyping import Array, Float

from ._eigen_arrays import block_factor_arrays as block_factor_arrays
from ._eigen_arrays import block_solve_arrays as block_solve_arrays
from ._eigen_arrays import pseudo_inverse_eq16 as pseudo_inverse_eq16
from ._eigen_arrays import smallest_eigenpairs_single as smallest_eigenpairs_single
from ._eigen_kernels import CHUNK as CHUNK
from ._eigen_kernels import chunked, eigh_pairs, pseudo_solve, unbatched
from ._eigen_kernels import eigen_jacobian_kernel as eigen_jacobian_kernel
from ._eigen_kernels import eigh_system as eigh_system
from ._eigen_kernels import exact_jacobian_kernel as exact_jacobian_kernel
from ._eigen_kernels import inverse_iteration as inverse_iteration
from ._eigen_kernels import pinv_kernel as pinv_kernel
from ._eigen_kernels import second_eigenvalue as second_eigenvalue
from ._eigen_kernels import second_eigenvalue_iterative as second_eigenvalue_iterative
from ._eigen_scalar import MAX_STEPS as MAX_STEPS
from ._eigen_scalar import smallest_eigenpairs as smallest_eigenpairs
from ._point_moments import Moments as Moments
from ._point_moments import normal_matrix as normal_matrix
from ._point_moments import normalized_moments as normalized_moments
from ._point_moments import point_sums as point_sums
from ._point_moments import scatter_eigenvalues as scatter_eigenvalues
from ._point_moments import singularity_measure as singularity_measure

_HI = jax.lax.Precision.HIGHEST


# --------------------------------------------------------------------------- the solver, one instance or a batch


@custom_batching.custom_vmap
def _eigenpairs(N):
    return eigh_pairs(N)


@_eigenpairs.def_vmap
def _batched_eigenpairs(axis_size, in_batched, N):
    """Under `vmap`, the written-out solver ([`smallest_eigenpairs`][]) on chunks of `CHUNK`
    instances on CPU (`lax.map`): XLA then keeps each chunk's intermediates in cache, and a
    slowly converging instance only prolongs the loop of its own chunk."""
    (batched,) = in_batched
    if not batched:
        return unbatched(eigh_pairs, N)
    out = chunked(smallest_eigenpairs, axis_size, N)
    return out, (True,) * len(out)


# --------------------------------------------------------------------------- differentiable map


@functools.partial(jax.custom_jvp, nondiff_argnums=(1,))
def smallest_eigenvector(N: Float[Array, "9 9"], max_steps: int = MAX_STEPS):
    """`(v9, aux)`: the unit smallest eigenvector of the symmetric PSD `N` (sign arbitrary) and
    `aux = (lam9, lam8, steps, converged)` as floats (read them under `stop_gradient`).

    The tangent of `v9` is the exact derivative (`docs/design.md`, "Moments kernel"), finite whenever λ8 > λ9;
    `aux` has a zero tangent.
    """
    v9, lam9, lam8, steps, ok = _eigenpairs(N) if max_steps == MAX_STEPS else smallest_eigenpairs(N, max_steps)
    return v9, jnp.stack([lam9, lam8, steps.astype(N.dtype), ok.astype(N.dtype)])


@smallest_eigenvector.defjvp
def _smallest_eigenvector_jvp(max_steps, primals, tangents):
    (N,), (dN,) = primals, tangents
    if max_steps == MAX_STEPS:
        v9, lam9, lam8, steps, ok, X = exact_jacobian_kernel(N)
        aux = jnp.stack([lam9, lam8, steps.astype(N.dtype), ok.astype(N.dtype)])
        dv = -jnp.matmul(X, jnp.matmul(dN, v9, precision=_HI), precision=_HI)  # linear in dN
    else:
        v9, aux = smallest_eigenvector.fun(N, max_steps)
        dv = pseudo_solve(N, v9, aux[0], True, jnp.matmul(dN, v9, precision=_HI))
    return (v9, aux), (dv, jnp.zeros_like(aux))
