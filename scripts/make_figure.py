"""Draw the README's figure, `docs/figures/overview.png`: first-order uncertainty of transferred
points (eq. 23–24 through the transfer Jacobian) against a Monte Carlo cloud of re-estimates.

Usage: `python scripts/make_figure.py` (about 30 s on a laptop CPU; seeded, so the figure is
the same every run up to the last bits).
"""

from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import hetero_h as hh  # noqa: E402
from hetero_h import montecarlo, synthetic  # noqa: E402

OUT = Path(__file__).resolve().parents[1] / "docs" / "figures" / "overview.png"


def main() -> Path:
    hh.start_cpu_backend_single_threaded()
    scene = synthetic.random_scene(jax.random.key(7), synthetic.SceneConfig.small_patch(n=20, patch=160.0))
    x0, xp0 = scene.plane(0)
    H = scene.Hs[0]
    sigma, scale = 1.0, 2.0
    q = jnp.asarray(np.stack(np.meshgrid(np.linspace(60, 580, 5), np.linspace(60, 420, 4)), -1).reshape(-1, 2))
    f0 = hh.fit(x0, xp0, sigma=sigma)                       # first order at the noise-free points
    S = np.asarray(f0.transfer_covariance(q, point_noise=False))
    mc = montecarlo.run(lambda a, b: hh.normalized_dlt(a, b).reshape(9), x0, xp0, montecarlo.iid(sigma),
                        trials=1000, key=0, progress=False, store_samples=True)
    cloud = np.asarray(jax.vmap(lambda h: hh.transfer(h.reshape(3, 3), q))(jnp.asarray(mc.samples)))
    centre = np.asarray(hh.transfer(H, q))
    fig, ax = plt.subplots(figsize=(7.5, 5.2))
    ax.plot(*np.asarray(xp0).T, "k.", ms=4, label="the 20 matched points (view 2)")
    for k in range(q.shape[0]):
        ax.plot(*(centre[k] + scale * (cloud[:, k] - centre[k])).T, ",", color="tab:blue", alpha=0.35)
    hh.plot.uncertainty_ellipses(ax, centre, S, k=2, scale=scale)
    ax.plot([], [], color="tab:red", label="2σ ellipse, first order (eq. 23–24)")
    ax.plot([], [], ".", color="tab:blue", label="1000 Monte Carlo re-estimates")
    ax.set_xlim(0, 640)
    ax.set_ylim(480, 0)
    ax.set_aspect("equal")
    ax.set_title(f"Transferred points and their uncertainty: small near the 20 matches, large when extrapolating\n(σ = {sigma:g} px; deviations drawn ×{scale:g})", fontsize=9)
    ax.legend(loc="lower right", fontsize=8)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(OUT, dpi=90, bbox_inches="tight")
    return OUT


if __name__ == "__main__":
    print(main())
