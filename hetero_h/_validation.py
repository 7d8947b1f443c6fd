"""One validation layer for every public function.

**Policy** (also in the README, "Errors and status"):

- *Structure* (shapes, dtypes, counts) is static in JAX, so it is checked at trace time, eagerly
  and under `jit` alike: `TypeError` for a wrong dtype, `ValueError` for a wrong shape or count.
- *Values* (finiteness, degeneracy, symmetry, positive semi-definiteness, σ > 0) are checked only
  when the call is eager (the inputs are concrete arrays): `ValueError` naming the argument.
- Under `jit` / `vmap` / autodiff the values are tracers and cannot raise. Estimators then return
  **NaN** for an instance whose input is non-finite or degenerate, and report the reason in a
  [`Status`][] code (`return_info=True`); iterative solvers do the same with
  `Status.MAX_STEPS`. Nothing returns a silent wrong number.
"""

import warnings

import jax
import jax.numpy as jnp
import numpy as np

from ._linalg import eye
from .status import MEANING as MEANING  # the public home: hetero_h.status
from .status import Status as Status

__all__ = ["Status"]


def solver_status(result):
    """The [`Status`][] of an optimistix solve's `result` (int32): `OK` when successful,
    `MAX_STEPS` when the step bound was hit, `NONFINITE_RESULT` otherwise."""
    import optimistix as optx

    return jnp.where(
        result == optx.RESULTS.successful, Status.OK,
        jnp.where(result == optx.RESULTS.nonlinear_max_steps_reached, Status.MAX_STEPS, Status.NONFINITE_RESULT),
    ).astype(jnp.int32)


def throw_arg(throw):
    """`throw=` of the single-plane estimators: `None` (default), `True` or `False` (status.py)."""
    if throw is not None and not isinstance(throw, bool):
        raise TypeError(f"throw must be True, False or None, got {throw!r}")
    return throw


def solver_failure(status: int, throw, message: str, stacklevel: int = 3) -> None:
    """Eager `MAX_STEPS` / `NONFINITE_RESULT` (`message` says what happened): `RuntimeError`
    with `throw=True`, `RuntimeWarning` with the default `None`, nothing with `False`."""
    if status not in (Status.MAX_STEPS, Status.NONFINITE_RESULT) or throw is False:
        return
    if throw:
        raise RuntimeError(f"{message} (status {Status(status).name}; throw=False returns NaN and the status)")
    warnings.warn(message, RuntimeWarning, stacklevel=stacklevel + 1)


def error_if_not_ok(value, status, throw, name: str):
    """`value`, through `equinox.error_if(status != OK)` when `throw=True` and `status` is traced
    (under `jit`/`vmap`: the run raises, for any instance whose status is not OK)."""
    if throw is not True or is_concrete(status):
        return value
    import equinox as eqx

    return eqx.error_if(value, status != Status.OK,
                        f"{name}: the status is not OK (NONFINITE_INPUT, DEGENERATE, MAX_STEPS, "
                        "NONFINITE_RESULT or NO_CONSENSUS: hetero_h.status.MEANING); throw=False returns NaN and the status")


def repr_fields(name, **fields) -> str:
    """`Name(a=0.531, b=…)` for scalar fields (arrays under `vmap` print their shape)."""
    out = []
    for k, v in fields.items():
        try:
            a = np.asarray(v)
        except Exception:  # noqa: BLE001 - tracers
            out.append(f"{k}=<traced>")
            continue
        if a.ndim:
            out.append(f"{k}=<{a.dtype}{list(a.shape)}>")
        elif k == "status":
            out.append(f"{k}={Status(int(a)).name}")
        elif np.issubdtype(a.dtype, np.integer):
            out.append(f"{k}={int(a)}")
        else:
            out.append(f"{k}={float(a):.4g}")
    return f"{name}({', '.join(out)})"


def is_concrete(*xs) -> bool:
    """True when no argument is a JAX tracer, i.e. value checks can run eagerly."""
    return not any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(xs))


def degeneracy_tol(dtype) -> float:
    """Relative tolerance below which a singular value counts as zero for `dtype`."""
    return float(1e3 * jnp.finfo(dtype).eps)


def _dtype_of(x):
    return x.dtype if hasattr(x, "dtype") else np.asarray(x).dtype


_WARNED_X64 = []


def _warn_x64_off(name, dtype) -> None:
    """Warn once when float64 NumPy input is about to be computed in float32 (x64 off)."""
    if dtype == np.float64 and not jax.config.jax_enable_x64 and not _WARNED_X64:
        _WARNED_X64.append(True)
        warnings.warn(
            f"{name} is float64 but jax_enable_x64 is off, so hetero_h computes in float32; call "
            'jax.config.update("jax_enable_x64", True) at the start of your program for float64',
            UserWarning,
            stacklevel=4,
        )


def float_array(name: str, x, host: bool = False) -> jax.Array:
    """`x` as a floating-point JAX array (`host=True`: a NumPy array, for checks on the host that
    need no device copy); `TypeError` for any other dtype or type."""
    if isinstance(x, (str, bytes)) or x is None:
        raise TypeError(f"{name} must be a floating-point array, got {type(x).__name__}")
    try:
        dtype = _dtype_of(x)
    except Exception as err:  # noqa: BLE001 - anything that is not array-like
        raise TypeError(f"{name} must be a floating-point array, got {type(x).__name__}") from err
    if not jnp.issubdtype(dtype, jnp.floating):
        raise TypeError(
            f"{name} must have a floating-point dtype, got {dtype}; "
            f"convert it first, e.g. {name}.astype(float)"
        )
    if jnp.finfo(dtype).bits < 32:
        # float16 / bfloat16: no LAPACK kernels, and every tolerance here would be ~1.
        raise TypeError(f"{name} must be float32 or float64, got {dtype}")
    _warn_x64_off(name, dtype)
    return np.asarray(x) if host else jnp.asarray(x)


def check_finite(name: str, x) -> None:
    """Eager only: `ValueError` if `x` holds NaN or Inf."""
    if is_concrete(x):
        bad = ~np.isfinite(np.asarray(x))
        if bad.any():
            idx = np.argwhere(bad)[0].tolist()
            raise ValueError(
                f"{name} contains NaN or Inf ({int(bad.sum())} entries, first at index {idx}); "
                f"remove or repair those points"
            )


def points(name: str, x, *, min_points: int | None = None, check: bool = True, host: bool = False) -> jax.Array:
    """Validate an `(n, 2)` array of pixel coordinates (`check=False`: structure only;
    `host=True`: returned as a NumPy array)."""
    x = float_array(name, x, host)
    if x.ndim != 2 or x.shape[1] != 2:
        raise ValueError(f"{name} must have shape (n, 2), got {tuple(x.shape)}{_shape_hint(name, x.shape)}")
    if min_points is not None and x.shape[0] < min_points:
        raise ValueError(
            f"{name} has {x.shape[0]} points; at least {min_points} are needed"
        )
    if check:
        check_finite(name, x)
    return x


def _shape_hint(name, shape) -> str:
    """A fix for the usual wrong layouts of point arrays."""
    if len(shape) == 3 and shape[1:] == (1, 2):
        return f" (OpenCV's layout: use {name}.reshape(-1, 2))"
    if len(shape) == 2 and shape[0] == 2 and shape[1] != 2:
        return f" (did you mean {name}.T?)"
    if len(shape) == 2 and shape[1] == 3:
        return f" (homogeneous rows? divide by the last column and drop it: {name}[:, :2] / {name}[:, 2:])"
    if len(shape) == 3:
        return " (a single instance; batch with jax.vmap)"
    return ""


def mask_arg(mask, n: int, name: str = "mask", host: bool = False):
    """Validate an optional `(n,)` bool mask of the points to use (`None`: all points);
    `host=True` (concrete input): a NumPy array, no device op."""
    if mask is None:
        return None
    dtype = _dtype_of(mask)
    if dtype != np.bool_:
        raise TypeError(f"{name} must be a bool array of shape ({n},), got dtype {dtype}; use x_valid.astype(bool)")
    mask = np.asarray(mask) if host else jnp.asarray(mask)
    if mask.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},) (one flag per point), got {tuple(mask.shape)}")
    return mask


def kept(x, mask):
    """Eager helper: the rows of `x` that `mask` keeps (all rows for `mask=None`)."""
    return x if mask is None else np.asarray(x)[np.asarray(mask)]


def masked_blocks(C, mask):
    """`C` (..., k, k) with the slots that `mask` (the leading dims of `C`) drops replaced by the
    identity, so that masked blocks (NaN padding included) are ignored by every check and result.
    Anything that does not fit (no mask, non-float, wrong shape) is returned as it is, for the
    caller's own validation to report."""
    if C is None or mask is None or isinstance(C, (str, bytes)):
        return C
    try:
        dtype = _dtype_of(C)
    except Exception:  # noqa: BLE001 - not array-like: the caller's check reports it
        return C
    if not jnp.issubdtype(dtype, jnp.floating):
        return C
    C, mask = jnp.asarray(C), jnp.asarray(mask)
    if C.ndim != mask.ndim + 2 or C.shape[:mask.ndim] != mask.shape or C.shape[-1] != C.shape[-2]:
        return C
    return jnp.where(mask[..., None, None], C, eye(C.shape[-1], dtype=C.dtype))


def _centred_singular_values(x):
    xn = np.asarray(x, dtype=np.float64)
    s = np.linalg.svd(xn - xn.mean(axis=0), compute_uv=False)
    scale = max(1.0, float(np.abs(xn).max()))
    return s, scale, degeneracy_tol(_dtype_of(x))


def _check_spread(name: str, x, lines: bool) -> None:
    if not is_concrete(x):
        return
    s, scale, tol = _centred_singular_values(x)
    if s[0] <= tol * scale * np.sqrt(x.shape[0]):
        raise ValueError(f"{name}: all points coincide; a homography needs points in general position")
    if lines and s[1] <= tol * s[0]:
        raise ValueError(
            f"{name}: all points are collinear; a homography needs at least 4 points, "
            f"no 3 of them collinear"
        )


def check_not_coincident(name: str, x) -> None:
    """Eager only: `ValueError` if all points of `x` coincide (a single point included)."""
    _check_spread(name, x, lines=False)


def check_not_collinear(name: str, x) -> None:
    """Eager only: `ValueError` if the points of `x` are coincident or all on one line (one SVD
    of the centred points)."""
    _check_spread(name, x, lines=True)


def point_pair(
    x, xp, *, min_points: int = 4, names=("x", "xp"), general_position: bool = True, mask=None,
    host: bool = False,
) -> tuple[jax.Array, jax.Array]:
    """Validate a correspondence set: two `(n, 2)` float arrays, same `n ≥ min_points`,
    finite, and (eager, unless `general_position=False`, e.g. for evaluating errors) not
    collinear or coincident. With a concrete `mask` ((n,) bool) the count, finiteness and
    position checks apply to the kept points only (masked-out rows may hold any padding).
    `host=True` (concrete input, checks on the host): NumPy arrays are returned."""
    if mask is None:
        x = points(names[0], x, min_points=min_points, host=host)
        xp = points(names[1], xp, min_points=min_points, host=host)
    else:
        x = points(names[0], x, min_points=None, check=False, host=host)
        xp = points(names[1], xp, min_points=None, check=False, host=host)
    if x.shape[0] != xp.shape[0]:
        raise ValueError(
            f"{names[0]} and {names[1]} must hold the same number of points, "
            f"got {x.shape[0]} and {xp.shape[0]}"
        )
    if mask is not None:
        mask = mask_arg(mask, x.shape[0], host=host)
        if not is_concrete(mask, x, xp):  # a constant mask with traced points: structure only
            return x, xp
        if int(np.sum(np.asarray(mask))) < min_points:
            raise ValueError(
                f"mask keeps {int(np.sum(np.asarray(mask)))} points; at least {min_points} are needed"
            )
        xk, xpk = kept(x, mask), kept(xp, mask)
        check_finite(names[0], xk)
        check_finite(names[1], xpk)
    else:
        xk, xpk = x, xp
    if general_position:
        check_not_collinear(names[0], xk)
        check_not_collinear(names[1], xpk)
    return x, xp


def solver_arg(solver) -> str:
    """The normalised-DLT solver: "moments" (default) or "svd"."""
    if solver not in ("moments", "svd"):
        raise ValueError(f"solver must be 'moments' or 'svd', got {solver!r}")
    return solver


def rows_arg(rows) -> int:
    """The DLT row count: 2 (default) or 3 (eq. 10)."""
    if isinstance(rows, bool) or rows not in (2, 3):
        raise ValueError(f"rows must be 2 or 3, got {rows!r}")
    return int(rows)


def homography(name: str, H) -> jax.Array:
    """Validate a `(3, 3)` float homography (finite when eager)."""
    H = float_array(name, H)
    if H.shape != (3, 3):
        raise ValueError(f"{name} must have shape (3, 3), got {tuple(H.shape)}")
    check_finite(name, H)
    return H


def homography_rep(name: str, H) -> jax.Array:
    """Validate a homography given at any non-zero scale and sign (OpenCV's `H₃₃ = 1`, `−H`)
    and return its representative (SPEC §1), so that every function taking `H` gives the same
    answer for `H` and `λH`."""
    from .normalization import representative

    H = homography(name, H)
    if is_concrete(H) and not np.any(np.asarray(H)):
        raise ValueError(f"{name} is the zero matrix, not a homography")
    return representative(H)


def consistency_tol(dtype) -> float:
    """Relative tolerance for `‖C h‖ ≤ tol ‖C‖` (a covariance of the representative `h`)."""
    return float(10.0 * np.sqrt(jnp.finfo(dtype).eps))


def check_cov_of(name_c: str, C, h, name_h: str = "H") -> None:
    """Eager only: `ValueError` unless `C` (9, 9) is a covariance of the representative `h`
    (its null vector), i.e. `‖C h‖ ≤ tol ‖C‖` with `h` unit."""
    if not is_concrete(C, h):
        return
    Cn, hn = np.asarray(C, np.float64), np.asarray(h, np.float64).reshape(9)
    hn = hn / np.linalg.norm(hn)
    nC = np.linalg.norm(Cn)
    if nC == 0:
        return
    r = np.linalg.norm(Cn @ hn) / nC
    if r > consistency_tol(_dtype_of(C)):
        e9 = np.zeros(9)
        e9[8] = 1.0
        h33 = np.linalg.norm(Cn @ e9) <= consistency_tol(_dtype_of(C)) * nC
        how = (
            f"{name_c} looks like a covariance in the H33 = 1 parameterisation: convert it with "
            f"hetero_h.from_h33({name_h}, {name_c})"
            if h33
            else f"compute {name_c} at this {name_h} (e.g. from its noise Jacobian), or map it with "
            "hetero_h.from_h33 if it belongs to H / H[2, 2]"
        )
        raise ValueError(
            f"{name_c} is not a covariance of {name_h}'s representative (‖{name_c} h‖/‖{name_c}‖ = "
            f"{r:.2e} for h = {name_h}/‖{name_h}‖_F, det > 0; SPEC §1): {how}"
        )


def check_jacobian_of(name: str, Xi, h, name_h: str = "H") -> None:
    """Eager only: `ValueError` unless the noise Jacobian `Xi` (9, k) is one of the
    representative `h` (every column ⟂ h: `‖hᵀ Xi‖ ≤ tol ‖Xi‖`)."""
    if not is_concrete(Xi, h):
        return
    Xn, hn = np.asarray(Xi, np.float64), np.asarray(h, np.float64).reshape(9)
    nX = np.linalg.norm(Xn)
    r = np.linalg.norm(hn @ Xn) / (np.linalg.norm(hn) * nX) if nX > 0 else 0.0
    if r > consistency_tol(_dtype_of(Xi)):
        raise ValueError(
            f"{name} is not a noise Jacobian of {name_h}'s representative (‖hᵀ {name}‖/‖{name}‖ = "
            f"{r:.2e}; SPEC §1: Δh must be ⟂ h = {name_h}/‖{name_h}‖_F): compute it at this "
            f"{name_h} with the estimator's noise-Jacobian function"
        )


def positive(name: str, v, *, shape=()) -> jax.Array:
    """Validate a positive scalar (or array of given shape), e.g. a noise level σ."""
    v = float_array(name, v) if hasattr(v, "dtype") else jnp.asarray(float(_scalar(name, v)))
    if v.shape != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {tuple(v.shape)}")
    if is_concrete(v):
        vn = np.asarray(v)
        if not np.all(np.isfinite(vn)) or np.any(vn <= 0):
            raise ValueError(f"{name} must be finite and > 0, got {vn.tolist()}")
    return v


def positive_host(name: str, v) -> None:
    """[`positive`][] for a host check (eager entry points): a Python number is checked without
    creating a device array; anything else goes through `positive`."""
    if hasattr(v, "dtype"):
        positive(name, v)
        return
    x = float(_scalar(name, v))
    if not (np.isfinite(x) and x > 0):
        raise ValueError(f"{name} must be finite and > 0, got {x}")


def sigma_arg(name: str, v, *, shape=()):
    """A noise level σ (standard deviation in pixels, never a variance): a positive number or
    array, or a `NoiseLevel` (its `.sigma` for a scalar, `(sigma1, sigma2)` for `shape=(2,)`)."""
    if hasattr(v, "sigma1") and hasattr(v, "sigma2"):
        v = jnp.stack([v.sigma1, v.sigma2]) if tuple(shape) == (2,) else v.sigma
    return positive(name, v, shape=shape)


def _scalar(name, v):
    if isinstance(v, bool) or not isinstance(v, (int, float, np.number)):
        hint = "; a NoiseLevel's value is its .sigma" if hasattr(v, "sigma") else ""
        raise TypeError(f"{name} must be a real number, got {type(v).__name__}{hint}")
    return v


def covariance(name: str, C, shape: tuple[int, ...]) -> jax.Array:
    """Validate a (stack of) covariance matrices: shape, symmetric, positive semi-definite (eager).

    Symmetry is judged to `sqrt(eps)` of the largest entry, so covariances computed as products
    (`G C Gᵀ`) pass despite rounding; the symmetric part `(C + Cᵀ)/2` is returned."""
    C = float_array(name, C)
    if C.shape != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {tuple(C.shape)}")
    check_finite(name, C)
    if is_concrete(C):
        Cn = np.asarray(C, dtype=np.float64)
        scale = max(np.abs(Cn).max(), np.finfo(np.float64).tiny)
        tol = degeneracy_tol(_dtype_of(C)) * scale
        sym_tol = float(np.sqrt(jnp.finfo(_dtype_of(C)).eps)) * scale
        if not np.allclose(Cn, np.swapaxes(Cn, -1, -2), rtol=0, atol=sym_tol):
            raise ValueError(f"{name} must be symmetric")
        w = np.linalg.eigvalsh(Cn)
        if np.any(w < -tol):
            raise ValueError(
                f"{name} must be positive semi-definite; smallest eigenvalue {w.min():.3g}"
            )
    return 0.5 * (C + jnp.swapaxes(C, -1, -2))


def max_steps_arg(max_steps) -> int:
    """An iteration bound: a positive Python int (static)."""
    if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
        raise ValueError(f"max_steps must be a positive integer, got {max_steps!r}")
    return int(max_steps)


def _where(route):
    return f" (route {route!r})" if route else ""


def _plane_pair(i, x, xp, min_points, where):
    try:
        return point_pair(x, xp, min_points=min_points, names=(f"planes[{i}] x", f"planes[{i}] xp"))
    except (ValueError, TypeError) as err:
        raise type(err)(f"{err}{where}") from None


def planes(planes, *, min_points: int = 4, min_planes: int = 1, route: str | None = None):
    """Validate a set of planes, each a correspondence set, and return the padded form.

    `planes` is a sequence of `(x, xp)` pairs (each `(n_i, 2)`, n_i may differ) or the padded
    form `(x, xp, mask)`, `x`, `xp` (m, n_max, 2), `mask` (m, n_max) bool. Errors name the plane
    index (`planes[i]`) and, if given, the route. Returns `(x, xp, mask)` padded, with the
    masked-out entries set to 0 (so that NaN padding cannot leak through `0 * NaN`)."""
    where = _where(route)
    if isinstance(planes, (str, bytes)) or not isinstance(planes, (list, tuple)):
        raise TypeError(
            f"planes must be a sequence of (x, xp) pairs or a tuple (x, xp, mask), "
            f"got {type(planes).__name__}{where}"
        )
    padded = (
        len(planes) == 3
        and all(hasattr(p, "ndim") for p in planes)
        and getattr(planes[0], "ndim", 0) == 3
    )
    if padded:
        x = float_array("planes x", planes[0])
        xp = float_array("planes xp", planes[1])
        mask = jnp.asarray(planes[2])
        if x.ndim != 3 or x.shape[2] != 2 or xp.shape != x.shape:
            raise ValueError(
                f"padded planes: x and xp must both have shape (m, n_max, 2), got "
                f"{tuple(x.shape)} and {tuple(xp.shape)}{where}"
            )
        if mask.shape != x.shape[:2]:
            raise ValueError(f"padded planes: mask must have shape {tuple(x.shape[:2])}, got {tuple(mask.shape)}{where}")
        if mask.dtype != jnp.bool_:
            raise TypeError(f"padded planes: mask must be boolean, got {mask.dtype}{where}")
        if x.shape[1] < min_points:
            raise ValueError(f"padded planes: n_max = {x.shape[1]} < {min_points} points per plane{where}")
        m = x.shape[0]
        if is_concrete(x, xp, mask):
            mn, xn, xpn = np.asarray(mask), np.asarray(x), np.asarray(xp)
            for i in range(m):
                k = int(mn[i].sum())
                if k < min_points:
                    raise ValueError(f"planes[{i}] has {k} points; at least {min_points} are needed{where}")
                _plane_pair(i, xn[i][mn[i]], xpn[i][mn[i]], min_points, where)
    else:
        pairs = []
        for i, p in enumerate(planes):
            if not isinstance(p, (list, tuple)) or len(p) != 2:
                raise TypeError(f"planes[{i}] must be a pair (x, xp){where}")
            pairs.append(_plane_pair(i, p[0], p[1], min_points, where))
        m = len(pairs)
        if m == 0:
            raise ValueError(f"planes is empty{where}")
        n_max = max(a.shape[0] for a, _ in pairs)
        dtype = jnp.result_type(*[a for pr in pairs for a in pr])
        pad = lambda a: jnp.concatenate([a.astype(dtype), jnp.zeros((n_max - a.shape[0], 2), dtype)])  # noqa: E731
        x = jnp.stack([pad(a) for a, _ in pairs])
        xp = jnp.stack([pad(b) for _, b in pairs])
        mask = jnp.asarray(np.arange(n_max)[None, :] < np.array([a.shape[0] for a, _ in pairs])[:, None])
    if m < min_planes:
        raise ValueError(f"{m} plane(s) given; at least {min_planes} are needed{where}")
    z = jnp.zeros((), x.dtype)
    return jnp.where(mask[..., None], x, z), jnp.where(mask[..., None], xp, z), mask


def homographies(name: str, Hs, *, min_planes: int = 1, route: str | None = None) -> jax.Array:
    """Validate a stack `(m, 3, 3)` of homographies, m ≥ `min_planes` (finite when eager)."""
    Hs = float_array(name, Hs)
    if Hs.ndim != 3 or Hs.shape[1:] != (3, 3):
        raise ValueError(f"{name} must have shape (m, 3, 3), got {tuple(Hs.shape)}{_where(route)}")
    if Hs.shape[0] < min_planes:
        raise ValueError(
            f"{name}: {Hs.shape[0]} homographies given; at least {min_planes} are needed{_where(route)}"
        )
    check_finite(name, Hs)
    return Hs


def device_mesh(devices, name: str = "devices"):
    """`devices` as a 1-D `jax.sharding.Mesh` (a 1-D mesh is returned as it is; a sequence of
    JAX devices becomes a mesh with the axis `"trials"`). `ValueError` for an empty sequence, a
    mesh of another rank, a device listed twice or devices of several platforms (`cpu`, `gpu`,
    ...); `TypeError` for anything that is not a device."""
    from jax.sharding import Mesh

    if isinstance(devices, Mesh):
        if devices.devices.ndim != 1:
            raise ValueError(
                f"{name} must be a 1-D mesh (one axis over which the trials are split), got a mesh "
                f"of shape {dict(devices.shape)}; pass mesh.devices.reshape(-1) for all its devices"
            )
        devs = list(devices.devices.flat)
    else:
        if isinstance(devices, (str, bytes)) or not hasattr(devices, "__iter__"):
            raise TypeError(f"{name} must be a sequence of JAX devices or a 1-D Mesh, got "
                            f"{type(devices).__name__}")
        devs = list(devices)
        if np.ndim(np.asarray(devs, dtype=object)) > 1:
            raise ValueError(f"{name} must be a flat sequence of devices (or a 1-D mesh), got a "
                             f"nested one of shape {np.shape(np.asarray(devs, dtype=object))}")
    if not devs:
        raise ValueError(f"{name} must hold at least one device, got an empty {type(devices).__name__}")
    for d in devs:
        if not all(hasattr(d, a) for a in ("platform", "id", "process_index")):
            raise TypeError(f"{name} must hold JAX devices (e.g. jax.devices()), got {type(d).__name__}")
    platforms = sorted({d.platform for d in devs})
    if len(platforms) > 1:
        raise ValueError(f"{name} must all be of one platform, got {', '.join(platforms)}: one run "
                         "compiles one program for every device")
    ids = [d.id for d in devs]
    if len(set(ids)) != len(ids):
        raise ValueError(f"{name} lists a device twice (ids {ids})")
    if isinstance(devices, Mesh):
        return devices
    return Mesh(np.asarray(devs, dtype=object), ("trials",))


def __getattr__(name):
    # `representative` lives in hetero_h.normalization (which imports this module): re-exported
    # on first use so that `val.representative` keeps working
    if name == "representative":
        from .normalization import representative

        return representative
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
