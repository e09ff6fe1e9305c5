"""Input checks shared by the command lines (mpchgg_jax.cli) (the library neither reads argv nor writes
files, so checking where a run will write is the CLIs' job)."""

from __future__ import annotations

import sys
from pathlib import Path

from mpchgg_jax._checks import OutputFolderError, ensure_output_folder


def output_folder(path: str | Path, flag: str = "--out") -> Path:
    """:func:`mpchgg_jax._checks.ensure_output_folder` for a command line: ``flag`` names the folder
    in the message; raises SystemExit with the command's ``error:`` line."""
    try:
        return ensure_output_folder(path, flag)
    except OutputFolderError as e:
        raise SystemExit(f"error: {e}") from None


def failed_groups_status(failed: list[str], total: int, where: str = "") -> int:
    """A sweep's exit status: 1 (with a message on stderr naming the ``failed`` groups) when any of
    its ``total`` groups failed, else 0. A script or CI job running a sweep must not take one whose
    groups failed for a success; the other groups' results are kept either way."""
    if not failed:
        return 0
    print(f"error: {len(failed)} of {total} group(s) failed ({'; '.join(failed)}{where})", file=sys.stderr)
    return 1
