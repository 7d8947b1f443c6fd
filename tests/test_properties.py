"""Property-based tests (hypothesis, derandomised): how the estimates must transform.

Each example draws a seed and a few discrete choices; the scene itself comes from a seeded
numpy generator (cheaper than drawing arrays, and every failure is reproducible from the seed).
Point counts come from a small set so that each compiled function is reused.
"""

import numpy as np
from _scenes import apply_h, compiled, rel, rep, scene, similarity
from hypothesis import given, settings
from hypothesis import strategies as st

import hetero_h as hh

SETTINGS = settings(max_examples=25, derandomize=True, deadline=None, database=None)

seeds = st.integers(0, 2**32 - 1)
kinds = st.sampled_from(["image", "patch"])
rows_ = st.sampled_from([2, 3])
names = st.sampled_from(["dlt", "normalized_dlt"])
sizes = st.sampled_from([4, 10])


def est(name, rows, x, xp):
    return np.asarray(compiled(name, rows)(x, xp))


@SETTINGS
@given(seed=seeds, kind=kinds, rows=rows_, reflect=st.booleans(), perspective=st.booleans())
def test_normalized_dlt_transforms_under_similarities(seed, kind, rows, reflect, perspective):
    """Noisy data: normalized_dlt(S1 x, S2 x') = rep(S2 H S1⁻¹), H = normalized_dlt(x, x')."""
    rng = np.random.default_rng(seed)
    _, x, xp = scene(rng, 10, sigma=1.0, kind=kind, perspective=perspective)
    S1, S2 = similarity(rng, reflect=reflect), similarity(rng)
    E = est("normalized_dlt", rows, x, xp)
    E2 = est("normalized_dlt", rows, apply_h(S1, x), apply_h(S2, xp))
    assert rel(E2, rep(S2 @ E @ np.linalg.inv(S1))) <= 1e-9


@SETTINGS
@given(seed=seeds, kind=kinds, rows=rows_, name=names)
def test_raw_dlt_and_normalized_dlt_transform_under_rotations_about_origin(seed, kind, rows, name):
    rng = np.random.default_rng(seed)
    _, x, xp = scene(rng, 10, sigma=1.0, kind=kind)
    a, b = rng.uniform(-np.pi, np.pi, 2)
    R1 = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    R2 = np.array([[np.cos(b), -np.sin(b), 0], [np.sin(b), np.cos(b), 0], [0, 0, 1]])
    E = est(name, rows, x, xp)
    E2 = est(name, rows, apply_h(R1, x), apply_h(R2, xp))
    # the raw DLT on the patch has s1/s8 ~ 1e9: rounding allows ~1e-7
    assert rel(E2, rep(R2 @ E @ R1.T)) <= (1e-9 if name == "normalized_dlt" else 1e-6)


@SETTINGS
@given(seed=seeds, kind=kinds, rows=rows_, name=names, n=sizes)
def test_invariant_to_point_permutations(seed, kind, rows, name, n):
    rng = np.random.default_rng(seed)
    _, x, xp = scene(rng, n, sigma=1.0, kind=kind, perspective=True)
    p = rng.permutation(n)
    tol = 1e-10 if name == "normalized_dlt" else 1e-6
    assert rel(est(name, rows, x[p], xp[p]), est(name, rows, x, xp)) <= tol


@SETTINGS
@given(seed=seeds, kind=kinds, rows=rows_, name=names, scale=st.floats(-1e6, 1e6).filter(lambda c: abs(c) > 1e-6))
def test_invariant_to_the_scale_of_the_generating_H(seed, kind, rows, name, scale):
    """H and c·H generate the same correspondences; the noise-free estimate is rep(H) for
    every c (negative included), and noisy estimates do not depend on c."""
    rng = np.random.default_rng(seed)
    H, x, _ = scene(rng, 10, kind=kind, perspective=True)
    E = est(name, rows, x, apply_h(scale * H, x))
    tol = 1e-10 if name == "normalized_dlt" else 1e-6
    assert rel(E, rep(H)) <= tol
    noise = rng.normal(size=x.shape)
    E1 = est(name, rows, x, apply_h(H, x) + noise)
    Ec = est(name, rows, x, apply_h(scale * H, x) + noise)
    assert rel(Ec, E1) <= tol


@SETTINGS
@given(seed=seeds, kind=kinds, rows=rows_, n=sizes)
def test_swapping_the_views_inverts_H_at_noise_free_data(seed, kind, rows, n):
    rng = np.random.default_rng(seed)
    H, x, xp = scene(rng, n, kind=kind, perspective=True)
    E = est("normalized_dlt", rows, xp, x)
    # The default two-row kernel solves the normal matrix AᵀA (issue 11): its accuracy is
    # eps·(s1/s8)² of the normalised design matrix, not eps·s1/s8 (measured 6e-10 for an
    # exact four-point set); bound it by that, with a factor 100.
    _, info = hh.normalized_dlt(xp, x, rows=rows, solver="svd", return_info=True)
    sv = np.asarray(info.singular_values)
    tol = max(1e-10, 100 * np.finfo(np.float64).eps * (sv[0] / sv[7]) ** 2) if rows == 2 else 1e-10
    assert rel(E, rep(np.linalg.inv(H))) <= tol


@SETTINGS
@given(seed=seeds, rows=rows_, name=names, n=sizes)
def test_any_points_give_a_representative_or_nan(seed, rows, name, n):
    """Unrelated random point sets (no model behind them): the estimate is still a
    representative, ‖H‖_F = 1 and det H > 0, or all NaN (a non-OK status under jit)."""
    rng = np.random.default_rng(seed)
    x, xp = rng.uniform(0, 640, (2, n, 2))
    H = est(name, rows, x, xp)
    if np.isfinite(H).all():
        assert abs(np.linalg.norm(H) - 1) <= 1e-12 and np.linalg.det(H) > 0
    else:
        assert np.isnan(H).all()
