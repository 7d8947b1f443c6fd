"""Helpers of an experiment's compute step: running its cells (checkpoint folders, a progress
bar, the scenes, the Monte Carlo of one scene) and its coordinates and estimators (the truth in
the scene's Hartley frame, the registry's estimators). Public names are re-exported by
`hetero_h.experiment`."""

from pathlib import Path
from typing import Any, NamedTuple

import numpy as np


def single_plane_scenes(catalogue: dict, presets, per_preset: int, base_key, *, stride: int = 100) -> list[dict]:
    """Noise-free single-plane scenes for an experiment: for each preset name (a key of
    `catalogue`, name -> (description, `SceneConfig` factory), e.g. `synthetic.PRESETS`) and
    `i < per_preset`, the scene of key `fold_in(base_key, stride · position_in_catalogue + i)`.

    **Returns:** dicts with `id`, `preset`, `index`, `fold_in`, `x`, `xp`, `H` (plane 0).
    """
    import jax

    from . import synthetic as syn

    names = list(catalogue)
    scenes = []
    for preset in presets:
        scfg = catalogue[preset][1]()
        for i in range(per_preset):
            k = stride * names.index(preset) + i
            sc = syn.random_scene(jax.random.fold_in(base_key, k), scfg)
            if not bool(np.all(sc.visible)):
                raise RuntimeError(f"scene {preset}/{i}: no visible placement found")
            x, xp = sc.plane(0)
            scenes.append(dict(id=f"{preset}/{i}", preset=preset, index=i, fold_in=k, x=x, xp=xp, H=sc.Hs[0]))
    return scenes




def nees(e, C, rtol: float = 1e-12):
    """`eᵀ C⁺ e` per draw: `e` (k, d) errors, `C` (k, d, d) their predicted covariances (PSD,
    possibly singular, e.g. a pose covariance of rank d − 1); the pseudo-inverse keeps the
    eigenvalues above `rtol` times the largest. NaN where `C` is not finite."""
    e, C = np.asarray(e, float), np.asarray(C, float)
    out = np.full(e.shape[0], np.nan)
    for i in range(e.shape[0]):
        if np.all(np.isfinite(C[i])):
            w, V = np.linalg.eigh(C[i])
            keep = w > rtol * w[-1]
            y = V[:, keep].T @ e[i]
            out[i] = np.sum(y**2 / w[keep])
    return out


def rotation_error(R, R_true):
    """The angle (radians) of `Rᵀ R_true` (3, 3 each), from the rotation vector: accurate near 0,
    where `arccos` of the trace is not. Traceable (`jit`/`vmap`)."""
    import jax.numpy as jnp

    from .pose import rotation_vector

    return jnp.linalg.norm(rotation_vector(R.T @ R_true))


def pose_truth(sc):
    """The true `θ = (rotation_vector(R), t/‖t‖, N_1 … N_m)` (6 + 3m,) of a
    [`hetero_h.synthetic.Scene`][] in [`hetero_h.pose.joint_pose`][]'s convention,
    `N_i = n_i ‖t‖ / d_i`. Traceable (`jit`/`vmap`)."""
    import jax.numpy as jnp

    from .pose import rotation_vector

    tn = jnp.linalg.norm(sc.t)
    N = sc.normals * tn / sc.distances[:, None]
    return jnp.concatenate([rotation_vector(sc.R), sc.t / tn, N.reshape(-1)])


def checkpoint_dir(out_dir, mode: str) -> Path:
    """`out_dir/checkpoints/<mode>` (created): where the Monte Carlo checkpoints of one run
    size (`"quick"`, `"full"`, ...) live, so that quick and full runs never share one."""
    d = Path(out_dir) / "checkpoints" / mode
    d.mkdir(parents=True, exist_ok=True)
    return d


class Progress:
    """A progress bar over the cells of a run (`tqdm`), or nothing when `enabled` is False.

    `cell(label)` names the cell being computed, `done()` counts it; a context manager (closes
    the bar on exit)."""

    def __init__(self, total: int, desc: str, enabled: bool = True):
        self._bar = None
        if enabled:
            from tqdm.auto import tqdm

            self._bar = tqdm(total=total, desc=desc, unit="cell", dynamic_ncols=True)

    def cell(self, label: str) -> None:
        if self._bar is not None:
            self._bar.set_postfix_str(label, refresh=True)

    def done(self) -> None:
        if self._bar is not None:
            self._bar.update(1)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def scene_cell(estimator, scene: dict, sigma: float, *, seed: int, trials: int, ck_dir,
               name: str = "{stem}", chunk_size: int | None = None, **kwargs):
    """The Monte Carlo of `estimator` on one scene of [`single_plane_scenes`][] at i.i.d. noise
    `sigma` (all four coordinates): `montecarlo.run` with the key
    `fold_in(key(seed), scene["fold_in"])` (the same standard-normal draws at every σ of a
    scene: common random numbers) and the checkpoint `ck_dir / (name + ".npz")`, where `{stem}`
    in `name` stands for `"<preset>_<index>_s<σ>"`. No progress bar (the caller's [`Progress`][]
    counts cells); further keywords go to `montecarlo.run` (`store_samples`, ...).
    **Returns:** its `MCResult`."""
    import jax

    from . import montecarlo as mc

    key = jax.random.fold_in(jax.random.key(seed), scene["fold_in"])
    stem = f"{scene['preset']}_{scene['index']}_s{sigma:g}"
    ck = Path(ck_dir) / (name.format(stem=stem) + ".npz")
    return mc.run(estimator, scene["x"], scene["xp"], mc.iid(sigma), trials=trials, key=key,
                  chunk_size=chunk_size, progress=False, checkpoint=ck, **kwargs)


# --------------------------------------------------------------------------------------------
# writing an experiment: coordinates and estimators


def normalized_representation(H, Tp, Ti):
    """`rep(T′ H T⁻¹)` as a 9-vector (SPEC §1, §4): `H` (3, 3) or (9,) in the coordinates fixed by
    `Tp = T′` and `Ti = T⁻¹` (typically the Hartley normalisation of the noise-free data)."""
    import hetero_h as hh

    return hh.representative(Tp @ H.reshape(3, 3) @ Ti).reshape(9)


def align_sign(y, ref):
    """`y` or `−y`, whichever has a non-negative inner product with `ref` (the sign of a
    homography is not identifiable; Monte Carlo outputs are aligned with the truth)."""
    import jax.numpy as jnp

    return jnp.where(y @ ref < 0, -y, y)


class TruthFrame(NamedTuple):
    """The fixed coordinate change of an experiment scene with its truth (a PyTree, so it can be
    a field of an `eqx.Module` estimator or pass through `jit`): `frame`, the Hartley
    [`Frame`][hetero_h.normalization.Frame] of eq. 12 at the noise-free data (`Tp = T′`,
    `Ti = T⁻¹` its properties here too), the truth `h0` (9,) in pixels and `g0` (9,) in
    normalised coordinates, and `G = ∂g/∂h` (9, 9) at `h0`. Made by [`normalized_frame`][]."""

    frame: Any
    h0: Any
    g0: Any
    G: Any

    @property
    def Tp(self):
        return self.frame.Tp

    @property
    def Ti(self):
        return self.frame.Ti

    def normalized(self, H):
        """[`normalized_representation`][] of `H` in this frame, (9,)."""
        return normalized_representation(H, self.Tp, self.Ti)

    def jacobian(self, h):
        """`∂g/∂h` (9, 9) at `h` (9,), `g` = [`normalized`][TruthFrame.normalized] (`jax.jacfwd`)."""
        import jax

        return jax.jacfwd(self.normalized)(h)


def normalized_frame(x, xp, H0) -> TruthFrame:
    """The [`TruthFrame`][] of a scene with noise-free data `x`, `xp` (n, 2) and truth `H0`
    (3, 3): Hartley's frame (eq. 12), `h0` = `H0` flat, `g0` = `rep(T′ H0 T⁻¹)` flat and
    `G = ∂g/∂h` at `h0`. Jit-compatible."""
    from .normalization import Frame

    fr = Frame.of(x, xp)
    h0 = H0.reshape(9)
    g0 = normalized_representation(H0, fr.Tp, fr.Ti)
    frame = TruthFrame(fr, h0, g0, None)
    return frame._replace(G=frame.jacobian(h0))


def estimator_of(kind: str):
    """The public estimator of the registry name `kind` (`"dlt"` → `hetero_h.dlt`,
    `"normalized_dlt"`, `"gold_standard"`, ...; [`hetero_h.estimators`][])."""
    from . import estimators

    if kind not in estimators.SINGLE_PLANE:
        raise ValueError(f"estimator kind must be one of {sorted(estimators.SINGLE_PLANE)}, got {kind!r}")
    return estimators.get(kind).estimator()


def noise_jacobian_of(kind: str):
    """The public noise Jacobian `Ξ` of the estimator `kind` (eq. 16–25 or eq. 30–35):
    `hetero_h.dlt_noise_jacobian` or `hetero_h.normalized_dlt_noise_jacobian`."""
    import hetero_h as hh

    from . import estimators

    table = {k: e.noise_jacobian for k, e in estimators.SINGLE_PLANE.items() if e.noise_jacobian}
    if kind not in table:
        raise ValueError(f"estimator kind must be one of {sorted(table)}, got {kind!r}")
    return getattr(hh, table[kind])
