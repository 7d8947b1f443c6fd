"""Noise models of the Monte Carlo engine ([`run`][hetero_h.montecarlo.run]): Gaussian noise on
the point coordinates. Public names are re-exported by `hetero_h.montecarlo`."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np


class GaussianNoise(eqx.Module):
    """Zero-mean Gaussian noise on every coordinate: `σ1` in view 1, `σ2` in view 2 (pixels).

    Called as `noise(key, x, xp) -> (x_noisy, xp_noisy)`. One draw `e = normal(key, (n, 4))`
    is the SPEC §1 noise vector in point order, `(ε_i1, ε_i2, ε'_i1, ε'_i2)` per point (so
    `e.reshape(4n)` is eq. 22's `e` before scaling). The σ's are array leaves, so one compiled
    Monte Carlo serves every noise level. Build it with [`iid`][] or [`per_view`][].
    For a PyTree of point sets (one (n_k, 2) leaf per plane, `xp` of the same structure) leaf `k`
    draws with `fold_in(key, k)`, so the planes' noise is independent.
    """

    sigma1: jax.Array
    sigma2: jax.Array

    def __call__(self, key, x, xp):
        if isinstance(x, jax.Array | np.ndarray):
            return self._draw(key, x, xp)
        # a PyTree of point sets (several planes): leaf `i` draws with `fold_in(key, i)`
        leaves, tree = jax.tree_util.tree_flatten(x)
        out = [self._draw(jax.random.fold_in(key, i), a, b)
               for i, (a, b) in enumerate(zip(leaves, tree.flatten_up_to(xp), strict=True))]
        return (jax.tree_util.tree_unflatten(tree, [o[0] for o in out]),
                jax.tree_util.tree_unflatten(tree, [o[1] for o in out]))

    def _draw(self, key, x, xp):
        # (n, 2) points, or a stack (..., n, 2) of point sets (e.g. a batch of scenes): one
        # independent draw per coordinate either way (for (n, 2) the draw is unchanged)
        e = jax.random.normal(key, (*x.shape[:-1], 4), dtype=x.dtype)
        s1 = jnp.asarray(self.sigma1, x.dtype)
        s2 = jnp.asarray(self.sigma2, xp.dtype)
        return x + s1 * e[..., :2], xp + s2 * e[..., 2:]

    def describe(self) -> str:
        return f"GaussianNoise(sigma1={float(self.sigma1)!r}, sigma2={float(self.sigma2)!r})"


def _sigma(name, s) -> jax.Array:
    if isinstance(s, bool):
        raise TypeError(f"{name} must be a real number, got bool")
    v = float(s)
    if not math.isfinite(v) or v < 0:
        raise ValueError(f"{name} must be finite and >= 0, got {v}")
    return np.asarray(v)


def iid(sigma: float) -> GaussianNoise:
    """i.i.d. Gaussian noise of standard deviation `sigma` px on all four coordinates."""
    s = _sigma("sigma", sigma)
    return GaussianNoise(s, s.copy())


def per_view(sigma1: float, sigma2: float) -> GaussianNoise:
    """Gaussian noise with `sigma1` px in view 1 and `sigma2` px in view 2 (SPEC §1, §5.3)."""
    return GaussianNoise(_sigma("sigma1", sigma1), _sigma("sigma2", sigma2))
