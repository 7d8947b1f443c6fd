# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 1. A homography, its covariance and the noise level
#
# Chen & Suter (MECSE-32-2005) estimate a plane homography with the normalised DLT
# (eq. 10–13) and give its **first-order covariance** (eq. 14–35) and an estimate of the noise
# level from the residuals (eq. 36–40). This notebook runs that pipeline on one synthetic
# plane, draws the predicted uncertainty of transferred points as ellipses, and checks them
# against a Monte Carlo cloud.
#
# float64 is the caller's choice: `hetero_h` never changes JAX's configuration.

# %%
import jax

jax.config.update("jax_enable_x64", True)
import hetero_h as hh

hh.start_cpu_backend_single_threaded()  # jax 0.10.2 CPU: batched LAPACK (raw DLT, joint solvers) can deadlock on a multi-thread pool
hh.enable_compilation_cache()  # compiled programs kept on disk for the next run (HETERO_H_CACHE moves it; off turns it off)
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

from hetero_h import montecarlo, synthetic

# %% [markdown]
# ## A scene
# `synthetic.random_scene` draws two cameras and a plane, and returns noise-free
# correspondences `x ↔ x'` (pixels) and the true homography as the representative of SPEC §1
# (`‖H‖_F = 1`, `det H > 0`).

# %%
scene = synthetic.random_scene(jax.random.key(7), synthetic.SceneConfig.single_plane(n=30))
x0, xp0 = scene.plane(0)
H_true = scene.Hs[0]
sigma = 1.0                                    # pixels, both views, i.i.d.
x, xp = synthetic.add_noise(jax.random.key(8), x0, xp0, sigma=sigma)
print(x.shape, xp.shape)

# %% [markdown]
# ## Estimate: `hh.fit`
# `hh.fit` runs the normalised DLT (two rows per point, eq. 10–13), the noise Jacobian
# `Δh = Ξ e` (eq. 22) and σ̂ of eq. 40; its `cov` is `Ξ Π Ξᵀ` (eq. 23–24) scaled by σ̂² when no
# noise level is given.

# %%
f = hh.fit(x, xp)
print(f)
print(f.noise_level)                           # σ̂, its degrees of freedom and a reliability measure
err = np.linalg.norm(np.asarray(f.H) - np.asarray(H_true))
print(f"‖H − H_true‖_F = {err:.2e},  √tr C = {np.sqrt(np.trace(np.asarray(f.cov))):.2e}")

# %% [markdown]
# The error is of the size the covariance predicts. A single draw says little; the
# normalised estimation error `(h − h_true)ᵀ C⁺ (h − h_true)` is χ²₈ on average (8 = the
# dimension of the representative's tangent space), which the Monte Carlo below checks.

# %% [markdown]
# ## Transferred points and their uncertainty
# `f.transfer_covariance(q)` is the covariance of `H q` for new points `q` of view 1: the
# contribution of `Δh` plus, by default, the noise of `q` itself.

# %%
q = jnp.asarray(np.stack(np.meshgrid(np.linspace(80, 560, 4), np.linspace(80, 400, 3)), -1).reshape(-1, 2))
pred = f.transfer(q)
S_h = f.transfer_covariance(q, point_noise=False)     # only the estimate's uncertainty

# %% [markdown]
# ## Monte Carlo: do the ellipses hold?
# `montecarlo.run` re-draws the noise, re-estimates H and keeps the samples; we transfer the
# grid `q` with every sample. Trial `t` uses `fold_in(key, t)`: the run is reproducible and
# can be checkpointed.

# %%
def estimator(a, b):
    return hh.normalized_dlt(a, b).reshape(9)

mc = montecarlo.run(estimator, x0, xp0, montecarlo.iid(sigma), trials=2000, key=0, progress=False,
                    store_samples=True, reference=np.asarray(H_true).reshape(9), align_sign=True)
clouds = np.asarray(jax.vmap(lambda h: hh.transfer(h.reshape(3, 3), q))(jnp.asarray(mc.samples)))
f0 = hh.fit(x0, xp0, sigma=sigma)                # the first-order prediction at the noise-free points
S0 = np.asarray(f0.transfer_covariance(q, point_noise=False))

fig, ax = plt.subplots(figsize=(7, 5))
for k in range(q.shape[0]):
    ax.plot(*(clouds[:, k] - np.asarray(hh.transfer(H_true, q))[k] + np.asarray(q)[k]).T, ",",
            color="tab:blue", alpha=0.3)
hh.plot.uncertainty_ellipses(ax, np.asarray(q), S0, k=2, scale=1.0)
ax.set_aspect("equal")
ax.set_title("2σ ellipses (first order, red) vs 2000 Monte Carlo transfers (blue), centred on the grid")
plt.show()

# %% [markdown]
# A number rather than a picture: the ratio of Monte Carlo variance to the first-order
# prediction, per transferred point (trace of the 2×2 covariance).

# %%
emp = np.array([np.cov(clouds[:, k].T) for k in range(q.shape[0])])
ratio = np.trace(emp, axis1=1, axis2=2) / np.trace(S0, axis1=1, axis2=2)
print("MC / first-order variance of the transfer, per grid point:", np.round(ratio, 3))
print(f"Monte Carlo / first-order trace of C(h): {mc.trace / np.trace(np.asarray(f0.cov)):.3f} "
      f"± {mc.se_trace() / np.trace(np.asarray(f0.cov)):.3f}")
assert np.all(np.abs(ratio - 1) < 0.15), ratio        # 2000 trials: s.e. of a variance ratio ≈ 3 %

# %% [markdown]
# ## σ̂ against σ
# Eq. 40 estimates σ from the residuals with 2n − 8 degrees of freedom. Over many noisy draws
# its mean is σ up to the small Jensen bias of the square root.

# %%
def sigma_hat(key):
    a, b = synthetic.add_noise(key, x0, xp0, sigma=sigma)
    return hh.estimate_noise_level(a, b).sigma

s = np.asarray(jax.jit(jax.vmap(sigma_hat))(jax.random.split(jax.random.key(1), 500)))
print(f"mean σ̂ / σ = {s.mean() / sigma:.4f} ± {s.std(ddof=1) / np.sqrt(s.size) / sigma:.4f}")
