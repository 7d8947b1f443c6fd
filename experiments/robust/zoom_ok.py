"""Issue 25 item 1 / issue 26: wrong models reported OK by `robust_homography` (defaults:
MSAC, σ unknown) on pairs with a strong scale change.

Generator (`zoomed_pair`): n = 50 matches in a 640-px image 1; view 2 sees image 1 shrunk by a
zoom in [5, 8] (uniform), rotated (strong: uniform in ±π; else ±0.3 rad), mild perspective;
n_in = 15 inliers (30 %) with noise σ (uniform in [0.5, 2.5] px) on all four coordinates;
optionally a second plane (10 matches, a different homography of the same zoom); the rest
uniform outliers in both images, of which (optionally) a *cluster* of 10–16 have their point
in the small view within 1–4 σ of one point (at an extreme scale change many features of the
large view are matched to the few blobs of the small one). Easy pairs (`easy_pair`): zoom in [1, 1.5], 30 of 50 inliers,
σ = 1 px.

Kinds of pair (`KINDS`), each hard in a way real pairs are: `hard` (the zoomed pairs above),
`few` (the same with n = 20 matches of which 12 inliers, no second plane), `dup` (hard pairs in
which 30 % of the matches are repeated: real match lists hold 20–35 % duplicates) and `easy`.

Side by side (`compare`, issue 26): over (pair, key), the default `robust_homography` (every
result, whatever its status, and the OK ones alone) against `cv2.findHomography(USAC_MAGSAC)`
(maxIters 20000, confidence 0.999, `cv2.setRNGSeed(key)`) at OpenCV's default threshold 3 px
and at an *oracle* threshold that knows σ and the zoom (√(2 χ²₂(0.999)) σ √(1 + g²), g the
magnification of the view-1 noise in view 2): median and 95th percentile of the error, the
fraction beyond 10 σ; goals: median ≤ 1.05 ×, 95th percentile ≤ 1.5 × USAC_MAGSAC's, no OK
result beyond 10 σ.

Error of an estimate: RMS forward transfer error ‖x'ᵢ − H xᵢ‖ over the true inliers'
noise-free points, in units of σ. A result is *wrong-OK* when its status is OK and its error
is > 10 σ. `python experiments/robust/zoom_ok.py [pairs] [keys]` prints the counts.
"""

import json
import sys
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import hetero_h as hh

jax.config.update("jax_enable_x64", True)  # float64, as the test suite

N = 50


class Pair(NamedTuple):
    """A generated pair: the matches `x`, `xp`, the true inliers' noise-free points `xt`, `xpt`,
    the noise `sigma`, `zoom_in` (view 1 is the small one) and the second plane's noise-free
    points (empty without one)."""

    x: Any
    xp: Any
    xt: Any
    xpt: Any
    sigma: float
    zoom_in: bool
    second: Any


def _homography(r, zoom, strong):
    a = r.uniform(-np.pi, np.pi) if strong else r.uniform(-0.3, 0.3)
    c, s = np.cos(a), np.sin(a)
    H = np.array([[c, -s, 0], [s, c, 0], [r.normal(scale=2e-4), r.normal(scale=2e-4), 1.0]])
    H = H @ np.diag([1 / zoom, 1 / zoom, 1])
    t = r.uniform(-100, 100, 2)
    return np.array([[1, 0, 320 + t[0]], [0, 1, 320 + t[1]], [0, 0, 1.0]]) @ H @ np.array(
        [[1, 0, -320], [0, 1, -320], [0, 0, 1.0]])


def _apply(H, x):
    y = np.c_[x, np.ones(len(x))] @ H.T
    return y[:, :2] / y[:, 2:]


def zoomed_pair(seed, n=N, n_in=15, zoom=None, sigma=None, strong=None, second=None, zoom_in=None,
                cluster=None, cluster_radius=None):
    """`(x, xp, xt, xpt, sigma)`: the noisy matches and the true inliers' noise-free points
    (module docstring); None draws the setting from the seed. `zoom_in`: view 1 is the shrunk
    one (the forward transfer magnifies by the zoom), else view 2. `cluster` outliers have their
    small-view point within `cluster_radius` σ of one point (0: none)."""
    r = np.random.default_rng(seed)
    zoom_in = bool(r.integers(2)) if zoom_in is None else zoom_in
    zoom = r.uniform(5.0, 8.0) if zoom is None else zoom
    sigma = r.uniform(1.0, 4.0) if sigma is None else sigma
    strong = bool(r.integers(2)) if strong is None else strong
    second = bool(r.integers(2)) if second is None else second
    H = _homography(r, zoom, strong)
    x = r.uniform(0, 640, (n, 2))
    xp = _apply(H, x)
    n2 = 10 if second else 0
    if n2:
        H2 = _homography(r, zoom, strong)
        xp[n_in:n_in + n2] = _apply(H2, x[n_in:n_in + n2])
    xt, xpt = x[:n_in].copy(), xp[:n_in].copy()
    x2t, xp2t = x[n_in:n_in + n2].copy(), xp[n_in:n_in + n2].copy()
    x, xp = x + r.normal(scale=sigma, size=x.shape), xp + r.normal(scale=sigma, size=xp.shape)
    out = np.arange(n) >= n_in + n2
    x[out], xp[out] = r.uniform(0, 640, (out.sum(), 2)), r.uniform(0, 640, (out.sum(), 2))
    rc = np.random.default_rng([seed, 1])  # the cluster: its own stream (the rest as without it)
    if cluster is None:
        cluster = int(rc.integers(10, 17)) if rc.integers(2) else 0
    cluster_radius = rc.uniform(1.0, 4.0) if cluster_radius is None else cluster_radius
    cluster = min(cluster, int(out.sum()))
    if cluster:
        idx = np.nonzero(out)[0][:cluster]
        ang, rad = rc.uniform(0, 2 * np.pi, cluster), cluster_radius * sigma * np.sqrt(rc.uniform(0, 1, cluster))
        xp[idx] = rc.uniform(100, 540, 2) + np.c_[np.cos(ang), np.sin(ang)] * rad[:, None]  # xp: the small view
    if zoom_in:
        return Pair(xp, x, xpt, xt, sigma, True, (xp2t, x2t))
    return Pair(x, xp, xt, xpt, sigma, False, (x2t, xp2t))


def easy_pair(seed, n=N, n_in=30):
    r = np.random.default_rng(seed)
    zoom = r.uniform(1.0, 1.5)
    return zoomed_pair(seed + 10**6, n=n, n_in=n_in, zoom=zoom, sigma=1.0, strong=False, second=False,
                       zoom_in=bool(r.integers(2)), cluster=0)


def few_pair(seed):
    """A zoomed pair with few matches: 20, of which 12 inliers (60 %; the default consensus
    bound is 10 inliers), no second plane."""
    return zoomed_pair(seed + 2 * 10**6, n=20, n_in=12, second=False, cluster=0)


def dup_pair(seed, frac=0.3):
    """A zoomed pair with `frac` of its matches repeated (exact copies, appended)."""
    pr = zoomed_pair(seed + 3 * 10**6)
    r = np.random.default_rng([seed, 2])
    idx = r.choice(len(pr.x), int(round(frac * len(pr.x))), replace=False)
    return pr._replace(x=np.r_[pr.x, pr.x[idx]], xp=np.r_[pr.xp, pr.xp[idx]])


KINDS = {"hard": lambda s: zoomed_pair(s), "few": few_pair, "dup": dup_pair, "easy": lambda s: easy_pair(s)}


def transfer_rms(H, xt, xpt, backward=False):
    """RMS transfer error of `H` on the noise-free points, into view 2 (into view 1 with
    `backward`); NaN for a NaN H."""
    H = np.asarray(H, float)
    if not np.all(np.isfinite(H)) or len(xt) == 0:
        return np.nan
    if backward:
        return float(np.sqrt(np.mean(np.sum((_apply(np.linalg.inv(H), xpt) - xt) ** 2, axis=1))))
    return float(np.sqrt(np.mean(np.sum((_apply(H, xt) - xpt) ** 2, axis=1))))


def error(H, pr: Pair, plane=0):
    """`(small, forward)`: the RMS transfer error / σ into the view where the plane is small (the
    view whose noise the zoom does not magnify: the error measure) and into view 2."""
    xt, xpt = (pr.xt, pr.xpt) if plane == 0 else pr.second
    small = transfer_rms(H, xt, xpt, backward=pr.zoom_in) / pr.sigma
    return small, transfer_rms(H, xt, xpt) / pr.sigma


@jax.jit
def _run(x, xp, keys):
    f = lambda k: hh.robust_homography(x, xp, key=k, return_info=True)  # noqa: E731
    H, _, info = jax.vmap(f)(keys)
    return H, info.status, info.sigma, info.n_inliers, info.fit.H


class Row(NamedTuple):
    """One result: pair seed, key index, status, error (small view, view 2, second plane) / σ,
    σ̂, inlier count, and the error of the final inliers' fit whatever the status (`err_fit`:
    what a caller that ignores the status would get from `info.fit.H`)."""

    pair: int
    key: int
    status: int
    err: float
    err_fwd: float
    err_second: float
    sigma_hat: float
    k: int
    err_fit: float = float("nan")


def measure(pairs, n_keys, make=zoomed_pair, seed0=0):
    """Per (pair, key): status, error / σ, σ̂, inlier count."""
    rows = []
    for p in range(pairs):
        pr = make(seed0 + p)
        keys = jax.random.split(jax.random.key(7919 * (seed0 + p) + 1), n_keys)
        H, st, sh, k, Hf = _run(jnp.asarray(pr.x), jnp.asarray(pr.xp), keys)
        for j in range(n_keys):
            e, ef = error(H[j], pr)
            e2 = error(H[j], pr, 1)[0]
            rows.append(Row(seed0 + p, j, int(st[j]), e, ef, e2, float(sh[j]), int(k[j]), error(Hf[j], pr)[0]))
    return rows


def _zoom_of(pr: Pair):
    """The magnification of view-1 noise in view 2 at the plane's centroid (|det ∂x'/∂x|^½)."""
    A = np.c_[pr.xt - pr.xt.mean(0), np.ones(len(pr.xt))]
    J = np.linalg.lstsq(A, pr.xpt - pr.xpt.mean(0), rcond=None)[0][:2]
    return float(np.sqrt(abs(np.linalg.det(J))))


def usac(pr: Pair, n_keys, oracle: bool, seed0=0):
    """`cv2.findHomography(USAC_MAGSAC)` errors / σ (small view) for `n_keys` RNG seeds."""
    import cv2

    g = _zoom_of(pr)
    thr = (np.sqrt(2 * hh.robust.chi2_2_quantile(0.999)) * pr.sigma * np.sqrt(1 + g * g)) if oracle else 3.0
    out = []
    for j in range(n_keys):
        cv2.setRNGSeed(int(seed0 * 1000 + j))
        H, _ = cv2.findHomography(pr.x, pr.xp, cv2.USAC_MAGSAC, thr, maxIters=20000, confidence=0.999)
        out.append(np.nan if H is None else error(H, pr)[0])
    return out


def compare(pairs, n_keys, kinds=("hard", "few", "dup")):
    """Per kind: the error distribution of the defaults and of USAC_MAGSAC (module docstring)."""
    res = {}
    for kind in kinds:
        make = KINDS[kind]
        rows = measure(pairs, n_keys, make=make)
        e = np.array([r.err for r in rows])
        ok = np.array([r.status == hh.Status.OK for r in rows])
        cv = {o: np.array(sum((usac(make(p), n_keys, o, p) for p in range(pairs)), [])) for o in (False, True)}

        def stats(v):
            v = np.where(np.isfinite(v), v, np.inf)  # a failed estimate counts as infinitely wrong
            q = lambda a: float(np.quantile(v, a, method="inverted_cdf")) if len(v) else np.nan  # noqa: E731 (inf-safe)
            return dict(median=q(0.5), p95=q(0.95), beyond10=float(np.mean(v > 10)) if len(v) else np.nan)

        ef = np.array([r.err_fit for r in rows])
        r = dict(ours=stats(e), ours_ok=stats(e[ok]), ours_any_status=stats(ef), ok_fraction=float(ok.mean()),
                 wrong_ok=int(np.sum(ok & (e > 10))), usac_3px=stats(cv[False]), usac_oracle=stats(cv[True]))
        for ref in ("usac_3px", "usac_oracle"):
            r[f"median_ratio_{ref}"] = r["ours"]["median"] / r[ref]["median"]
            r[f"p95_ratio_{ref}"] = r["ours"]["p95"] / r[ref]["p95"]
        res[kind] = r
        print(f"{kind} ({pairs} pairs × {n_keys} keys): ours median {r['ours']['median']:.2f} p95 "
              f"{r['ours']['p95']:.2f} (>10σ {r['ours']['beyond10']:.3f}; OK {r['ok_fraction']:.3f}, "
              f"OK-only median {r['ours_ok']['median']:.2f} p95 {r['ours_ok']['p95']:.2f}; info.fit.H whatever "
              f"the status median {r['ours_any_status']['median']:.2f} p95 {r['ours_any_status']['p95']:.2f} "
              f">10σ {r['ours_any_status']['beyond10']:.3f}; "
              f"wrong-OK {r['wrong_ok']}); USAC 3 px median {r['usac_3px']['median']:.2f} p95 "
              f"{r['usac_3px']['p95']:.2f} (>10σ {r['usac_3px']['beyond10']:.3f}); USAC oracle median "
              f"{r['usac_oracle']['median']:.2f} p95 {r['usac_oracle']['p95']:.2f} (>10σ "
              f"{r['usac_oracle']['beyond10']:.3f}); ratios median {r['median_ratio_usac_3px']:.2f} / "
              f"{r['median_ratio_usac_oracle']:.2f}, p95 {r['p95_ratio_usac_3px']:.2f} / {r['p95_ratio_usac_oracle']:.2f}",
              flush=True)
    return res


def summary(rows, label):
    st = np.array([r.status for r in rows])
    e = np.array([r.err for r in rows])
    e2 = np.array([r.err_second for r in rows])
    ef = np.array([r.err_fwd for r in rows])
    ok = st == hh.Status.OK
    wrong = ok & (e > 10)
    other = wrong & (e2 <= 10)
    good = e <= 10
    print(f"{label}: {len(rows)} results, OK {ok.sum()}, wrong-OK (> 10 σ) {wrong.sum()} (of them the second "
          f"plane within 10 σ: {other.sum()}), view-2 transfer > 10 σ and OK {np.sum(ok & (ef > 10))}; "
          f"good (≤ 10 σ) {good.sum()}, of them not OK {np.sum(good & ~ok)}; "
          f"statuses {dict((int(a), int(b)) for a, b in zip(*np.unique(st, return_counts=True), strict=True))}")
    return st, e


def false_flags(rows, before):
    """Results within 10 σ with status OK in `before` (rows of the same grid by an earlier
    version) that are not OK in `rows`."""
    old = {(r["pair"], r["key"]): r for r in before}
    good = [(r.pair, r.key) for r in rows if old[(r.pair, r.key)]["status"] == hh.Status.OK
            and old[(r.pair, r.key)]["err"] <= 10]
    now = {(r.pair, r.key): r for r in rows}
    return len(good), sum(now[g].status != hh.Status.OK for g in good)


if __name__ == "__main__":
    # zoom_ok.py [pairs] [keys] [OUT.json] [BEFORE.json]: OUT the rows; BEFORE rows of an earlier
    # version of the library on the same grid, for the good results it reported OK and this one flags
    if len(sys.argv) > 1 and sys.argv[1] == "compare":  # zoom_ok.py compare [pairs] [keys] [OUT.json] [kinds]
        pairs = int(sys.argv[2]) if len(sys.argv) > 2 else 40
        keys = int(sys.argv[3]) if len(sys.argv) > 3 else 20
        res = compare(pairs, keys, *([tuple(sys.argv[5].split(","))] if len(sys.argv) > 5 else []))
        if len(sys.argv) > 4:
            with open(sys.argv[4], "w") as fh:
                json.dump(dict(config=dict(pairs=pairs, keys=keys, seed0=0), versions=dict(
                    hetero_h=hh.__version__, jax=jax.__version__), results=res), fh, indent=1)
        sys.exit(0)
    pairs = int(sys.argv[1]) if len(sys.argv) > 1 else 40
    keys = int(sys.argv[2]) if len(sys.argv) > 2 else 20
    out = {}
    for name, make in (("hard", zoomed_pair), ("easy", easy_pair)):
        rows = measure(pairs, keys, make=make)
        summary(rows, f"{name} ({pairs} pairs x {keys} keys)")
        for r in rows:
            if r.status == hh.Status.OK and r.err > 10:
                print("  wrong-OK", r)
        out[name] = [r._asdict() for r in rows]
    if len(sys.argv) > 3:
        with open(sys.argv[3], "w") as fh:
            json.dump(out, fh)
    if len(sys.argv) > 4:
        with open(sys.argv[4]) as fh:
            before = json.load(fh)
        for name in out:
            g, f = false_flags([Row(**r) for r in out[name]], before[name])
            print(f"{name}: good results OK before: {g}, not OK now: {f}")
