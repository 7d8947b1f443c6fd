"""The README's code runs as written (in a subprocess, from a temporary folder): the API tour
and the real-data example."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from hetero_h import datasets

README = Path(__file__).resolve().parents[1] / "README.md"


def _example(heading: str = "A real-data example") -> str:
    text = README.read_text()
    m = re.search(rf"### {heading}.*?```python\n(.*?)```", text, re.S)
    assert m, f"README lost its section '{heading}'"
    return m.group(1)


def _run(code: str, cwd, **env_defaults):
    env = {**env_defaults, **os.environ}
    env["PYTHONPATH"] = str(README.parent) + os.pathsep + os.environ.get("PYTHONPATH", "")
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=300)


def test_readme_api_tour_runs(tmp_path):
    out = _run(_example("API tour"), tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "Fit(sigma=" in out.stdout
    assert float(re.search(r"exact Ξ vs jax.jacfwd: (\S+)", out.stdout).group(1)) < 1e-8
    r, se = (float(v) for v in re.search(r"first-order trace: ([0-9.]+) ± ([0-9.]+)", out.stdout).groups())
    assert abs(r - 1) < 4 * se + 0.02  # k = 4 s.e., plus 2% for second-order terms at σ = 1
    assert float(re.search(r"joint / independent RMS transfer error: ([0-9.]+)", out.stdout).group(1)) < 1.0


def test_readme_real_data_example_runs(tmp_path):
    try:
        datasets.adelaidermf_dir()
    except FileNotFoundError as err:
        pytest.skip(f"AdelaideRMF data not found ({err})")
    out = _run(_example(), tmp_path, HETERO_H_DATA=str(datasets.data_root()))
    assert out.returncode == 0, out.stderr[-3000:]
    assert "NoiseLevel(sigma=" in out.stdout and "held-out NEES" in out.stdout
    ratio = float(re.search(r"first-order trace: ([0-9.]+) ± ([0-9.]+)", out.stdout).group(1))
    se = float(re.search(r"first-order trace: ([0-9.]+) ± ([0-9.]+)", out.stdout).group(2))
    assert abs(ratio - 1) < 4 * se + 0.02  # k = 4 s.e., plus 2% for second-order terms
    assert (tmp_path / "heldout_ellipses.png").stat().st_size > 10_000
