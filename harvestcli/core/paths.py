"""Checks on output paths, run before any work: an `--out` of the wrong kind is bad input (exit 3), named at once.

`check_output_dir` for outputs that are folders, `check_output_file` for outputs that are single files. A path
that does not exist yet is fine when the nearest existing ancestor is a folder (outputs create their parents).
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from harvestcli.core.errors import InputError


def _check_parents(path: Path) -> None:
    """The nearest existing ancestor of `path` must be a folder (the rest are created)."""
    for parent in path.parents:
        if os.path.lexists(parent):
            if not parent.is_dir():
                raise InputError(path, f"parent {parent} is not a folder")
            return


def check_output_dir(path: str | os.PathLike[str]) -> Path:
    """`path` as a Path when it can be an output folder: a folder, or missing under a folder; else InputError."""
    p = Path(path)
    if os.path.lexists(p):
        if p.is_dir():
            return p
        if not p.exists():
            raise InputError(p, "is a broken symbolic link, expected a folder")
        raise InputError(p, "exists and is not a folder")
    _check_parents(p)
    return p


def check_output_file(path: str | os.PathLike[str]) -> Path:
    """`path` as a Path when it can be an output file: a regular file (replaced), or missing under a folder; else
    InputError (a folder, a device or other special file, a parent that is a file)."""
    p = Path(path)
    if os.path.lexists(p):
        if p.is_dir():
            raise InputError(p, "is a folder, expected a file path")
        if not p.exists():  # a dangling link: the atomic rename replaces the link itself
            _check_parents(p)
            return p
        if not stat.S_ISREG(p.stat().st_mode):
            raise InputError(p, "is not a regular file, expected a file path")
        return p
    _check_parents(p)
    return p
