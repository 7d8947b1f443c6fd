"""Small scene generators for the DLT / geometry tests (numpy, float64, seeded).

Local to the tests on purpose: `hetero_h.synthetic` is developed separately, and these tests
must not depend on it. Every function takes a `numpy.random.Generator`.
"""

import functools

import jax
import numpy as np

IMAGE = 640.0  # points lie in a 640 × 640 px image


def rep(H):
    """The representative of SPEC §1 (‖H‖_F = 1, det H > 0), in numpy."""
    H = np.asarray(H, dtype=np.float64)
    H = H / np.linalg.norm(H)
    return -H if np.linalg.det(H) < 0 else H


def hom(x):
    return np.concatenate([x, np.ones(x.shape[:-1] + (1,))], axis=-1)


def apply_h(H, x):
    """Transfer points (…, n, 2) through H (3, 3): π(H x)."""
    y = hom(np.asarray(x, np.float64)) @ np.asarray(H, np.float64).T
    return y[..., :2] / y[..., 2:]


def rotation(rng, max_deg):
    """A random 3-D rotation of angle ≤ max_deg (axis-angle, Rodrigues)."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    a = np.deg2rad(rng.uniform(0.0, max_deg))
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


def intrinsics(rng):
    f = rng.uniform(500.0, 900.0)
    return np.array([[f, 0, IMAGE / 2], [0, f, IMAGE / 2], [0, 0, 1.0]])


def plane_homography(rng, max_deg=15.0):
    """`K'(R − t vᵀ)K⁻¹`: a plane seen from two calibrated cameras, in pixels (unnormalised)."""
    K, Kp = intrinsics(rng), intrinsics(rng)
    R = rotation(rng, max_deg)
    t = rng.normal(scale=0.2, size=3)
    normal = np.array([0.0, 0.0, 1.0]) + rng.normal(scale=0.3, size=3)
    normal /= np.linalg.norm(normal)
    v = normal / rng.uniform(3.0, 8.0)  # plane nᵀX = d, v = n / d
    return Kp @ (R - np.outer(t, v)) @ np.linalg.inv(K)


def general_homography(rng):
    """A random well-conditioned H near a similarity, with mild perspective, in pixels."""
    a = rng.uniform(-np.pi, np.pi)
    s = rng.uniform(0.7, 1.4)
    A = s * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]) + rng.normal(scale=0.1, size=(2, 2))
    c = np.array([IMAGE / 2, IMAGE / 2])
    H = np.eye(3)
    H[:2, :2] = A
    H[:2, 2] = c - A @ c + rng.normal(scale=30.0, size=2)
    H[2, :2] = rng.normal(scale=3e-4, size=2)
    return H


def points(rng, n, kind="image"):
    """`n` points in view 1: `image` uniform in 640 px, `patch` in an 80-px square."""
    if kind == "image":
        return rng.uniform(0.0, IMAGE, size=(n, 2))
    if kind == "patch":
        corner = rng.uniform(100.0, IMAGE - 180.0, size=2)
        return corner + rng.uniform(0.0, 80.0, size=(n, 2))
    raise ValueError(kind)


def near_collinear(rng, n, offset):
    """`n` points spread ±250 px along a random line through the image centre, displaced from it
    by at most `offset` px (offset = 0: exactly collinear up to rounding)."""
    d = rng.normal(size=2)
    d /= np.linalg.norm(d)
    nrm = np.array([-d[1], d[0]])
    t = rng.uniform(-250.0, 250.0, size=n)
    o = rng.uniform(-offset, offset, size=n)
    return IMAGE / 2 + t[:, None] * d + o[:, None] * nrm


def scene(rng, n, *, kind="image", sigma=0.0, H=None, perspective=False):
    """`(H, x, xp)`: noise-free correspondences `xp = π(H x)` plus i.i.d. N(0, σ²) noise on all
    four coordinates. `H` is returned as generated (not normalised)."""
    if H is None:
        H = plane_homography(rng) if perspective else general_homography(rng)
    x0 = points(rng, n, kind)
    xp0 = apply_h(H, x0)
    x = x0 + sigma * rng.normal(size=x0.shape)
    xp = xp0 + sigma * rng.normal(size=xp0.shape)
    return H, x, xp


def similarity(rng, reflect=False):
    """A random similarity `[[sR, t], [0, 1]]` of the image plane (optionally a reflection)."""
    a = rng.uniform(-np.pi, np.pi)
    s = np.exp(rng.uniform(np.log(0.05), np.log(20.0)))
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    if reflect:
        R = R @ np.diag([1.0, -1.0])
    S = np.eye(3)
    S[:2, :2] = s * R
    S[:2, 2] = rng.uniform(-2000.0, 2000.0, size=2)
    return S


def exact_four_point(x, xp):
    """H through exactly four correspondences: the 8 × 8 linear system with h9 = 1."""
    M, b = [], []
    for (u, v), (up, vp) in zip(x, xp, strict=True):
        M.append([u, v, 1, 0, 0, 0, -up * u, -up * v])
        b.append(up)
        M.append([0, 0, 0, u, v, 1, -vp * u, -vp * v])
        b.append(vp)
    h = np.linalg.solve(np.array(M), np.array(b))
    return np.append(h, 1.0).reshape(3, 3)


def rel(a, b):
    """Relative Frobenius difference ‖a − b‖ / ‖b‖."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


@functools.cache
def compiled(name, rows=2, what="value"):
    """One `jax.jit` per (estimator, rows, transformation), shared by all test modules so that
    each shape compiles once per session. `what`: value, info, jacfwd, jacrev."""
    import hetero_h as hh

    f = functools.partial({"dlt": hh.dlt, "normalized_dlt": hh.normalized_dlt}[name], rows=rows)
    if what == "info":
        f = functools.partial(f, return_info=True)
    elif what == "jacfwd":
        f = jax.jacfwd(f, argnums=(0, 1))
    elif what == "jacrev":
        f = jax.jacrev(f, argnums=(0, 1))
    elif what != "value":
        raise ValueError(what)
    return jax.jit(f)
