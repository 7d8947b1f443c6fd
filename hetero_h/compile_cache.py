"""JAX's persistent compilation cache, in one call.

Most of the wait of a fresh process is XLA compiling the library's programs. With the cache on,
a program compiled once (by any process of the same user, jax version and machine) is read
back from disk instead. The library never turns it on by itself (no global state changed on
import); the `hetero-h` command, the experiments, the notebooks and the test suite do, and a
user's program can with `hetero_h.enable_compilation_cache()`.

The folder is `$HETERO_H_CACHE` when set, else `$XDG_CACHE_HOME/hetero_h/jax` (default
`~/.cache/hetero_h/jax`): outside any checkout, so it survives a fresh clone.
`HETERO_H_CACHE=off` (or `0`, `none`, empty) turns it off.
"""

import os
from pathlib import Path

import jax

_OFF = ("", "0", "off", "none", "false", "no")


def cache_dir() -> Path | None:
    """The cache folder the environment asks for (module docstring), or None when it is off."""
    env = os.environ.get("HETERO_H_CACHE")
    if env is not None:
        return None if env.strip().lower() in _OFF else Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "hetero_h" / "jax"


def enable_compilation_cache(path: str | os.PathLike | None = None) -> Path | None:
    """Turn on JAX's persistent compilation cache for this process, caching every program
    (no minimum compile time or size).

    **Arguments:** `path`: the folder (created if needed); None: [`cache_dir`][] (the
    environment's choice, possibly off).

    **Returns:** the folder used, or None when the cache is off (then nothing changes).
    Changes this process's JAX configuration: call it at the start of a program.
    """
    folder = Path(path).expanduser() if path is not None else cache_dir()
    if folder is None:
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None  # a read-only home: compile as usual
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    return folder


__all__ = ["cache_dir", "enable_compilation_cache"]
