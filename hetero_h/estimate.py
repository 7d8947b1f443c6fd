"""A user's own matches in, homographies with their uncertainty out (`hetero-h estimate`).

[`estimate_matches`][] fits every labelled plane of a correspondence set (jointly, with
[`hetero_h.joint_homographies`][], when there are several), and returns, per plane, the
representative `H` (SPEC §1), its first-order 9×9 covariance (eq. 23–24), σ̂ of eq. 40, the
per-point residuals and the flagged outliers. [`write_result`][] writes `result.json` and a
figure atomically; [`run_file`][] is the whole command.

**Outlier rule** (the same everywhere in the package, see [`trim_outliers`][]). A match is
flagged when its symmetric transfer error `e` (`hetero_h.symmetric_transfer_error`, the RMS of
the two one-sided transfer errors) exceeds `k·σ̂`, `k = OUTLIER_K = 5`, with σ̂ the plane's
noise level (eq. 40, both views equally noisy) or the `sigma` given. For an inlier with i.i.d.
noise σ on all four coordinates and a local scale s ≈ 1 of `H`, `e² ≈ 2σ²·χ²₂`, so an inlier is
flagged with probability ≈ `exp(−k²/4)` = 0.2 % (more where the scale changes: s = 2 gives
`e² ≈ 3.1σ²χ²₂`, 1.8 %). `estimate` flags only; [`trim_outliers`][] iterates the rule (refit on
the kept matches until the kept set repeats).
"""

import json
import math
import os
import platform
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from . import estimators

__all__ = ["OUTLIER_K", "estimate_matches", "read_images", "read_result", "run_file", "trim_outliers",
           "write_result", "METHODS"]

OUTLIER_K = 5.0
"""`k` of the outlier rule `e > k·σ̂` (module docstring)."""

#: `--method` choices: "auto" (joint "weighted" for ≥ 2 planes, else the normalised DLT), the
#: joint routes of `joint_homographies` and the single-plane estimators of `hetero_h.fit`, both
#: from the registry [`hetero_h.estimators`][].
METHODS = ("auto",) + estimators.joint_routes() + estimators.names()
_JOINT = estimators.joint_routes()


# --------------------------------------------------------------------------------------------
# the outlier rule


def _fit_masked(x, xp, mask):
    import hetero_h as hh

    f = hh.fit(x, xp, mask=mask)
    return f.H, f.noise_level.sigma, hh.symmetric_transfer_error(f.H, x, xp)


_FIT_MASKED = jax.jit(_fit_masked)


def trim_outliers(x, xp, *, k: float = OUTLIER_K, sigma=None, max_rounds: int = 20,
                  min_points: int = 8, valid=None):
    """Iterative trimming of one plane's matches at `k·σ̂` of the symmetric transfer error.

    Round r fits the normalised DLT on the kept matches (all at first), estimates σ̂ on them
    (eq. 40; or uses `sigma`), and keeps every match with `e ≤ k·σ̂` (trimmed matches may come
    back). It stops when the kept set repeats, after `max_rounds`, or before a round that
    would keep fewer than `min_points`. Deterministic (no randomness); one compilation per
    array length (pad with `valid` to reuse it).

    **Arguments:** `x`, `xp` (n, 2); `k`; `sigma` (px) or None for σ̂; `max_rounds`;
    `min_points`; `valid` (n,) bool: the matches that exist (padding), default all.

    **Returns:** `(keep, info)`: `keep` (n,) NumPy bool (False on padding), `info` a dict with
    `rounds`, `sigma` (σ̂ of the final kept set, px), `sigma_raw` (σ̂ of all valid matches),
    `errors` (n,) symmetric transfer errors of the final fit, `H` (3, 3) that fit (the
    normalised DLT of the kept matches), `converged`.
    """
    x, xp = jnp.asarray(x), jnp.asarray(xp)
    valid = np.ones(x.shape[0], bool) if valid is None else np.asarray(valid, bool)
    keep = valid.copy()
    sig_raw, converged, rounds = None, False, 0
    for rounds in range(1, max_rounds + 1):  # noqa: B007
        H, s, e = _FIT_MASKED(x, xp, jnp.asarray(keep))
        s, e = float(s), np.asarray(e)
        sig_raw = s if sig_raw is None else sig_raw
        thr = k * (s if sigma is None else float(sigma))
        new = valid & (e <= thr)
        if new.sum() < min_points:
            break
        if np.array_equal(new, keep):
            converged = True
            break
        keep = new
    H, s, e = _FIT_MASKED(x, xp, jnp.asarray(keep))
    return keep, dict(rounds=rounds, sigma=float(s), sigma_raw=sig_raw, errors=np.asarray(e),
                      H=np.asarray(H), converged=converged)


# --------------------------------------------------------------------------------------------
# estimation


def _groups(labels):
    planes = [int(v) for v in np.unique(labels) if v >= 0]
    return planes, [np.flatnonzero(labels == k) for k in planes]


def estimate_matches(x, xp, labels=None, *, method: str = "auto", sigma=None, k: float = OUTLIER_K):
    """Estimate the homography of every labelled plane, with covariance, σ̂ and outliers.

    **Arguments:**
    - `x`, `xp` (N, 2) pixels; `labels` (N,) int (negative: on no plane; default all 0).
    - `method`: one of [`METHODS`][]: `"auto"` (joint `"weighted"` for ≥ 2 planes, the
      normalised DLT for one), a route of `joint_homographies` (all planes together), or a
      single-plane estimator of `hetero_h.fit` (each plane on its own).
    - `sigma`: the noise level (px, i.i.d. on the four coordinates) if known; else σ̂ (eq. 40).
    - `k`: the outlier rule `e > k·σ̂` (module docstring).

    **Returns:** a dict (JSON-ready): `method`, `sigma_given`, `outlier_rule`, `planes` (one
    dict per plane: `label`, `rows` (file rows, 0-based), `n`, `H` (3×3 representative),
    `covariance` (9×9, or None where the route propagates none), `sigma_hat` (eq. 40, this
    plane's own normalised-DLT fit), `sigma_used`, `residuals` (N_i × 2, `π(H x) − x'`),
    `symmetric_transfer_error` (N_i,), `outliers` (rows flagged), `status`), `joint` (the
    joint fit's status and pooled σ̂, or None).
    """
    import hetero_h as hh

    from . import _validation as val

    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    x = np.asarray(x, np.float64)
    xp = np.asarray(xp, np.float64)
    labels = np.zeros(len(x), np.int64) if labels is None else np.asarray(labels, np.int64)
    planes, rows = _groups(labels)
    m = len(planes)
    if m == 0:
        raise ValueError("labels: no match has a plane label ≥ 0")
    if method == "auto":
        method = "weighted" if m >= 2 else "normalized_dlt"
    if method in _JOINT and m < estimators.min_planes(method):
        raise ValueError(f"method {method!r} needs at least {estimators.min_planes(method)} planes, the "
                         f"file has {m}; use --method normalized_dlt (or weighted for ≥ 2 planes)")
    fits = [hh.fit(x[r], xp[r], method="normalized_dlt") for r in rows]
    sig_hat = [float(f.noise_level.sigma) for f in fits]
    joint = None
    if method in _JOINT:
        Hs, C, info = hh.joint_homographies([(x[r], xp[r]) for r in rows], method=method,
                                            return_cov=True, return_info=True, sigma=sigma, throw=False)
        Hs, C = np.asarray(Hs), np.asarray(C)
        status = val.Status(int(info.status)).name
        joint = dict(method=method, status=status, steps=int(info.steps),
                     pooled_sigma_hat=float(info.sigma) if sigma is None else None)
        sig_used = [float(info.sigma) if sigma is None else float(sigma)] * m
        statuses = [val.Status(int(s)).name if status == "OK" else status for s in np.asarray(info.plane_status)]
    else:
        if method == "normalized_dlt":
            fs = fits if sigma is None else [hh.fit(x[r], xp[r], sigma=sigma) for r in rows]
        else:
            fs = [hh.fit(x[r], xp[r], method=method, sigma=sigma) for r in rows]
        Hs = np.stack([np.asarray(f.H) for f in fs])
        C = np.stack([np.asarray(f.cov) for f in fs])
        if sigma is None and method != "normalized_dlt":  # σ̂ of eq. 40 with this estimator's Ξ
            sig_used = [float(f.noise_level.sigma) for f in fs]
        else:
            sig_used = [float(f.sigma[1]) for f in fs]
        statuses = [val.Status(int(f.info.status)).name for f in fs]
    out = []
    for i, r in enumerate(rows):
        H = Hs[i]
        cov = C[i] if np.all(np.isfinite(C[i])) else None
        res = np.asarray(hh.transfer(jnp.asarray(H), jnp.asarray(x[r]))) - xp[r]
        e = np.asarray(hh.symmetric_transfer_error(jnp.asarray(H), jnp.asarray(x[r]), jnp.asarray(xp[r])))
        flagged = e > k * sig_used[i]
        out.append(dict(
            label=planes[i], rows=r.tolist(), n=int(r.size), H=H.tolist(),
            covariance=None if cov is None else cov.tolist(), sigma_hat=sig_hat[i],
            sigma_hat_dof=int(2 * r.size - 8), sigma_used=sig_used[i], residuals=res.tolist(),
            symmetric_transfer_error=e.tolist(), outliers=r[flagged].tolist(),
            status=statuses[i],
        ))
    ok = all(p["status"] == "OK" for p in out) and all(np.all(np.isfinite(p["H"])) for p in out)
    return dict(method=method, sigma_given=None if sigma is None else float(sigma),
                outlier_rule=f"symmetric transfer error > {k:g} * sigma_used (hetero_h.estimate)",
                outlier_k=float(k), n_matches=int(len(x)), n_unassigned=int(np.sum(labels < 0)),
                status="OK" if ok else "FAILED", planes=out, joint=joint)


def _versions() -> dict:
    import hetero_h

    from .experiment import code_version

    return dict(hetero_h=getattr(hetero_h, "__version__", None), jax=jax.__version__,
                numpy=np.__version__, python=platform.python_version(), code=code_version())


# --------------------------------------------------------------------------------------------
# output


def _figure(result, x, xp, path, *, images=None):
    """`hetero_h.plot.result_figure` of the result, saved to `path`."""
    from ._experiment_plot import pyplot
    from .plot import result_figure

    fig = result_figure(result, x, xp, images=images, image_size=result.get("image_size"))
    fig.savefig(path, dpi=110, format="png")
    pyplot().close(fig)


def read_images(paths) -> tuple:
    """The two images of `--images A B` as arrays (`matplotlib.image.imread`: PNG, and JPEG
    or TIFF through Pillow). **Raises:** `FileNotFoundError` / `ValueError` naming the file."""
    from matplotlib import image

    paths = [Path(p) for p in paths]
    if len(paths) != 2:
        raise ValueError(f"--images takes two files (view 1, view 2), got {len(paths)}")
    out = []
    for p in paths:
        if not p.is_file():
            raise FileNotFoundError(f"{p}: no such image file")
        try:
            out.append(image.imread(p))
        except Exception as err:  # noqa: BLE001 - Pillow raises many kinds for a bad file
            raise ValueError(f"{p}: cannot be read as an image ({err}); give PNG or JPEG files") from err
    return tuple(out)


def _check_frames(x, xp, imgs, paths) -> None:
    """A warning when more than 10 % of a view's points lie outside its image: the views or
    the images swapped, or the coordinates scaled."""
    import warnings

    for v, (pts, img, p) in enumerate(zip((x, xp), imgs, paths, strict=True)):
        h, w = img.shape[:2]
        out = np.mean((pts[:, 0] < -0.5) | (pts[:, 0] > w - 0.5) | (pts[:, 1] < -0.5) | (pts[:, 1] > h - 0.5))
        if out > 0.1:
            warnings.warn(f"{p}: {100 * out:.0f} % of the view-{v + 1} points lie outside this "
                          f"{w}×{h} image; check the order of --images (view 1, then view 2) and "
                          "that the matches are in pixels of these images", stacklevel=3)


def read_result(out_dir) -> tuple[dict, np.ndarray, np.ndarray]:
    """`(result, x, xp)` of a directory written by `hetero-h estimate --out DIR` (its
    `result.json`, which holds the matches). **Raises:** `FileNotFoundError`, `ValueError`
    for a `result.json` without matches (written before they were kept)."""
    path = Path(out_dir) / "result.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file (a directory written by `hetero-h estimate "
                                "MATCHES --out DIR` holds one)")
    with open(path, encoding="utf-8") as f:
        result = json.load(f)
    m = result.get("matches")
    if not m:
        raise ValueError(f"{path} holds no matches (written by an older hetero-h); run "
                         f"`hetero-h estimate {result.get('file', 'MATCHES')} --out DIR` again")
    return result, np.asarray(m["x"], float), np.asarray(m["xp"], float)


def _json_ready(v):
    """Non-finite floats → None (strict JSON), recursively."""
    if isinstance(v, dict):
        return {k: _json_ready(a) for k, a in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_ready(a) for a in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _umask() -> int:
    """The process umask (read by setting and restoring it; there is no other portable way)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def write_result(result: dict, x, xp, out_dir, *, figure: bool = True, images=None) -> list[Path]:
    """Write `out_dir/result.json` (strict JSON: non-finite numbers as null) and
    `out_dir/matches.png` (`hetero_h.plot.result_figure`, on `images` = (img1, img2) when given)
    atomically: everything goes to
    temporary files in `out_dir` first, renamed into place only when all are complete; on any
    error the temporaries are removed, and `out_dir` too if this call created it.
    **Returns:** the paths written."""
    out_dir = Path(out_dir)
    created = not out_dir.exists()
    out_dir.mkdir(parents=True, exist_ok=True)
    temps, final = [], []
    try:
        if figure:
            fd, tmp = tempfile.mkstemp(prefix=".matches.", suffix=".png", dir=out_dir)
            os.close(fd)
            temps.append(tmp)
            kw = {} if images is None else dict(images=images)  # `_figure(result, x, xp, path)` as before
            _figure(result, np.asarray(x), np.asarray(xp), tmp, **kw)
            final.append(out_dir / "matches.png")
        fd, tmp = tempfile.mkstemp(prefix=".result.", suffix=".json", dir=out_dir)
        temps.append(tmp)
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump(_json_ready(result), f, indent=1, allow_nan=False)
        final.append(out_dir / "result.json")
        mode = 0o666 & ~_umask()  # mkstemp makes 0600 files: give what a plain open() would
        for tmp, dst in zip(temps, final, strict=True):
            os.chmod(tmp, mode)
            os.replace(tmp, dst)
        temps = []
    finally:
        for tmp in temps:
            Path(tmp).unlink(missing_ok=True)
        if temps and created:
            try:
                out_dir.rmdir()
            except OSError:
                pass
    return final


def _detect(x, xp, labels, mode, seed, sigma):
    """Labels from the robust front end (`hetero_h.robust`) for unlabelled matches."""
    try:
        from . import robust
    except ImportError as err:
        raise RuntimeError(
            f"--{mode} needs the robust front end hetero_h.robust (robust_homography, detect_planes), "
            "which this installation lacks; label the planes in the file instead (--plane-column)"
        ) from err
    key = jax.random.key(seed)
    kw = {} if sigma is None else dict(sigma=sigma)
    if mode == "detect-planes":
        lab, _ = robust.detect_planes(jnp.asarray(x), jnp.asarray(xp), key=key, **kw)
        return np.asarray(lab, np.int64)
    _, inl = robust.robust_homography(jnp.asarray(x), jnp.asarray(xp), key=key, **kw)
    return np.where(np.asarray(inl, bool), 0, -1).astype(np.int64)


def run_file(path, *, plane_column=None, method: str = "auto", sigma=None, out_dir=None,
             detect: str | None = None, seed: int = 0, figure: bool = True,
             images=None) -> tuple[dict, list[Path]]:
    """`hetero-h estimate`: [`read_matches`][hetero_h.io.read_matches] → (robust labelling
    when `detect` is `"robust"` or `"detect-planes"`) → [`estimate_matches`][] → (with
    `out_dir`) [`write_result`][], the figure on `images` (two image files, view 1 and 2) when
    given. Nothing is written unless everything before succeeded. The result also holds the
    matches and labels used, the command's `config`, `seed` and `versions`.
    **Returns:** `(result, paths written)`."""
    from .io import read_matches

    if images is not None and out_dir is None:
        raise ValueError("--images draws the result into DIR/matches.png: give --out DIR too")
    imgs = read_images(images) if images is not None else None
    if sigma is not None and not (isinstance(sigma, (int, float)) and math.isfinite(sigma) and sigma > 0):
        raise ValueError(f"--sigma must be a positive number of pixels, got {sigma!r}")
    x, xp, labels = read_matches(path, plane_column=plane_column)
    if imgs is not None:
        _check_frames(x, xp, imgs, images)
    if detect is not None:
        if np.unique(labels).size > 1:
            raise ValueError(f"{path}: --detect {detect} is for unlabelled matches, but the file has plane "
                             "labels (a label column); pass --plane-column none to ignore that column")
        labels = _detect(x, xp, labels, detect, seed, sigma)
    result = estimate_matches(x, xp, labels, method=method, sigma=sigma)
    config = dict(matches=str(Path(path).resolve()), plane_column=plane_column, method=method,
                  sigma=sigma, detect=detect, seed=seed,
                  images=None if images is None else [str(Path(p).resolve()) for p in images])
    result = dict(file=str(path), **result, detect=detect, seed=seed, config=config,
                  image_size=None if imgs is None else list(imgs[0].shape[:2]),
                  matches=dict(x=x.tolist(), xp=xp.tolist(), labels=np.asarray(labels).tolist()),
                  versions=_versions())
    paths = write_result(result, x, xp, out_dir, figure=figure, images=imgs) if out_dir is not None else []
    return result, paths


def summary(result: dict) -> str:
    """A few lines for the terminal."""
    lines = [f"{result['file']}: {result['n_matches']} matches, {len(result['planes'])} plane(s), "
             f"method {result['method']}, status {result['status']}"]
    for p in result["planes"]:
        H = np.asarray(p["H"])
        Hn = H / H[2, 2] if abs(H[2, 2]) > 1e-12 else H
        sd = "n/a" if p["covariance"] is None else f"{float(np.sqrt(np.trace(p['covariance']))):.2e}"
        lines.append(f"  plane {p['label']}: n={p['n']}, σ̂={p['sigma_hat']:.3g} px "
                     f"(dof {p['sigma_hat_dof']}), σ used {p['sigma_used']:.3g} px, "
                     f"sqrt(tr C)={sd}, RMS sym. transfer error "
                     f"{float(np.sqrt(np.mean(np.square(p['symmetric_transfer_error'])))):.3g} px, "
                     f"{len(p['outliers'])} flagged (> {result['outlier_k']:g}σ), {p['status']}")
        lines.append("    H/H33 = " + np.array2string(Hn, precision=5, suppress_small=True).replace("\n", "\n            "))
    return "\n".join(lines)
