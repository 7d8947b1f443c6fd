"""The SVD decomposition of a calibrated homography into its four `(R, t/d, n)` (the route of
[`hetero_h.pose`][]'s module docstring), the rays of pixels and the intrinsics check: the
kernels that `pose`, the joint pose and the joint bound share."""

import jax
import jax.numpy as jnp
import numpy as np

from . import _validation as val
from ._linalg import det3
from ._linalg_extra import svd_thin

_HI = jax.lax.Precision.HIGHEST


def matmul(A, B):
    return jnp.matmul(A, B, precision=_HI)


def _sign_largest(v):
    """`v` with its largest-magnitude entry made positive (locally constant sign)."""
    return v * jnp.where(v[jnp.argmax(jnp.abs(v))] < 0, -1.0, 1.0).astype(v.dtype)


def _safe_sqrt(a):
    return jnp.sqrt(jnp.maximum(a, 0.0))


def solutions(h, K1, K2inv):
    """The four `(R, t/d, n)` of `h` (9,) (module docstring), `Ĥ`'s singular values and the
    pure-rotation flag; smooth in `h` away from repeated singular values."""
    G = matmul(K2inv, matmul(h.reshape(3, 3), K1))
    U, s, Vt = svd_thin(G)
    sgn = jnp.where(det3(G) < 0, -1.0, 1.0).astype(G.dtype)
    Hn = sgn * G / s[1]
    sn = s / s[1]
    v1, v2, v3 = _sign_largest(Vt[0]), Vt[1], _sign_largest(Vt[2])
    a, b = _safe_sqrt(1.0 - sn[2] ** 2), _safe_sqrt(sn[0] ** 2 - 1.0)
    rot = sn[0] - sn[2] < jnp.sqrt(jnp.finfo(G.dtype).eps)
    c = jnp.sqrt(jnp.where(rot, 1.0, sn[0] ** 2 - sn[2] ** 2))

    def one(u):
        n = jnp.cross(v2, u)
        Hv2, Hu = matmul(Hn, v2), matmul(Hn, u)
        R = jnp.outer(Hv2, v2) + jnp.outer(Hu, u) + jnp.outer(jnp.cross(Hv2, Hu), n)
        t = matmul(Hn - R, n)
        flip = jnp.where(n[2] < 0, -1.0, 1.0).astype(n.dtype)
        return R, flip * t, flip * n

    R1, t1, n1 = one((a * v1 + b * v3) / c)
    R2, t2, n2 = one((a * v1 - b * v3) / c)
    Rs = jnp.stack([R1, R2, R1, R2])
    ts = jnp.stack([t1, t2, -t1, -t2])
    ns = jnp.stack([n1, n2, -n1, -n2])
    # pure rotation: the rotation nearest to Ĥ (det +1: sign(det U Vᵀ) = sgn), no t, no n
    R0 = sgn * matmul(U, Vt)
    Rs = jnp.where(rot, jnp.broadcast_to(R0, Rs.shape), Rs)
    ts = jnp.where(rot, 0.0, ts)
    ns = jnp.where(rot, jnp.nan, ns)
    return Rs, ts, ns, sn, rot


def rays(x, Kinv):
    xh = jnp.concatenate([x, jnp.ones_like(x[:, :1])], axis=1)
    return matmul(xh, Kinv.T)


def intrinsics(name, K):
    K = val.float_array(name, K)
    if K.shape != (3, 3):
        raise ValueError(f"{name} must have shape (3, 3), got {tuple(K.shape)}")
    val.check_finite(name, K)
    if val.is_concrete(K):
        Kn = np.asarray(K, np.float64)
        if Kn[2, 2] == 0 or abs(np.linalg.det(Kn)) <= val.degeneracy_tol(K.dtype) * np.abs(Kn).max() ** 3:
            raise ValueError(f"{name} must be an invertible intrinsic matrix with {name}[2, 2] != 0, got "
                             f"{Kn.tolist()}")
    return K / K[2, 2]  # rays K⁻¹(x, 1) then have positive depth for the usual K (K₃₃ > 0)
