"""Checkpoints of a Monte Carlo run: the fingerprint of its configuration and its running state
saved atomically as `.npz` (and read by every process of a run that spans several)."""

import hashlib
import io
import os
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._mc_result import StreamingMoments

_CHECKPOINT_VERSION = 1


def _key_data(key) -> np.ndarray:
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        return np.asarray(jax.random.key_data(key))
    return np.asarray(key)


def _name(f) -> str:
    if hasattr(f, "describe"):
        return f.describe()
    return f"{getattr(f, '__module__', '')}.{getattr(f, '__qualname__', type(f).__name__)}"


def fingerprint(*, key, x, xp, ref, d, dtype, align, store_samples, noise, estimator) -> str:
    h = hashlib.sha256()
    for a in (_key_data(key), *jax.tree_util.tree_leaves(x), *jax.tree_util.tree_leaves(xp)):
        a = np.asarray(a)
        h.update(str(a.dtype).encode() + str(a.shape).encode() + np.ascontiguousarray(a).tobytes())
    if not isinstance(x, jax.Array):  # several planes: the structure too
        h.update(str(jax.tree_util.tree_structure(x)).encode())
    h.update(b"ref:" + (b"none" if ref is None else np.asarray(ref, np.float64).tobytes()))
    h.update(f"|{d}|{dtype}|{align}|{store_samples}|{_name(noise)}|{_name(estimator)}".encode())
    h.update(f"|v{_CHECKPOINT_VERSION}".encode())
    return h.hexdigest()


class Saved(NamedTuple):
    """The running state of a run (saved after every chunk, resumed from a checkpoint):
    trials `done`, the moments `mom`, the `failed` trial indices and the stored `samples`
    (a list of (k, d) blocks; None without `store_samples`). `failed` and `samples` grow in
    place as chunks are absorbed."""

    done: int
    mom: StreamingMoments
    failed: list
    samples: list | None


def save(path: Path, fp: str, trials_done: int, mom: StreamingMoments, failed, samples):
    tmp = path.with_name(path.name + ".tmp")
    arrays = dict(
        fingerprint=np.asarray(fp),
        trials_done=np.asarray(trials_done),
        n=np.asarray(mom.n),
        mean=mom.mean,
        M2=mom.M2,
        S3=mom.S3,
        S4=mom.S4,
        failed=np.asarray(failed, np.int64),
    )
    if samples is not None:
        arrays["samples"] = samples
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
    os.replace(tmp, path)


def load(path: Path, fp: str, src=None) -> Saved:
    """The state saved at `path` (read from `src`, a file-like object, when given); its
    `samples` the saved (k, d) array, or None."""
    with np.load(path if src is None else src, allow_pickle=False) as z:
        if str(z["fingerprint"]) != fp:
            raise ValueError(
                f"checkpoint {path} was written by a different Monte Carlo configuration "
                "(key, points, reference, noise, estimator, output or options differ); "
                "delete it or choose another path"
            )
        mom = StreamingMoments(int(z["n"]), z["mean"], z["M2"], z["S3"], z["S4"])
        samples = z["samples"] if "samples" in z else None
        return Saved(int(z["trials_done"]), mom, list(z["failed"]), samples)


def load_everywhere(path: Path, fp: str):
    """`load` in a run whose mesh spans several processes: process 0 reads the file (it alone
    writes it) and sends its bytes to every process, which all parse them (and raise alike), so
    every process resumes from the same state without a shared file system. `None` when
    process 0 has no file."""
    from jax.experimental import multihost_utils as mh

    raw = path.read_bytes() if jax.process_index() == 0 and path.exists() else None
    size = int(mh.broadcast_one_to_all(np.int32(-1 if raw is None else len(raw))))
    if size < 0:
        return None
    buf = np.frombuffer(raw, np.uint8) if raw is not None else np.zeros(size, np.uint8)
    data = np.asarray(mh.broadcast_one_to_all(buf), np.uint8).tobytes()
    return load(path, fp, io.BytesIO(data))
