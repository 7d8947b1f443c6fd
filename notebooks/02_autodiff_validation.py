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
# # 2. Validating the first-order analysis: autodiff, finite differences, Monte Carlo
#
# The report derives the noise Jacobian `Ξ` of the (normalised) DLT by perturbation theory
# (eq. 14–35): `Δh = Ξ e` for image noise `e`. JAX gives three independent routes to check it:
# `jax.jacfwd` of the estimator itself (through its SVD or eigen-solver), central finite
# differences, and Monte Carlo. This notebook runs all three and then shows where first
# order stops holding.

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

scene = synthetic.random_scene(jax.random.key(3), synthetic.SceneConfig.single_plane(n=20))
x0, xp0 = scene.plane(0)
x, xp = synthetic.add_noise(jax.random.key(4), x0, xp0, sigma=1.0)   # noisy data: residual ≠ 0

# %% [markdown]
# ## Eq. 16 versus the exact derivative
# Eq. 16 (`exact=False`) drops the terms proportional to the residual, so it is the exact
# derivative only at noise-free data. `exact=True` keeps them and must equal `jax.jacfwd` of
# `normalized_dlt` at any data.

# %%
def rel(a, b):
    return float(jnp.linalg.norm(a - b) / jnp.linalg.norm(b))

J_ad = hh.autodiff_noise_jacobian(hh.normalized_dlt, x, xp)          # jax.jacfwd, (9, 4n)
J_exact = hh.normalized_dlt_noise_jacobian(x, xp, exact=True)
J_eq16 = hh.normalized_dlt_noise_jacobian(x, xp)
J_ad0 = hh.autodiff_noise_jacobian(hh.normalized_dlt, x0, xp0)
print(f"noisy data:      exact vs jacfwd {rel(J_exact, J_ad):.1e},  eq. 16 vs jacfwd {rel(J_eq16, J_ad):.1e}")
print(f"noise-free data: eq. 16 vs jacfwd {rel(hh.normalized_dlt_noise_jacobian(x0, xp0), J_ad0):.1e}")
assert rel(J_exact, J_ad) < 1e-8 and rel(hh.normalized_dlt_noise_jacobian(x0, xp0), J_ad0) < 1e-8

# %% [markdown]
# ## Finite differences
# A route that knows nothing about JAX's derivative rules: central differences of the
# estimator along a few random noise directions `e`, `(h(x + εe) − h(x − εe)) / 2ε ≈ Ξ e`.

# %%
def h_of(e):
    d = e.reshape(-1, 4)
    return hh.normalized_dlt(x + d[:, :2], xp + d[:, 2:]).reshape(9)

eps = 1e-5
for k in range(3):
    e = jax.random.normal(jax.random.key(100 + k), (4 * x.shape[0],))
    fd = (h_of(eps * e) - h_of(-eps * e)) / (2 * eps)
    print(f"direction {k}: ‖FD − Ξ e‖ / ‖Ξ e‖ = {rel(fd, J_exact @ e):.1e}")

# %% [markdown]
# ## Monte Carlo: the covariance `Ξ Π Ξᵀ`
# At σ = 1 px the predicted covariance (eq. 23–24, evaluated at the noise-free points) and the
# Monte Carlo covariance of the estimate agree to within Monte Carlo error.
#
# Representation (SPEC §4): the pixel representative `‖H‖_F = 1` is dominated by its
# translation entries, so errors are compared in Hartley-normalised coordinates,
# `g(H) = rep(T' H T⁻¹)` with the noise-free `T`, `T'`, and `C_g = G C_h Gᵀ`, `G = ∂g/∂h`.

# %%
Tp, Ti = hh.normalization_transform(xp0), hh.normalization_inverse(x0)
g = lambda h: hh.representative(Tp @ h.reshape(3, 3) @ Ti).reshape(9)
h_true = np.asarray(scene.Hs[0]).reshape(9)
G = np.asarray(jax.jacfwd(g)(jnp.asarray(h_true)))

def g_normalized(a, b):
    return g(hh.normalized_dlt(a, b))

def g_raw(a, b):
    return g(hh.dlt(a, b))

def mc_ratio(est, Xi0, sigma, trials=1500):
    """Monte Carlo E‖g − g_true‖² over the first-order tr(G Ξ Π Ξᵀ Gᵀ), ± its s.e.
    (`est` is defined once, so the jitted Monte Carlo kernel is compiled once per estimator)."""
    r = montecarlo.run(est, x0, xp0, montecarlo.iid(sigma), trials=trials, key=11,
                       progress=False, reference=np.asarray(g(jnp.asarray(h_true))), align_sign=True)
    t = np.trace(G @ np.asarray(hh.homography_covariance(Xi0, sigma=sigma)) @ G.T)
    return r.mse_trace / t, r.se_mse_trace() / t

Xi_n = hh.normalized_dlt_noise_jacobian(x0, xp0)
Xi_r = hh.dlt_noise_jacobian(x0, xp0)
r, se = mc_ratio(g_normalized, Xi_n, 1.0, trials=600)
print(f"normalised DLT, σ = 1: MC mse / first-order trace = {r:.3f} ± {se:.3f}")

# %% [markdown]
# ## Where first order breaks
# The same ratio as σ grows, for the normalised DLT and for the raw DLT in pixels (whose
# design matrix is badly conditioned, SPEC §3): the raw DLT's error grows faster than first
# order predicts.

# %%
sigmas = [0.25, 1.0, 2.0, 4.0]
norm_r = [mc_ratio(g_normalized, Xi_n, s, 600) for s in sigmas]
raw_r = [mc_ratio(g_raw, Xi_r, s, 600) for s in sigmas]
fig, ax = plt.subplots(figsize=(6, 4))
ax.errorbar(sigmas, [a for a, _ in norm_r], [2 * b for _, b in norm_r], marker="o", label="normalised DLT")
ax.errorbar(sigmas, [a for a, _ in raw_r], [2 * b for _, b in raw_r], marker="s", label="raw DLT (pixels)")
ax.axhline(1, color="k", lw=0.8)
ax.set_xscale("log")
ax.set_xlabel("σ (px)")
ax.set_ylabel("MC mse / first-order trace (±2 s.e.)")
ax.legend()
plt.show()
for s, a, b in zip(sigmas, norm_r, raw_r):
    print(f"σ = {s:>4}: normalised {a[0]:.3f} ± {a[1]:.3f}   raw {b[0]:.3f} ± {b[1]:.3f}")
