"""Tests of hetero_h.datasets (AdelaideRMF). Expected values are the table of
/work/shared/data/adelaidermf/README.md, pasted here. Tests that need the data skip when the
data folder is absent; the rest (names, errors) always run."""

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hetero_h
from hetero_h import datasets

# name: (N, points per plane 1..K, outliers, image (H, W) or None, per-plane DLT transfer RMS px)
TABLE = {
    "barrsmith": (241, (52, 23), 166, (682, 909), (4.10, 3.20)),
    "bonhall": (
        1068,
        (105, 304, 61, 339, 77, 116),
        66,
        (490, 653),
        (0.62, 0.65, 0.71, 0.59, 0.56, 0.51),
    ),
    "bonython": (198, (52,), 146, (512, 682), (2.40,)),
    "elderhalla": (214, (38, 46), 130, (512, 682), (6.47, 2.21)),
    "elderhallb": (255, (42, 28, 63), 122, (341, 455), (1.82, 0.95, 1.66)),
    "hartley": (320, (90, 33), 197, (375, 500), (2.20, 1.38)),
    "johnsona": (373, (77, 91, 69, 58), 78, None, (5.58, 0.80, 2.70, 1.16)),
    "johnsonb": (
        649,
        (20, 77, 291, 69, 41, 15, 58),
        78,
        None,
        (10.66, 5.58, 1.86, 2.70, 7.89, 1.41, 1.16),
    ),
    "ladysymon": (237, (108, 52), 77, (512, 682), (4.37, 1.98)),
    "library": (215, (50, 46), 119, (341, 455), (1.80, 1.53)),
    "napiera": (302, (30, 82), 190, (341, 455), (0.93, 3.17)),
    "napierb": (259, (49, 36, 72), 102, (426, 568), (10.27, 3.41, 3.42)),
    "neem": (241, (64, 43, 46), 88, (426, 568), (2.98, 1.51, 4.32)),
    "nese": (254, (92, 77), 85, (426, 568), (1.65, 0.80)),
    "oldclassicswing": (379, (185, 71), 123, (512, 682), (1.46, 0.78)),
    "physics": (106, (58,), 48, (512, 682), (4.98,)),
    "sene": (250, (86, 46), 118, (341, 455), (2.23, 0.88)),
    "unihouse": (2084, (500, 87, 496, 500, 156), 345, (735, 980), (0.75, 1.58, 0.53, 0.48, 0.43)),
    "unionhouse": (332, (78,), 254, (341, 455), (1.96,)),
}
NAMES = sorted(TABLE)
MAT_NAMES = [n for n in NAMES if TABLE[n][3] is not None]
TXT_NAMES = [n for n in NAMES if TABLE[n][3] is None]


def _rmf_dir() -> Path:
    try:
        return datasets.adelaidermf_dir()
    except FileNotFoundError as e:
        pytest.skip(f"AdelaideRMF data folder absent (set HETERO_H_DATA to run these tests): {e}")


@pytest.fixture(scope="module")
def rmf_dir() -> Path:
    return _rmf_dir()


@pytest.fixture(scope="module")
def sequences(rmf_dir) -> dict:
    """All 19 sequences without images (together well under a second)."""
    return {n: datasets.load_adelaidermf(n, images=False) for n in NAMES}


# --- no data needed ------------------------------------------------------------------------


def test_names_sorted_and_complete(monkeypatch, tmp_path):
    monkeypatch.setenv(datasets.ENV_VAR, str(tmp_path / "nowhere"))  # must not need the data
    names = datasets.adelaidermf_names()
    assert names == NAMES
    assert len(names) == 19
    names.append("mutated")  # a fresh list each call
    assert datasets.adelaidermf_names() == NAMES


@pytest.mark.parametrize("bad", ["bonhal", "Bonhall", "johnssona", ""])
def test_unknown_name(bad):
    with pytest.raises(
        ValueError, match=r"Unknown AdelaideRMF sequence.*valid names: barrsmith, bonhall"
    ):
        datasets.load_adelaidermf(bad)


@pytest.mark.parametrize("bad", [3, None, b"bonhall", Path("bonhall")])
def test_name_wrong_type(bad):
    with pytest.raises(TypeError, match="name must be a str"):
        datasets.load_adelaidermf(bad)


def test_root_wrong_type():
    with pytest.raises(TypeError, match="root must be a str or os.PathLike"):
        datasets.data_root(42)


def test_missing_root_argument(tmp_path, monkeypatch):
    monkeypatch.setenv(datasets.ENV_VAR, str(tmp_path))  # an explicit root beats the env var
    missing = tmp_path / "no_such_folder"
    with pytest.raises(FileNotFoundError) as info:
        datasets.load_adelaidermf("bonhall", root=missing)
    msg = str(info.value)
    assert str(missing) in msg and "root argument" in msg and "no such directory" in msg
    assert "HETERO_H_DATA=/path/to/data" in msg and "root=" in msg
    with pytest.raises(
        FileNotFoundError, match=r"(?s)Data folder not found.*HETERO_H_DATA=/path/to/data"
    ):
        datasets.data_root(missing)


def test_root_without_the_data(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"(?s)has no adelaidermf/ folder.*HETERO_H_DATA="):
        datasets.load_adelaidermf("bonhall", root=tmp_path)
    assert datasets.data_root(tmp_path) == tmp_path  # the data folder itself exists


def test_missing_env_var_folder(tmp_path, monkeypatch):
    missing = tmp_path / "nope"
    monkeypatch.setenv(datasets.ENV_VAR, str(missing))
    with pytest.raises(FileNotFoundError, match=r"nope \(environment variable HETERO_H_DATA\)"):
        datasets.load_adelaidermf("neem")
    with pytest.raises(FileNotFoundError, match="nope"):
        datasets.data_root()


def test_defaults_list_every_place(tmp_path, monkeypatch):
    monkeypatch.delenv(datasets.ENV_VAR, raising=False)
    work = tmp_path / "checkout"
    work.mkdir()
    monkeypatch.chdir(work)
    places = [p for p, _ in datasets._candidates(None)]
    assert places[0] == Path(hetero_h.__file__).resolve().parents[2] / "shared" / "data"
    assert places[-1] == tmp_path / "shared" / "data"
    # With the defaults hidden, the error names both.
    monkeypatch.setattr(
        datasets, "_default_candidates", lambda: [(tmp_path / "a", "one"), (tmp_path / "b", "two")]
    )
    with pytest.raises(FileNotFoundError) as info:
        datasets.load_adelaidermf("nese")
    assert str(tmp_path / "a") in str(info.value) and str(tmp_path / "b") in str(info.value)


def test_import_is_light():
    code = "import sys, hetero_h; sys.exit('scipy.io' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], timeout=120).returncode == 0


# --- with the data -------------------------------------------------------------------------


@pytest.mark.parametrize("name", NAMES)
def test_counts_match_readme(sequences, name):
    n, sizes, n_out, size, _ = TABLE[name]
    seq = sequences[name]
    assert seq.name == name
    assert seq.n_planes == len(sizes) == len(seq.planes)
    assert seq.plane_sizes == sizes
    assert seq.n_outliers == n_out
    assert seq.n_points == n == sum(sizes) + n_out
    assert seq.image_size == size
    assert seq.images is None  # images=False
    for x, xp in [*seq.planes, seq.outliers]:
        for a in (x, xp):
            assert a.dtype == np.float64 and a.ndim == 2 and a.shape[1] == 2
            assert np.all(np.isfinite(a))
        assert x.shape == xp.shape
    assert seq.labels.dtype == np.int64 and seq.labels.shape == (n,)
    assert np.array_equal(np.bincount(seq.labels), [n_out, *sizes])
    if size is not None:  # points lie inside the images (pixels, 0.5 px margin)
        x, xp, _ = seq.all_points()
        for a in (x, xp):
            assert a.min() >= 0 and np.all(a.max(axis=0) <= np.array(size[::-1]) + 0.5)
    assert (seq.scores is None) == (name in TXT_NAMES)
    if seq.scores is not None:
        assert seq.scores.shape == (n,) and np.all(np.isfinite(seq.scores))


@pytest.mark.parametrize("name", MAT_NAMES)
def test_images(rmf_dir, name):
    h, w = TABLE[name][3]
    seq = datasets.load_adelaidermf(name)
    img1, img2 = seq.images
    assert img1.shape == img2.shape == (h, w, 3)
    assert img1.dtype == img2.dtype == np.uint8
    assert seq.image_size == (h, w)


@pytest.mark.parametrize("name", TXT_NAMES)
def test_johnson_has_no_images(rmf_dir, name):
    seq = datasets.load_adelaidermf(name, images=True)
    assert seq.images is None and seq.image_size is None and seq.scores is None
    assert (
        seq.source.name == {"johnsona": "johnssona_pts.txt", "johnsonb": "johnssonb_pts.txt"}[name]
    )


@pytest.mark.parametrize("name", ["bonhall", "unionhouse", "johnsonb"])
def test_file_order_kept(rmf_dir, sequences, name):
    seq = sequences[name]
    if name in TXT_NAMES:
        raw = np.loadtxt(seq.source)
        data, labels = raw[:, :6], raw[:, 6]
    else:
        import scipy.io

        m = scipy.io.loadmat(seq.source, variable_names=["data", "label"])
        data, labels = m["data"].T, m["label"].ravel()
    x, xp, lab = seq.all_points()
    np.testing.assert_array_equal(x, data[:, 0:2])
    np.testing.assert_array_equal(xp, data[:, 3:5])
    np.testing.assert_array_equal(lab, labels)
    for k, (xk, xpk) in enumerate(seq.planes, start=1):
        np.testing.assert_array_equal(xk, data[labels == k, 0:2])
        np.testing.assert_array_equal(xpk, data[labels == k, 3:5])


@jax.jit  # one compile per plane size; far quicker than eager dispatch here
def _dlt_transfer_error(x, xp):
    return hetero_h.transfer_error(hetero_h.normalized_dlt(x, xp), x, xp)


@pytest.mark.parametrize("name", ["bonhall", "napiera", "johnsona"])
def test_dlt_transfer_rms_matches_readme(sequences, name):
    """The README's sanity column: per-plane normalised DLT, RMS one-sided transfer error."""
    for (x, xp), expected in zip(sequences[name].planes, TABLE[name][4], strict=True):
        e = np.asarray(_dlt_transfer_error(jnp.asarray(x), jnp.asarray(xp)))
        assert abs(np.sqrt(np.mean(e**2)) - expected) <= 0.05


def test_env_var_and_root_forms(rmf_dir, sequences, tmp_path, monkeypatch):
    """HETERO_H_DATA is honoured; root may be the folder holding adelaidermf/ or adelaidermf/
    itself; an explicit root beats the environment variable."""
    link_parent = tmp_path / "mydata"
    link_parent.mkdir()
    (link_parent / "adelaidermf").symlink_to(rmf_dir, target_is_directory=True)
    renamed = tmp_path / "rmf_elsewhere"
    renamed.symlink_to(rmf_dir, target_is_directory=True)
    ref = sequences["nese"].all_points()

    monkeypatch.setenv(datasets.ENV_VAR, str(link_parent))
    assert datasets.data_root() == link_parent
    assert datasets.adelaidermf_dir() == link_parent / "adelaidermf"
    seq = datasets.load_adelaidermf("nese", images=False)
    assert seq.source == link_parent / "adelaidermf" / "nese.mat"
    for a, b in zip(seq.all_points(), ref, strict=True):
        np.testing.assert_array_equal(a, b)

    monkeypatch.setenv(datasets.ENV_VAR, str(renamed))  # adelaidermf/ itself, under another name
    assert datasets.load_adelaidermf("johnsona").source.parent.parent == renamed

    monkeypatch.setenv(datasets.ENV_VAR, str(tmp_path / "missing"))
    seq = datasets.load_adelaidermf("nese", root=str(link_parent), images=False)
    assert seq.source.parent == link_parent / "adelaidermf"
    assert datasets.load_adelaidermf("nese", root=renamed, images=False).n_points == 254


def test_missing_file_in_found_folder(rmf_dir, tmp_path):
    partial = tmp_path / "adelaidermf"
    partial.mkdir()
    (partial / "nese.mat").symlink_to(rmf_dir / "nese.mat")
    assert datasets.load_adelaidermf("nese", root=tmp_path, images=False).n_points == 254
    with pytest.raises(
        FileNotFoundError, match=r"bonhall\.mat not found.*lacks sequence 'bonhall'"
    ):
        datasets.load_adelaidermf("bonhall", root=tmp_path)


def test_frozen_read_only_and_repr(sequences):
    seq = sequences["bonhall"]
    with pytest.raises(dataclasses.FrozenInstanceError):
        seq.name = "other"
    with pytest.raises(ValueError, match="read-only"):
        seq.planes[0][0][0, 0] = 0.0
    x, _, _ = seq.all_points()
    x[0, 0] = 0.0  # copies are writable
    assert repr(seq) == (
        "AdelaideRMF('bonhall', 1068 correspondences, planes [105, 304, 61, 339, 77, 116], "
        "66 outliers, images 490x653 (not loaded))"
    )
    assert repr(sequences["johnsona"]).endswith("78 outliers, no images)")
    assert os.fspath(seq.source).endswith("bonhall.mat")
