"""What every frame source shares: `SourceOptions` (how to read a SOURCE), the `Source` interface and the shape of
what `Source.info()` returns (`SourceInfo`: `ImagesInfo` or `RecordingInfo`, plain JSON-able dicts that
`harvest info` renders and prints with --json; a key absent from a TypedDict here is absent from the output).

Image folders and COCO data sets (`sources.py`) and recordings (`recording/source.py`) implement `Source`; this
module imports none of them, so each can import it without a circle. `sources.py` re-exports these names.
"""

from __future__ import annotations

import abc
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypedDict

from harvestcli.core.errors import UsageError
from harvestcli.core.progress import ProgressFn
from harvestcli.core.records import Frame


@dataclass(frozen=True, kw_only=True)
class SourceOptions:
    """How to read a SOURCE. Times are seconds from the start of the recording; `max_dt_s` pairs depth to colour."""

    color_topic: str | None = None
    depth_topic: str | None = None
    info_topic: str | None = None
    max_dt_s: float = 0.02
    require_depth: bool = False
    depth_dir: Path | None = None
    intrinsics_path: Path | None = None
    extrinsics_path: Path | None = None  # T_color_depth for a recording whose depth is another camera's
    depth_scale: float = 0.001  # metres per unit of a uint16 depth PNG (0.001: millimetres)
    recursive: bool = False
    every: int = 1
    start_s: float | None = None
    end_s: float | None = None
    limit: int | None = None

    def __post_init__(self) -> None:
        if self.every < 1:
            raise UsageError(f"--every must be at least 1, got {self.every}")
        if self.limit is not None and self.limit < 0:
            raise UsageError(f"--limit must not be negative, got {self.limit}")
        if self.max_dt_s < 0:
            raise UsageError(f"--max-dt must not be negative, got {self.max_dt_s}")
        if self.depth_scale <= 0:
            raise UsageError(f"--depth-scale must be positive, got {self.depth_scale}")
        if self.start_s is not None and self.end_s is not None and self.end_s < self.start_s:
            raise UsageError(f"--end ({self.end_s}) is before --start ({self.start_s})")


class ImagesInfo(TypedDict, total=False):
    """`info()` of an image folder or a COCO data set's images (sizes from a sample of at most 50 headers)."""

    format: str  # 'images' or 'coco'
    path: str
    images: int
    image_sizes: dict[str, int]  # 'WxH' -> images of that size in the sample
    sample_size: int
    unreadable_in_sample: int
    unreadable: list[dict[str, str]]  # {file, problem}
    depth_dir: str | None
    intrinsics: dict[str, Any] | None  # CameraIntrinsics.to_dict()
    rgbd: bool
    skipped: list[dict[str, str]]  # {file, problem}: image-named FIFOs, sockets, devices (folders only)


class TopicRow(TypedDict, total=False):
    """One topic of a recording in `RecordingInfo.topics`; role is color, depth, camera_info, undecodable or other."""

    topic: str
    type: str
    count: int
    role: str
    problem: str
    encoding: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float


class RgbdPairing(TypedDict, total=False):
    """How a recording's frames pair colour with depth (`RecordingInfo.rgbd`)."""

    color_topic: str
    depth_topic: str
    info_topic: str | None
    max_dt_s: float
    first_stamp_dt_s: float | None  # how far apart the first colour and depth stamps are: a hint for --max-dt
    registration: dict[str, Any]  # {depth_info_topic, extrinsics}: depth from another camera


class RecordingInfo(TypedDict, total=False):
    """`info()` of a recording (ROS1 bag, ROS2 bag, MCAP log)."""

    format: str  # 'ros1', 'ros2' or 'mcap'
    path: str
    storage: str
    compression: str | None
    message_count: int
    start_ns: int
    end_ns: int
    duration_s: float
    topics: list[TopicRow]
    undecodable: dict[str, str]
    rgbd: RgbdPairing | None
    frames: int | None
    problem: str | None  # why no frames can be read (no or ambiguous image topics)
    color_topic: str
    info_topic: str | None


SourceInfo = ImagesInfo | RecordingInfo


class Source(abc.ABC):
    """A readable SOURCE. `frames()` may be called more than once; each call streams from the start."""

    kind: str
    path: Path
    notes: list[str] | tuple[str, ...] = ()  # one line each for the user (the command prints them on stderr)

    @abc.abstractmethod
    def frames(self) -> Iterator[Frame]:
        """Frames in order, after the selection options (every/start/end/limit) are applied."""

    @abc.abstractmethod
    def info(self, *, progress: ProgressFn | None = None) -> SourceInfo:
        """What the source holds, JSON-able: format, counts, topics, sizes, RGB-D pairing. `progress` wraps a
        per-image loop, where there is one (see `core.progress`)."""

    def count_hint(self) -> int | None:
        """How many frames `frames()` will yield, when known cheaply (for progress bars)."""
        return None

    @property
    def image_dir(self) -> Path | None:
        """The folder the frame keys are image paths relative to (what a COCO file of these frames records as
        its `info.image_root`); None for a recording, whose frames have no image file."""
        return None


def select_by_index(frames: Iterator[Frame], options: SourceOptions) -> Iterator[Frame]:
    """Apply --every and --limit to a frame stream (start/end are applied by timed sources themselves)."""
    emitted = 0
    for i, frame in enumerate(frames):
        if options.limit is not None and emitted >= options.limit:
            return
        if i % options.every:
            continue
        emitted += 1
        yield frame


def selected_count(total: int, options: SourceOptions) -> int:
    n = (total + options.every - 1) // options.every
    return n if options.limit is None else min(n, options.limit)
