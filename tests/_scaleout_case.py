"""The Monte Carlo case shared by the scale-out tests (`test_scaleout.py`) and the scripts they
run in subprocesses (several CPU devices, several processes): one scene, estimators, and the
comparison of two `MCResult`s."""

import json

import jax
import jax.numpy as jnp
import numpy as np
from _scenes import rep, scene

import hetero_h
from hetero_h import montecarlo as mc

H0, X, XP = scene(np.random.default_rng(12), 12)
H_VEC = rep(H0).reshape(9)
SIGMA = 1.0
X0 = np.asarray(X)


def est_ndlt(x, xp):
    """The LAPACK-free normalised DLT (default solver), flat."""
    return hetero_h.normalized_dlt(x, xp).reshape(9)


def est_svd(x, xp):
    """A DLT through `jnp.linalg.svd` itself: batched LAPACK under `vmap` (the library's own SVD
    routes are written out there)."""
    return jnp.linalg.svd(hetero_h.design_matrix(x, xp))[2][-1]


def est_flaky(x, xp):
    """Cheap point statistics, NaN when the first noise coordinate exceeds σ/2 (≈ 31% of trials)."""
    y = jnp.concatenate([jnp.mean(x, 0), jnp.std(xp, 0), jnp.mean(x * xp, 0) / 1e3])
    return jnp.where(x[0, 0] - X0[0, 0] > 0.5 * SIGMA, jnp.nan, y)


def run(est, trials, devices=None, **kw):
    kw = dict(key=jax.random.key(3), chunk_size=64, reference=None, progress=False) | kw
    return mc.run(est, X, XP, mc.iid(SIGMA), trials=trials, devices=devices, **kw)


FIELDS = ("mean", "cov", "m3", "m4")


def summary(r) -> dict:
    """The parts of an `MCResult` that must not depend on the layout, JSON-ready."""
    out = dict(n=r.n, n_failed=r.n_failed, trials=r.trials, failed=r.failed.tolist(),
               complete=r.complete)
    out.update({f: np.asarray(getattr(r, f)).tolist() for f in FIELDS})
    if r.samples is not None:
        out["samples"] = np.asarray(r.samples).tolist()
    return out


def same(a: dict, b: dict, rtol: float = 1e-12) -> list[str]:
    """What differs between two [`summary`][]s: counts and failed indices exactly, moments and
    samples to `rtol` relative to the largest entry (the estimates may differ in the last bits
    with the batch shape XLA compiles for). An empty list: the same result."""
    bad = [k for k in ("n", "n_failed", "trials", "failed", "complete") if a[k] != b[k]]
    for f in (*FIELDS, "samples"):
        if f not in a or f not in b:  # samples: only where both runs kept them
            continue
        u, v = np.asarray(a.get(f), float), np.asarray(b.get(f), float)
        scale = np.nanmax(np.abs(u)) if np.isfinite(u).any() else 1.0
        if f == "m3" and np.isfinite(u).any():
            # E[d_i² d_j] is nearly 0 for a symmetric spread: its scale is the Cauchy–Schwarz
            # bound sqrt(E[d_i⁴] E[d_j²]), the size of the terms it sums
            scale = float(np.sqrt(np.nanmax(np.diag(a["m4"])) * np.nanmax(np.diag(a["cov"]))))
        if u.shape != v.shape or not np.array_equal(np.isnan(u), np.isnan(v)) or \
                np.nanmax(np.abs(u - v), initial=0.0) > rtol * scale:
            bad.append(f)
    return bad


def dump(path, **results) -> None:
    with open(path, "w", encoding="utf-8") as f:
        json.dump(results, f)
