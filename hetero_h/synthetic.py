"""Seeded synthetic two-view scenes with several planes, and correspondence noise.

A scene has two pinhole cameras and `m` planes. Camera 1 is `K [I | 0]` (its frame is the world
frame), camera 2 is `K' [R | t]`, so a point `X` (camera-1 coordinates) is seen at
`x ~ K X` and `x' ~ K'(R X + t)`. Plane `i` is `n_iᵀ X = d_i` with unit normal `n_i` (pointing
away from camera 1, `n_i,3 > 0`) and perpendicular distance `d_i > 0` from camera 1's centre.
Written as `v_iᵀ X + 1 = 0`, i.e. `v_i = −n_i / d_i`, its homography is the canonical form of
eq. 2 in pixels (SPEC §1):

$$H_i = K' (R - t\\, v_i^\\top) K^{-1} = K' (R + t\\, n_i^\\top / d_i) K^{-1},$$

and the `9 × m` matrix of the `vec(H_i)` has rank ≤ 4: every column lies in the span of
`vec(K' R K⁻¹)` and `vec(K' t e_kᵀ K⁻¹)`, `k = 1..3`.

**How points are made.** For each plane a region of image 1 is chosen (an axis-aligned square
of side `w`, or, for near-collinear data, a thin randomly oriented rectangle), points are drawn
uniformly inside it, back-projected onto the plane and projected into image 2. Every point is
visible in both images *by construction*, with fixed shapes: `n_candidates` placements of the
region are drawn and the first one is kept whose four corners (i) lie in image 1, (ii) lie on
rays that meet the plane in front of camera 1, (iii) are in front of camera 2 and (iv) project
inside image 2 (shrunk by `visibility_margin`); camera 2 must also be on camera 1's side of the
plane. The region is convex and both central projections restricted to the plane are projective
maps with positive depth on it, so corners inside imply every point inside. The region size is
drawn once per block of `positions_per_size` candidates, so the size distribution is the
configured one unless a size fits nowhere (then the next size is tried). If no candidate is
valid, `Scene.visible[i]` is False (candidate 0 is used); with the presets this practically never
happens (tested over many scenes) — filter on `scene.visible.all()` if you change the geometry.

Everything is pure JAX with static shapes: `jax.vmap(lambda k: random_scene(k, cfg))(keys)`
batches scenes and `jax.jit(random_scene, static_argnums=1)` compiles one (the config is a
frozen, hashable dataclass). The dtype is JAX's default float (float64 only when the caller
enabled `jax_enable_x64`; this module never changes JAX's configuration).

Noise (SPEC §1, eq. 22): per point the perturbation `(ε_1, ε_2, ε'_1, ε'_2)` of
`(x_1, x_2, x'_1, x'_2)`; [`add_noise`][] draws it and [`noise_covariance`][] returns the
per-point covariance (n, 4, 4) that was used (or the block-diagonal `Π` (4n, 4n) of eq. 23).
"""

import dataclasses
import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from . import _validation as val
from ._linalg import block_diag, eye, sqrt_psd
from .geometry import homogeneous
from .normalization import representative

__all__ = ["SceneConfig", "Scene", "random_scene", "add_noise", "noise_covariance", "PRESETS"]

_HI = jax.lax.Precision.HIGHEST


# --------------------------------------------------------------------------------------------
# configuration


def _range(name, r, *, positive=True):
    if not (isinstance(r, tuple) and len(r) == 2):
        raise TypeError(f"SceneConfig.{name} must be a tuple (lo, hi), got {r!r}")
    lo, hi = (float(v) for v in r)
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi < lo:
        raise ValueError(f"SceneConfig.{name} must be a finite range with lo <= hi, got {r!r}")
    if positive and lo <= 0:
        raise ValueError(f"SceneConfig.{name} must be positive, got {r!r}")
    return (lo, hi)


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """Static description of a random two-view, several-plane scene (frozen and hashable, so it
    can be a static argument of `jax.jit`). All lengths are in the same arbitrary unit as the
    plane distances; image quantities in pixels.

    **Fields:**
    - `n_planes`, `points_per_plane`: `m` and `n` (static shapes of `Scene.x`: (m, n, 2)).
    - `image_size`: `(W, H)` of both images, in pixels.
    - `centered`: if False (default) pixel coordinates run over `[0, W] × [0, H]` and the
      principal point is the image centre `(W/2, H/2)`; if True they run over
      `[−W/2, W/2] × [−H/2, H/2]` with the principal point at `(0, 0)` (the convention of the
      published MATLAB code of the SPEC §5 protocol).
    - `focal_range`: focal lengths of both cameras, drawn independently and uniformly (px).
    - `max_rotation_deg`: the rotation `R` has a uniformly random axis and angle uniform in
      `[0, max_rotation_deg]`. With `look_at=True` it is the perturbation applied after the
      look-at rotation instead.
    - `translation_range`: `‖t‖` (= the baseline `‖C'‖`, camera 2's centre `C' = −Rᵀt`),
      uniform in this range.
    - `translation_max_elevation_deg`: the direction of `C'` has uniform azimuth in the x-y
      plane of camera 1 and elevation (towards the optical axis) uniform in
      `[−e, e]`: 0 is purely sideways motion, 90 allows any direction.
    - `look_at`: if True camera 2 is turned (its x axis kept ⟂ camera 1's y axis) to look at the point
      of camera 1's optical axis at the mean plane distance before the perturbation.
    - `distance_range`: perpendicular distance `d_i` of each plane from camera 1's centre.
    - `tilt_range_deg`: angle between the plane normal and camera 1's optical axis (uniform),
      with uniformly random azimuth.
    - `region_size_range`: side `w` (px in image 1) of the square point region; for near-collinear
      data the length of the strip.
    - `line_spread`: None for square regions; a number `s` makes the region a strip of length `w`
      and half-width `s` px about a randomly oriented line (offsets uniform in `[−s, s]`).
    - `n_candidates`, `positions_per_size`: region placements tried per plane, and how many
      positions are tried per drawn region size (see the module docstring).
    - `visibility_margin`: required distance (px) of every point from the border of image 2.
    """

    n_planes: int = 4
    points_per_plane: int = 50
    image_size: tuple[float, float] = (500.0, 500.0)
    centered: bool = False
    focal_range: tuple[float, float] = (250.0, 350.0)
    max_rotation_deg: float = 10.0
    translation_range: tuple[float, float] = (150.0, 350.0)
    translation_max_elevation_deg: float = 20.0
    look_at: bool = False
    distance_range: tuple[float, float] = (650.0, 1300.0)
    tilt_range_deg: tuple[float, float] = (0.0, 40.0)
    region_size_range: tuple[float, float] = (80.0, 240.0)
    line_spread: float | None = None
    n_candidates: int = 128
    positions_per_size: int = 16
    visibility_margin: float = 0.0

    def __post_init__(self):
        for name in ("n_planes", "points_per_plane", "n_candidates", "positions_per_size"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"SceneConfig.{name} must be a positive int, got {v!r}")
        if self.n_candidates % self.positions_per_size:
            raise ValueError(
                "SceneConfig.n_candidates must be a multiple of positions_per_size, got "
                f"{self.n_candidates} and {self.positions_per_size}"
            )
        if not (
            isinstance(self.image_size, tuple)
            and len(self.image_size) == 2
            and all(isinstance(v, (int, float)) and math.isfinite(v) and v > 0 for v in self.image_size)
        ):
            raise ValueError(f"SceneConfig.image_size must be (W, H) > 0, got {self.image_size!r}")
        _range("focal_range", self.focal_range)
        _range("translation_range", self.translation_range, positive=False)
        if self.translation_range[0] < 0:
            raise ValueError(f"SceneConfig.translation_range must be >= 0, got {self.translation_range!r}")
        _range("distance_range", self.distance_range)
        _range("tilt_range_deg", self.tilt_range_deg, positive=False)
        if not (0 <= self.tilt_range_deg[0] and self.tilt_range_deg[1] < 90):
            raise ValueError(f"SceneConfig.tilt_range_deg must lie in [0, 90), got {self.tilt_range_deg!r}")
        _range("region_size_range", self.region_size_range)
        if max(self.region_size_range) > min(self.image_size):
            raise ValueError(
                f"SceneConfig.region_size_range {self.region_size_range!r} exceeds the image "
                f"size {self.image_size!r}"
            )
        if not (0 <= self.max_rotation_deg <= 180):
            raise ValueError(f"SceneConfig.max_rotation_deg must lie in [0, 180], got {self.max_rotation_deg!r}")
        if not (0 <= self.translation_max_elevation_deg <= 90):
            raise ValueError(
                "SceneConfig.translation_max_elevation_deg must lie in [0, 90], got "
                f"{self.translation_max_elevation_deg!r}"
            )
        if self.line_spread is not None and not self.line_spread > 0:
            raise ValueError(f"SceneConfig.line_spread must be None or > 0, got {self.line_spread!r}")
        if not self.visibility_margin >= 0:
            raise ValueError(f"SceneConfig.visibility_margin must be >= 0, got {self.visibility_margin!r}")

    def replace(self, **changes) -> "SceneConfig":
        """A copy with some fields changed (`dataclasses.replace`)."""
        return dataclasses.replace(self, **changes)

    @property
    def principal_point(self) -> tuple[float, float]:
        """`(c_1, c_2)`: the image centre in this config's pixel coordinates."""
        W, H = self.image_size
        return (0.0, 0.0) if self.centered else (W / 2, H / 2)

    @property
    def image_bounds(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """`((x_min, x_max), (y_min, y_max))` of both images in pixel coordinates."""
        W, H = self.image_size
        c1, c2 = self.principal_point
        return ((c1 - W / 2, c1 + W / 2), (c2 - H / 2, c2 + H / 2))

    # ---------------------------------------------------------------------------- presets

    @classmethod
    def szpak(cls, n_planes: int = 4, points_per_plane: int = 50) -> "SceneConfig":
        """The several-plane protocol of SPEC §5 (Szpak, Chojnacki et al., CVIU 2014 / MVA 2015).

        4 planes, 50 points per plane (all visible in both images), 500×500 images with
        coordinates centred on the principal point (`centered=True`, as in the public code),
        focal lengths uniform in 250–350 (the public code fixes 250 and 350), rotation angle
        ≤ 10°, plane distance 650–1300, square point regions 80–240 px wide anywhere in image 1,
        plane tilt ≤ 40° (the code's two ±30° tilts), baseline 150–350 mostly sideways (the
        code's cameras are 364 apart, sideways).
        """
        return cls(
            n_planes=n_planes,
            points_per_plane=points_per_plane,
            image_size=(500.0, 500.0),
            centered=True,
            focal_range=(250.0, 350.0),
            max_rotation_deg=10.0,
            translation_range=(150.0, 350.0),
            translation_max_elevation_deg=20.0,
            look_at=False,
            distance_range=(650.0, 1300.0),
            tilt_range_deg=(0.0, 40.0),
            region_size_range=(80.0, 240.0),
        )

    @classmethod
    def single_plane(cls, n: int = 50, image: float = 640.0) -> "SceneConfig":
        """One plane, `n` points well spread over an `image`×`image` image (square regions
        50–75 % of the image side), moderate perspective (f 550–650, distance 800–1200,
        tilt ≤ 30°, baseline 100–250 with camera 2 looking at the scene plus ≤ 3° rotation, i.e.
        a total rotation of about 3–17°)."""
        image = float(image)
        return cls(
            n_planes=1,
            points_per_plane=n,
            image_size=(image, image),
            focal_range=(550.0, 650.0),
            max_rotation_deg=3.0,
            translation_range=(100.0, 250.0),
            translation_max_elevation_deg=20.0,
            look_at=True,
            distance_range=(800.0, 1200.0),
            tilt_range_deg=(0.0, 30.0),
            region_size_range=(0.5 * image, 0.75 * image),
        )

    @classmethod
    def small_patch(cls, n: int = 30, patch: float = 80.0, image: float = 640.0) -> "SceneConfig":
        """Hard case: `n` points in one `patch`×`patch` px square of an `image`-px image (the
        geometry of [`single_plane`][]); the 8th singular direction of the DLT is weakly
        determined (SPEC §3)."""
        return cls.single_plane(n=n, image=image).replace(region_size_range=(float(patch), float(patch)))

    @classmethod
    def near_collinear(
        cls, spread: float = 3.0, n: int = 30, length: float = 400.0, image: float = 640.0
    ) -> "SceneConfig":
        """Hard case: `n` points within `±spread` px of a randomly oriented segment of `length`
        px in image 1 (a strip, offsets uniform); `spread → 0` approaches the degenerate
        collinear configuration. Geometry of [`single_plane`][]."""
        return cls.single_plane(n=n, image=image).replace(
            region_size_range=(float(length), float(length)), line_spread=float(spread)
        )

    @classmethod
    def strong_perspective(cls, n: int = 30, image: float = 640.0) -> "SceneConfig":
        """Hard case: a strongly slanted plane (tilt 45–60°) close to the cameras (distance
        200–350, f 400–600) seen from a wide baseline (120–220, camera 2 looking at the
        scene, i.e. a rotation of about 17–50°), `n` points in a square region 200–400 px wide."""
        image = float(image)
        return cls.single_plane(n=n, image=image).replace(
            focal_range=(400.0, 600.0),
            max_rotation_deg=5.0,
            translation_range=(120.0, 220.0),
            distance_range=(200.0, 350.0),
            tilt_range_deg=(45.0, 60.0),
            region_size_range=(200.0, min(400.0, image)),
        )


# --------------------------------------------------------------------------------------------
# scene


class Scene(eqx.Module):
    """A two-view scene with `m` planes and `n` noise-free correspondences per plane (a PyTree;
    under `vmap` every field gains a leading batch axis).

    **Fields:**
    - `K`, `Kp`: (3, 3) intrinsics of views 1 and 2 (zero skew, square pixels).
    - `R` (3, 3), `t` (3,): camera 2 is `K' [R | t]`; camera 1 is `K [I | 0]`.
    - `normals` (m, 3), `distances` (m,): plane `i` is `n_iᵀ X = d_i` (unit `n_i`, `d_i > 0`),
      i.e. `v_iᵀ X + 1 = 0` with `v_i = −n_i/d_i` ([`plane_vectors`][]).
    - `x`, `xp` (m, n, 2): noise-free correspondences of each plane, pixels, `xp ~ H_i x`.
    - `Hs` (m, 3, 3): the true homographies as representatives (`‖H‖_F = 1`, `det H > 0`).
    - `Hs_canonical` (m, 3, 3): `K'(R − t v_iᵀ)K⁻¹` (eq. 2 in pixels, unnormalised), the
      consistent family whose `9 × m` matrix has rank ≤ 4.
    - `region_centers` (m, 2), `region_sizes` (m,), `region_angles` (m,): the region of image 1
      the points were drawn from (side / strip length, orientation in radians).
    - `visible` (m,): True when the region, hence every point, lies inside both images (always,
      unless the candidate search of the module docstring failed).
    """

    K: Float[Array, "3 3"]
    Kp: Float[Array, "3 3"]
    R: Float[Array, "3 3"]
    t: Float[Array, " 3"]
    normals: Float[Array, "m 3"]
    distances: Float[Array, " m"]
    x: Float[Array, "m n 2"]
    xp: Float[Array, "m n 2"]
    Hs: Float[Array, "m 3 3"]
    Hs_canonical: Float[Array, "m 3 3"]
    region_centers: Float[Array, "m 2"]
    region_sizes: Float[Array, " m"]
    region_angles: Float[Array, " m"]
    visible: Bool[Array, " m"]

    @property
    def n_planes(self) -> int:
        return self.x.shape[-3]

    def plane(self, i: int) -> tuple[Float[Array, "n 2"], Float[Array, "n 2"]]:
        """The correspondences `(x, xp)` of plane `i`, each (n, 2)."""
        return self.x[i], self.xp[i]

    @property
    def plane_vectors(self) -> Float[Array, "m 3"]:
        """`v_i = −n_i / d_i` (m, 3): plane `i` is `v_iᵀ X + 1 = 0` (eq. 2)."""
        return -self.normals / self.distances[..., None]

    @property
    def camera_center(self) -> Float[Array, " 3"]:
        """Camera 2's centre `C' = −Rᵀ t` in camera-1 coordinates."""
        return -jnp.einsum("...ji,...j->...i", self.R, self.t)

    def homography_matrix(self, canonical: bool = False) -> Float[Array, "9 m"]:
        """The `9 × m` homography matrix with columns `vec(H_i)` (row-major, SPEC §1), of `Hs` or
        (`canonical=True`) of `Hs_canonical`."""
        Hs = self.Hs_canonical if canonical else self.Hs
        return jnp.swapaxes(Hs.reshape(*Hs.shape[:-2], 9), -1, -2)

    def noisy(self, key, *, sigma=None, sigmas=None, point_cov=None):
        """[`add_noise`][] applied to every plane with independent keys.

        **Arguments:** `key`; exactly one of `sigma`, `sigmas`, or `point_cov` (m, n, 4, 4).

        **Returns:** `(x_noisy, xp_noisy)`, each (m, n, 2).
        """
        m = self.x.shape[0]
        keys = jax.random.split(key, m)
        if point_cov is not None:
            point_cov = val.float_array("point_cov", point_cov)
            if point_cov.shape[:1] != (m,):
                raise ValueError(
                    f"point_cov must have shape {(m, *self.x.shape[1:2], 4, 4)} for a scene, got "
                    f"{tuple(point_cov.shape)}"
                )
            out = [add_noise(keys[i], self.x[i], self.xp[i], point_cov=point_cov[i]) for i in range(m)]
        else:
            out = [add_noise(keys[i], self.x[i], self.xp[i], sigma=sigma, sigmas=sigmas) for i in range(m)]
        return jnp.stack([o[0] for o in out]), jnp.stack([o[1] for o in out])


def _intrinsics(f, pp, dtype):
    one, zero = jnp.ones((), dtype), jnp.zeros((), dtype)
    c1, c2 = (jnp.asarray(c, dtype) for c in pp)
    return jnp.stack([jnp.stack([f, zero, c1]), jnp.stack([zero, f, c2]), jnp.stack([zero, zero, one])])


def _intrinsics_inverse(f, pp, dtype):
    """`K⁻¹` in closed form (no `jnp.linalg.inv`, SPEC §3)."""
    one, zero = jnp.ones((), dtype), jnp.zeros((), dtype)
    c1, c2 = (jnp.asarray(c, dtype) for c in pp)
    return jnp.stack(
        [jnp.stack([1 / f, zero, -c1 / f]), jnp.stack([zero, 1 / f, -c2 / f]), jnp.stack([zero, zero, one])]
    )


def _rodrigues(axis, angle):
    """Rotation by `angle` about the unit vector `axis`."""
    a1, a2, a3 = axis
    z = jnp.zeros_like(a1)
    S = jnp.stack([jnp.stack([z, -a3, a2]), jnp.stack([a3, z, -a1]), jnp.stack([-a2, a1, z])])
    ident = eye(3, dtype=axis.dtype)
    return ident + jnp.sin(angle) * S + (1 - jnp.cos(angle)) * (S @ S)


def _look_at(C, target):
    """World-to-camera rotation whose optical axis points from `C` to `target`, x axis
    perpendicular to camera 1's y axis (no roll)."""
    z = target - C
    z = z / jnp.linalg.norm(z)
    xa = jnp.cross(jnp.array([0.0, 1.0, 0.0], C.dtype), z)
    xa = xa / jnp.linalg.norm(xa)
    ya = jnp.cross(z, xa)
    return jnp.stack([xa, ya, z])


def _cameras(key, cfg: SceneConfig, dtype):
    # one draw for everything (each jax.random call is a separately compiled threefry)
    u = jax.random.uniform(key, (8,), dtype)
    lerp = lambda v, r: r[0] + v * (r[1] - r[0])  # noqa: E731
    f1, f2 = lerp(u[0], cfg.focal_range), lerp(u[1], cfg.focal_range)
    # camera 2's centre: uniform azimuth, elevation and baseline
    az = 2 * np.pi * u[2]
    emax = np.deg2rad(cfg.translation_max_elevation_deg)
    el = emax * (2 * u[3] - 1)
    b = lerp(u[4], cfg.translation_range)
    C = b * jnp.stack([jnp.cos(el) * jnp.cos(az), jnp.cos(el) * jnp.sin(az), jnp.sin(el)])
    # rotation: axis uniform on the sphere, angle uniform in [0, max]
    z, phi = 2 * u[5] - 1, 2 * np.pi * u[6]
    rho = jnp.sqrt(jnp.maximum(1 - z**2, 0.0))
    axis = jnp.stack([rho * jnp.cos(phi), rho * jnp.sin(phi), z])
    R = _rodrigues(axis, np.deg2rad(cfg.max_rotation_deg) * u[7])
    if cfg.look_at:
        target = jnp.array([0.0, 0.0, 0.5 * sum(cfg.distance_range)], dtype)
        R = R @ _look_at(C, target)
    t = -R @ C
    return f1, f2, R, t, C


def _backproject(xr, Kinv, normal, d):
    """Points of plane `nᵀX = d` seen at pixels `xr` (k, 2) by camera 1, and `nᵀ r` of the rays."""
    r = jnp.matmul(homogeneous(xr), Kinv.T, precision=_HI)
    nr = r @ normal
    return d * r / nr[:, None], nr


def _project(X, Kp, R, t):
    X2 = jnp.matmul(X, R.T, precision=_HI) + t
    p = jnp.matmul(X2, Kp.T, precision=_HI)
    return p[:, :2] / p[:, 2:], X2[:, 2]


def _plane(key, cfg: SceneConfig, Kinv, Kp, R, t, C, dtype):
    nc, pps, n = cfg.n_candidates, cfg.positions_per_size, cfg.points_per_plane
    nb = nc // pps
    # one draw for everything, sliced: plane (3), sizes (nb), positions (2 nc), angles (nc), points (2 n)
    u = jax.random.uniform(key, (3 + nb + 3 * nc + 2 * n,), dtype)
    u_plane, u_size = u[:3], u[3 : 3 + nb]
    u_pos = u[3 + nb : 3 + nb + 2 * nc].reshape(nc, 2)
    u_ang = u[3 + nb + 2 * nc : 3 + nb + 3 * nc]
    u_pts = u[3 + nb + 3 * nc :].reshape(n, 2)
    # plane
    lo, hi = np.deg2rad(cfg.tilt_range_deg)
    tilt = lo + (hi - lo) * u_plane[0]
    az = 2 * np.pi * u_plane[1]
    normal = jnp.stack([jnp.sin(tilt) * jnp.cos(az), jnp.sin(tilt) * jnp.sin(az), jnp.cos(tilt)])
    lo, hi = cfg.distance_range
    d = lo + (hi - lo) * u_plane[2]

    # candidate regions: a size per block of positions_per_size, then positions
    lo, hi = cfg.region_size_range
    sizes = jnp.repeat(lo + (hi - lo) * u_size, pps)
    if cfg.line_spread is None:
        angles = jnp.zeros((nc,), dtype)
        half = jnp.stack([sizes / 2, sizes / 2], axis=1)
    else:
        angles = np.pi * u_ang
        half = jnp.stack([sizes / 2, jnp.full_like(sizes, cfg.line_spread)], axis=1)
    cs, sn = jnp.cos(angles), jnp.sin(angles)
    rot = jnp.stack([jnp.stack([cs, -sn], -1), jnp.stack([sn, cs], -1)], -2)  # (nc, 2, 2)
    ext = jnp.stack(
        [jnp.abs(cs) * half[:, 0] + jnp.abs(sn) * half[:, 1], jnp.abs(sn) * half[:, 0] + jnp.abs(cs) * half[:, 1]],
        axis=1,
    )
    (x0, x1), (y0, y1) = cfg.image_bounds
    bmin, bmax = jnp.array([x0, y0], dtype), jnp.array([x1, y1], dtype)
    centers = bmin + ext + u_pos * jnp.maximum(bmax - bmin - 2 * ext, 0.0)
    signs = jnp.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype)
    corners = centers[:, None, :] + jnp.einsum("cij,ckj->cki", rot, signs[None] * half[:, None, :])

    def ok(cn):
        X, nr = _backproject(cn, Kinv, normal, d)
        p2, z2 = _project(X, Kp, R, t)
        m = cfg.visibility_margin
        in1 = jnp.all((cn >= bmin - 1e-9) & (cn <= bmax + 1e-9))
        in2 = jnp.all((p2 >= bmin + m) & (p2 <= bmax - m))
        return in1 & in2 & jnp.all(nr > 0) & jnp.all(z2 > 0)

    same_side = normal @ C < d
    valid = jax.vmap(ok)(corners) & same_side
    idx = jnp.argmax(valid)  # first valid candidate; 0 when there is none

    # points, uniform in the chosen region
    local = (2 * u_pts - 1) * half[idx]
    x = centers[idx] + local @ rot[idx].T
    X, _ = _backproject(x, Kinv, normal, d)
    xp, _ = _project(X, Kp, R, t)
    return normal, d, x, xp, centers[idx], sizes[idx], angles[idx], valid[idx]


def random_scene(key, cfg: SceneConfig) -> Scene:
    """A random scene of `cfg.n_planes` planes with `cfg.points_per_plane` noise-free
    correspondences each (see the module docstring for the geometry and visibility guarantee).

    **Arguments:**
    - `key`: a `jax.random` key; the scene is a deterministic function of it.
    - `cfg`: a [`SceneConfig`][] (static: close over it or mark it static under `jit`).

    **Returns:** a [`Scene`][]: `x`, `xp` (m, n, 2), `Hs` and `Hs_canonical` (m, 3, 3) with
    `Hs_canonical[i] = K'(R − t v_iᵀ)K⁻¹` (eq. 2), `Hs[i]` its representative.
    Works under `jax.vmap` over keys and `jax.jit(random_scene, static_argnums=1)`.
    """
    if not isinstance(cfg, SceneConfig):
        raise TypeError(f"cfg must be a SceneConfig, got {type(cfg).__name__}")
    return _random_scene(key, cfg, jnp.result_type(float))


@functools.partial(jax.jit, static_argnums=(1, 2))
def _random_scene(key, cfg: SceneConfig, dtype) -> Scene:
    # compiled once per (config, dtype), also when called eagerly; inlined under an outer jit
    k_cam, k_planes = jax.random.split(key)
    f1, f2, R, t, C = _cameras(k_cam, cfg, dtype)
    pp = cfg.principal_point
    K, Kinv, Kp = _intrinsics(f1, pp, dtype), _intrinsics_inverse(f1, pp, dtype), _intrinsics(f2, pp, dtype)
    keys = jax.random.split(k_planes, cfg.n_planes)
    normals, ds, x, xp, centers, sizes, angles, visible = jax.vmap(
        lambda k: _plane(k, cfg, Kinv, Kp, R, t, C, dtype)
    )(keys)
    # H_i = K'(R − t v_iᵀ)K⁻¹ with v_i = −n_i/d_i
    G = R[None] + t[None, :, None] * (normals / ds[:, None])[:, None, :]
    Hc = jnp.einsum("ij,mjk,kl->mil", Kp, G, Kinv, precision=_HI)
    Hs = jax.vmap(representative)(Hc)
    return Scene(
        K=K, Kp=Kp, R=R, t=t, normals=normals, distances=ds, x=x, xp=xp, Hs=Hs, Hs_canonical=Hc,
        region_centers=centers, region_sizes=sizes, region_angles=angles, visible=visible,
    )


# --------------------------------------------------------------------------------------------
# noise


def _noise_args(n, sigma, sigmas, point_cov, caller):
    given = [name for name, v in (("sigma", sigma), ("sigmas", sigmas), ("point_cov", point_cov)) if v is not None]
    if len(given) != 1:
        got = "none" if not given else " and ".join(given)
        raise ValueError(
            f"{caller}: give exactly one of sigma (i.i.d. on all 4 coordinates), "
            f"sigmas=(σ1, σ2) (per view) or point_cov (n, 4, 4); got {got}"
        )
    if sigma is not None:
        return "sigma", val.positive("sigma", sigma)
    if sigmas is not None:
        if isinstance(sigmas, (tuple, list)):
            if len(sigmas) != 2:
                raise ValueError(f"sigmas must hold two noise levels (σ1, σ2), got {len(sigmas)}")
            return "sigmas", (val.positive("sigmas[0]", sigmas[0]), val.positive("sigmas[1]", sigmas[1]))
        s = val.positive("sigmas", sigmas, shape=(2,))
        return "sigmas", (s[0], s[1])
    return "point_cov", val.covariance("point_cov", point_cov, (n, 4, 4))


def _count(n):
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n must be a positive int (number of points), got {n!r}")
    return int(n)


def noise_covariance(n: int, *, sigma=None, sigmas=None, point_cov=None, dense: bool = False):
    """The per-point covariance of the noise [`add_noise`][] draws with the same arguments.

    **Arguments:**
    - `n`: number of points.
    - exactly one of `sigma` (i.i.d. σ on all four coordinates), `sigmas=(σ1, σ2)` (σ1 on view
      1, σ2 on view 2) or `point_cov` (n, 4, 4) (returned as validated).
    - `dense`: return the block-diagonal `Π` (4n, 4n) of eq. 23 instead, ordered as the noise
      vector `e` of eq. 22 (per point `(ε_1, ε_2, ε'_1, ε'_2)`, points in order).

    **Returns:** (n, 4, 4) over `(x_1, x_2, x'_1, x'_2)`, or (4n, 4n) with `dense=True`.
    """
    n = _count(n)
    kind, p = _noise_args(n, sigma, sigmas, point_cov, "noise_covariance")
    dtype = jnp.result_type(float)
    if kind == "sigma":
        C = jnp.broadcast_to(p**2 * eye(4, dtype=dtype), (n, 4, 4))
    elif kind == "sigmas":
        s1, s2 = p
        C = jnp.broadcast_to(jnp.diag(jnp.stack([s1, s1, s2, s2]) ** 2).astype(dtype), (n, 4, 4))
    else:
        C = p
    if dense:
        return block_diag(C)
    return C


def add_noise(key, x: Float[Array, "n 2"], xp: Float[Array, "n 2"], *, sigma=None, sigmas=None, point_cov=None):
    """Add zero-mean Gaussian noise to correspondences (SPEC §1, eq. 22).

    **Arguments:**
    - `key`: a `jax.random` key.
    - `x`, `xp`: (n, 2) points of views 1 and 2 (single instance; batch with `jax.vmap`).
    - exactly one of
        - `sigma`: σ > 0, i.i.d. `N(0, σ²)` on all four coordinates;
        - `sigmas=(σ1, σ2)`: σ1 on view 1, σ2 on view 2;
        - `point_cov`: (n, 4, 4) covariance of `(ε_1, ε_2, ε'_1, ε'_2)` per point; it must be
          symmetric positive semi-definite (checked when eager). It is factored by Cholesky; a
          singular (PSD) matrix falls back to its symmetric square root.

    All three modes use the same standard normal draws `z` (n, 4), so `sigma=s` and
    `point_cov = s² I` give identical results. [`noise_covariance`][] returns the covariance.

    **Returns:** `(x_noisy, xp_noisy)`, each (n, 2), the dtype of `x`.
    """
    x = val.points("x", x, min_points=1)
    xp = val.points("xp", xp, min_points=1)
    if x.shape != xp.shape:
        raise ValueError(f"x and xp must hold the same number of points, got {x.shape[0]} and {xp.shape[0]}")
    n = x.shape[0]
    kind, p = _noise_args(n, sigma, sigmas, point_cov, "add_noise")
    return _perturb(key, x, xp, p, kind)


@functools.partial(jax.jit, static_argnums=4)
def _perturb(key, x, xp, p, kind):
    n = x.shape[0]
    dtype = jnp.result_type(x.dtype, xp.dtype)
    z = jax.random.normal(key, (n, 4), dtype)
    if kind == "sigma":
        e = p.astype(dtype) * z
    elif kind == "sigmas":
        s1, s2 = (s.astype(dtype) for s in p)
        e = z * jnp.stack([s1, s1, s2, s2])
    else:
        L = sqrt_psd(p.astype(dtype))
        e = jnp.einsum("nij,nj->ni", L, z, precision=_HI)
    return x + e[:, :2], xp + e[:, 2:]


#: The single-plane scenes the experiments use: name -> (description, `SceneConfig` factory).
PRESETS = {
    "spread50": ("50 points, square region 320–480 px of a 640-px image",
                 lambda: SceneConfig.single_plane(n=50)),
    "spread20": ("20 points, square region 320–480 px of a 640-px image",
                 lambda: SceneConfig.single_plane(n=20)),
    "strong_perspective": ("30 points, tilt 45–60°, close plane, wide baseline",
                           lambda: SceneConfig.strong_perspective()),
    "small_patch": ("30 points in an 80 × 80 px patch of a 640-px image",
                    lambda: SceneConfig.small_patch()),
    "near_collinear": ("30 points within ±3 px of a 400-px segment",
                       lambda: SceneConfig.near_collinear()),
}
