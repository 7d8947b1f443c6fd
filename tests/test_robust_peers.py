"""The peer wrappers of the experiment `robust` (`experiments/robust/peers.py`, issue 26): each
installed peer recovers a noise-free homography from a seeded pair with 30 % outliers to
≤ 1e-6 relative (OpenCV's USAC_MAGSAC, float32 inside: 1e-4), marks the inliers, and fails cleanly (None) on too few points; an absent
package is skipped with its reason."""

import numpy as np
import pytest

from hetero_h import experiment as ex

peers = ex.sibling_module(str(ex.experiments_dir() / "robust" / "run.py"), "peers")


def _pair(seed=7, n=100, outliers=0.3):
    rng = np.random.default_rng(seed)
    H = np.array([[1.05, 0.08, 12.0], [-0.04, 0.93, -7.0], [2e-4, -1e-4, 1.0]])
    x = rng.uniform(0.0, 640.0, (n, 2))
    y = np.c_[x, np.ones(n)] @ H.T
    xp = y[:, :2] / y[:, 2:]
    k = int(round(n * (1 - outliers)))
    xp[k:] = rng.uniform(0.0, 640.0, (n - k, 2))  # uniform outliers in image 2
    return x, xp, H, np.arange(n) < k


@pytest.mark.parametrize("name", list(peers.WRAPPERS))
def test_peer_recovers_noise_free_homography(name):
    if name not in peers.available(peers.WRAPPERS):
        pytest.skip(f"{peers.PACKAGES[name]} not installed (the `peers` extra)")
    x, xp, H, truth = _pair()
    Hp, inl = peers.WRAPPERS[name](x, xp, 2.0, 0)
    assert Hp is not None and Hp.shape == (3, 3) and Hp[2, 2] == 1.0
    tol = 1e-4 if name == "USAC_MAGSAC" else 1e-6  # OpenCV's USAC works in float32 (measured 2e-5)
    assert np.max(np.abs(Hp - H)) / np.max(np.abs(H)) <= tol
    assert inl.dtype == bool and inl.shape == (len(x),)
    assert np.all(inl[truth])  # every true inlier found (an outlier may fall within 2 px by chance)
    assert np.sum(inl & ~truth) <= 2
    none, mask = peers.WRAPPERS[name](x[:3], xp[:3], 2.0, 0)
    assert none is None and mask.shape == (3,) and not mask.any()


def test_sequential_labels_two_planes():
    name = next(iter(peers.available(peers.WRAPPERS)), None)
    if name is None:
        pytest.skip("no peer installed (the `peers` extra)")
    x1, xp1, _, _ = _pair(seed=1, n=60, outliers=0.0)
    x2, xp2 = x1[:40] + 3.0, x1[:40] @ np.array([[0.9, 0.1], [-0.1, 0.9]]) + 50.0  # an affine second plane
    labels = peers.sequential(peers.WRAPPERS[name], np.r_[x1, x2], np.r_[xp1, xp2], 2.0, 10)
    assert len(set(labels[:60])) == 1 and len(set(labels[60:])) == 1 and labels[0] != labels[60] and labels.min() >= 0


def test_absent_peers_get_an_absent_row():
    """With no peer package (as after `pip install .` without the `peers` extra) the experiment
    reports each one as absent and still builds its claims."""
    mod = ex.load_experiment("robust")
    cell = dict(ratio=0.5, sigma=1.0, **{m: dict(median=0.5, errors=[0.5], pairs_per_s=1.0) for m in mod.OURS})
    results = dict(cells=[cell], adelaide=dict(skipped="no data"), opencv=None, peers=dict.fromkeys(peers.NEW))
    rows, text = mod.claims(results, mod.settings(True))
    absent = [r for r in rows if r.claim.startswith("peer ")]
    assert [r.claim.split()[1] for r in absent] == list(peers.NEW)
    assert all(r.measured.startswith("absent") and r.holds is None for r in absent)
