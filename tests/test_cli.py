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
