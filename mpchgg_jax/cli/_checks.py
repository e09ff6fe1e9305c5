"""Input checks shared by the command lines (mpchgg_jax.cli) (the library neither reads argv nor writes
files, so checking where a run will write is the CLIs' job)."""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path


def output_folder(path: str | Path, flag: str = "--out") -> Path:
    """Create ``path`` (with its parents) and check that a file can be written there.

    Call it before the work whose results go there: a run must not end unable to save them.
    Raises SystemExit naming the folder (a plain file in the path, no permission, ...).
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise SystemExit(f"error: {flag} {path} is a file, not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):  # mkdir succeeds on a folder we cannot write into
            pass
    except OSError as e:
        raise SystemExit(f"error: {flag} {path}: cannot write there ({e.strerror or e})") from None
    return path


def failed_groups_status(failed: list[str], total: int, where: str = "") -> int:
    """A sweep's exit status: 1 (with a message on stderr naming the ``failed`` groups) when any of
    its ``total`` groups failed, else 0. A script or CI job running a sweep must not take one whose
    groups failed for a success; the other groups' results are kept either way."""
    if not failed:
        return 0
    print(f"error: {len(failed)} of {total} group(s) failed ({'; '.join(failed)}{where})", file=sys.stderr)
    return 1
