"""Results files of the experiments: [`save_results`][hetero_h.experiment.save_results] (JSON with
the configuration, seed and provenance), [`load_results`][hetero_h.experiment.load_results] and the
code version. Public names are re-exported by `hetero_h.experiment`."""

import dataclasses
import datetime as _dt
import json
import os
import platform
import subprocess
from pathlib import Path
from typing import Any

import numpy as np


def repo_root() -> Path:
    import hetero_h

    return Path(hetero_h.__file__).resolve().parents[1]


def code_version() -> dict[str, Any]:
    """`{"commit": sha or None, "dirty": bool or None}` of the checkout holding the package."""
    root = repo_root()
    try:
        commit = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
            timeout=10, check=True,
        ).stdout.strip()
        dirty = bool(
            subprocess.run(
                ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                capture_output=True, text=True, timeout=10, check=True,
            ).stdout.strip()
        )
        return {"commit": commit, "dirty": dirty}
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}


def _environment() -> dict[str, Any]:
    import hetero_h

    env: dict[str, Any] = {
        "hetero_h": getattr(hetero_h, "__version__", None),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "platform": platform.platform(),
    }
    try:
        import jax

        env["jax"] = jax.__version__
        env["jax_enable_x64"] = bool(jax.config.jax_enable_x64)
        env["devices"] = [str(d) for d in jax.devices()]
    except Exception:  # noqa: BLE001 - the metadata must never break a save
        pass
    return env


def _jsonable(v):
    """Convert NumPy/JAX arrays and scalars, Paths, dataclasses, tuples and sets for JSON."""
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return _jsonable(dataclasses.asdict(v))
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple, set)):
        return [_jsonable(x) for x in v]
    if isinstance(v, Path):
        return str(v)
    if isinstance(v, (np.generic,)):
        return v.item()
    if hasattr(v, "__array__") and not isinstance(v, (str, bytes)):
        return np.asarray(v).tolist()
    return v


def save_results(out_dir, name: str, config: dict, seed, results: dict) -> Path:
    """Write `out_dir/<name>.json` and return its path.

    The file holds `name`, `config`, `seed`, `results` (arrays become nested lists; NaN and
    Inf are written as the JSON extensions `NaN`/`Infinity`, which Python reads back), and the
    provenance: `code` (git commit of the package's checkout and whether tracked files were
    modified), `timestamp` (UTC, ISO 8601), `version` (package), `environment` (Python, NumPy,
    JAX, x64 flag, devices, platform).
    """
    import hetero_h

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    doc = {
        "name": name,
        "config": _jsonable(config),
        "seed": _jsonable(seed),
        "results": _jsonable(results),
        "code": code_version(),
        "timestamp": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "version": getattr(hetero_h, "__version__", None),
        "environment": _environment(),
    }
    path = out_dir / f"{name}.json"
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2, allow_nan=True) + "\n", encoding="utf-8")
    os.replace(tmp, path)
    return path


def load_results(path, name: str | None = None) -> dict:
    """Read a results file: `load_results(file)` or `load_results(out_dir, name)`."""
    path = Path(path)
    if name is not None:
        path = path / f"{name}.json"
    elif path.is_dir():
        files = sorted(path.glob("*.json"))
        if len(files) != 1:
            raise ValueError(f"{path} holds {len(files)} JSON files; pass the name")
        path = files[0]
    return json.loads(path.read_text(encoding="utf-8"))
