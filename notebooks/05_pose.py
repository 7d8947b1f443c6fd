# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.8
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 5. Camera motion from homographies, with its uncertainty
#
# With calibrated cameras a plane's homography is `H ∝ K' (R + t nᵀ/d) K⁻¹` (`X₂ = R X₁ + t`,
# plane `nᵀX₁ = d`). This notebook decomposes one plane's estimate into its four solutions,
# picks the physical one by cheirality, propagates the estimate's first-order covariance to
# the pose and checks it by Monte Carlo; then it estimates one motion from three planes at
# once (`joint_pose`) and compares it with the best single plane and with the Cramér–Rao
# (KCR) bound of the consistent model (`kcr_bound_joint`).

# %%
import jax

jax.config.update("jax_enable_x64", True)
import hetero_h as hh

hh.start_cpu_backend_single_threaded()  # jax 0.10.2 CPU: batched LAPACK can deadlock on a multi-thread pool
hh.enable_compilation_cache()  # compiled programs kept on disk for the next run (HETERO_H_CACHE moves it; off turns it off)
import jax.numpy as jnp
import numpy as np

from hetero_h import synthetic
from hetero_h.pose import rotation_vector

scene = synthetic.random_scene(jax.random.key(3), synthetic.SceneConfig.szpak(n_planes=3, points_per_plane=30))
K1, K2, sigma = scene.K, scene.Kp, 1.0
x, xp = scene.plane(0)
angle = lambda A, B: float(np.degrees(np.linalg.norm(rotation_vector(A.T @ B))))  # noqa: E731
print("true rotation angle (°):", float(np.degrees(np.linalg.norm(rotation_vector(scene.R)))))

# %% [markdown]
# ## One plane: four solutions, cheirality
#
# `decompose_homography` returns the four `(R, t/d, n)` (two distinct and their negatives).
# The points in front of both cameras rule out two; the other two often both pass with one
# plane (all four share the same normalised H): `info.ambiguous` says so.

# %%
noisy = scene.noisy(jax.random.key(11), sigma=sigma)
f = hh.fit(noisy[0][0], noisy[1][0], sigma=sigma)
R4, t4, n4, info = hh.decompose_homography(f.H, K1, K2, x=noisy[0][0], xp=noisy[1][0], cov=f.cov)
for k in range(4):
    print(f"solution {k}: rotation error {angle(R4[k], scene.R):6.2f}°, in front: {bool(info.passes[k])}")
print("selected:", int(info.selected), " ambiguous:", bool(info.ambiguous))

# %% [markdown]
# ## Its first-order covariance against Monte Carlo
#
# `info.cov[k]` (9, 9) is the covariance of (rotation vector, t/d, n) of solution `k`,
# `J C Jᵀ` with `J = jax.jacfwd` of the decomposition. Over noisy draws the NEES of the
# rotation-vector block should average 3 to first order (on this scene, σ = 1 px and 30 points,
# it comes out about 10 % higher: the second-order terms the first-order analysis drops).

# %%
def rotation_nees(key):
    xs, xps = scene.noisy(key, sigma=sigma)
    xa, xb = xs[0], xps[0]
    g = hh.fit(xa, xb, sigma=sigma)
    R, _, _, inf = hh.decompose_homography(g.H, K1, K2, x=xa, xp=xb, cov=g.cov)
    k = jnp.argmin(jax.vmap(lambda Rk: jnp.linalg.norm(rotation_vector(Rk.T @ scene.R)))(R))  # the true one
    e = rotation_vector(R[k]) - rotation_vector(scene.R)
    return e @ jnp.linalg.solve(inf.cov[k][:3, :3], e)


draws = np.asarray(jax.jit(jax.vmap(rotation_nees))(jax.random.split(jax.random.key(7), 400)))
print(f"rotation NEES: {draws.mean():.2f} ± {draws.std() / np.sqrt(draws.size):.2f} (expected 3)")

# %% [markdown]
# ## Three planes, one motion
#
# `joint_pose` fits `H_i ∝ K' (R + t N_iᵀ) K⁻¹` with one `(R, t)` (`‖t‖ = 1`) for all planes:
# the calibrated consistent model. Its covariance is over `(rotation vector, t, N_1 … N_m)`.

# %%
planes = [(noisy[0][i], noisy[1][i]) for i in range(3)]
R, t, N, jinfo = hh.joint_pose(planes, K1, K2, sigma=sigma)
print("joint rotation error (°):", round(angle(R, scene.R), 3))
for i, (a, b) in enumerate(planes):
    g = hh.fit(a, b, sigma=sigma)
    Ri, *_ = hh.decompose_homography(g.H, K1, K2, x=a, xp=b)
    print(f"plane {i} alone, nearest solution (°):", round(min(angle(Ri[k], scene.R) for k in range(4)), 3))
sd_rot = np.degrees(np.sqrt(np.trace(np.asarray(jinfo.cov)[:3, :3])))
print(f"joint first-order s.d. of the rotation vector: {sd_rot:.3f}°")

# %% [markdown]
# ## Against the bound
#
# `kcr_bound_joint` is the Cramér–Rao bound of the consistent model with the points as nuisance
# parameters; with `K1`, `K2` its `pose` field bounds the same `(rotation vector, t, N)`. The
# "ml" joint pose reaches it to first order; the default "weighted" within a fraction of a percent.

# %%
bound = hh.kcr_bound_joint(scene.Hs, [scene.plane(i) for i in range(3)], sigma=sigma, K1=K1, K2=K2)
print("trace of the joint covariance / trace of the bound:",
      round(float(np.trace(np.asarray(jinfo.cov)) / np.trace(np.asarray(bound.pose))), 3))
