"""Demo: one random scene, DLT vs normalised DLT at σ = 1 px, and a Monte Carlo of the error.

Command: `hetero-h experiment demo [--quick] [--out results]`
(or `python -m hetero_h experiment demo` from the repository root, or, with the package
installed, `python experiments/demo/run.py [--quick]`).

A random homography and 50 points uniform over a 640 × 640 px image; i.i.d. Gaussian noise of
σ = 1 px on all four coordinates. One noisy draw is estimated with `dlt` and `normalized_dlt`,
each with 2 and 3 rows per point (SPEC §1), and the RMS symmetric transfer error on the
noise-free points is printed. Then a Monte Carlo (2000 trials; 200 with `--quick`) of the RMS
transfer error of both estimators, with common random numbers (the same noise for both), gives
the claim row "normalised DLT more accurate than raw DLT".
"""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import hetero_h
from hetero_h import experiment as ex
from hetero_h import montecarlo as mc
from hetero_h.experiment import ClaimRow, ExperimentReport

NAME = "demo"
SEED = 0
SIGMA = 1.0
N_POINTS = 50
IMAGE = 640.0


def random_scene(seed: int = SEED, n: int = N_POINTS, size: float = IMAGE):
    """A random homography `H` (representative, SPEC §1) and noise-free matches `x`, `xp`.

    `x` is uniform over the `size` × `size` image; `H = S⁻¹ (I + G) S` with `S` mapping the
    image to [−1, 1]² and `G` Gaussian (σ = 0.1, the (3, 3) entry 0), redrawn until every
    point maps in front of the camera and within twice the image.
    """
    rng = np.random.default_rng(seed)
    x = rng.uniform(0.0, size, (n, 2))
    S = np.array([[2 / size, 0, -1], [0, 2 / size, -1], [0, 0, 1]])
    Sinv = np.array([[size / 2, 0, size / 2], [0, size / 2, size / 2], [0, 0, 1]])
    while True:
        G = rng.normal(scale=0.1, size=(3, 3))
        G[2, 2] = 0.0
        H = Sinv @ (np.eye(3) + G) @ S
        y = np.c_[x, np.ones(n)] @ H.T
        if np.all(y[:, 2] > 0.2 * np.abs(y[:, 2]).max()):
            xp = y[:, :2] / y[:, 2:]
            if np.all(np.abs(xp - size / 2) < size):
                break
    H = H / np.linalg.norm(H)
    return H * np.sign(np.linalg.det(H)), x, xp


def rms_transfer_error(H, x, xp):
    """RMS over points of the symmetric transfer error (px)."""
    return jnp.sqrt(jnp.mean(hetero_h.symmetric_transfer_error(H, x, xp) ** 2))


ESTIMATORS = {
    "dlt (2 rows)": lambda x, xp: hetero_h.dlt(x, xp, rows=2),
    "dlt (3 rows)": lambda x, xp: hetero_h.dlt(x, xp, rows=3),
    "normalized_dlt (2 rows)": lambda x, xp: hetero_h.normalized_dlt(x, xp, rows=2),
    "normalized_dlt (3 rows)": lambda x, xp: hetero_h.normalized_dlt(x, xp, rows=3),
}


def demo(seed: int = SEED, sigma: float = SIGMA, trials: int = 2000, progress: bool = True):
    """Simulate, estimate, print; return a dict of the numbers (used by `main` and the CLI)."""
    H, x, xp = random_scene(seed)
    x0, xp0 = jnp.asarray(x), jnp.asarray(xp)
    key = jax.random.key(seed)
    xn, xpn = mc.iid(sigma)(jax.random.fold_in(key, 10**6), x0, xp0)
    np.set_printoptions(precision=6, suppress=False, linewidth=100)
    print(f"scene: {N_POINTS} points over a {IMAGE:.0f} px image, sigma = {sigma} px, seed {seed}")
    print("true H (||H||_F = 1, det H > 0):")
    print(np.asarray(H))

    @jax.jit
    def all_estimates(a, b):
        out = {}
        for name, f in ESTIMATORS.items():
            He = f(a, b)
            out[name] = (He, rms_transfer_error(He, x0, xp0))
        return out

    single = {}
    for name, (He, err) in all_estimates(xn, xpn).items():
        single[name] = {"H": np.asarray(He), "rms_transfer_error_px": float(err)}
        print(f"\n{name}: RMS transfer error on the noise-free points {float(err):.4f} px")
        print(np.asarray(He))

    compared = ("dlt (2 rows)", "normalized_dlt (2 rows)")

    def errors(a, b):  # both estimators on the same noisy points (common random numbers)
        return jnp.stack([rms_transfer_error(ESTIMATORS[n](a, b), x0, xp0) for n in compared])

    r = mc.run(errors, x0, xp0, mc.iid(sigma), trials=trials, key=key, store_samples=True,
               progress=progress, desc="Monte Carlo (DLT, normalised DLT)")
    se = r.se_mean()
    for i, name in enumerate(compared):
        print(f"\nMonte Carlo, {name}: mean RMS transfer error {r.mean[i]:.4f} ± {se[i]:.4f} px "
              f"over {r.n} trials ({r.n_failed} failed)")
    ratio, se_ratio = ex.ratio_of_means(r, 0, 1)  # paired (same noise): delta-method s.e.
    print(f"\nratio DLT / normalised DLT (mean RMS transfer error): {ratio:.4f} ± {se_ratio:.4f}"
          f"  [Monte Carlo {r.seconds:.1f} s]")
    return {
        "H_true": np.asarray(H),
        "x": x,
        "xp": xp,
        "single_draw": single,
        "monte_carlo": {
            name: {"mean_rms_px": float(r.mean[i]), "se_px": float(se[i]), "n": r.n,
                   "n_failed": r.n_failed}
            for i, name in enumerate(compared)
        },
        "monte_carlo_seconds": r.seconds,
        "ratio_dlt_over_normalized": float(ratio),
        "ratio_se": float(se_ratio),
        "_samples": {"dlt": r.samples[:, 0], "normalized_dlt": r.samples[:, 1]},
    }


def plot_errors(samples: dict, trials: int, out_dir) -> list[Path]:
    """Histogram of the per-trial RMS transfer errors of both estimators."""
    from hetero_h._experiment_plot import pyplot, save_figure

    fig, ax = pyplot().subplots(figsize=(6, 3.5))
    bins = np.linspace(0, np.nanquantile(samples["dlt"], 0.99), 40)
    ax.hist(samples["dlt"], bins=bins, alpha=0.6, label="DLT (pixels)")
    ax.hist(samples["normalized_dlt"], bins=bins, alpha=0.6, label="normalised DLT")
    ax.set_xlabel("RMS symmetric transfer error on noise-free points (px)")
    ax.set_ylabel("trials")
    ax.set_title(f"{N_POINTS} points, σ = {SIGMA} px, {trials} trials")
    ax.legend()
    return [save_figure(fig, Path(out_dir) / "demo_errors.png", dpi=100)]


def main(out_dir: Path, quick: bool = False) -> ExperimentReport:
    out_dir = ex.start(out_dir)
    trials = 200 if quick else 2000
    res = demo(SEED, SIGMA, trials)
    samples = res.pop("_samples")
    config = {"n_points": N_POINTS, "image_px": IMAGE, "sigma_px": SIGMA, "trials": trials,
              "noise": "iid Gaussian, all four coordinates", "quick": quick}
    mcr = res["monte_carlo"]
    r, se = res["ratio_dlt_over_normalized"], res["ratio_se"]
    nd, dl = mcr["normalized_dlt (2 rows)"], mcr["dlt (2 rows)"]
    rows = [
        ClaimRow(
            f"normalised DLT more accurate than raw DLT at σ = {SIGMA:g} px (§4.1)",
            f"mean RMS transfer error DLT / normalised DLT = {r:.3f} ± {se:.3f} "
            f"({dl['mean_rms_px']:.3f} vs {nd['mean_rms_px']:.3f} px, {nd['n']} trials)",
            bool(r > 1.0),
        ),
        ClaimRow(
            "Monte Carlo of the normalised DLT's RMS transfer error (illustration)",
            f"{nd['mean_rms_px']:.4f} ± {nd['se_px']:.4f} px, {nd['n_failed']} failed trials",
            None,
        ),
    ]
    text = (
        f"One random scene ({N_POINTS} points uniform over a {IMAGE:.0f}-px image), σ = {SIGMA:g} px "
        f"i.i.d., {trials} Monte Carlo trials with the same noise for both estimators (seed {SEED})."
    )
    return ex.finish(NAME, out_dir, config, SEED, res, rows, text,
                     plot=lambda results, config, out: plot_errors(samples, trials, out))


if __name__ == "__main__":
    ex.script_main(main, NAME, __doc__)
