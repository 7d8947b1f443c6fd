"""One call for the common case: `hh.fit(x, xp) -> Fit`, the estimate with its first-order
covariance (eq. 22–24), its noise level (eq. 40) and its status.

A [`Fit`][] is a PyTree (an `equinox.Module`): `jit`, `vmap` over padded point sets (`mask=`)
and differentiate through it like any other result. Besides the pixel-frame `H`, `Xi` and `cov`
it keeps the estimate in the normalised frame of its data (eq. 12), where every product is of
order one: the transfer covariance of held-out points and σ̂ are formed there, so they are
invariant to translating both views (≤ 1e-6 relative at a 1e5-px offset in float64, ≤ 1e-2 at
1e4 px in float32), which the pixel-frame `G C Gᵀ` is not.

Methods (`method=`): the single-plane estimators of the registry [`hetero_h.estimators`][] —
`"normalized_dlt"` (default), `"dlt"`, and the optimal estimators of [`hetero_h.optimal`][]
(`"gold_standard"`, `"sampson"`, `"fns"`, `"hyper_renormalization"`, `"hyper_least_squares"`).
"""

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from . import _validation as val
from . import estimators
from ._eager import _last_points, compiled_when_eager, cut_leaves
from ._linalg import adjugate, eye, transfer_points
from ._noise_jacobian import (
    checked_points,
    inverse_transfer_jacobians,
    normalized_frame_jacobian,
    null_vector_jacobian,
    point_transfer_jacobians,
    skip_t,
    view_noise_blocks,
)
from ._nullspace import dlt_status
from .covariance import covariance_product, point_noise_blocks, propagate
from .dlt import degenerate_message, svd_info
from .noise_level import NoiseLevel, _noise_level_in_frame
from .normalization import Frame, representative, representative_tangent
from .parameterization import to_h33

_HI = jax.lax.Precision.HIGHEST


class Fit(eqx.Module):
    """A single-homography estimate with its first-order uncertainty (a PyTree).

    - `H` (3, 3): the representative (SPEC §1); NaN when `info.status` is not OK (under `jit`).
    - `Xi` (9, 4n): the noise Jacobian `Δh = Ξ e` (eq. 22), masked-out columns 0.
    - `cov` (9, 9): `Ξ Π Ξᵀ` (eq. 23–24) with the noise `Π` of the fit points: from `sigma`,
      `sigmas` or `point_cov` when given, else from σ̂ of eq. 40 (absolute units, px²-scaled).
    - `sigma` (2,): the per-view noise levels (σ1, σ2) used for `cov` (NaN with `point_cov`).
    - `noise_level`: the [`NoiseLevel`][hetero_h.NoiseLevel] of eq. 40 (always computed).
    - `info`: the estimator's diagnostics (`status`, ...).
    - `point_cov` (n, 4, 4): the `Π` used; `frame`: the [`Frame`][hetero_h.normalization.Frame]
      of eq. 12 of the fit points (unpacks as `(c, l), (c', l')`);
      `Hn`, `Xn`: the estimate and its noise Jacobian in that normalised frame (same scale).
    - `n_duplicates`: how many kept matches repeat an earlier kept one exactly (`(x, x')` equal;
      with `dedupe=True` the number dropped). They count twice in the fit and shrink `cov`;
      `noise_level.dof` counts distinct matches only.
    """

    H: Float[Array, "3 3"]
    Xi: Float[Array, "9 4n"]
    cov: Float[Array, "9 9"]
    sigma: Float[Array, " 2"]
    noise_level: NoiseLevel
    info: eqx.Module
    point_cov: Float[Array, "n 4 4"]
    frame: Frame
    Hn: Float[Array, "3 3"]
    Xn: Float[Array, "9 4n"]
    n_duplicates: Int[Array, ""]

    def transfer(self, x: Float[Array, "q 2"], *, inverse: bool = False) -> Float[Array, "q 2"]:
        """`π(H x)` (view 1 → 2), or with `inverse=True` `π(H⁻¹ x)` (view 2 → 1)."""
        x = val.points("x", x, min_points=1)
        fr = self.frame.swapped() if inverse else self.frame
        Hn = self.Hn if not inverse else adjugate(self.Hn)
        return fr.cp + fr.lp * transfer_points(Hn, (x - fr.c) / fr.l)

    def transfer_covariance(
        self, x: Float[Array, "q 2"], *, point_noise: bool = True, inverse: bool = False, point_cov=None
    ) -> Float[Array, "q 2 2"]:
        """Predicted covariance (q, 2, 2) of the transferred held-out points.

        **Arguments:**
        - `x` (q, 2): points of view 1 (view 2 with `inverse=True`), not necessarily fit points.
        - `point_noise`: add the noise of the points `x` themselves, `D Σ Dᵀ`: `True` with Σ the
          fit's noise level of their view (σ1² I, or σ2² I with `inverse=True`), a number for
          Σ = σ² I with that σ (a standard deviation in pixels, never a variance), `False` for
          none; `point_cov` (q, 2, 2) gives Σ per point instead.
        - `inverse`: transfer view 2 → 1 through `H⁻¹` (`Δ(H⁻¹) = −H⁻¹ ΔH H⁻¹`).

        **Returns:** (q, 2, 2) in pixels² of the output view: `(G Ξ) Π (G Ξ)ᵀ (+ D Σ Dᵀ)`,
        formed in the fit's normalised frame (translation-invariant). To predict the residual
        against an observed point, add that point's own covariance.
        """
        x = val.points("x", x, min_points=1)
        fr = self.frame.swapped() if inverse else self.frame
        c, l, lp = fr.c, fr.l, fr.lp  # a translation of the output view adds no variance
        xn = (x - c) / l
        if inverse:
            G, D = inverse_transfer_jacobians(self.Hn, xn)
        else:
            G, D = point_transfer_jacobians(self.Hn, xn)
        n = self.Xn.shape[1] // 4
        GX = jnp.einsum("qak,knc->qanc", G, self.Xn.reshape(9, n, 4), precision=_HI)
        out = lp**2 * propagate(GX, self.point_cov)
        if point_cov is not None:
            S = val.covariance("point_cov", point_cov, (x.shape[0], 2, 2))
        elif point_noise is not False and point_noise is not None:
            if point_noise is True:
                s = self.sigma[1] if inverse else self.sigma[0]
            else:
                s = val.sigma_arg("point_noise", point_noise)
            S = jnp.broadcast_to(s**2 * eye(2, dtype=x.dtype), (x.shape[0], 2, 2))
        else:
            S = None
        if S is not None:
            out = out + (lp / l) ** 2 * jnp.einsum("pac,pcd,pbd->pab", D, S, D, precision=_HI)
        return 0.5 * (out + jnp.swapaxes(out, 1, 2))

    def to_h33(self):
        """`(H / H₃₃, C₃₃)`: the estimate and `cov` in the `H₃₃ = 1` parameterisation."""
        return to_h33(self.H, self.cov)

    def __repr__(self):
        status = getattr(self.info, "status", 0)
        return val.repr_fields("Fit", sigma=self.sigma[..., 1], n=jnp.asarray(self.Xi.shape[-1] // 4),
                     status=status) + f"\n  H = {jnp.asarray(self.H).tolist()!r}"


#: low bits of the sort key of `_sorted_repeats` that carry the row index (float64 route: n < 2^20)
_DUP_INDEX_BITS = 20


def _duplicate_count(x, xp, mask):
    """The number of kept matches that repeat an earlier kept match exactly (`Fit.n_duplicates`):
    [`_sorted_repeats`][] counted, with no scatter back to the points. Which matches are the
    copies is found on the host, where it is needed ([`_duplicates_host`][]: eager messages and
    `dedupe=True`)."""
    return jnp.sum(_sorted_repeats(x, xp, mask)[1]).astype(jnp.int32)


def _first_copies(x, xp, mask):
    """(n,) int: for each kept match the index of its first exact copy (itself unless it
    repeats an earlier kept match; itself for a dropped one), from [`_sorted_repeats`][]."""
    order, same = _sorted_repeats(x, xp, mask)
    n = x.shape[0]
    idx = jnp.arange(n, dtype=jnp.int32)
    same = jnp.concatenate([jnp.zeros(1, bool), same])
    lead = jax.lax.cummax(jnp.where(same, 0, idx))  # per sorted row, the first row of its run
    return jnp.zeros(n, jnp.int32).at[order].set(order[lead])


def _sorted_repeats(x, xp, mask):
    """`(order, same)`: the kept matches sorted so that exact copies are neighbours in index
    order (the dropped ones last), and (n − 1,) whether each sorted row equals the one before
    (both kept). In-graph: one sort of a scalar key (a fixed projection of `(x, x')`; copies
    have equal keys and stay in index order), then a comparison of the full rows of neighbours,
    so keys that collide without the rows being equal flag nothing. In float64 the key is an
    unsigned integer: the projection's bit pattern less its lowest 20 bits, with the row index in
    them, so one plain integer sort orders the copies by index (~4× faster than a stable argsort
    of a float key under `vmap`, which XLA's CPU sort runs with a NaN-aware comparator; a
    distinct row whose projection agrees to 2⁻³² relative and whose index falls between two
    copies can hide the later copy: a missed flag, never a false one). Float32, or n ≥ 2²⁰: the
    stable argsort of the float key. (Either is ~2.4× cheaper under `vmap` than a lexicographic
    sort of the four coordinates.)"""
    n = x.shape[0]
    keep = jnp.ones(n, bool) if mask is None else mask
    z = jnp.concatenate([x, xp], 1) + 0.0  # -0.0 -> +0.0
    w = jnp.asarray([1.0, 0.7548776662466927, 0.5698402909980532, 0.4301597090019468], z.dtype)
    p = jnp.matmul(z, w, precision=_HI)
    if p.dtype == jnp.float64 and n < 2**_DUP_INDEX_BITS:
        u, b = jnp.uint64, _DUP_INDEX_BITS
        hi = jax.lax.shift_right_logical(jax.lax.bitcast_convert_type(p, u), u(b))
        hi = jnp.where(keep, hi, u(2 ** (64 - b) - 1))  # dropped rows: one group at the end
        key = jnp.sort(jax.lax.shift_left(hi, u(b)) | jnp.arange(n, dtype=u))
        order = (key & u(2**b - 1)).astype(jnp.int32)
    else:
        order = jnp.argsort(jnp.where(keep, p, jnp.inf), stable=True).astype(jnp.int32)
    zs, ks = z[order], keep[order]
    return order, jnp.all(zs[1:] == zs[:-1], axis=1) & ks[1:] & ks[:-1]


def _normalized_dlt_method(x, xp, *, mask, rows=2, exact=False, **_):
    """`(H, Xi, info, (frame, Hn, Xn))` of the normalised DLT, natively in its frame."""
    nj = normalized_frame_jacobian(x, xp, rows, exact, mask, with_t_terms=not skip_t(rows, exact, False))
    Xi = nj.pixel(nj.total)
    H = representative(nj.frame.to_pixels(nj.Ht))
    return H, Xi, nj.info, (nj.frame, nj.Ht, nj.total.reshape(9, -1))


def _dlt_method(x, xp, *, mask, rows=2, exact=False, **_):
    v9, Xr, s = null_vector_jacobian(x, xp, rows, exact, mask)
    s = jax.lax.stop_gradient(s)
    Hn = jax.lax.stop_gradient(Frame.of(x, xp, mask).to_normalized(v9.reshape(3, 3)))
    info = svd_info(dlt_status(x, xp, s, Hn, mask), s)
    return representative(v9.reshape(3, 3)), representative_tangent(v9, Xr).reshape(9, -1), info, None


#: the `hh.fit` entries of the estimators implemented here (the registry, `hetero_h.estimators`,
#: lists every method)
FIT_METHODS = {"normalized_dlt": _normalized_dlt_method, "dlt": _dlt_method}


def methods() -> dict:
    """The estimators `fit` knows (the registry [`hetero_h.estimators`][], those whose module
    imports): name → `fn(x, xp, *, mask, ...) -> (H, Xi, info[, frame])`."""
    table = {}
    for name, est in estimators.SINGLE_PLANE.items():
        try:
            table[name] = est.fit_method()
        except ImportError:
            continue
    return table


def _duplicates_host(x, xp, mask):
    """[`_duplicates`][] on the host (NumPy), with the index of each match's first copy:
    `(dup, first)`."""
    z = np.concatenate([np.asarray(x), np.asarray(xp)], 1) + 0.0
    n = z.shape[0]
    kept = np.arange(n) if mask is None else np.flatnonzero(np.asarray(mask))
    first = np.arange(n)
    zk = z[kept]
    order = np.lexsort(zk.T[::-1])  # stable: equal rows stay in index order, the first copy leads
    s = zk[order]
    new = np.r_[True, np.any(s[1:] != s[:-1], axis=1)] if len(s) else np.zeros(0, bool)
    lead = order[np.flatnonzero(new)][np.cumsum(new) - 1]  # per sorted row, its group's first copy
    first[kept[order]] = kept[lead]
    return first != np.arange(n), first


def _fit_checks(x, xp, *, sigma=None, sigmas=None, point_cov=None, mask=None, view_ratio=1.0, dedupe=False,
                **options):
    """The host checks of [`fit`][] (the value checks its body skips under tracing)."""
    x, xp = val.point_pair(x, xp, min_points=5, mask=mask, host=True)
    val.positive_host("view_ratio", view_ratio)
    if sigma is not None or sigmas is not None or point_cov is not None:
        point_noise_blocks(x.shape[0], x.dtype, sigma, sigmas, point_cov)
    if not dedupe:  # (dedupe=True runs eagerly: its mask depends on the values)
        dup, first = _duplicates_host(x, xp, mask)
        n_kept = x.shape[0] if mask is None else int(np.sum(np.asarray(mask)))
        _check_distinct(dup, first, n_kept - int(dup.sum()), n_kept, warn=True, stacklevel=5)


def unpadded(f: "Fit", n: int) -> "Fit":
    """The [`Fit`][] `f` of a padded call (masked-out rows after the first `n`) cut to `n` points."""
    return cut_leaves(f, n, _fit_point_leaves)


def _fit_point_leaves(path):
    """The cut of a [`Fit`][]'s per-point leaf at key `path` ([`cut_leaves`][]), `None` for others."""
    name = getattr(path[-1], "name", None) if len(path) == 1 else None
    return _last_points if name in ("Xi", "Xn") else _first_points if name == "point_cov" else None


def _first_points(a, n):
    return a[:n]


def _fit_report(out: "Fit", x, xp, *, method="normalized_dlt", throw=None, **_):
    """The eager statement of a compiled [`fit`][] whose iterative estimator stopped without
    converging (`MAX_STEPS`, `NONFINITE_RESULT`): that estimator's `RuntimeWarning`, pointing at
    the caller, and the compiled result (NaN estimate, the status), as the op-by-op route gives.
    `None` for other statuses: the eager route raises their messages in order."""
    entry = estimators.get(method).fit_method()
    if not hasattr(entry, "report") or int(out.info.status) not in (val.Status.MAX_STEPS,
                                                                     val.Status.NONFINITE_RESULT):
        return None
    entry.report(out.info, val.throw_arg(throw), stacklevel=4)  # the caller of the wrapper
    return out


@compiled_when_eager(checks=_fit_checks, unpad=unpadded, per_point=("point_cov",), report=_fit_report)
def fit(
    x: Float[Array, "n 2"],
    xp: Float[Array, "n 2"],
    *,
    method: str = "normalized_dlt",
    sigma=None,
    sigmas=None,
    point_cov=None,
    mask=None,
    view_ratio=1.0,
    dedupe: bool = False,
    throw: bool | None = None,
    **options,
) -> Fit:
    """Estimate `H` with its first-order covariance, noise level and status, in one call.

    **Arguments:**
    - `x`, `xp`: (n, 2) matches, n ≥ 5 (σ̂ needs a residual), `xp ~ H x`.
    - `method`: a single-plane estimator (module docstring; [`methods`][]); joint and robust
      estimators return their own results, built from `Fit`s.
    - at most one of `sigma` (σ in pixels, a number or a `NoiseLevel`), `sigmas` (σ1, σ2) or
      `point_cov` (n, 4, 4): the noise of the fit points. With none, σ̂ of eq. 40.
    - `mask`: optional (n,) bool of the points used (padded point sets under `vmap`).
    - `view_ratio`: λ = σ1/σ2 assumed for σ̂ (eq. 40) when no noise is given.
    - `dedupe`: `True` drops exact duplicate matches (a repeat of an earlier `(x, x')`) before
      fitting, by masking them out (eager calls only; under `jit` pass a `mask`). With `False`
      they are kept, counted in `Fit.n_duplicates`, and an eager call warns: each copy counts
      as an independent measurement and shrinks `cov` (by √2 in s.d. for a list given twice).
      Fewer than 5 distinct matches: `DEGENERATE` (eagerly a `ValueError` naming the copies).
    - `throw`: what a status other than OK does ([`hetero_h.status`][]): `None` (default) an
      eager call raises on bad or degenerate input (and warns for MAX_STEPS), a traced one
      returns NaN; `True` raises for every non-OK status, also under `jit`/`vmap`
      (`equinox.error_if`); `False` never raises for a value (eagerly too): NaN fields and
      `info.status` (but `dedupe=True` runs op by op, where bad input still raises).
    - `options`: passed to the estimator (`rows`, `exact` for the DLTs; solver settings for the
      iterative ones); for the optimal estimators the noise arguments are passed on too.

    **Returns:** a [`Fit`][]. Eager calls raise on bad or degenerate input, as the estimator
    does (`throw`); under `jit` the fields are NaN and `info.status` says why.
    """
    est = estimators.get(method)  # the registry; the module is imported on demand
    throw = val.throw_arg(throw)
    val.point_pair(x, xp, min_points=5, mask=mask)  # first: σ̂ needs 5 points, not the DLT's 4
    x, xp, rows, mask = checked_points(x, xp, options.get("rows", 2), mask)
    n = x.shape[0]
    n_dup, mask0 = _duplicate_count(x, xp, mask), mask
    n_kept = n if mask is None else jnp.sum(mask)
    n_distinct = n_kept - n_dup
    if dedupe:
        if not val.is_concrete(x, xp, mask):
            raise ValueError("dedupe=True needs concrete inputs (an eager call); under jit, pass a "
                             "mask that excludes the duplicates")
        mask = (jnp.ones(n, bool) if mask is None else mask) & ~jnp.asarray(_duplicates_host(x, xp, mask)[0])
    eager_raise = throw is not False
    if eager_raise and val.is_concrete(n_dup):  # first: fewer than 5 distinct is said as such
        _check_distinct(*_duplicates_host(x, xp, mask0), int(n_distinct), int(n_kept), warn=not dedupe)
    if est.noise_model:
        out = est.fit_method()(x, xp, mask=mask, sigma=sigma, sigmas=sigmas, point_cov=point_cov, throw=throw,
                               **options)
    else:
        out = est.fit_method()(x, xp, mask=mask, **{**options, "rows": rows})
    H, Xi, info = out[:3]
    extra = out[3] if len(out) > 3 else None
    if mask is not None:  # masked-out columns exactly 0
        Xi = (Xi.reshape(9, n, 4) * mask.astype(Xi.dtype)[None, :, None]).reshape(9, -1)
    if (eager_raise and val.is_concrete(info.status) and int(info.status) == val.Status.DEGENERATE
            and hasattr(info, "singular_values")):
        raise ValueError(degenerate_message(info, x, xp, mask, normalized=method != "dlt"))
    info = eqx.tree_at(lambda i: i.status, info,
                       jnp.where((n_distinct < 5) & (info.status == val.Status.OK), val.Status.DEGENERATE,
                                 info.status).astype(jnp.asarray(info.status).dtype))
    if extra is None:
        frame = Frame.of(x, xp, mask)
        Hn, Xn = frame.to_normalized(H), frame.xi_to_normalized(Xi)
    else:
        frame, Hn, Xn = extra
    w = jnp.ones(n, x.dtype) if mask is None else mask.astype(x.dtype)
    lam = val.positive("view_ratio", view_ratio).astype(x.dtype)
    nl = _noise_level_in_frame(x, xp, w, frame, Hn, Xn, lam, info.status, getattr(info, "sv_ratio", jnp.nan))
    nl = eqx.tree_at(lambda v: v.dof, nl, (2 * n_distinct - 8).astype(jnp.asarray(nl.dof).dtype))
    if sigma is None and sigmas is None and point_cov is None:
        sig = jnp.stack([nl.sigma1, nl.sigma2])
        Pi = view_noise_blocks(n, x.dtype, sig)  # NaN when the fit failed: not an argument to check
    else:
        Pi = point_noise_blocks(n, x.dtype, sigma, sigmas, point_cov)
        sig = (
            jnp.full((2,), jnp.nan, x.dtype)
            if point_cov is not None
            else jnp.sqrt(jnp.stack([Pi[0, 0, 0], Pi[0, 2, 2]]))
        )
    ok = info.status == val.Status.OK
    H = val.error_if_not_ok(jnp.where(ok, H, jnp.nan), info.status, throw, "fit")
    if throw and val.is_concrete(info.status) and int(info.status) != val.Status.OK:
        st = val.Status(int(info.status))
        raise (RuntimeError if st in (val.Status.MAX_STEPS, val.Status.NONFINITE_RESULT) else ValueError)(
            f"fit(method={method!r}): status {st.name} ({val.MEANING[st]}); throw=False returns NaN and the status")
    cov = covariance_product(Xi, Pi)
    return Fit(H, Xi, cov, sig, nl, info, Pi, frame, Hn, Xn, n_dup)


def _check_distinct(dup, first, n_distinct, n_kept, warn, stacklevel=3):
    """Eager: fewer than 5 distinct matches raise (naming the copies); duplicates warn."""
    if not dup.any():
        return
    pairs = ", ".join(f"index {i} (copy of {first[i]})" for i in np.flatnonzero(dup)[:10])
    more = "" if dup.sum() <= 10 else f" and {int(dup.sum()) - 10} more"
    if n_distinct < 5:
        raise ValueError(f"x, xp hold {n_distinct} distinct matches ({n_kept} given; duplicated: {pairs}{more}); "
                         f"at least 5 distinct are needed (σ̂ needs a residual); remove the copies or add matches")
    if warn:
        warnings.warn(f"{int(dup.sum())} of the {n_kept} matches are exact duplicates of others ({pairs}{more}); each "
                      f"copy counts as an independent measurement and shrinks the covariance: pass "
                      f"dedupe=True, or remove them", UserWarning, stacklevel=stacklevel)


__all__ = ["FIT_METHODS", "Fit", "fit", "methods"]
