"""JAX's persistent compilation cache for the command-line tools.

Compiling the training cycle or an evaluation rollout with MJX costs tens of seconds (about 60 s
for the training cycle on an H100, 25 s per evaluation group); a rerun, a resumed run or another
seed of the same settings compiles the same programs again. The entry points under
``mpchgg`` call :func:`enable` first, so those reruns load the compiled programs from disk
instead (measured: an MJX evaluation group's compile 26 s → 8 s on the CPU, the rest being
tracing). ``MPCHGG_JAX_CACHE`` chooses the folder (default ``$XDG_CACHE_HOME/mpchgg_jax/xla``,
i.e. ``~/.cache/mpchgg_jax/xla``); ``MPCHGG_JAX_CACHE=off`` disables it; a
``JAX_COMPILATION_CACHE_DIR`` already set is left as it is.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

MIN_COMPILE_S = 1.0
"""Programs that compile faster than this are not written to the cache."""


def cache_dir() -> Path | None:
    """The folder :func:`enable` uses, or None when the cache is off."""
    choice = os.environ.get("MPCHGG_JAX_CACHE", "")
    if choice.lower() in ("off", "0", "false", "no"):
        return None
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return Path(os.environ["JAX_COMPILATION_CACHE_DIR"])
    if choice:
        return Path(choice).expanduser()
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "mpchgg_jax" / "xla"


def enable() -> Path | None:
    """Turn the persistent cache on (see the module docstring); returns its folder or None."""
    path = cache_dir()
    if path is None:
        return None
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:  # a read-only home: run without the cache rather than fail
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_S)
    return path
