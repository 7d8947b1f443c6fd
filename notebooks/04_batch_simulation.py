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
# # 4. A batch simulation study: does first order hold across many scenes?
#
# One scene says little about the first-order covariance (eq. 23–24); a study runs it over
# many random scenes and noise levels. Everything here is one jitted, vmapped program per
# noise level: scenes are a batch axis of the estimator and trials the batch axis of
# `montecarlo.run`, which streams the moments in chunks (memory does not grow with trials),
# derives trial `t`'s noise from `fold_in(key, t)` only, and can checkpoint and resume.
#
# **Size.** `SCALE = 1` runs in well under a minute on a laptop CPU. On GPUs or several hosts
# set `SCALE = 100` (or more): 100× the scenes and 10× the trials; nothing else changes.

# %%
SCALE = 1

import time

import jax

jax.config.update("jax_enable_x64", True)
import hetero_h as hh

hh.start_cpu_backend_single_threaded()  # jax 0.10.2 CPU: batched LAPACK can deadlock on a multi-thread pool
hh.enable_compilation_cache()  # compiled programs kept on disk for the next run (HETERO_H_CACHE moves it; off turns it off)
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

from hetero_h import montecarlo, synthetic

n_scenes, trials = 8 * SCALE, 400 * min(SCALE, 10)
sigmas = [0.5, 1.0, 2.0, 4.0]
print(jax.devices(), f"{n_scenes} scenes × {trials} trials × {len(sigmas)} noise levels")

# %% [markdown]
# ## Scenes, vmapped
# `random_scene` is traceable, so a batch of scenes is one `vmap` over keys. Errors are
# taken in each scene's Hartley-normalised representation `g = rep(T' H T⁻¹)` (SPEC §4).

# %%
cfg = synthetic.SceneConfig.single_plane(n=30)
scenes = jax.vmap(lambda k: synthetic.random_scene(k, cfg))(jax.random.split(jax.random.key(0), n_scenes))
X0, XP0 = scenes.x[:, 0], scenes.xp[:, 0]                     # (S, n, 2) noise-free points
Tp = jax.vmap(hh.normalization_transform)(XP0)
Ti = jax.vmap(hh.normalization_inverse)(X0)

def g(H, tp, ti):
    return hh.representative(tp @ H @ ti).reshape(9)

def estimator(x, xp):                                          # (S, n, 2) each -> (S, 9)
    return jax.vmap(lambda a, b, tp, ti: g(hh.normalized_dlt(a, b), tp, ti))(x, xp, Tp, Ti)

# first-order prediction per scene at unit σ: tr(G Ξ Ξᵀ Gᵀ)
def predicted_trace(x, xp, H, tp, ti):
    G = jax.jacfwd(lambda h: g(h.reshape(3, 3), tp, ti))(H.reshape(9))
    C = hh.homography_covariance(hh.normalized_dlt_noise_jacobian(x, xp))
    return jnp.trace(G @ C @ G.T)

tr1 = np.asarray(jax.jit(jax.vmap(predicted_trace))(X0, XP0, scenes.Hs[:, 0], Tp, Ti))
ref = np.asarray(jax.vmap(g)(scenes.Hs[:, 0], Tp, Ti)).reshape(-1)

# %% [markdown]
# ## The Monte Carlo
# One `montecarlo.run` per σ over all scenes at once (the output is (S·9,) per trial; the
# streaming mean squared error per scene is read off the diagonal blocks).

# %%
ratios, seconds = [], []
for s in sigmas:   # the σ's are array leaves of the noise model: one compilation serves all
    t0 = time.perf_counter()
    r = montecarlo.run(estimator, X0, XP0, montecarlo.iid(s), trials=trials, key=1, progress=False,
                       reference=ref)
    seconds.append(time.perf_counter() - t0)
    mse = (np.diag(r.cov) + np.asarray(r.bias) ** 2).reshape(n_scenes, 9).sum(1)
    ratios.append(mse / (s**2 * tr1))
ratios = np.array(ratios)                                      # (σ, S)
print(f"first σ (with compilation) {seconds[0]:.1f} s; then {n_scenes * trials:,} estimates in "
      f"{np.median(seconds[1:]):.2f} s per σ ({n_scenes * trials / np.median(seconds[1:]):,.0f} per second)")

# %% [markdown]
# ## Result
# Per scene and σ, the Monte Carlo mean squared error over the first-order trace. Each
# value has a Monte Carlo standard error of about √(2/(8·trials)) (8 degrees of freedom of the
# representative).

# %%
fig, ax = plt.subplots(figsize=(6, 4))
for k in range(n_scenes):
    ax.plot(sigmas, ratios[:, k], "o-", color="tab:blue", alpha=0.4)
ax.axhline(1, color="k", lw=0.8)
ax.set_xscale("log")
ax.set_xlabel("σ (px)")
ax.set_ylabel("MC mse / first-order trace")
ax.set_title(f"normalised DLT, {n_scenes} random scenes, {trials} trials each")
plt.show()
se = np.sqrt(2 / (8 * trials))
for s, row in zip(sigmas, ratios):
    print(f"σ = {s:>3}: median {np.median(row):.3f}, range {row.min():.3f}–{row.max():.3f} (s.e. per value ≈ {se:.3f})")
