"""Atomic output: write to a temporary file beside the target, then rename, so a crash never leaves half a file."""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from harvestcli.core.paths import check_output_file


@contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path in the target's folder; on success it replaces `path`, on error it is removed.

    The temporary name keeps the target's suffix so writers that choose a format by extension
    (OpenCV, PLY writers) still work. A target that cannot be a file (a folder, a parent that is a file) is an
    InputError naming it, before anything is written.
    """
    target = check_output_file(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{target.stem}.", suffix=f".tmp{target.suffix}", dir=target.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    # mkstemp creates 0600 files; outputs should get the usual permissions (0666 less the umask).
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    try:
        yield tmp
        os.replace(tmp, target)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        if err.filename2 is None and err.filename in (None, str(tmp), tmp):
            # a failed write (a full disk, `ulimit -f`) names the file being written, not its temporary name
            raise OSError(err.errno, err.strerror or str(err), str(target)) from err
        raise
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())


def write_text(path: str | os.PathLike[str], text: str) -> None:
    write_bytes(path, text.encode("utf-8"))


def write_json(path: str | os.PathLike[str], obj: Any, *, indent: int | None = None) -> None:
    text = json.dumps(obj, indent=indent, allow_nan=False, separators=None if indent else (",", ":"))
    write_text(path, text + "\n")


def write_yaml(path: str | os.PathLike[str], obj: Any) -> None:
    import yaml

    write_text(path, yaml.safe_dump(obj, sort_keys=False))


def link_or_copy(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> None:
    """`dst` as the bytes of `src`, which stays: a hard link where the file system has them, else a copy (merges
    of window folders use it, so one cut off half-way starts again from intact parts)."""
    import shutil

    dst = Path(dst)
    dst.unlink(missing_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)
