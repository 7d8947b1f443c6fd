"""The pair matrix M of several homographies (eq. 7–8, App. B) and its first-order error
(eq. 41–43, App. D); the public names are re-exported by [`hetero_h.rank4`][].

Single instance; batch with `jax.vmap`.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import _validation as val
from ._linalg_extra import eigh
from .normalization import representative

_HI = jax.lax.Precision.HIGHEST


def representatives(Hs):
    """The SPEC §1 representatives of `Hs` (m, 3, 3)."""
    return jax.vmap(representative)(Hs)


# --------------------------------------------------------------------------------------------
# the pair matrix M (eq. 7–8, App. B) and its first-order error (eq. 41–43, App. D)

# Row r of M_ij and its column pair (p, q) of (H_iᵀ l, H_jᵀ l): rows are (c_z, −c_y, c_x) of
# c = [H_iᵀ l]_× H_jᵀ l (SPEC §2); columns of L(l) = (lx², ly², lz², lx ly, lx lz, ly lz).
_ROW_PQ = ((0, 1), (0, 2), (1, 2))
_COL_KK = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))


def _pair_tensor() -> np.ndarray:
    """`T` (18, 9, 9) with `vec(M_ij) = T[:, a, b] h_i[a] h_j[b]` (row-major vec), antisymmetric
    in (a, b). Entry (r, c) of App. B, with its erratum for `M^{3,6}` (SPEC §2):
    `h_{i,3k+p} h_{j,3k'+q} − h_{j,3k+p} h_{i,3k'+q}`, plus the same with k and k' exchanged
    when k ≠ k' (0-based, (p, q) the row's pair, (k, k') the column's)."""
    T = np.zeros((18, 9, 9))
    for r, (p, q) in enumerate(_ROW_PQ):
        for c, (k, kk) in enumerate(_COL_KK):
            terms = [(3 * k + p, 3 * kk + q)] if k == kk else [(3 * k + p, 3 * kk + q), (3 * kk + p, 3 * k + q)]
            for a, b in terms:
                T[6 * r + c, a, b] += 1.0
                T[6 * r + c, b, a] -= 1.0
    return T


_T = _pair_tensor()


def pairs(m: int) -> tuple[np.ndarray, np.ndarray]:
    """Plane indices `(i, j)`, i < j, in the order of eq. 8: (0,1), (0,2), …, (0,m−1), (1,2), …"""
    return np.triu_indices(m, 1)


def pair_blocks(h):
    """`vec(M_ij)` (P, 18) and the Jacobian blocks ∂/∂h_i, ∂/∂h_j (P, 2, 18, 9) for h (m, 9)."""
    i, j = pairs(h.shape[0])
    T = jnp.asarray(_T, h.dtype)
    Ji = jnp.einsum("pab,kb->kpa", T, h[j], precision=_HI)  # linear in h_j
    Jj = jnp.einsum("pab,ka->kpb", T, h[i], precision=_HI)  # linear in h_i
    vecM = jnp.einsum("kpa,ka->kp", Ji, h[i], precision=_HI)
    return vecM, jnp.stack([Ji, Jj], axis=1)


def checked_pair_hs(Hs, route=None, min_planes=2):
    Hs = val.homographies("Hs", Hs, min_planes=min_planes, route=route)
    _check_distinct(Hs, route)
    return Hs, representatives(Hs).reshape(-1, 9)


def _check_distinct(Hs, route):
    """Eager: duplicate planes (h_i = ±h_j) give M_ij = 0; all of them duplicates is a zero
    baseline (M = 0)."""
    if not val.is_concrete(Hs):
        return
    h = np.asarray(Hs, dtype=np.float64).reshape(-1, 9)
    h = h / np.linalg.norm(h, axis=1, keepdims=True)
    tol = val.degeneracy_tol(Hs.dtype)
    i, j = pairs(h.shape[0])
    dup = 1.0 - np.abs(np.sum(h[i] * h[j], axis=1)) <= tol
    where = f" (route {route!r})" if route else ""
    if dup.all():
        raise ValueError(
            f"Hs: all homographies are equal up to scale: zero baseline (or one plane seen "
            f"{h.shape[0]} times); M = 0 and the translation is not determined{where}"
        )
    if dup.any():
        k = int(np.argmax(dup))
        raise ValueError(f"Hs: planes {int(i[k])} and {int(j[k])} have the same homography (duplicate planes){where}")


def pair_matrix(Hs: Float[Array, "m 3 3"]) -> Float[Array, "3P 6"]:
    """The matrix M of eq. 8: the 3×6 blocks `M_ij` of App. B stacked for i < j (P = C(m, 2)).

    Block `M_ij` is defined by `M_ij L(l) = (c_z, −c_y, c_x)` for every 3-vector `l`, where
    `c = [H_iᵀ l]_× H_jᵀ l` and `L(l) = (l_x², l_y², l_z², l_x l_y, l_x l_z, l_y l_z)` (eq. 7;
    App. B with the erratum of SPEC §2). For consistent homographies (common `t`) and `l ⊥ t`,
    `c = 0` (eq. 6), so `span{L(l_1), L(l_2), L_{1,2}}` is a 3-dimensional null space of M.
    The `h_i` are the representatives of SPEC §1 (M is bilinear in them).

    **Arguments:** `Hs` (m, 3, 3), m ≥ 2, any scale and sign, no two equal up to scale.

    **Returns:** M (3·C(m,2), 6); `vec(M)` everywhere in this library is the row-major
    `M.reshape(-1)` (the report's `vec(Mᵀ)` of eq. 41).
    """
    _, h = checked_pair_hs(Hs)
    return pair_blocks(h)[0].reshape(-1, 6)


class PairJacobian(eqx.Module):
    """Φ of eq. 41–42 (App. D), factored: `ζ = vec(M) error = Φ η`, `η = (η_1, …, η_m)` the
    errors of the representatives `h_i` (9m,), `vec(M)` row-major (18·P,).

    Row block of pair p = (i, j) (18 rows, eq. 42) has two non-zero 18×9 blocks
    (App. D's `φ_{i,j,r,2}` and `φ_{i,j,r,4}`, rows r = 1..3 of `M_ij`): `blocks[p, 0] =
    ∂vec(M_ij)/∂h_i` (linear in `h_j`) and `blocks[p, 1] = ∂vec(M_ij)/∂h_j` (linear in `h_i`);
    M is bilinear, so these are exact derivatives, obtained by differentiating App. B.

    - `mv(eta)`: Φ η for η (9m,) → (18P,); `rmv(v)`: Φᵀ v → (9m,).
    - `as_matrix()`: dense Φ (18P, 9m) (small m only).
    """

    blocks: Float[Array, "P 2 18 9"]
    m: int = eqx.field(static=True)

    def mv(self, eta):
        i, j = pairs(self.m)
        e = eta.reshape(self.m, 9)
        out = jnp.einsum("kpa,ka->kp", self.blocks[:, 0], e[i], precision=_HI)
        out = out + jnp.einsum("kpa,ka->kp", self.blocks[:, 1], e[j], precision=_HI)
        return out.reshape(-1)

    def rmv(self, v):
        i, j = pairs(self.m)
        v = v.reshape(-1, 18)
        a = jnp.einsum("kpa,kp->ka", self.blocks[:, 0], v, precision=_HI)
        b = jnp.einsum("kpa,kp->ka", self.blocks[:, 1], v, precision=_HI)
        w = jnp.zeros((self.m, 9), v.dtype).at[i].add(a).at[j].add(b)
        return w.reshape(-1)

    def as_matrix(self, *, max_entries: float = 5e7):
        P = self.blocks.shape[0]
        _dense_ok("Phi", 18 * P * 9 * self.m, max_entries)
        i, j = pairs(self.m)
        F = jnp.zeros((P, 18, self.m, 9), self.blocks.dtype)
        F = F.at[np.arange(P), :, i].set(self.blocks[:, 0]).at[np.arange(P), :, j].set(self.blocks[:, 1])
        return F.reshape(18 * P, 9 * self.m)


def _dense_ok(name, entries, max_entries):
    if entries > max_entries:
        raise ValueError(
            f"{name}: the dense matrix would hold {entries:.3g} entries (> max_entries = "
            f"{max_entries:.3g}); use the factored operator (mv) or raise max_entries"
        )


def pair_matrix_jacobian(Hs: Float[Array, "m 3 3"]) -> PairJacobian:
    """Φ of eq. 41–42 (App. D) at `Hs`, as a factored [`PairJacobian`][]: the derivative of
    `vec(M)` (row-major, (18·C(m,2),)) with respect to the representatives `h_i` (9m,).

    **Arguments:** `Hs` (m, 3, 3), m ≥ 2, any scale and sign.

    **Returns:** a [`PairJacobian`][] (`mv`, `rmv`, `as_matrix`).
    """
    _, h = checked_pair_hs(Hs)
    return PairJacobian(pair_blocks(h)[1], h.shape[0])


class PairMatrixCovariance(eqx.Module):
    """`C_ζ = Φ E(ηηᵀ) Φᵀ` of eq. 43, factored: the Φ blocks and the per-plane covariances
    `Cs` (m, 9, 9) (E(ηηᵀ) is block diagonal, §5.4). Rank ≤ Σ rank(C_i) ≤ 8m, far below 18·C(m,2).

    - `mv(v)`: `C_ζ v` for v (18P,), in O(P) work; `as_matrix()`: dense (18P, 18P), small m only
      (at m = 200 it would hold 1.3·10¹¹ entries).
    - `factor()`: `W` (18P, 9m) with `C_ζ = W Wᵀ`: `W = Φ L`, `L = blockdiag(L_i)`,
      `C_i = L_i L_iᵀ` (eigen-factor, negative rounding eigenvalues clipped). Its columns span
      the range of `C_ζ`; [`hetero_h.wlra.weighted_low_rank`][] uses it to keep the correction
      `vec(M − X) = W z` in that range.
    """

    jacobian: PairJacobian
    Cs: Float[Array, "m 9 9"]
    second_order: Float[Array, "P 18 18"] | None = None

    @property
    def m(self) -> int:
        return self.jacobian.m

    def mv(self, v):
        w = self.jacobian.rmv(v).reshape(self.m, 9)
        out = self.jacobian.mv(jnp.einsum("kab,kb->ka", self.Cs, w, precision=_HI).reshape(-1))
        if self.second_order is not None:
            out = out + jnp.einsum("kpq,kq->kp", self.second_order, v.reshape(-1, 18), precision=_HI).reshape(-1)
        return out

    def kernel_covariance(self, N):
        """Covariance of `vec(M N)` for N (6, k): (3Pk, 3Pk), built from the blocks (the
        operation [`hetero_h.wlra.weighted_low_rank`][] needs; never forms the 18P × 18P matrix)."""
        P, k = self.jacobian.blocks.shape[0], N.shape[1]
        i, j = pairs(self.m)
        G = jnp.einsum("pxrcd,ck->pxrkd", self.jacobian.blocks.reshape(P, 2, 3, 6, 9), N, precision=_HI)
        G = G.reshape(P, 2, 3 * k, 9)
        # Cy[p, q] = Σ_{planes l of both pairs} G_pl C_l G_qlᵀ, through one-hot plane selectors
        # (no scatter: scatters and their transposes were the slow part under autodiff)
        Ei, Ej = (jnp.asarray(np.eye(self.m)[idx], N.dtype) for idx in (i, j))
        GCi = jnp.einsum("pxb,pl->pxlb", jnp.einsum("pxa,pab->pxb", G[:, 0], self.Cs[i], precision=_HI), Ei)
        GCj = jnp.einsum("pxb,pl->pxlb", jnp.einsum("pxa,pab->pxb", G[:, 1], self.Cs[j], precision=_HI), Ej)
        Gi = jnp.einsum("pxb,pl->pxlb", G[:, 0], Ei)
        Gj = jnp.einsum("pxb,pl->pxlb", G[:, 1], Ej)
        Cy = jnp.einsum("pxlb,qylb->pxqy", GCi + GCj, Gi + Gj, precision=_HI).reshape(3 * k * P, 3 * k * P)
        if self.second_order is not None:
            D = jnp.einsum("prcsd,ck,dl->prksl", self.second_order.reshape(P, 3, 6, 3, 6), N, N, precision=_HI)
            Cy = Cy + jax.scipy.linalg.block_diag(*D.reshape(P, 3 * k, 3 * k))
        return Cy

    def plane_factors(self):
        """`L_i` (m, 9, 9) with `C_i = L_i L_iᵀ`."""
        w, V = jax.lax.map(eigh, self.Cs)  # one unbatched eigh per plane (written out under vmap)
        return V * jnp.sqrt(jnp.maximum(w, 0.0))[:, None, :]

    def factor(self, *, max_entries: float = 5e7):
        P = self.jacobian.blocks.shape[0]
        _dense_ok("factor", 18 * P * 9 * self.m, max_entries)
        L = self.plane_factors()
        i, j = pairs(self.m)
        blocks = jnp.stack(
            [jnp.matmul(self.jacobian.blocks[:, 0], L[i], precision=_HI),
             jnp.matmul(self.jacobian.blocks[:, 1], L[j], precision=_HI)], axis=1)
        return PairJacobian(blocks, self.m).as_matrix(max_entries=max_entries)

    def as_matrix(self, *, max_entries: float = 5e7):
        P = self.jacobian.blocks.shape[0]
        _dense_ok("covariance", (18 * P) ** 2, max_entries)
        W = self.factor(max_entries=max_entries)
        C = jnp.matmul(W, W.T, precision=_HI)
        if self.second_order is not None:
            C = C + jax.scipy.linalg.block_diag(*self.second_order)
        return C


def pair_matrix_covariance(
    Hs: Float[Array, "m 3 3"], Cs: Float[Array, "m 9 9"], *, second_order: bool = False
) -> PairMatrixCovariance:
    """Covariance of `vec(M)`: eq. 43, `C_ζ = Φ E(ηηᵀ) Φᵀ`, factored as a [`PairMatrixCovariance`][].

    **Second order.** M is bilinear in the `h_i`, so with independent zero-mean errors `η_i`,
    `M(h + η) = M(h) + Φ η + M(η)` exactly, and the two terms are uncorrelated (third moments
    of independent planes vanish). Hence the exact covariance is eq. 43 plus a block-diagonal
    term, one 18×18 block per pair: `Cov vec(B(η_i, η_j)) = T (C_i ⊗ C_j) Tᵀ`, with `T` the
    18×81 bilinear form of App. B. `second_order=True` adds it. It is O(σ⁴) but makes the
    covariance non-singular: eq. 43 alone has rank ≤ 8m < 18·C(m,2), and weighting M with it is
    ill-posed (see [`translation_direction`][]).

    **Arguments:**
    - `Hs` (m, 3, 3), m ≥ 2, any scale and sign (Φ is evaluated at the representatives).
    - `Cs` (m, 9, 9): covariance of each representative `h_i` (SPEC §1), e.g.
      `homography_covariance(normalized_dlt_noise_jacobian(x_i, xp_i), sigma=σ)`; planes are
      independent (§5.4). The coordinates must be those of `Hs`.
    - `second_order`: add the exact O(σ⁴) term above.

    **Returns:** a [`PairMatrixCovariance`][] (`mv`, `kernel_covariance`, `factor`, `as_matrix`).
    """
    Hs, h = checked_pair_hs(Hs)
    m = h.shape[0]
    Cs = val.covariance("Cs", Cs, (m, 9, 9))
    D = second_order_blocks(Cs) if second_order else None
    return PairMatrixCovariance(PairJacobian(pair_blocks(h)[1], m), Cs, D)


def second_order_blocks(Cs):
    """`T (C_i ⊗ C_j) Tᵀ` (P, 18, 18): covariance of `vec(B(η_i, η_j))` for each pair."""
    i, j = pairs(Cs.shape[0])
    T = jnp.asarray(_T, Cs.dtype)
    return jnp.einsum("pab,kac,kbd,qcd->kpq", T, Cs[i], Cs[j], T, precision=_HI)
