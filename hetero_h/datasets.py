"""Real two-view data: the AdelaideRMF homography sequences.

AdelaideRMF (Wong, Chin, Yu, Suter, ICCV 2011) holds two-view point correspondences with
manual plane labels. Its 19 homography sequences are loaded here as plain float64 numpy
arrays, one `(x, xp)` pair per plane, ready for `jnp.asarray`:

```python
from hetero_h.datasets import load_adelaidermf
seq = load_adelaidermf("bonhall", images=False)
x, xp = seq.planes[0]                     # (105, 2) each, xp ~ H x
H = hetero_h.normalized_dlt(jnp.asarray(x), jnp.asarray(xp))
```

The data are not shipped with the package. They are looked for, in this order, under the
`root` argument, under the folder named by the environment variable `HETERO_H_DATA`, or under
`shared/data/` beside the repository (see [`data_root`][]).

Caveats of the data that matter for evaluation (see the data folder's README.md):

- The labels are slightly noisy: a few labelled "inliers" are tens of pixels off their
  plane's homography (napierb plane 1, elderhalla plane 1, ...). Trim or evaluate robustly.
- Many correspondences are exact duplicates (120 of 1068 in bonhall, 300 of 2084 in
  unihouse), and a few duplicated pairs carry two different plane labels. Nothing here
  removes them: the arrays are the files' contents, in the files' order.
- `johnsona` and `johnsonb` come from text files (printed to 5 significant digits, so
  coordinates of 1000 px or more are rounded to 0.1 px) and have no images or scores. They
  are one image pair: every johnsona correspondence is also in johnsonb, whose labelling
  is finer.

Please cite the data set as its authors ask: Hoi Sim Wong, Tat-Jun Chin, Jin Yu and
David Suter, *Dynamic and Hierarchical Multi-Structure Geometric Model Fitting*, ICCV 2011.
"""

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ENV_VAR = "HETERO_H_DATA"
"""Environment variable naming the data folder (the one holding `adelaidermf/`)."""

_RMF_DIR = "adelaidermf"
_MAT_NAMES = (
    "barrsmith",
    "bonhall",
    "bonython",
    "elderhalla",
    "elderhallb",
    "hartley",
    "ladysymon",
    "library",
    "napiera",
    "napierb",
    "neem",
    "nese",
    "oldclassicswing",
    "physics",
    "sene",
    "unihouse",
    "unionhouse",
)
_TXT_DIR = "johnson_txt_from_magsac"
_TXT_FILES = {"johnsona": "johnssona_pts.txt", "johnsonb": "johnssonb_pts.txt"}  # magsac's spelling
_NAMES = tuple(sorted(_MAT_NAMES + tuple(_TXT_FILES)))

PointPair = tuple[np.ndarray, np.ndarray]


def adelaidermf_names() -> list[str]:
    """The names of the 19 AdelaideRMF homography sequences, sorted. Needs no data.

    **Returns:**

    A new list of 19 strings, from `"barrsmith"` to `"unionhouse"`.
    """
    return list(_NAMES)


@dataclass(frozen=True, eq=False, repr=False)
class AdelaideRMF:
    """One AdelaideRMF sequence, as returned by [`load_adelaidermf`][].

    All arrays are read-only numpy arrays (copy them to modify). Points are in pixels,
    `x` in image 1 and `xp` in image 2, and keep the file's order within each group.

    **Fields:**

    - `name`: the sequence name.
    - `planes`: one `(x, xp)` pair of `(k, 2)` float64 arrays per labelled plane, in label
      order 1..K.
    - `outliers`: the `(x, xp)` pair of the points labelled 0 (gross outliers).
    - `images`: `(img1, img2)`, `(H, W, 3)` uint8 arrays; `None` for johnsona / johnsonb
      (no images) or when loaded with `images=False`.
    - `labels`: `(N,)` int64, the label of every correspondence in file order
      (0 = outlier, k = plane k).
    - `scores`: `(N,)` float64 SIFT matching scores in file order; `None` for the johnson
      sequences.
    - `image_size`: `(H, W)` of the images, known even with `images=False`; `None` for
      the johnson sequences.
    - `source`: the file the data came from.
    """

    name: str
    planes: list[PointPair]
    outliers: PointPair
    images: tuple[np.ndarray, np.ndarray] | None
    labels: np.ndarray
    scores: np.ndarray | None
    image_size: tuple[int, int] | None
    source: Path

    @property
    def n_planes(self) -> int:
        """The number of labelled planes K."""
        return len(self.planes)

    @property
    def plane_sizes(self) -> tuple[int, ...]:
        """The number of points of each plane, in label order 1..K."""
        return tuple(len(x) for x, _ in self.planes)

    @property
    def n_outliers(self) -> int:
        """The number of points labelled 0."""
        return len(self.outliers[0])

    @property
    def n_points(self) -> int:
        """The number N of correspondences, inliers and outliers together."""
        return len(self.labels)

    def all_points(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every correspondence in the file's order, for robust or multi-model fitting.

        **Returns:**

        `(x, xp, labels)`: new, writable arrays of shapes `(N, 2)`, `(N, 2)` float64 and
        `(N,)` int64.
        """
        n = self.n_points
        x, xp = np.empty((n, 2)), np.empty((n, 2))
        for k, (xk, xpk) in enumerate([self.outliers, *self.planes]):
            mask = self.labels == k
            x[mask], xp[mask] = xk, xpk
        return x, xp, self.labels.copy()

    def __repr__(self) -> str:
        if self.image_size is None:
            images = "no images"
        else:
            images = "images {}x{}".format(*self.image_size)
            images += "" if self.images is not None else " (not loaded)"
        return (
            f"AdelaideRMF({self.name!r}, {self.n_points} correspondences, planes "
            f"{list(self.plane_sizes)}, {self.n_outliers} outliers, {images})"
        )


def _default_candidates() -> list[tuple[Path, str]]:
    here = Path(__file__).resolve().parents[2] / "shared" / "data"
    cwd = Path.cwd().parent / "shared" / "data"
    out = [(here, "default: ../shared/data beside the repository")]
    if cwd.resolve() != here:
        out.append((cwd, "default: ../shared/data relative to the working directory"))
    return out


def _candidates(root: str | os.PathLike | None) -> list[tuple[Path, str]]:
    """The places to look, each with where it came from. An explicit `root`, else a set
    `HETERO_H_DATA`, is the only place looked: a wrong setting fails instead of being
    silently replaced by a default."""
    if root is not None:
        if not isinstance(root, (str, os.PathLike)):
            raise TypeError(f"root must be a str or os.PathLike, got {type(root).__name__}")
        return [(Path(root).expanduser(), "root argument")]
    env = os.environ.get(ENV_VAR, "")
    if env:
        return [(Path(env).expanduser(), f"environment variable {ENV_VAR}")]
    return _default_candidates()


def _not_found(what: str, looked: list[str]) -> FileNotFoundError:
    places = "\n".join(f"  - {line}" for line in looked)
    return FileNotFoundError(
        f"{what} not found. Looked in:\n{places}\n"
        f"Point at the data folder (the one holding {_RMF_DIR}/, or {_RMF_DIR}/ itself) with "
        f"the environment variable {ENV_VAR}=/path/to/data or with the argument "
        f"root='/path/to/data'."
    )


def data_root(root: str | os.PathLike | None = None) -> Path:
    """The data folder: where the data sets (`adelaidermf/`, ...) are looked for.

    Looked for, in order: `root`; else the environment variable `HETERO_H_DATA`; else
    `../shared/data` beside the repository (`Path(hetero_h.__file__).resolve().parents[2]
    / "shared" / "data"`), then `../shared/data` relative to the working directory.
    When `root` or `HETERO_H_DATA` is given, it is the only place looked.

    **Arguments:**

    - `root`: a folder, or `None` to use the environment variable or the defaults.

    **Returns:**

    The first of these that is an existing directory, as a `Path`.

    **Raises:**

    `FileNotFoundError` listing every place looked, if none exists; `TypeError` if `root`
    is not a path.
    """
    looked = []
    for path, origin in _candidates(root):
        if path.is_dir():
            return path
        looked.append(f"{path} ({origin}): no such directory")
    raise _not_found("Data folder", looked)


def _is_rmf_dir(path: Path) -> bool:
    return (path / _TXT_DIR).is_dir() or any((path / f"{n}.mat").is_file() for n in _MAT_NAMES)


def adelaidermf_dir(root: str | os.PathLike | None = None) -> Path:
    """The AdelaideRMF folder: `adelaidermf/` under the data folder, or the folder itself.

    **Arguments:**

    - `root`: as for [`data_root`][]; it may name the folder holding `adelaidermf/` or
      `adelaidermf/` itself.

    **Returns:**

    The folder holding the `.mat` files, as a `Path`.

    **Raises:**

    `FileNotFoundError` listing every place looked, if none holds the data.
    """
    looked = []
    for path, origin in _candidates(root):
        if (path / _RMF_DIR).is_dir():
            return path / _RMF_DIR
        if path.is_dir() and _is_rmf_dir(path):
            return path
        why = f"has no {_RMF_DIR}/ folder" if path.is_dir() else "no such directory"
        looked.append(f"{path} ({origin}): {why}")
    raise _not_found("AdelaideRMF data", looked)


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.flags.writeable = False
    return a


def _check_name(name: object) -> str:
    if not isinstance(name, str):
        raise TypeError(f"name must be a str, got {type(name).__name__}: {name!r}")
    if name not in _NAMES:
        raise ValueError(f"Unknown AdelaideRMF sequence {name!r}; valid names: {', '.join(_NAMES)}")
    return name


def _read_mat(path: Path, images: bool):
    import scipy.io  # lazily: keeps `import hetero_h` light

    fields = ["data", "label", "score"] + (["img1", "img2"] if images else [])
    m = scipy.io.loadmat(path, variable_names=fields)
    missing = [f for f in fields if f not in m]
    if missing:
        raise ValueError(f"{path}: not an AdelaideRMF file, lacks field(s) {missing}")
    if images:
        imgs = (m["img1"], m["img2"])
        size = imgs[0].shape[:2]
    else:
        imgs = None
        size = next(shape[:2] for var, shape, _ in scipy.io.whosmat(path) if var == "img1")
    return m["data"].T, m["label"].ravel(), m["score"].ravel(), imgs, size


def _read_txt(path: Path):
    a = np.loadtxt(path, dtype=np.float64, ndmin=2)
    if a.shape[1] != 7:
        raise ValueError(f"{path}: expected 7 columns (x1 y1 1 x2 y2 1 label), got {a.shape[1]}")
    return a[:, :6], a[:, 6], None, None, None


def load_adelaidermf(
    name: str, root: str | os.PathLike | None = None, *, images: bool = True
) -> AdelaideRMF:
    """Load one AdelaideRMF homography sequence.

    The `.mat` files' homogeneous rows (exactly 1 in every file) are divided out, so the
    returned points are inhomogeneous pixels; nothing else is changed (no deduplication,
    no reordering within a group).

    **Arguments:**

    - `name`: one of [`adelaidermf_names`][]`()`.
    - `root`: where the data are, as for [`adelaidermf_dir`][]; by default the environment
      variable `HETERO_H_DATA`, else `../shared/data` beside the repository.
    - `images`: whether to load the two images (a few MB per sequence). Without them a
      sequence loads in a few milliseconds; `image_size` is filled in either way.

    **Returns:**

    An [`AdelaideRMF`][] with `planes`, `outliers`, `images`, `labels`, `scores`,
    `image_size` and `source`.

    **Raises:**

    `TypeError` if `name` is not a string; `ValueError` for an unknown name (the message
    lists the valid ones) or a malformed file; `FileNotFoundError` if the data are not
    found (the message lists every place looked and how to point at the data).
    """
    name = _check_name(name)
    folder = adelaidermf_dir(root)
    if name in _TXT_FILES:
        source = folder / _TXT_DIR / _TXT_FILES[name]
    else:
        source = folder / f"{name}.mat"
    if not source.is_file():
        raise FileNotFoundError(
            f"{source} not found: the AdelaideRMF folder {folder} lacks sequence {name!r}. "
            f"Point {ENV_VAR}=/path/to/data (or root=) at a complete copy."
        )
    if name in _TXT_FILES:
        data, labels, scores, imgs, size = _read_txt(source)
    else:
        data, labels, scores, imgs, size = _read_mat(source, images)

    if data.ndim != 2 or data.shape[1] != 6 or labels.shape != (len(data),):
        raise ValueError(
            f"{source}: expected 6xN data and N labels, got {data.shape}, {labels.shape}"
        )
    if not np.all(labels == np.round(labels)) or labels.min(initial=0) < 0:
        raise ValueError(f"{source}: labels must be non-negative integers")
    labels = labels.astype(np.int64)
    n_planes = int(labels.max(initial=0))
    present = set(np.unique(labels[labels > 0]).tolist())
    if present != set(range(1, n_planes + 1)):
        raise ValueError(f"{source}: plane labels {sorted(present)} are not 1..{n_planes}")
    data = np.asarray(data, dtype=np.float64)
    x = data[:, 0:2] / data[:, 2:3]
    xp = data[:, 3:5] / data[:, 5:6]

    def group(k: int) -> PointPair:
        mask = labels == k
        return _readonly(x[mask]), _readonly(xp[mask])

    return AdelaideRMF(
        name=name,
        planes=[group(k) for k in range(1, n_planes + 1)],
        outliers=group(0),
        images=None if imgs is None else (_readonly(imgs[0]), _readonly(imgs[1])),
        labels=_readonly(labels),
        scores=None if scores is None else _readonly(scores.astype(np.float64)),
        image_size=None if size is None else (int(size[0]), int(size[1])),
        source=source,
    )
