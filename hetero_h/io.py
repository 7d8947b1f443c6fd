"""Reading a user's own correspondences: [`read_matches`][].

One correspondence per row, `x, y, x', y'` in pixels (`(x, y)` in view 1, `(x', y')` in
view 2, `x' ~ H x`), optionally with a plane label. Supported files:

- **text** (`.csv`, `.tsv`, `.txt`, `.dat`): comma, tab, semicolon or whitespace separated
  (detected from the first data line); an optional header line (any line whose fields are not
  all numbers, before the first data line); blank lines and lines starting with `#` are
  skipped (a header line has no numeric field). 4 columns, or 5 with the plane label last; with a header, `plane_column` may name
  the label column (anywhere), else it is a 0-based column index; `plane_column="none"`
  reads no labels: the first 4 columns are the coordinates and any further ones are ignored
  (a 5th column of scores or weights).
- **NumPy** `.npy`: one (N, 4) or (N, 5) array; `.npz`: the arrays `x`, `xp` (N, 2) and
  optionally `labels` (N,), or one (N, 4) / (N, 5) array.
- **MATLAB** `.mat` (`scipy.io.loadmat`, read lazily): the variables `x`, `xp` (N, 2) and
  optionally `labels`; or one (N, 4) / (N, 5) matrix; or the AdelaideRMF layout `data`
  (6, N) homogeneous `(x, y, 1, x', y', 1)` with `label` (1, N), whose label 0 (gross
  outlier) becomes −1.

**Labels.** Integers; a negative label marks a correspondence that belongs to no plane (it
is read but not fitted). Without a label column every correspondence is on one plane
(label 0).

**Errors.** A file that cannot be used raises `ValueError` naming the file, the line (text,
1-based, header counted) or row (arrays, 0-based) and the fix: wrong number of columns, a
non-numeric or non-finite value, a non-integer label, a plane with fewer than `min_points`
correspondences, an unknown or unreadable format. `FileNotFoundError` if there is no file.
"""

import os
from pathlib import Path

import numpy as np

__all__ = ["read_matches", "TEXT_SUFFIXES", "SUFFIXES"]

TEXT_SUFFIXES = (".csv", ".tsv", ".txt", ".dat")
SUFFIXES = TEXT_SUFFIXES + (".npy", ".npz", ".mat")
_NAMES4 = ("x", "y", "x'", "y'")
_COLUMNS = "x, y, x', y' (pixels), optionally a 5th column with the plane label"


def _err(path, where: str, what: str, fix: str) -> ValueError:
    loc = f" {where}" if where else ""
    return ValueError(f"{path}{loc}: {what}; {fix}")


# --------------------------------------------------------------------------------------------
# text files


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def _split(line: str, delim: str | None) -> list[str]:
    return [f.strip() for f in (line.split(delim) if delim else line.split())]


def _delimiter(line: str, suffix: str) -> str | None:
    if suffix == ".tsv" or "\t" in line:
        return "\t"
    for d in (",", ";"):
        if d in line:
            return d
    return None  # whitespace


def _no_labels(plane_column) -> bool:
    """`plane_column="none"` (any case): no label column, extra columns ignored."""
    return isinstance(plane_column, str) and plane_column.strip().lower() == "none"


def _label_index(plane_column, header: list[str] | None, ncol: int, path, where: str) -> int | None:
    if _no_labels(plane_column):
        return None
    if plane_column is None:
        return 4 if ncol == 5 else None
    if isinstance(plane_column, str) and not plane_column.lstrip("-").isdigit():
        if header is None:
            raise _err(path, "", f"plane_column {plane_column!r} is a name but the file has no header line",
                       "give the 0-based column index instead, or add a header line")
        if plane_column not in header:
            raise _err(path, "line of the header", f"no column named {plane_column!r} (columns: {header})",
                       "pass one of those names as the plane column")
        return header.index(plane_column)
    j = int(plane_column)
    j = j + ncol if j < 0 else j
    if not 0 <= j < ncol:
        raise _err(path, where, f"plane column {plane_column} is out of range for {ncol} columns",
                   f"give a 0-based index below {ncol}")
    return j


def _read_text(path: Path, plane_column):
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as err:
        raise _err(path, "", "not a text file (it is not UTF-8)",
                   f"save it as CSV/TSV text or use one of {', '.join(SUFFIXES)}") from err
    header, hdr_line, rows, lines = None, None, [], []
    delim = None
    ncol = None
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if delim is None and ncol is None:
            delim = _delimiter(line, path.suffix.lower())
        fields = _split(line, delim)
        if ncol is None and header is None and not any(_is_number(f) for f in fields):
            header, hdr_line = fields, lineno
            continue
        if ncol is None:
            ncol = len(fields) if header is None else len(header)
        if len(fields) != ncol:
            raise _err(path, f"line {lineno}", f"{len(fields)} columns, expected {ncol} like "
                       f"{'the header' if header is not None and not rows else 'the first data line'}",
                       f"every row needs the same columns ({_COLUMNS}); repair or remove that line")
        rows.append(fields)
        lines.append(lineno)
    if not rows:
        raise _err(path, "", "no data lines", f"write one correspondence per line: {_COLUMNS}")
    where0 = f"line {hdr_line}" if header is not None else f"line {lines[0]}"
    lab = _label_index(plane_column, header, ncol, path, where0)
    n_coord = ncol - (lab is not None)
    if n_coord != 4 and not (_no_labels(plane_column) and ncol > 4):
        raise _err(path, where0, f"{ncol} columns"
                   + (f" with the plane label in column {lab}" if lab is not None else ""),
                   f"expected 4 coordinate columns ({_COLUMNS}); with more columns name the label "
                   "column (--plane-column) and remove the others")
    coord_cols = [j for j in range(ncol) if j != lab][:4]
    coords = np.empty((len(rows), 4))
    labels = np.zeros(len(rows), np.int64)
    names = header or ["x", "y", "x'", "y'", "label"]
    for i, (fields, lineno) in enumerate(zip(rows, lines, strict=True)):
        for c, j in enumerate(coord_cols):
            try:
                v = float(fields[j])
            except ValueError:
                v = None
            if v is None or not np.isfinite(v):
                raise _err(path, f"line {lineno}", f"column {j} ({names[j] if j < len(names) else j}) is "
                           f"{fields[j]!r}, not a finite number",
                           "repair or remove that line (NaN/Inf and empty fields are not allowed)")
            coords[i, c] = v
        if lab is not None:
            labels[i] = _label_value(fields[lab], path, f"line {lineno}")
    return coords[:, :2], coords[:, 2:], labels


def _label_value(s, path, where) -> int:
    try:
        v = float(s)
    except (TypeError, ValueError):
        v = float("nan")
    if not np.isfinite(v) or v != round(v):
        raise _err(path, where, f"plane label '{s}' is not an integer",
                   "labels must be integers (a negative label: the match is on no plane); if that "
                   "column is not a plane label, read the file with plane_column='none' "
                   "(hetero-h: --plane-column none)")
    return int(v)


# --------------------------------------------------------------------------------------------
# arrays (.npy, .npz, .mat)


def _from_table(a, path, plane_column, what: str):
    a = np.asarray(a)
    if a.ndim != 2:
        raise _err(path, "", f"{what} has shape {a.shape}, expected (N, 4) or (N, 5)",
                   f"store one correspondence per row: {_COLUMNS}")
    ncol = a.shape[1]
    lab = _label_index(plane_column, None, ncol, path, "") if plane_column is not None else (
        4 if ncol == 5 else None)
    if ncol - (lab is not None) != 4 and not (_no_labels(plane_column) and ncol > 4):
        raise _err(path, "", f"{what} has {ncol} columns, expected 4 or 5",
                   f"store one correspondence per row: {_COLUMNS}"
                   + ("" if ncol in (4, 5) else "; or give the label column (--plane-column)"))
    cols = [j for j in range(ncol) if j != lab][:4]
    return _checked_arrays(a[:, cols[:2]], a[:, cols[2:]], None if lab is None else a[:, lab], path)


def _checked_arrays(x, xp, labels, path):
    for name, a in (("x", x), ("xp", xp)):
        a = np.asarray(a)
        if not np.issubdtype(a.dtype, np.number) or np.issubdtype(a.dtype, np.complexfloating):
            raise _err(path, "", f"{name} has dtype {a.dtype}, not real numbers",
                       "store the coordinates as floating-point numbers")
    x, xp = np.asarray(x, np.float64), np.asarray(xp, np.float64)
    if x.ndim != 2 or x.shape[1] != 2 or xp.shape != x.shape:
        raise _err(path, "", f"x and xp have shapes {x.shape} and {xp.shape}, expected (N, 2) each",
                   "store x (view 1) and xp (view 2) as N-by-2 arrays of pixels")
    bad = ~np.isfinite(np.c_[x, xp])
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise _err(path, f"row {i} (0-based)", f"coordinate {_NAMES4[j]} is "
                   f"{np.c_[x, xp][i, j]}, not a finite number",
                   f"repair or remove that row ({int(bad.any(axis=1).sum())} such rows in all)")
    if labels is None:
        lab = np.zeros(len(x), np.int64)
    else:
        labels = np.asarray(labels).reshape(-1)
        if labels.shape != (len(x),):
            raise _err(path, "", f"{labels.size} labels for {len(x)} correspondences",
                       "give one plane label per correspondence")
        lab = np.empty(len(x), np.int64)
        for i, v in enumerate(labels):
            lab[i] = _label_value(v, path, f"row {i} (0-based)")
    return x, xp, lab


def _read_npz(path, plane_column):
    with np.load(path, allow_pickle=False) as z:
        keys = list(z.files)
        if "x" in keys and "xp" in keys:
            lk = next((k for k in ("labels", "label") if k in keys), None)
            return _checked_arrays(z["x"], z["xp"], None if lk is None else z[lk], path)
        if len(keys) == 1:
            return _from_table(z[keys[0]], path, plane_column, f"array {keys[0]!r}")
    raise _err(path, "", f"holds the arrays {keys}", "store x and xp ((N, 2) each, optionally labels "
               "(N,)) or a single (N, 4) / (N, 5) array")


def _read_mat(path, plane_column):
    import scipy.io  # lazily: keeps `import hetero_h` light

    m = {k: v for k, v in scipy.io.loadmat(path).items() if not k.startswith("__")}
    if "x" in m and "xp" in m:
        lk = next((k for k in ("labels", "label") if k in m), None)
        return _checked_arrays(m["x"], m["xp"], None if lk is None else m[lk], path)
    if "data" in m and np.ndim(m["data"]) == 2 and np.shape(m["data"])[0] == 6:  # AdelaideRMF
        d = np.asarray(m["data"], np.float64).T
        with np.errstate(divide="ignore", invalid="ignore"):
            x, xp = d[:, 0:2] / d[:, 2:3], d[:, 3:5] / d[:, 5:6]
        lab = None
        if "label" in m:
            lab = np.asarray(m["label"]).reshape(-1).astype(np.float64)
            lab = np.where(lab == 0, -1, lab)  # AdelaideRMF: 0 = gross outlier
        return _checked_arrays(x, xp, lab, path)
    tables = [k for k, v in m.items() if np.ndim(v) == 2 and np.shape(v)[1] in (4, 5)]
    if len(tables) == 1:
        return _from_table(m[tables[0]], path, plane_column, f"variable {tables[0]!r}")
    raise _err(path, "", f"holds the variables {sorted(m)}", "store x and xp (N-by-2 each, optionally "
               "labels) or a single N-by-4 / N-by-5 matrix, or AdelaideRMF's data (6-by-N) and label")


# --------------------------------------------------------------------------------------------


def read_matches(path, *, plane_column=None, min_points: int = 5):
    """Read correspondences and their plane labels from a file (module docstring for formats).

    **Arguments:**
    - `path`: the file (`str` or `os.PathLike`).
    - `plane_column`: the label column of a text file (a header name, or a 0-based index;
      negative counts from the end) or of a single-array file; default: the 5th column when
      there are 5, else no labels.
    - `min_points`: correspondences needed per plane (5: four determine `H`, σ̂ of eq. 40
      needs at least one residual).

    **Returns:** `(x, xp, labels)`: (N, 2), (N, 2) float64 pixels in file order and (N,) int64
    labels (negative: on no plane; all 0 without a label column).

    **Raises:** `FileNotFoundError` if `path` is not a file; `ValueError` naming the file, the
    line or row and the fix for anything unusable (module docstring).
    """
    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"path must be a str or os.PathLike, got {type(path).__name__}")
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    suffix = path.suffix.lower()
    try:
        if suffix in TEXT_SUFFIXES:
            x, xp, labels = _read_text(path, plane_column)
        elif suffix == ".npy":
            x, xp, labels = _from_table(np.load(path, allow_pickle=False), path, plane_column, "the array")
        elif suffix == ".npz":
            x, xp, labels = _read_npz(path, plane_column)
        elif suffix == ".mat":
            x, xp, labels = _read_mat(path, plane_column)
        else:
            raise _err(path, "", f"unknown file type {suffix!r}",
                       f"use one of {', '.join(SUFFIXES)} (text: {_COLUMNS})")
    except ValueError as err:
        if str(err).startswith(str(path)):
            raise
        raise _err(path, "", f"cannot be read as {suffix} ({err})",
                   f"check that the file is a valid {suffix} file") from err
    except Exception as err:  # noqa: BLE001 - numpy/scipy raise many kinds for a broken file
        raise _err(path, "", f"cannot be read as {suffix} ({type(err).__name__}: {err})",
                   f"check that the file is a valid {suffix} file") from err
    _check_planes(path, labels, min_points)
    return x, xp, labels


def _check_planes(path, labels, min_points):
    planes = np.unique(labels[labels >= 0])
    if planes.size == 0:
        raise _err(path, "", "no correspondence has a plane label ≥ 0",
                   "label at least one plane (negative labels mark matches on no plane)")
    for k in planes:
        rows = np.flatnonzero(labels == k)
        if rows.size < min_points:
            shown = ", ".join(str(r) for r in rows[:8])
            raise _err(path, "", f"plane {int(k)} has {rows.size} correspondence(s) (data rows {shown}, "
                       f"0-based); at least {min_points} are needed",
                       "add matches to that plane, or give its rows a negative label to leave them out")
