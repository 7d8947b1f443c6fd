"""`hetero_h.io.read_matches`, `hetero_h.estimate` and the commands `hetero-h estimate` / `show`.

Compile budget: one plane size (40) for the single-plane fits, one two-plane shape (2 × 30) for
the joint fit; the error cases never reach JAX.
"""

import importlib.util
import json
import re
import shlex
import shutil
from pathlib import Path

import numpy as np
import pytest
import scipy.io
from _scenes import apply_h, intrinsics, rep, rotation
from scipy import stats

from hetero_h import cli
from hetero_h import estimate as est
from hetero_h.io import read_matches

SIGMA = 0.5
N = 40
# NEES of the 9-vector h against its rank-8 covariance is χ²₈ to first order; one draw per
# plane, bound at its 99.9 % point (k written: P(fail | correct) = 1e-3 per plane).
NEES_BOUND = float(stats.chi2.ppf(0.999, 8))


def _scene(rng, planes=1, n=N, sigma=SIGMA):
    """Matches of `planes` planes seen by two cameras (consistent H_i = K'(R − t v_iᵀ)K⁻¹)."""
    K, Kp = intrinsics(rng), intrinsics(rng)
    R, t = rotation(rng, 10.0), np.array([0.4, 0.1, 0.05])
    Hs, xs, xps = [], [], []
    for _ in range(planes):
        nrm = np.array([0.0, 0.0, 1.0]) + rng.normal(scale=0.4, size=3)
        v = nrm / np.linalg.norm(nrm) / rng.uniform(3.0, 6.0)
        H = Kp @ (R - np.outer(t, v)) @ np.linalg.inv(K)
        x = rng.uniform(40, 600, (n, 2))
        xps.append(apply_h(H, x) + rng.normal(scale=sigma, size=(n, 2)))
        xs.append(x + rng.normal(scale=sigma, size=(n, 2)))
        Hs.append(rep(H))
    return Hs, xs, xps


def _readme_commands() -> list[list[str]]:
    """The `hetero-h` command lines of the README's section on `hetero-h estimate`."""
    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    m = re.search(r"## Your own matches: `hetero-h estimate`.*?```bash\n(.*?)```", text, re.S)
    assert m, "README lost its hetero-h estimate example"
    return [shlex.split(line)[1:] for line in m.group(1).splitlines() if line.startswith("hetero-h ")]


def _nees(H, C, H_true):
    h, h0 = np.asarray(H).ravel(), np.asarray(H_true).ravel()
    d = h - h0 if h @ h0 >= 0 else h + h0
    return float(d @ np.linalg.pinv(np.asarray(C), rcond=1e-10, hermitian=True) @ d)


@pytest.fixture(scope="module")
def one_plane(tmp_path_factory):
    rng = np.random.default_rng(7)
    (H,), (x,), (xp,) = _scene(rng)
    path = tmp_path_factory.mktemp("one") / "matches.csv"
    np.savetxt(path, np.c_[x, xp], delimiter=",", header="x,y,xp,yp", comments="")
    return H, x, xp, path


# --------------------------------------------------------------------------------------------
# reading


def test_read_formats_agree(tmp_path, one_plane):
    _, x, xp, csv = one_plane
    lab = np.repeat([1, 2, -1, 1], N // 4)
    a = np.c_[x, xp, lab]
    files = {}
    np.savetxt(tmp_path / "t.tsv", a, delimiter="\t", fmt="%.17g")
    files["tsv"] = (tmp_path / "t.tsv", {})
    np.savetxt(tmp_path / "w.txt", a, fmt="%.17g", header="comment line")  # '#' header skipped
    files["txt"] = (tmp_path / "w.txt", {})
    (tmp_path / "n.csv").write_text("plane;x1;y1;x2;y2\n" + "\n".join(
        ";".join([str(int(r[4]))] + [repr(float(v)) for v in r[:4]]) for r in a))
    files["named"] = (tmp_path / "n.csv", {"plane_column": "plane"})
    np.save(tmp_path / "a.npy", a)
    files["npy"] = (tmp_path / "a.npy", {})
    np.savez(tmp_path / "a.npz", x=x, xp=xp, labels=lab)
    files["npz"] = (tmp_path / "a.npz", {})
    scipy.io.savemat(tmp_path / "a.mat", {"x": x, "xp": xp, "labels": lab})
    files["mat"] = (tmp_path / "a.mat", {})
    d = np.r_[x.T, np.ones((1, N)), xp.T, np.ones((1, N))]
    scipy.io.savemat(tmp_path / "rmf.mat", {"data": d, "label": np.where(lab < 0, 0, lab)[None]})
    files["adelaidermf"] = (tmp_path / "rmf.mat", {})
    for name, (path, kw) in files.items():
        rx, rxp, rl = read_matches(path, **kw)
        np.testing.assert_allclose(rx, x, rtol=1e-15, err_msg=name)
        np.testing.assert_allclose(rxp, xp, rtol=1e-15, err_msg=name)
        np.testing.assert_array_equal(rl, lab, err_msg=name)
    rx, rxp, rl = read_matches(csv)  # header, 4 columns: one plane
    np.testing.assert_allclose(np.c_[rx, rxp], np.c_[x, xp], rtol=1e-15)
    assert rl.tolist() == [0] * N


def test_plane_column_none_ignores_a_fifth_column(tmp_path, one_plane):
    """Issue 26: a 5th numeric column (scores) is read as labels by default; `plane_column=
    "none"` (`--plane-column none`) reads the first 4 columns as coordinates and ignores the
    rest, for text and array files; a non-integer 5th column names that way out; `--detect`
    on labelled data names its flag as spelled."""
    _, x, xp, _ = one_plane
    score = np.linspace(0.1, 0.9, N)
    a = np.c_[x, xp, score]
    np.savetxt(tmp_path / "s.csv", a, delimiter=",", fmt="%.17g")
    np.save(tmp_path / "s.npy", np.c_[a, score])  # 6 columns: both extra ones ignored
    with pytest.raises(ValueError, match="--plane-column none"):
        read_matches(tmp_path / "s.csv")
    for name, kw in (("s.csv", {"plane_column": "none"}), ("s.npy", {"plane_column": "None"})):
        rx, rxp, rl = read_matches(tmp_path / name, **kw)
        np.testing.assert_allclose(np.c_[rx, rxp], np.c_[x, xp], rtol=1e-15, err_msg=name)
        assert rl.tolist() == [0] * N
    lab = np.repeat([0, 1], N // 2)
    np.savetxt(tmp_path / "l.csv", np.c_[x, xp, lab], delimiter=",", fmt="%.17g")
    with pytest.raises(ValueError, match="--detect robust is for unlabelled matches.*--plane-column none"):
        est.run_file(tmp_path / "l.csv", detect="robust")


def _bad_files(tmp_path, x, xp):
    good = [f"{a:.3f},{b:.3f},{c:.3f},{d:.3f}" for (a, b), (c, d) in zip(x, xp, strict=True)]
    cases = {}

    def text(name, lines):
        p = tmp_path / name
        p.write_text("\n".join(lines) + "\n")
        return p

    cases["too_few"] = (text("few.csv", good[:4]), ["plane 0 has 4", "at least 5", "add matches"])
    nan = list(good)
    nan[6] = "1.0,2.0,nan,4.0"
    cases["nan_row"] = (text("nan.csv", ["x,y,xp,yp"] + nan), ["line 8", "'nan'", "repair or remove"])
    cols = list(good)
    cols[2] = "1.0,2.0,3.0"
    cases["columns"] = (text("cols.csv", cols), ["line 3", "3 columns, expected 4", "same columns"])
    six = [g + ",1,7" for g in good]
    cases["six_columns"] = (text("six.csv", six), ["6 columns", "--plane-column"])
    empty_field = list(good)
    empty_field[0] = "1.0,,3.0,4.0"
    cases["empty_field"] = (text("empty.csv", empty_field), ["line 1", "not a finite number"])
    p = tmp_path / "bin.csv"
    p.write_bytes(b"\xff\xfe\x00\x81garbage")
    cases["not_text"] = (p, ["not a text file", "CSV/TSV"])
    p = tmp_path / "m.xlsx"
    p.write_text("x")
    cases["unknown_type"] = (p, ["unknown file type '.xlsx'", ".csv"])
    p = tmp_path / "broken.npy"
    p.write_bytes(b"not an npy file")
    cases["broken_npy"] = (p, ["cannot be read as .npy", "valid .npy"])
    p = tmp_path / "broken.mat"
    p.write_bytes(b"\x00" * 200)
    cases["broken_mat"] = (p, ["cannot be read as .mat"])
    np.save(tmp_path / "nan.npy", np.r_[np.c_[x, xp], [[1.0, np.nan, 2.0, 3.0]]])
    cases["nan_npy"] = (tmp_path / "nan.npy", [f"row {N} (0-based)", "repair or remove"])
    np.save(tmp_path / "three.npy", np.c_[x, xp][:, :3])
    cases["npy_columns"] = (tmp_path / "three.npy", ["3 columns, expected 4 or 5"])
    lab = np.zeros(N)
    lab[5] = 0.5
    np.savez(tmp_path / "lab.npz", x=x, xp=xp, labels=lab)
    cases["fractional_label"] = (tmp_path / "lab.npz", ["row 5", "not an integer"])
    return cases


def test_bad_files_error_and_leave_nothing(tmp_path, one_plane, capsys):
    _, x, xp, _ = one_plane
    for name, (path, parts) in _bad_files(tmp_path, x, xp).items():
        with pytest.raises(ValueError) as exc:
            read_matches(path)
        msg = str(exc.value)
        assert msg.startswith(str(path)), (name, msg)
        for part in parts:
            assert part in msg, (name, part, msg)
        out = tmp_path / f"out_{name}"
        assert cli.main(["estimate", str(path), "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert str(path) in err and parts[0] in err, (name, err)
        assert not out.exists(), name
    assert cli.main(["estimate", str(tmp_path / "missing.csv"), "--out", str(tmp_path / "o")]) == 2
    assert "no such file" in capsys.readouterr().err and not (tmp_path / "o").exists()


def test_write_result_is_atomic(tmp_path, monkeypatch):
    """A failure while writing leaves neither a half-written file nor the folder."""
    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(est, "_figure", boom)
    out = tmp_path / "new"
    with pytest.raises(RuntimeError, match="disk full"):
        est.write_result({"a": 1}, np.zeros((5, 2)), np.zeros((5, 2)), out)
    assert not out.exists()
    old = tmp_path / "old"
    old.mkdir()
    (old / "result.json").write_text('{"old": true}')
    with pytest.raises(RuntimeError):
        est.write_result({"a": 1}, np.zeros((5, 2)), np.zeros((5, 2)), old)
    assert sorted(p.name for p in old.iterdir()) == ["result.json"]
    assert json.loads((old / "result.json").read_text()) == {"old": True}


@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
def test_write_result_modes_honour_the_umask(tmp_path, monkeypatch, umask):
    """Issue 25 item 9: result.json and matches.png get the mode a plain `open` would give
    (0o666 & ~umask), not mkstemp's 0600."""
    import os
    import stat

    monkeypatch.setattr(est, "_figure", lambda result, x, xp, path: Path(path).write_bytes(b"png"))
    old = os.umask(umask)
    try:
        paths = est.write_result({"a": 1}, np.zeros((5, 2)), np.zeros((5, 2)), tmp_path / "out")
    finally:
        os.umask(old)
    assert sorted(p.name for p in paths) == ["matches.png", "result.json"]
    for p in paths:
        assert stat.S_IMODE(p.stat().st_mode) == 0o666 & ~umask, (p.name, oct(p.stat().st_mode))


# --------------------------------------------------------------------------------------------
# estimation


def test_estimate_single_plane_recovers_truth(tmp_path, one_plane, capsys, monkeypatch):
    H_true, x, xp, path = one_plane
    shutil.copy(path, tmp_path / "matches.csv")
    monkeypatch.chdir(tmp_path)
    cmd = _readme_commands()[0]
    assert cmd[:2] == ["estimate", "matches.csv"]
    out = tmp_path / cmd[cmd.index("--out") + 1]
    assert cli.main(cmd) == 0  # the README's example, as written
    printed = capsys.readouterr().out
    assert "1 plane(s)" in printed and "σ̂=" in printed
    res = json.loads((out / "result.json").read_text())
    assert (out / "matches.png").stat().st_size > 10_000
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temporaries left
    assert res["status"] == "OK" and res["method"] == "normalized_dlt"
    assert set(res["versions"]) >= {"hetero_h", "jax", "numpy", "python"}
    (p,) = res["planes"]
    assert _nees(p["H"], p["covariance"], H_true) < NEES_BOUND
    # σ̂² has 2n − 8 = 72 dof: within the 99.9 % interval of σ² χ²₇₂ / 72
    lo, hi = stats.chi2.ppf([0.0005, 0.9995], 72) / 72
    assert lo < p["sigma_hat"] ** 2 / SIGMA**2 < hi
    # residuals are π(H x) − x' with the reported H (numpy route), errors their symmetric form
    np.testing.assert_allclose(p["residuals"], apply_h(p["H"], x) - xp, atol=1e-9)
    e_back = np.linalg.norm(apply_h(np.linalg.inv(p["H"]), xp) - x, axis=1)
    e_sym = np.sqrt(0.5 * (np.sum(np.square(p["residuals"]), 1) + e_back**2))
    np.testing.assert_allclose(p["symmetric_transfer_error"], e_sym, rtol=1e-9)
    assert p["outliers"] == []


def test_outliers_flagged_and_sigma_given(one_plane):
    H_true, x, xp, _ = one_plane
    xp = xp.copy()
    xp[[3, 17]] += [[30.0, -20.0], [0.0, 25.0]]
    res = est.estimate_matches(x, xp)
    assert res["planes"][0]["outliers"] == [3, 17]
    # with sigma given, the covariance is that σ² times the unit one: the ratio to σ̂ is exact
    a = est.estimate_matches(x, xp, sigma=0.7)
    b = est.estimate_matches(x, xp, sigma=1.4)
    np.testing.assert_allclose(np.asarray(b["planes"][0]["covariance"]),
                               4.0 * np.asarray(a["planes"][0]["covariance"]), rtol=1e-12)
    assert a["planes"][0]["sigma_used"] == 0.7


def test_trim_outliers_deterministic(one_plane):
    _, x, xp, _ = one_plane
    xp = xp.copy()
    xp[[3, 17]] += [[30.0, -20.0], [0.0, 25.0]]
    valid = np.ones(N, bool)
    valid[-2:] = False  # padding
    keep, info = est.trim_outliers(x, xp, valid=valid)
    keep2, _ = est.trim_outliers(x, xp, valid=valid)
    np.testing.assert_array_equal(keep, keep2)
    assert not keep[[3, 17]].any() and not keep[-2:].any() and keep.sum() == N - 4
    assert info["converged"] and info["sigma"] < info["sigma_raw"]


def test_estimate_joint_two_planes(tmp_path, monkeypatch):
    rng = np.random.default_rng(11)
    Hs, xs, xps = _scene(rng, planes=2, n=30)
    lab = np.repeat([3, 8], 30)
    np.savetxt(tmp_path / "planes.tsv", np.c_[lab, np.concatenate(xs), np.concatenate(xps)],
               delimiter="\t", header="plane\tx\ty\txp\typ", comments="", fmt="%.12g")
    monkeypatch.chdir(tmp_path)
    cmd = _readme_commands()[1]
    assert cmd[:2] == ["estimate", "planes.tsv"]
    out = tmp_path / cmd[cmd.index("--out") + 1]
    assert cli.main(cmd) == 0  # the README's example, as written
    res = json.loads((out / "result.json").read_text())
    assert res["method"] == "weighted" and res["joint"]["status"] == "OK"
    assert [p["label"] for p in res["planes"]] == [3, 8]
    for p, H in zip(res["planes"], Hs, strict=True):
        assert _nees(p["H"], p["covariance"], H) < NEES_BOUND


@pytest.mark.skipif(importlib.util.find_spec("hetero_h.robust") is None,
                    reason="hetero_h.robust (issue 13) not merged yet")
def test_estimate_unlabelled_robust(tmp_path, one_plane):
    H_true, x, xp, _ = one_plane
    xp = xp.copy()
    xp[:6] = np.random.default_rng(3).uniform(0, 640, (6, 2))
    path = tmp_path / "u.csv"
    np.savetxt(path, np.c_[x, xp], delimiter=",")
    res, _ = est.run_file(path, detect="robust")
    (p,) = res["planes"]
    assert not set(range(6)) & set(p["rows"])
    assert _nees(p["H"], p["covariance"], H_true) < NEES_BOUND


def test_estimate_without_out_prints_and_writes_nothing(tmp_path, one_plane, capsys, monkeypatch):
    """`hetero-h estimate FILE` (no --out) prints the summary and writes no file (it crashed:
    the output folder of None)."""
    _, _, _, path = one_plane
    monkeypatch.chdir(tmp_path)
    assert cli.main(["estimate", str(path)]) == 0
    assert "1 plane(s)" in capsys.readouterr().out
    assert not list(tmp_path.iterdir())


@pytest.mark.skipif(importlib.util.find_spec("hetero_h.robust") is not None,
                    reason="hetero_h.robust is present")
def test_detect_without_robust_module_says_so(one_plane, capsys):
    _, _, _, path = one_plane
    assert cli.main(["estimate", str(path), "--detect", "robust"]) == 2
    assert "needs the robust front end hetero_h.robust" in capsys.readouterr().err


def test_show_adelaidermf(tmp_path, monkeypatch):
    from hetero_h.datasets import adelaidermf_dir

    try:
        adelaidermf_dir()
    except FileNotFoundError:
        pytest.skip("AdelaideRMF data not found")
    monkeypatch.chdir(tmp_path)
    cmd = _readme_commands()[2]
    assert cmd[:2] == ["show", "adelaidermf"] and cli.main(cmd) == 0  # the README's example
    assert (tmp_path / cmd[-1]).stat().st_size > 100_000  # the image pair
    out = tmp_path / "f" / "johnsona.png"  # no images: the points on the frame
    assert cli.main(["show", "adelaidermf", "johnsona", "--out", str(out)]) == 0
    assert out.stat().st_size > 10_000
    assert cli.main(["show", "adelaidermf", "nosuch", "--out", str(out)]) == 2
