"""Shared checks of config fields (the configs are frozen dataclasses validated in __post_init__)."""

from __future__ import annotations

import operator


def as_int(value):
    """``value`` as a plain int; TypeError for a float, a bool or anything else that is not an integer."""
    if isinstance(value, bool):
        raise TypeError(f"{value!r} is a bool")
    return operator.index(value)


def integers(obj, *names: str) -> None:
    """Make each named field of the frozen dataclass ``obj`` a plain int, or raise ValueError.

    Counts and sizes become shapes, loop lengths and ``range`` bounds: 2.5 substeps would run 3 while
    the control period said 2.5, and True would pass as 1. So floats and bools are refused, and
    integer types such as numpy's (sweeps build configs from arrays) are stored as int. None is kept.
    """
    for name in names:
        value = getattr(obj, name)
        if value is None:
            continue
        try:
            value = as_int(value)
        except TypeError:
            raise ValueError(f"{name} must be an integer, got {value!r}") from None
        object.__setattr__(obj, name, value)


class OutputFolderError(ValueError):
    """An output folder that cannot be written (a file in its place, no permission, a full disk)."""


def ensure_output_folder(path, name: str = "out"):
    """Create ``path`` (with its parents) and check that a file can be written there; returns it as
    a Path. Call it before the work whose results go there: a run must not end unable to save them.
    Raises :class:`OutputFolderError` naming the folder (``name``: the setting that gave it)."""
    import tempfile
    from pathlib import Path

    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputFolderError(f"{name} {path} is a file, not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):  # mkdir succeeds on a folder we cannot write into
            pass
    except OSError as e:
        raise OutputFolderError(f"{name} {path}: cannot write there ({e.strerror or e})") from None
    return path
