"""The README's real-data example runs as written (in a subprocess, from a temporary folder)."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from hetero_h import datasets

README = Path(__file__).resolve().parents[1] / "README.md"


def _example() -> str:
    text = README.read_text()
    m = re.search(r"### A real-data example.*?```python\n(.*?)```", text, re.S)
    assert m, "README lost its real-data example"
    return m.group(1)


def test_readme_real_data_example_runs(tmp_path):
    try:
        datasets.adelaidermf_dir()
    except FileNotFoundError as err:
        pytest.skip(f"AdelaideRMF data not found ({err})")
    env = dict(os.environ, PYTHONPATH=str(README.parent) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.setdefault("HETERO_H_DATA", str(datasets.data_root()))
    out = subprocess.run([sys.executable, "-c", _example()], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "NoiseLevel(sigma=" in out.stdout and "held-out NEES" in out.stdout
    ratio = float(re.search(r"first-order trace: ([0-9.]+) ± ([0-9.]+)", out.stdout).group(1))
    se = float(re.search(r"first-order trace: ([0-9.]+) ± ([0-9.]+)", out.stdout).group(2))
    assert abs(ratio - 1) < 4 * se + 0.02  # k = 4 s.e., plus 2% for second-order terms
    assert (tmp_path / "heldout_ellipses.png").stat().st_size > 10_000
