"""What kind of SOURCE a path is, judged by its name and what sits beside it (never by opening a reader).

Low in the io package on purpose: `sources.open_source`, the recording dispatcher and its readers and
`recording.tf.read_tf` all ask it, and it imports none of them.
"""

from __future__ import annotations

from pathlib import Path

from harvestcli.core.errors import InputError
from harvestcli.core.io.images import IMAGE_SUFFIXES

RECORDING_KINDS = ("ros1", "ros2", "mcap")


def regular_file_problem(path: Path) -> str | None:
    """Why `path` (not a folder) is no file to read: a FIFO, socket or device would block or never end. None for
    a regular file (or a link to one); checked by name (stat), never by opening it."""
    import stat

    try:
        mode = path.stat().st_mode
    except OSError:
        return None  # missing: whoever opens it says so
    if stat.S_ISREG(mode):
        return None
    what = ("a FIFO" if stat.S_ISFIFO(mode) else "a socket" if stat.S_ISSOCK(mode)
            else "a character device" if stat.S_ISCHR(mode) else "a block device" if stat.S_ISBLK(mode)
            else "a folder" if stat.S_ISDIR(mode) else "not a file")
    return f"not a regular file ({what})"


def detect_kind(path: Path) -> str:
    """'image', 'folder', 'coco', 'ros1', 'ros2' or 'mcap'; InputError for anything else."""
    if not path.exists():
        raise InputError(path, "no such file or folder")
    if not path.is_dir() and (problem := regular_file_problem(path)):
        raise InputError(path, problem)
    if path.is_dir():
        if (path / "metadata.yaml").is_file() or any(path.glob("*.db3")) or any(path.glob("*.mcap")):
            return "ros2"
        return "folder"
    suffix = path.suffix.lower()
    if suffix in IMAGE_SUFFIXES:
        return "image"
    if suffix == ".bag":
        return "ros1"
    if suffix == ".db3":
        return "ros2"
    if suffix == ".mcap":
        return "ros2" if (path.parent / "metadata.yaml").is_file() else "mcap"
    if suffix == ".json":
        return "coco"
    raise InputError(path, f"unknown file type {suffix or '(no suffix)'}: expected an image, a folder of images, "
                     "a COCO .json, a ROS1 .bag, a ROS2 bag (.db3/.mcap/folder) or an .mcap log")
