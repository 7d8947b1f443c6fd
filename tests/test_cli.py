"""Tests of the command line `hetero-h` (in-process) and the experiment machinery."""

import json

import pytest

from hetero_h import cli
from hetero_h import experiment as ex

SUBCOMMANDS = ["reproduce", "experiment", "list", "demo"]


@pytest.mark.parametrize("argv", [[]] + [[c] for c in SUBCOMMANDS])
def test_help(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(argv + ["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "usage: hetero-h" in out
    if not argv:
        for c in SUBCOMMANDS:
            assert c in out


def test_no_command_is_an_error(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main([])
    assert exc.value.code == 2


def test_list_shows_demo(capsys):
    assert cli.main(["list"]) == 0
    out = capsys.readouterr().out
    assert "demo" in out and "normalised DLT" in out


def test_unknown_experiment(capsys, tmp_path):
    assert cli.main(["experiment", "no-such-thing", "--out", str(tmp_path)]) == 2
    assert "no experiment named" in capsys.readouterr().err
    assert cli.main(["reproduce", "--only", "no-such-thing", "--out", str(tmp_path)]) == 2


def test_experiment_demo_quick(tmp_path, capsys):
    assert cli.main(["experiment", "demo", "--quick", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "RMS transfer error" in out and "report:" in out
    res = ex.load_results(tmp_path / "demo", "demo")
    assert res["name"] == "demo" and res["seed"] == 0 and res["config"]["quick"] is True
    assert set(res) >= {"config", "seed", "results", "code", "timestamp", "version", "environment"}
    assert res["environment"]["jax_enable_x64"] is True
    assert res["results"]["ratio_dlt_over_normalized"] > 0
    report = (tmp_path / "demo" / "report.md").read_text()
    assert "| claim of the report | measured here | holds? |" in report
    assert "normalised DLT more accurate than raw DLT" in report
    assert "](demo_errors.png)" in report and (tmp_path / "demo" / "demo_errors.png").exists()
    json.loads((tmp_path / "demo" / "demo.json").read_text())


FAKE = '''"""A fake experiment for the tests.

Command: `hetero-h experiment fake`
"""
from hetero_h.experiment import ClaimRow, ExperimentReport, save_results

NAME = "fake"


def main(out_dir, quick=False):
    p = save_results(out_dir, NAME, {"quick": quick}, 1, {"value": 3.0})
    (out_dir / "fig.png").write_bytes(b"")
    return ExperimentReport(NAME, [ClaimRow("a | b", "3.0", True), ClaimRow("c", "-", None)],
                            ["fig.png"], "Some *text*.", results_path=p)
'''

BROKEN = '''"""A broken experiment."""
NAME = "broken"


def main(out_dir, quick=False):
    raise RuntimeError("boom")
'''


def test_reproduce_with_env_override(tmp_path, monkeypatch, capsys):
    root = tmp_path / "exps"
    for name, src in [("fake", FAKE), ("broken", BROKEN)]:
        (root / name).mkdir(parents=True)
        (root / name / "run.py").write_text(src)
    (root / "_skip").mkdir()
    (root / "_skip" / "run.py").write_text('"""skipped"""')
    monkeypatch.setenv(ex.ENV_VAR, str(root))
    assert [e.name for e in ex.list_experiments()] == ["broken", "fake"]
    assert cli.main(["list"]) == 0
    assert "A fake experiment for the tests." in capsys.readouterr().out

    out = tmp_path / "out"
    assert cli.main(["reproduce", "--quick", "--out", str(out), "--only", "fake"]) == 0
    report = (out / "report.md").read_text()
    assert "| fake | a \\| b | 3.0 | yes |" in report and "| fake | c | - | — |" in report
    assert "](fake/fig.png)" in report and "](fake/fake.json)" in report
    assert ex.load_results(out / "fake" / "fake.json")["results"] == {"value": 3.0}

    assert cli.main(["reproduce", "--out", str(out)]) == 1  # the broken one fails, fake runs
    report = (out / "report.md").read_text()
    assert "RuntimeError: boom" in report and "| broken | experiment runs to completion" in report
    assert "| fake | a \\| b | 3.0 | yes |" in report


def test_reproduce_jobs_gives_the_same_report(tmp_path, monkeypatch):
    """`--jobs 2` (spawned worker processes) writes the report `--jobs 1` writes, rows in the
    order of the experiments, times aside; a bad `--jobs` is refused by argparse."""
    root = tmp_path / "exps"
    for name, src in [("fake", FAKE), ("broken", BROKEN), ("zfake", FAKE.replace('"fake"', '"zfake"'))]:
        (root / name).mkdir(parents=True)
        (root / name / "run.py").write_text(src)
    monkeypatch.setenv(ex.ENV_VAR, str(root))

    def rows(out):
        text = (out / "report.md").read_text()
        return [ln for ln in text.splitlines() if ln.startswith("| ") and " s |" not in ln and "min |" not in ln]

    assert cli.main(["reproduce", "--quick", "--jobs", "1", "--out", str(tmp_path / "one")]) == 1
    assert cli.main(["reproduce", "--quick", "--jobs", "2", "--out", str(tmp_path / "two")]) == 1
    one, two = rows(tmp_path / "one"), rows(tmp_path / "two")
    assert one == two and any("zfake" in r for r in one) and any("RuntimeError: boom" in r for r in one)
    assert [r.split("|")[1].strip() for r in one if "| 3.0 |" in r] == ["fake", "zfake"]
    for bad in ("0", "-1", "two"):
        with pytest.raises(SystemExit):
            cli.main(["reproduce", "--jobs", bad, "--out", str(tmp_path / "bad")])


# --------------------------------------------------------------------------------------------
# `hetero-h bench --help`, `estimate --images`, `show RESULT_DIR`, `show MATCHES` (issue 26).
# Compile budget: one single-plane fit of 40 points (the shape of tests/test_estimate.py).


def test_bench_help_names_the_command(capfd):
    """`hetero-h bench --help` runs benchmarks/run.py, whose usage names the command."""
    assert cli.main(["bench", "--help"]) == 0
    out = capfd.readouterr().out
    assert out.startswith("usage: hetero-h bench ") and "usage: run.py" not in out
    assert "--quick" in out


N_PLANE = 40
IMAGES = ("view1.png", "view2.png")


def _readme_commands() -> list[list[str]]:
    """The `hetero-h` command lines of the README's section on `hetero-h estimate`."""
    import re
    import shlex
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    m = re.search(r"## Your own matches: `hetero-h estimate`.*?```bash\n(.*?)```", text, re.S)
    assert m, "README lost its hetero-h estimate example"
    return [shlex.split(line)[1:] for line in m.group(1).splitlines() if line.startswith("hetero-h ")]


def _pair(tmp_path):
    """40 matches of one plane (3 of them gross outliers), 2 more on no plane (label −1), and
    two 480 × 640 images."""
    import numpy as np
    from _scenes import apply_h

    rng = np.random.default_rng(26)
    H = np.array([[0.9, 0.05, 30.0], [-0.04, 0.95, 15.0], [1e-4, -5e-5, 1.0]])
    x = rng.uniform(40, 600, (N_PLANE + 2, 2))
    x[:, 1] *= 0.7
    xp = apply_h(H, x) + rng.normal(scale=0.5, size=x.shape)
    x = x + rng.normal(scale=0.5, size=x.shape)
    xp[[4, 9, 30]] += [[40.0, -25.0], [-30.0, 30.0], [0.0, 45.0]]
    labels = np.r_[np.zeros(N_PLANE, int), [-1, -1]]
    path = tmp_path / "matches.csv"
    np.savetxt(path, np.c_[x, xp, labels], delimiter=",", header="x,y,xp,yp,plane", comments="",
               fmt="%.10g")
    from hetero_h._experiment_plot import pyplot

    img = np.zeros((480, 640, 3))
    img[..., 1] = np.linspace(0, 1, 640)
    for name in IMAGES:
        pyplot().imsave(tmp_path / name, img)
    return x, xp, labels, path


def _by_gid(fig, gid):
    return [a for ax in fig.axes for a in ax.get_children() if a.get_gid() == gid]


def _counts(fig):
    """Points drawn per gid in each view, the ellipses, the labelled worst rows."""
    out = {}
    for v, ax in enumerate(fig.axes[:2]):
        for gid in ("inliers", "flagged", "unassigned"):
            (c,) = [a for a in ax.collections if a.get_gid() == gid]
            out[gid, v] = len(c.get_offsets())
    (ell,) = _by_gid(fig, "ellipses")
    out["ellipses"] = len(ell.get_paths())
    out["worst"] = sorted(int(t.get_text().split(":")[0][1:]) for t in _by_gid(fig, "worst"))
    return out


def test_estimate_images_figure_and_show_round_trip(tmp_path, capsys, monkeypatch):
    """The README's `estimate --images A B --out DIR` draws inliers, flagged and unassigned
    matches apart (counts from result.json), one ellipse per inlier magnified by the factor
    written on the figure, the 5 worst rows labelled; result.json keeps the matches,
    configuration, seed and versions, and `show DIR` redraws the figure from it alone."""
    import numpy as np

    from hetero_h import estimate as est
    from hetero_h.plot import N_WORST, ellipse_magnification, result_figure

    x, xp, labels, path = _pair(tmp_path)
    monkeypatch.chdir(tmp_path)
    cmd, show, _ = _readme_commands()[3:6]
    assert cmd[:2] == ["estimate", "matches.csv"] and cmd[cmd.index("--images") + 1:][:2] == list(IMAGES)
    out = tmp_path / cmd[cmd.index("--out") + 1]
    assert cli.main(cmd) == 0  # the README's example, as written
    assert (out / "matches.png").stat().st_size > 20_000
    res, x2, xp2 = est.read_result(out)
    np.testing.assert_allclose(x2, x, atol=1e-7)
    np.testing.assert_allclose(xp2, xp, atol=1e-7)
    assert res["matches"]["labels"] == labels.tolist() and res["image_size"] == [480, 640]
    assert res["seed"] == 0 and res["config"]["seed"] == 0 and res["config"]["method"] == "auto"
    assert res["config"]["images"] == [str((tmp_path / n).resolve()) for n in IMAGES]
    assert res["config"]["matches"] == str(path.resolve())
    assert set(res["versions"]) >= {"hetero_h", "jax", "numpy", "python", "code"}
    (p,) = res["planes"]
    assert p["outliers"] == [4, 9, 30] and res["n_unassigned"] == 2

    fig = result_figure(res, x2, xp2, image_size=res["image_size"])
    c = _counts(fig)
    for v in (0, 1):
        assert c["inliers", v] == N_PLANE - 3 and c["flagged", v] == 3 and c["unassigned", v] == 2
    assert c["ellipses"] == N_PLANE - 3
    e = np.asarray(p["symmetric_transfer_error"])
    assert c["worst"] == sorted(np.argsort(-e)[:N_WORST].tolist())  # rows of the file = rows here
    texts = " ".join(t.get_text() for t in fig.texts) + fig.axes[1].get_title()
    # the factor on the figure is ellipse_magnification of the drawn covariances
    (ell,) = _by_gid(fig, "ellipses")
    import hetero_h as hh

    keep = np.setdiff1d(p["rows"], p["outliers"])
    S = hh.transfer_covariance(np.asarray(p["H"]), np.asarray(p["covariance"]), x[keep],
                               point_cov=np.broadcast_to(p["sigma_used"] ** 2 * np.eye(2), (keep.size, 2, 2)))
    scale = ellipse_magnification(np.asarray(S), area=480 * 640, n=len(x))
    assert f"magnified {scale:g}×" in texts and scale >= 1
    from hetero_h._experiment_plot import pyplot

    pyplot().close(fig)

    # show RESULT_DIR: the figure again (the images from the result's config), elsewhere
    assert show[:2] == ["show", str(out.relative_to(tmp_path)) + "/"] and cli.main(show) == 0
    assert (tmp_path / show[-1]).stat().st_size > 20_000 and "wrote" in capsys.readouterr().out
    # the images moved since: a note, the figure on the image frame
    (tmp_path / IMAGES[1]).rename(tmp_path / "moved.png")
    assert cli.main(["show", str(out), "--out", str(tmp_path / "frame.png")]) == 0
    assert "no such image file" in capsys.readouterr().err and (tmp_path / "frame.png").exists()
    (tmp_path / "moved.png").rename(tmp_path / IMAGES[1])
    # a directory without result.json, or --images without --out: messages, exit status 2
    assert cli.main(["show", str(tmp_path / "nothing")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert cli.main(["estimate", str(path), "--images", *IMAGES]) == 2
    assert "give --out DIR" in capsys.readouterr().err


def test_show_matches_with_images(tmp_path, monkeypatch, capsys):
    """The README's `show MATCHES --images A B` draws a user's pair by plane label (no
    estimation): every match in each view, the unlabelled ones apart; default output MATCHES
    with .png."""
    _, _, _, path = _pair(tmp_path)
    fig = cli._show_matches(path, None, [tmp_path / n for n in IMAGES])
    for ax in fig.axes[:2]:
        sizes = [len(c.get_offsets()) for c in ax.collections]
        assert sorted(sizes) == [2, N_PLANE]  # grey: no plane; plane 0
        assert ax.get_images()  # drawn on the image
    monkeypatch.chdir(tmp_path)
    cmd = _readme_commands()[5]
    assert cmd[:2] == ["show", "matches.csv"] and cli.main(cmd) == 0  # the README's example
    assert (tmp_path / cmd[-1]).stat().st_size > 10_000
    assert cli.main(["show", "matches.csv", "--images", *IMAGES]) == 0  # default: MATCHES .png
    assert (tmp_path / "matches.png").stat().st_size > 10_000
    assert cli.main(["show", "matches.csv", "--images", IMAGES[0], "missing.png"]) == 2
    assert "missing.png: no such image file" in capsys.readouterr().err
    assert cli.main(["show", "adelaidermf"]) == 2  # a sequence name is needed
    assert "needs a sequence name" in capsys.readouterr().err


def test_ellipse_magnification_direct():
    """Median 2σ semi-axis 2 px, 500 points on 640 × 480: target 0.4·sqrt(614.4) = 9.9 px,
    ratio 4.96 → 5; never below 1; 1 for no ellipses."""
    import numpy as np

    from hetero_h.plot import ellipse_magnification

    covs = np.broadcast_to(np.eye(2), (500, 2, 2))
    assert ellipse_magnification(covs, k=2.0, area=640 * 480, n=500) == 5.0
    assert ellipse_magnification(covs, k=2.0, area=640 * 480, n=20) == 20.0  # ratio 24.8
    assert ellipse_magnification(400 * covs, k=2.0, area=640 * 480, n=500) == 1.0
    assert ellipse_magnification(np.zeros((0, 2, 2)), area=1.0, n=5) == 1.0


def test_estimate_images_of_another_size_warn(tmp_path):
    """Matches far outside an image given with --images: a warning that names the file."""
    import numpy as np

    from hetero_h import estimate as est
    from hetero_h._experiment_plot import pyplot

    _, _, _, path = _pair(tmp_path)
    pyplot().imsave(tmp_path / "small.png", np.zeros((100, 120, 3)))
    with pytest.warns(UserWarning, match=r"small\.png: \d+ % of the view-2 points lie outside"):
        est.run_file(path, out_dir=tmp_path / "o", images=[tmp_path / IMAGES[0], tmp_path / "small.png"])
