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
# # 3. Several planes: the rank-4 constraint and joint estimation
#
# The homographies of m planes between the same two views are `H_i = λ_i K'(R − t v_iᵀ)K⁻¹`
# (eq. 2): all lie in the 4-dimensional span of `vec(K'RK⁻¹)` and `vec(K't vᵀK⁻¹)`, and the
# 9 × m homography matrix has rank ≤ 4 (§2). Pairs of planes give the matrix `M` (eq. 7–8,
# App. B) of rank 3 whose null vector is the translation direction (eq. 9). This notebook
# checks these facts on a synthetic scene, then estimates the homographies jointly.

# %%
import jax

jax.config.update("jax_enable_x64", True)
import hetero_h as hh

hh.start_cpu_backend_single_threaded()  # jax 0.10.2 CPU: batched LAPACK (raw DLT, joint solvers) can deadlock on a multi-thread pool
hh.enable_compilation_cache()  # compiled programs kept on disk for the next run (HETERO_H_CACHE moves it; off turns it off)
import matplotlib.pyplot as plt
import numpy as np

from hetero_h import rank4, synthetic

scene = synthetic.random_scene(jax.random.key(5), synthetic.SceneConfig.szpak(n_planes=6, points_per_plane=40))
Hs = scene.Hs                                    # (6, 3, 3) true homographies (representatives)

# %% [markdown]
# ## The rank facts, noise-free
# Singular values of the 9 × m homography matrix (rank 4 once m ≥ 4) and of `M` (rank 3:
# its null vector is the epipole direction `K't`, since these `Hs` are in pixels).

# %%
print("homography matrix:", np.round(np.linalg.svd(np.asarray(rank4.homography_matrix(Hs)), compute_uv=False), 12))
M = rank4.pair_matrix(Hs)
print("M", M.shape, ":", np.round(np.linalg.svd(np.asarray(M), compute_uv=False), 12))
t = np.asarray(rank4.translation_direction(Hs))
e_true = np.asarray(scene.Kp @ scene.t)
e_true = e_true / np.linalg.norm(e_true)
print(f"angle(t, K't) = {np.degrees(np.arccos(min(1.0, abs(t @ e_true)))):.1e}°")
U = rank4.subspace_from_translation(Hs, t)
res = np.linalg.norm(np.asarray(rank4.homography_matrix(Hs)) - U @ (U.T @ np.asarray(rank4.homography_matrix(Hs))))
print(f"every h_i in span(U): residual {res:.1e}")

# %% [markdown]
# ## With noise: independent versus joint
# σ = 1 px on every point. `joint_homographies` takes the planes as a list of `(x, x')` pairs
# (different point counts allowed). Routes (SPEC §5):
# - `"independent"`: the normalised DLT per plane;
# - `"svd"`: the rank-4 projection of the stacked estimates by plain SVD;
# - `"weighted"`: the fit of a consistent family `A + b w_iᵀ` to the per-plane estimates,
#   weighted by their first-order covariances (the report's covariances put to work);
# - `"ml"` (joint maximum likelihood, the accuracy anchor) and `"wlra"`/`"translation"` are
#   measured in `experiments/multiplane_synthetic`; they are left out here to keep the notebook
#   under a minute. With m = 4 planes the plain SVD projection changes nothing (4 vectors
#   always span a 4-dimensional space: the report's "no gain from the plain rank-4 projection
#   with 4 planes"), which the numbers below show.
#
# Error measure: RMS symmetric transfer error on the noise-free points (pixels).

# %%
# four of the six planes, 40 points each: the real sequence below has four planes too and is
# given as the same padded (4, 40) shape, so each route compiles once for the whole notebook
xs, xps = scene.noisy(jax.random.key(6), sigma=1.0)
planes = [(xs[i], xps[i]) for i in range(4)]
truth = [scene.plane(i) for i in range(4)]
Hi, Ci = hh.joint_homographies(planes, method="independent", return_cov=True)
Hw, Cw = hh.joint_homographies(planes, method="weighted", return_cov=True)
Hs_ = {"independent": Hi, "svd": hh.joint_homographies(planes, method="svd"), "weighted": Hw}
errors = {m: float(np.sqrt(hh.joint.transfer_mse(H_, truth))) for m, H_ in Hs_.items()}
for m, e in errors.items():
    print(f"{m:>12}: {e:.3f} px   ({e / errors['independent']:.3f} × independent)")
assert errors["weighted"] < errors["independent"]
assert abs(errors["svd"] / errors["independent"] - 1) < 1e-6

# %% [markdown]
# One scene is one draw; `experiments/multiplane_synthetic` averages 80 scenes (SPEC §5:
# joint ML / independent ≈ 0.79). The joint estimate also comes with its covariance
# (`return_cov=True`, used above): per plane 9 × 9, scaled by σ̂ pooled over the planes unless
# σ is given. The predicted spread shrinks most for the planes the others constrain best.

# %%
print("√tr C per plane, weighted / independent:",
      np.round(np.sqrt(np.trace(np.asarray(Cw), axis1=1, axis2=2) / np.trace(np.asarray(Ci), axis1=1, axis2=2)), 3))

# %% [markdown]
# ## A real sequence (AdelaideRMF)
# `hh.datasets.load_adelaidermf` reads the labelled matches (set `HETERO_H_DATA`, else
# `../shared/data` is used). If the data are absent this cell says so and stops.

# %%
try:
    seq = hh.datasets.load_adelaidermf("johnsona")
except (FileNotFoundError, OSError) as err:
    seq = None
    print(f"AdelaideRMF not found: {err}")
if seq is not None:
    # one rule for every plane: iterative trimming at 5 σ̂ of the symmetric transfer error
    # (hetero_h.estimate.trim_outliers; planes padded to one length: one compilation); then fit
    # on (up to 40 of) every other point, padded form (x, xp, mask), and test on the rest
    n_max = max(len(a) for a, _ in seq.planes)
    pad = lambda a, n: np.concatenate([np.asarray(a)[:n], np.zeros((n - min(len(a), n), 2))])  # noqa: E731
    X, XP, MASK, held = [], [], [], []
    for a, b in seq.planes:
        keep, _ = hh.estimate.trim_outliers(pad(a, n_max), pad(b, n_max), valid=np.arange(n_max) < len(a))
        idx = np.flatnonzero(keep)
        fit_idx = idx[::2][:40]
        X.append(pad(pad(a, n_max)[fit_idx], 40))
        XP.append(pad(pad(b, n_max)[fit_idx], 40))
        MASK.append(np.arange(40) < len(fit_idx))
        test_idx = np.setdiff1d(idx, fit_idx)
        held.append((pad(a, n_max)[test_idx], pad(b, n_max)[test_idx]))
    padded = (np.stack(X), np.stack(XP), np.stack(MASK))
    print(f"{seq.name}: {len(seq.planes)} labelled planes, fit points {[int(m.sum()) for m in MASK]}, "
          f"held-out points {[len(h[0]) for h in held]}")
    fig, ax = plt.subplots(figsize=(6, 4.5))
    if seq.images is not None:
        ax.imshow(seq.images[0])
    for i, (a, _) in enumerate(seq.planes):
        ax.plot(*np.asarray(a).T, ".", ms=3, label=f"plane {i}")
    ax.legend(fontsize=7)
    ax.set_title("labelled planes, view 1")
    plt.show()
    for name in ("independent", "weighted"):
        H_, _ = hh.joint_homographies(padded, method=name, return_cov=True)
        print(f"{name:>12}: held-out RMS symmetric transfer error {float(np.sqrt(hh.joint.transfer_mse(H_, held))):.3f} px")
