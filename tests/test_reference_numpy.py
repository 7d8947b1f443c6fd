"""`normalized_dlt` pinned against an independent NumPy implementation, written from the report
(eq. 10–13, §5.2.1) without any of the library's code, on noisy data."""

import numpy as np
import pytest
from _scenes import scene

import hetero_h as hh


def numpy_normalized_dlt(x, xp, rows):
    """Hartley-normalise each view (centroid to 0, RMS distance √2: l = sqrt(Σ‖x − c‖² / 2n)),
    stack `rows` rows of `x'_h × (H x_h) = 0` per point, take the right singular vector of the
    smallest singular value, undo the normalisation `H = T'⁻¹ H̃ T`, then ‖H‖_F = 1, det H > 0."""

    def transform(p):
        c = p.mean(axis=0)
        l = np.sqrt(np.sum((p - c) ** 2) / (2 * len(p)))
        return np.array([[1 / l, 0, -c[0] / l], [0, 1 / l, -c[1] / l], [0, 0, 1.0]])

    T, Tp = transform(x), transform(xp)
    u = np.c_[x, np.ones(len(x))] @ T.T
    up = np.c_[xp, np.ones(len(xp))] @ Tp.T
    A = []
    for a, (b1, b2, b3) in zip(u, up, strict=True):
        z = np.zeros(3)
        # rows of [x'_h]_× (I ⊗ x_hᵀ): the cross product x'_h × (H x_h), linear in h
        A.append(np.r_[z, -b3 * a, b2 * a])
        A.append(np.r_[b3 * a, z, -b1 * a])
        if rows == 3:
            A.append(np.r_[-b2 * a, b1 * a, z])
    Ht = np.linalg.svd(np.array(A))[2][-1].reshape(3, 3)
    H = np.linalg.solve(Tp, Ht @ T)
    H /= np.linalg.norm(H)
    return H if np.linalg.det(H) > 0 else -H


CASES = [  # (kind, perspective, n, sigma): wide, perspective, small patch, few points
    ("image", False, 30, 1.0),
    ("image", True, 100, 2.0),
    ("patch", False, 25, 0.5),
    ("image", True, 6, 1.0),
]


@pytest.mark.parametrize("rows", [2, 3])
@pytest.mark.parametrize("case", CASES)
def test_normalized_dlt_equals_numpy_reference(case, rows):
    kind, perspective, n, sigma = case
    rng = np.random.default_rng(1000 + 10 * n + rows)
    for _ in range(3):
        H_true, x, xp = scene(rng, n, kind=kind, sigma=sigma, perspective=perspective)
        ref = numpy_normalized_dlt(x, xp, rows)
        H = np.asarray(hh.normalized_dlt(x, xp, rows=rows))
        # the noise moves H well away from the truth, so agreement is not by construction
        assert np.linalg.norm(ref - H_true / np.linalg.norm(H_true) * np.sign(np.linalg.det(H_true))) > 1e-6
        assert np.linalg.norm(H - ref) <= 1e-10
